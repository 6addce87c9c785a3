//! Recording on a writer thread writes the same file as recording on the
//! caller's thread: the same calls, the same bytes.

use mocomp_experiment::{BuiltinSegmenters, ExperimentConfig};
use mocomp_record::{BackgroundRecorder, Recorder, RunInfo};
use std::path::{Path, PathBuf};

const CONFIG: &str = r#"
name = "record-background"
seed = 7
duration_s = 2.0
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
kind = "predictive"
[segmenter]
kind = "classical"
"#;

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("mocomp-record-background");
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

#[test]
fn a_background_recording_is_byte_identical() {
    let cfg = ExperimentConfig::from_toml(CONFIG).unwrap();
    let info = RunInfo {
        source: "twin".into(),
        config_toml: cfg.to_toml(),
    };
    let (direct, background) = (tmp("direct.mcap"), tmp("background.mcap"));
    let mut r = Recorder::create(&direct, &info).unwrap();
    mocomp_experiment::run_observed(&cfg, &BuiltinSegmenters, &mut r, &mut |_| {}).unwrap();
    let n_direct = r.finish().unwrap();
    let mut b = BackgroundRecorder::start(Recorder::create(&background, &info).unwrap()).unwrap();
    mocomp_experiment::run_observed(&cfg, &BuiltinSegmenters, &mut b, &mut |_| {}).unwrap();
    let n_background = b.finish().unwrap();
    assert_eq!(n_direct, n_background);
    assert!(n_direct > 100, "{n_direct} messages");
    let (a, c) = (
        std::fs::read(&direct).unwrap(),
        std::fs::read(&background).unwrap(),
    );
    assert!(
        a == c,
        "the files differ ({} and {} bytes)",
        a.len(),
        c.len()
    );
}
