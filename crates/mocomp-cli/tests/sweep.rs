//! `mocomp sweep`: the table and plots it writes, shards that merge into
//! the same table as one run, and bad sweeps refused with exit code 2.

mod common;

use common::{mocomp, tmp};
use std::path::Path;

/// A short, cheap sweep (oracle segmenter, 3 s runs) into `out`.
fn sweep(out: &Path, extra: &[&str]) -> std::process::Output {
    let out = out.to_string_lossy().into_owned();
    let mut args = vec![
        "sweep",
        "paper-fig4a,paper-fig4c",
        "--segmenter",
        "oracle",
        "--duration",
        "3",
        "--seeds",
        "2",
        "--param",
        "twin.robot.latency_s=0.02,0.12",
        "--param",
        "faults.segmentation_jitter_rows=2",
        "--quiet",
        "--out",
        &out,
    ];
    args.extend_from_slice(extra);
    mocomp(&args)
}

fn csv_rows(dir: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            // The label is quoted and holds commas; the rest do not.
            let (head, rest) = l.split_once(",\"").unwrap();
            let (label, tail) = rest.split_once("\",").unwrap();
            let mut v = vec![head.to_string(), label.to_string()];
            v.extend(tail.split(',').map(str::to_string));
            v
        })
        .collect()
}

#[test]
fn one_at_a_time_sweep_writes_its_table_and_plots() {
    let d = tmp("sweep_oat");
    let out = sweep(&d, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // Defaults, then two latencies, then one jitter: 4 sets x 2 experiments.
    let rows = csv_rows(&d);
    assert_eq!(rows.len(), 8, "{rows:?}");
    assert_eq!(rows[0][1], "defaults");
    // Columns: set, label, latency, jitter, experiment, seeds, max_median...
    let latency = |r: &Vec<String>| r[2].parse::<f64>().unwrap();
    assert_eq!(latency(&rows[0]), 0.02, "the defaults' own latency");
    // Latency 0.02 is the preset's own value: the same runs as the defaults.
    assert_eq!(rows[2][1], "twin.robot.latency_s=0.02");
    assert_eq!(rows[0][5..], rows[2][5..]);
    assert_eq!(rows[1][5..], rows[3][5..]);
    // Jitter changes what the paper's controller does.
    assert_ne!(rows[0][6], rows[6][6]);
    for f in [
        "sweep.json",
        "runs.jsonl",
        "sweep.txt",
        "sweep-twin.robot.latency_s.png",
        "sweep-faults.segmentation_jitter_rows.png",
    ] {
        assert!(d.join(f).is_file(), "{f} missing");
    }
    // Without the paper's four hold experiments there is no region table.
    assert!(!d.join("region.csv").exists());
}

#[test]
fn shards_merge_into_the_table_of_one_run() {
    let whole = tmp("sweep_whole");
    assert!(sweep(&whole, &[]).status.success());
    let parts = tmp("sweep_parts");
    for k in ["0/2", "1/2"] {
        let out = sweep(&parts, &["--shard", k]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let merged = sweep(&parts, &["--merge"]);
    assert!(merged.status.success());
    assert_eq!(
        std::fs::read_to_string(whole.join("sweep.csv")).unwrap(),
        std::fs::read_to_string(parts.join("sweep.csv")).unwrap()
    );
}

#[test]
fn bad_sweeps_exit_2() {
    let d = tmp("sweep_bad");
    let check = |out: std::process::Output, needle: &str| {
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "expected `{needle}` in: {err}");
        assert!(!err.contains("panicked"), "{err}");
    };
    let p = d.to_string_lossy().into_owned();
    check(
        mocomp(&[
            "sweep",
            "paper-fig4a",
            "--param",
            "twin.robot.latency=0.1",
            "--out",
            &p,
        ]),
        "no setting `latency`",
    );
    check(
        mocomp(&[
            "sweep",
            "paper-fig4a",
            "--param",
            "twin.robot.tau_s=-1",
            "--out",
            &p,
        ]),
        "tau_s",
    );
    check(
        mocomp(&["sweep", "paper-fig4a", "--param", "x=1:2", "--out", &p]),
        "LO:HI:N",
    );
    check(mocomp(&["sweep", "paper-fig4a", "--out", &p]), "--param");
    check(sweep(&d, &["--shard", "2/2"]), "--shard");
    check(sweep(&d, &["--merge"]), "no sweep.json");
    // A folder holding another sweep is not overwritten.
    let other = tmp("sweep_other");
    assert!(sweep(&other, &[]).status.success());
    check(
        sweep(&other, &["--param", "twin.robot.tau_s=0.1"]),
        "another sweep",
    );
    let sets = d.join("sets.txt");
    std::fs::write(
        &sets,
        "defaults\ntwin.robot.latency_s=0.1,twin.robot.latency_s=0.2\n",
    )
    .unwrap();
    let s = sets.to_string_lossy().into_owned();
    check(
        mocomp(&["sweep", "paper-fig4a", "--sets", &s, "--out", &p]),
        "sets.txt:2",
    );
}
