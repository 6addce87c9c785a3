//! Helpers shared by the binary's end-to-end tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs the `mocomp` binary with `args`.
pub fn mocomp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mocomp"))
        .args(args)
        .output()
        .expect("the mocomp binary runs")
}

/// A fresh, empty folder under the target's temporary directory.
pub fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
