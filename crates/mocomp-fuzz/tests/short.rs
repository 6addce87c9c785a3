//! Every fuzz target for a fixed number of executions from a fixed seed:
//! no crash and no hang, and the same figures on a second run.

use mocomp_fuzz::{fuzz, summary_line, targets, FuzzOptions, Report, SUMMARY_HEADER};
use std::path::PathBuf;
use std::time::Duration;

/// Executions per target: cheap targets get more.
fn execs(name: &str) -> u64 {
    match name {
        "mcap" => 3000,
        "tcpros" | "experiment-config" => 5000,
        _ => 20_000,
    }
}

fn opts(name: &str) -> FuzzOptions {
    FuzzOptions {
        seed: 26,
        max_execs: Some(execs(name)),
        // Generous: the test profile is slower than release, and the
        // machine is shared.
        hang_after: Duration::from_secs(5),
        worker_exe: Some(PathBuf::from(env!("CARGO_BIN_EXE_mocomp-fuzz"))),
        ..FuzzOptions::default()
    }
}

fn check(r: &Report) {
    eprintln!("{}", summary_line(r));
    let bad: Vec<_> = r
        .crashes
        .iter()
        .map(|f| format!("crash: {} (input {:?})", f.what, &f.input))
        .chain(
            r.hangs
                .iter()
                .map(|f| format!("hang: {} (input {:?})", f.what, &f.input)),
        )
        .collect();
    assert!(bad.is_empty(), "{}: {bad:#?}", r.target);
    assert_eq!(r.execs, execs(r.target));
    assert!(
        r.corpus > r.seeds.min(1),
        "{}: the corpus never grew",
        r.target
    );
}

#[test]
fn every_target_runs_clean() {
    eprintln!("{SUMMARY_HEADER}");
    for t in targets() {
        check(&fuzz(&t, &opts(t.name)));
    }
}

#[test]
fn a_run_is_reproducible() {
    let t = mocomp_fuzz::target("xmlrpc").unwrap();
    let o = FuzzOptions {
        max_execs: Some(800),
        ..opts("xmlrpc")
    };
    let (a, b) = (fuzz(&t, &o), fuzz(&t, &o));
    assert_eq!(a.classes, b.classes);
    assert_eq!(a.corpus, b.corpus);
}
