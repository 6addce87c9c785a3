//! End-to-end tests of the `mocomp` binary: outputs, determinism, and bad
//! input answered with a clear message and exit code 2 (never a panic).

use mocomp_core::{B5Scan, Label, ScanSource};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec};
mod common;

use common::{mocomp, tmp};
use std::path::Path;
use std::process::{Command, Output};

/// Asserts exit code 2, an `error:` line mentioning `needle`, and no panic.
fn assert_user_error(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert!(err.contains("error:"), "stderr: {err}");
    assert!(err.contains(needle), "expected `{needle}` in: {err}");
    assert!(!err.contains("panicked"), "stderr: {err}");
}

fn print_config(preset: &str) -> String {
    let out = mocomp(&["run", preset, "--print-config"]);
    assert!(out.status.success());
    String::from_utf8(out.stdout).unwrap()
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_string_lossy().into_owned()
}

#[test]
fn presets_lists_the_paper_experiments() {
    let out = mocomp(&["presets"]);
    assert!(out.status.success());
    let s = String::from_utf8_lossy(&out.stdout);
    for p in [
        "paper-fig4a",
        "paper-fig4b",
        "paper-fig4c",
        "paper-fig4d",
        "paper-injection",
        "paper-calibrated-fig4a",
        "paper-calibrated-injection",
        "physio-supine",
        "physio-seated",
        "physio-supine-windkessel",
        "physio-seated-windkessel",
    ] {
        assert!(s.contains(p), "{p} missing from:\n{s}");
    }
}

#[test]
fn bad_configs_exit_2_naming_the_problem() {
    let d = tmp("bad_configs");
    assert_user_error(
        &mocomp(&["run", "paper-fig9"]),
        "unknown preset `paper-fig9`",
    );
    let base = print_config("paper-fig4a");
    let cases = [
        (
            "malformed.toml",
            "name = \"x\n".to_string(),
            "malformed config",
        ),
        (
            "unknown.toml",
            format!("{base}\nbogus_key = 1\n"),
            "bogus_key",
        ),
        (
            "nan_period.toml",
            base.replacen("period_s = 5.0", "period_s = nan", 1),
            "period_s",
        ),
        (
            "negative_period.toml",
            base.replacen("period_s = 5.0", "period_s = -5.0", 1),
            "period_s",
        ),
        (
            "negative_amplitude.toml",
            base.replacen("amplitude_um = 100.0", "amplitude_um = -1.0", 1),
            "amplitude_um",
        ),
        (
            "nan_amplitude.toml",
            base.replacen("amplitude_um = 100.0", "amplitude_um = nan", 1),
            "amplitude_um",
        ),
    ];
    for (name, text, needle) in cases {
        assert_ne!(text, base, "{name}: the edit did not apply");
        let p = write(&d, name, &text);
        assert_user_error(&mocomp(&["run", &p, "--quiet"]), needle);
    }
    assert_user_error(
        &mocomp(&["run", d.join("missing.toml").to_str().unwrap()]),
        "cannot read config",
    );
    assert_user_error(
        &mocomp(&["run", "paper-fig4a", "--duration=-3"]),
        "duration",
    );
}

/// A short classical run twice with the same seed: byte-identical outputs
/// with the documented keys; a third run with another seed differs.
#[test]
fn run_writes_outputs_and_is_deterministic() {
    let d = tmp("determinism");
    let run = |seed: &str, sub: &str| {
        let out_dir = d.join(sub);
        let o = mocomp(&[
            "run",
            "paper-fig4a",
            "--seed",
            seed,
            "--duration",
            "4",
            "--quiet",
            "--out",
            out_dir.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out_dir
    };
    let a = run("7", "a");
    let b = run("7", "b");
    let c = run("8", "c");
    for f in [
        "timeseries.csv",
        "scans.csv",
        "metrics.json",
        "plot.png",
        "config.toml",
    ] {
        let fa = std::fs::read(a.join(f)).unwrap();
        assert!(!fa.is_empty(), "{f} empty");
        assert_eq!(
            fa,
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs between identical runs"
        );
    }
    assert_ne!(
        std::fs::read(a.join("timeseries.csv")).unwrap(),
        std::fs::read(c.join("timeseries.csv")).unwrap()
    );
    let ts = std::fs::read_to_string(a.join("timeseries.csv")).unwrap();
    let header = ts.lines().next().unwrap();
    for k in [
        "t_s",
        "stage_z_um",
        "retina_z_um",
        "needle_tip_z_um",
        "distance_um",
        "distance_error_um",
        "command_mm_per_s",
    ] {
        assert!(
            header.split(',').any(|h| h == k),
            "{k} missing from {header}"
        );
    }
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("metrics.json")).unwrap()).unwrap();
    for k in [
        "max_abs_error_um",
        "rms_error_um",
        "drift_um",
        "phase_lag_s",
        "scan_period_mean_s",
        "scan_period_p95_s",
    ] {
        assert!(m[k].as_f64().is_some_and(f64::is_finite), "{k}: {}", m[k]);
    }
    // ~10 B5-scans per second; the run is the warm-up, the wait for a
    // turning point (at most 6 s) and the 4 s hold.
    let scans = m["scans"].as_u64().unwrap();
    assert!((40..=115).contains(&scans), "{scans} scans");
    let period = m["scan_period_mean_s"].as_f64().unwrap();
    assert!((0.09..0.14).contains(&period), "{period}");
    assert!(m.get("injections").is_none());
}

/// One injection with the oracle (fast), from an edited `--print-config`.
#[test]
fn injection_run_reports_injection_counts() {
    let d = tmp("injection");
    let cfg = print_config("paper-injection").replacen("trials = 7", "trials = 1", 1);
    let p = write(&d, "one.toml", &cfg);
    let out_dir = d.join("out");
    let o = mocomp(&[
        "run",
        &p,
        "--segmenter",
        "oracle",
        "--quiet",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("metrics.json")).unwrap())
            .unwrap();
    assert_eq!(m["injections"].as_u64(), Some(1));
    let (s, v, r) = (
        m["successes"].as_u64().unwrap(),
        m["vitreous_injections"].as_u64().unwrap(),
        m["rpe_violations"].as_u64().unwrap(),
    );
    assert!(
        s + v + r >= 1 || m["insertion_failures"].as_u64() == Some(1),
        "{m}"
    );
    assert!(out_dir.join("trials.csv").exists());
}

/// Renders one twin B-scan to PNG, segments it with `mocomp segment`, and
/// checks the CSV against the twin's ground truth.
#[test]
fn segment_twin_png_against_truth() {
    let d = tmp("segment");
    let spec = TwinSpec::default();
    let g = spec.geometry;
    let motion = Motion::new(
        &MotionSpec::Sinusoid {
            amplitude_um: 0.0,
            period_s: 5.0,
            phase_rad: 0.0,
            random_phase: false,
        },
        1,
        1.0,
    )
    .unwrap();
    let mut twin = Twin::new(&spec, motion, 42, true).unwrap();
    twin.place_tip_above_ilm(200.0);
    twin.advance_to(0.2);
    let mut scan = B5Scan::allocate(&g, true);
    assert!(twin.poll_scan(0.2, &mut scan).unwrap());
    let mut rm = Vec::new();
    scan.bscans[2].to_row_major(&mut rm);
    let img = image::GrayImage::from_raw(g.a_scans as u32, g.rows as u32, rm).unwrap();
    let inp = d.join("in");
    std::fs::create_dir_all(&inp).unwrap();
    img.save(inp.join("scan.png")).unwrap();
    let out_dir = d.join("out");
    let o = mocomp(&[
        "segment",
        inp.to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out_dir.join("scan_overlay.png").exists());
    let csv = std::fs::read_to_string(out_dir.join("scan.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("a_scan,ilm_row,rpe_row,needle_row"));
    let truth = &scan.truth.as_ref().unwrap()[2];
    let (mut ilm_err, mut rpe_err, mut needle_cols) = (Vec::new(), Vec::new(), 0);
    let mut rows = 0;
    for (c, line) in lines.enumerate() {
        rows += 1;
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 4, "{line}");
        assert_eq!(f[0], c.to_string());
        let cell = |s: &str| s.parse::<i64>().ok();
        for (k, label, errs) in [(1, Label::Ilm, &mut ilm_err), (2, Label::Rpe, &mut rpe_err)] {
            if let (Some(p), Some(t)) = (cell(f[k]), truth.top_row(c, label)) {
                errs.push((p - t as i64).abs());
            }
        }
        if !f[3].is_empty() {
            needle_cols += 1;
        }
    }
    assert_eq!(rows, g.a_scans);
    let median = |v: &mut Vec<i64>| {
        v.sort_unstable();
        v[v.len() / 2]
    };
    assert!(ilm_err.len() > g.a_scans / 2 && rpe_err.len() > g.a_scans / 2);
    assert!(median(&mut ilm_err) <= 1, "ILM median error");
    assert!(median(&mut rpe_err) <= 1, "RPE median error");
    assert!(needle_cols > 50, "needle found in {needle_cols} A-scans");
}

#[test]
fn bad_images_exit_2() {
    let d = tmp("bad_images");
    let garbage = write(&d, "garbage.png", "this is not a PNG");
    assert_user_error(
        &mocomp(&["segment", &garbage, "--out", d.join("o").to_str().unwrap()]),
        "garbage.png",
    );
    let small = d.join("small.png");
    image::GrayImage::new(640, 480).save(&small).unwrap();
    let o = mocomp(&[
        "segment",
        small.to_str().unwrap(),
        "--out",
        d.join("o").to_str().unwrap(),
    ]);
    assert_user_error(&o, "640 x 480");
    // --any-size accepts it.
    let o = mocomp(&[
        "segment",
        small.to_str().unwrap(),
        "--any-size",
        "--out",
        d.join("o").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_user_error(
        &mocomp(&[
            "segment",
            d.join("nope.jpg").to_str().unwrap(),
            "--out",
            d.join("o").to_str().unwrap(),
        ]),
        "nope.jpg",
    );
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert_user_error(
        &mocomp(&[
            "segment",
            empty.to_str().unwrap(),
            "--out",
            d.join("o").to_str().unwrap(),
        ]),
        "no PNG, JPEG or TIFF",
    );
}

#[test]
fn bad_controller_and_supervisor_values_exit_2() {
    let d = tmp("bad_predictive");
    let out = mocomp(&[
        "run",
        "paper-fig4a",
        "--controller",
        "predictive",
        "--print-config",
    ]);
    assert!(out.status.success());
    let base = String::from_utf8(out.stdout).unwrap();
    let cases = [
        ("kp_per_s = 8.0", "kp_per_s = nan", "kp_per_s"),
        (
            "speed_max_mm_per_s = 1.0",
            "speed_max_mm_per_s = -1.0",
            "speed_max_mm_per_s",
        ),
        ("no_go_depth = 0.85", "no_go_depth = 1.5", "no_go_depth"),
        ("no_go_depth = 0.85", "no_go_depth = -0.1", "no_go_depth"),
        ("stale_s = 0.3", "stale_s = -0.3", "stale_s"),
        ("meas_sd_um = 0.5", "meas_sd_um = nan", "meas_sd_um"),
        ("plan_trust_s = 0.2", "plan_trust_s = -1.0", "plan_trust_s"),
        ("robot_tau_s = 0.03", "robot_tau_s = nan", "robot_tau_s"),
        (
            "plan_scenario_scale = 0.6",
            "plan_scenario_scale = 1.5",
            "plan_scenario_scale",
        ),
        (
            "plan_scenario_rate = 0.5",
            "plan_scenario_rate = nan",
            "plan_scenario_rate",
        ),
        (
            "pulse_rate_psd = 0.03",
            "pulse_rate_psd = -0.3",
            "pulse_rate_psd",
        ),
        (
            "pulse_beat_rate_cv = 0.05",
            "pulse_beat_rate_cv = 0.9",
            "pulse_beat_rate_cv",
        ),
        (
            "dropped_scan_rate = 0.0",
            "dropped_scan_rate = 2.0",
            "dropped_scan_rate",
        ),
    ];
    for (i, (from, to, needle)) in cases.iter().enumerate() {
        let text = base.replacen(from, to, 1);
        assert_ne!(text, base, "`{from}` not found in the printed config");
        let p = write(&d, &format!("c{i}.toml"), &text);
        assert_user_error(&mocomp(&["run", &p, "--quiet"]), needle);
    }
}

/// `compare` twice with the same seeds: byte-identical compare.json, with
/// both controllers, per-seed and aggregated figures.
#[test]
fn compare_is_deterministic() {
    let d = tmp("compare");
    let run = |sub: &str| {
        let o = mocomp(&[
            "compare",
            "paper-fig4c",
            "--seeds",
            "2",
            "--duration",
            "3",
            "--segmenter",
            "oracle",
            "--quiet",
            "--out",
            d.join(sub).to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read(d.join(sub).join("compare.json")).unwrap()
    };
    let a = run("a");
    assert_eq!(a, run("b"));
    let v: serde_json::Value = serde_json::from_slice(&a).unwrap();
    for c in ["paper", "predictive"] {
        assert_eq!(
            v["controllers"][c]["per_seed"].as_array().map(|x| x.len()),
            Some(2)
        );
        assert!(v["controllers"][c]["aggregate"]["rms_error_um"]["mean"]
            .as_f64()
            .is_some());
    }
    assert!(d.join("a").join("compare.png").exists());
}

/// A predictive run writes the supervisor log and its counts.
#[test]
fn predictive_run_reports_supervisor_interventions() {
    let d = tmp("predictive_run");
    let o = mocomp(&[
        "run",
        "paper-fig4b",
        "--controller",
        "predictive",
        "--segmenter",
        "oracle",
        "--duration",
        "5",
        "--quiet",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["controller"], "predictive");
    let total = m["supervisor_interventions"].as_u64().unwrap();
    let by: u64 = m["supervisor_by_reason"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, by);
    let log = std::fs::read_to_string(d.join("supervisor.csv")).unwrap();
    assert_eq!(
        log.lines().count() as u64,
        total + 1,
        "one line per intervention plus the header"
    );
}

#[test]
fn a_closed_output_pipe_is_not_a_panic() {
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_mocomp"))
        .arg("presets")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader goes away (`| head`)
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "stderr: {err}");
}

/// `mocomp floor`: a row per seed with the achieved max, the floor at the
/// twin's limits (never above what the run achieved, and falling with a
/// larger acceleration limit) and the error of not moving; bad values
/// exit 2.
#[test]
fn floor_prints_the_floor_beside_the_achieved_error() {
    let out = mocomp(&[
        "floor",
        "physio-seated",
        "--duration",
        "8",
        "--controller",
        "predictive",
        "--accel",
        "1,20",
    ]);
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{s}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let row: Vec<f64> = s
        .lines()
        .find(|l| l.trim_start().starts_with("1 "))
        .unwrap_or_else(|| panic!("no row for seed 1 in {s}"))
        .split_whitespace()
        // The ratio is `-` where the floor is nearly nothing.
        .map(|x| x.parse().unwrap_or(f64::NAN))
        .collect();
    // seed, max, RMS, floor, ratio, @1, @20, still.
    assert_eq!(row.len(), 8, "{s}");
    let (max, floor, at1, at20, still) = (row[1], row[3], row[5], row[6], row[7]);
    assert!(floor > 0.0 && floor <= max, "{s}");
    assert!(at1 >= floor && at20 <= floor && at1 < still, "{s}");
    assert_user_error(
        &mocomp(&["floor", "paper-fig4a", "--accel", "0"]),
        "--accel",
    );
    assert_user_error(
        &mocomp(&["floor", "paper-fig4a", "--seeds", "0"]),
        "--seeds",
    );
}
