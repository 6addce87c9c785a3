//! `run --record` then `replay`: identical commands, also from a recording
//! without its B-scans (`--record-bscans`); a recording cut short (a killed
//! process) still opens and replays up to its last chunk.

mod common;

use common::{mocomp, tmp};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn config(controller: &str, duration_s: f64) -> String {
    format!(
        r#"
name = "record-test"
seed = 11
duration_s = {duration_s}
[motion]
kind = "sinusoid"
amplitude_um = 100.0
period_s = 5.0
phase_rad = 0.0
random_phase = true
[task]
kind = "hold_distance"
start_height_um = [100.0, 400.0]
warmup_s = 0.5
engage = "immediately"
[controller]
kind = "{controller}"
[segmenter]
kind = "classical"
[pipeline]
stream_bscans = true
"#
    )
}

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn record_then_replay_gives_identical_commands() {
    let d = tmp("record_replay");
    for controller in ["predictive", "paper"] {
        let cfg = d.join(format!("{controller}.toml"));
        std::fs::write(&cfg, config(controller, 1.5)).unwrap();
        let rec = d.join(format!("{controller}.mcap"));
        let o = mocomp(&[
            "run",
            cfg.to_str().unwrap(),
            "--quiet",
            "--out",
            d.join(controller).to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(stdout(&o).contains("recorded"), "{}", stdout(&o));
        let report = d.join(format!("{controller}.json"));
        let o = mocomp(&[
            "replay",
            rec.to_str().unwrap(),
            "--out",
            report.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        let n = r["report"]["commands"].as_u64().unwrap();
        assert!(n >= 10, "{controller}: only {n} commands: {r}");
        assert_eq!(
            r["report"]["identical"].as_u64(),
            Some(n),
            "{controller}: {r}"
        );
        assert_eq!(r["report"]["max_abs_diff_mm_per_s"].as_f64(), Some(0.0));
        assert_eq!(r["complete"].as_bool(), Some(true));
        assert!(r["report"]["scans"].as_u64().unwrap() >= 15, "{r}");
        // The predictive controller gets each B-scan's sample as it is
        // processed (pipeline.stream_bscans, set above), and replay
        // hands them over as recorded; the paper's compares whole scans.
        let streamed = r["report"]["bscans_reused"].as_u64().unwrap();
        if controller == "predictive" {
            assert!(
                streamed >= 4 * 15,
                "{controller}: {streamed} B-scan samples: {r}"
            );
        } else {
            assert_eq!(streamed, 0, "{r}");
        }
        assert!(stdout(&o).contains("(100.0%)"), "{}", stdout(&o));
        // Another controller on the same scans gives other commands.
        if controller == "predictive" {
            let o = mocomp(&["replay", rec.to_str().unwrap(), "--controller", "paper"]);
            assert!(o.status.success());
            assert!(!stdout(&o).contains("(100.0%)"), "{}", stdout(&o));
            assert!(stdout(&o).contains("first difference"), "{}", stdout(&o));
        }
        // A cut copy opens and replays what it holds, identically.
        let bytes = std::fs::read(&rec).unwrap();
        let cut = d.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
        let report = d.join("cut.json");
        let o = mocomp(&[
            "replay",
            cut.to_str().unwrap(),
            "--out",
            report.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let c: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        let m = c["report"]["commands"].as_u64().unwrap();
        assert!(m > 0 && m < n, "{m} of {n}");
        assert_eq!(c["report"]["identical"].as_u64(), Some(m));
        assert_eq!(c["complete"].as_bool(), Some(false));
        assert!(stdout(&o).contains("cut short"), "{}", stdout(&o));
        for f in [&rec, &cut] {
            std::fs::remove_file(f).unwrap();
        }
    }
}

#[test]
fn a_killed_recording_still_replays_up_to_its_last_chunk() {
    let d = tmp("record_killed");
    let cfg = d.join("long.toml");
    std::fs::write(&cfg, config("predictive", 30.0)).unwrap();
    let rec = d.join("killed.mcap");
    let mut child = Command::new(env!("CARGO_BIN_EXE_mocomp"))
        .args([
            "run",
            cfg.to_str().unwrap(),
            "--quiet",
            "--out",
            d.join("out").to_str().unwrap(),
            "--record",
        ])
        .arg(&rec)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until a few B5-scans (5 MB each) are on disk, then kill -9.
    let t0 = Instant::now();
    while std::fs::metadata(&rec).map_or(0, |m| m.len()) < 40 << 20 {
        assert!(t0.elapsed() < Duration::from_secs(120), "nothing recorded");
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before the kill"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let o = mocomp(&["replay", rec.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = stdout(&o);
    assert!(
        s.contains("cut short") || s.contains("not finalised"),
        "{s}"
    );
    assert!(s.contains("(100.0%)"), "{s}");
    std::fs::remove_file(&rec).unwrap();
}

#[test]
fn a_recording_without_bscans_replays_its_commands_and_says_what_it_could_not_resegment() {
    let d = tmp("record_bscans");
    let cfg = d.join("short.toml");
    std::fs::write(&cfg, config("predictive", 1.5)).unwrap();
    let mut sizes = Vec::new();
    for policy in ["all", "one-per-scan", "none"] {
        let rec = d.join(format!("{policy}.mcap"));
        let o = mocomp(&[
            "run",
            cfg.to_str().unwrap(),
            "--quiet",
            "--out",
            d.join(policy).to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
            "--record-bscans",
            policy,
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        sizes.push(std::fs::metadata(&rec).unwrap().len());
        let report = d.join(format!("{policy}.json"));
        let o = mocomp(&[
            "replay",
            rec.to_str().unwrap(),
            "--out",
            report.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = stdout(&o);
        assert!(s.contains("(100.0%)"), "{policy}: {s}");
        assert!(s.contains(&format!("B-scans recorded: {policy}")), "{s}");
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        let scans = r["report"]["scans"].as_u64().unwrap();
        let reused = r["report"]["measurements_reused"].as_u64().unwrap();
        assert_eq!(r["bscans"].as_str(), Some(policy));
        if policy == "all" {
            assert_eq!(reused, 0, "{r}");
            continue;
        }
        assert!(scans >= 15 && reused == scans, "{r}");
        assert!(s.contains("recorded measurement was reused"), "{s}");
        // Another segmenter: the same commands (nothing to re-segment), and
        // the scans it could not re-segment counted.
        let o = mocomp(&[
            "replay",
            rec.to_str().unwrap(),
            "--segmenter",
            "oracle",
            "--out",
            report.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = stdout(&o);
        assert!(
            s.contains(&format!(
                "{scans} scans could not be re-segmented with the oracle segmenter"
            )),
            "{s}"
        );
        assert!(s.contains("(100.0%)"), "{s}");
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        assert_eq!(r["not_resegmented"].as_u64(), Some(scans), "{r}");
    }
    assert!(sizes[2] < sizes[1] && sizes[1] * 3 < sizes[0], "{sizes:?}");
    // The policy without a recording is a usage error.
    let o = mocomp(&["run", "paper-fig4a", "--record-bscans", "none"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn bad_recordings_are_clear_errors() {
    let d = tmp("record_bad");
    let g = d.join("garbage.mcap");
    std::fs::write(&g, b"not an mcap file at all").unwrap();
    let o = mocomp(&["replay", g.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not an MCAP file"));
    let o = mocomp(&["replay", d.join("missing.mcap").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing.mcap"));
    // A folder that cannot take the recording: the run fails before it starts.
    let o = mocomp(&[
        "run",
        "paper-fig4a",
        "--quiet",
        "--duration",
        "1",
        "--out",
        d.join("o").to_str().unwrap(),
        "--record",
        d.join("no/such/dir/x.mcap").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot write recording"));
}
