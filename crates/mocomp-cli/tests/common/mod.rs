//! Helpers shared by the binary's end-to-end tests (each test binary uses
//! its own subset of them).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output};
use std::time::{Duration, Instant};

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

/// A child process, killed when dropped (a failing test leaves none).
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `mocomp args` against the master at `uri`, its output to `log`.
pub fn spawn(args: &[&str], uri: &str, log: &Path) -> Proc {
    let f = std::fs::File::create(log).unwrap();
    Proc(
        Command::new(env!("CARGO_BIN_EXE_mocomp"))
            .args(args)
            .env("ROS_MASTER_URI", uri)
            .stdout(f.try_clone().unwrap())
            .stderr(f)
            .spawn()
            .unwrap(),
    )
}

/// Sends SIGTERM and waits (at most 20 s) for the process to end.
pub fn sigterm(p: &mut Proc) -> ExitStatus {
    // SAFETY: sending a signal to our own child.
    unsafe {
        libc::kill(p.0.id() as i32, libc::SIGTERM);
    }
    let t0 = Instant::now();
    loop {
        if let Some(s) = p.0.try_wait().unwrap() {
            return s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "process ignored SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits until `f` holds; fails the test naming `what` after `secs`.
pub fn wait_for(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(secs) {
        if f() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("{what}: not within {secs} s");
}

/// A JSON file.
pub fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}
