//! The file targets: experiment and hardware configs (TOML) and MCAP
//! recordings.

use super::ok_or_class;
use mocomp_core::{B5Scan, BScan, TipPosition, TipVelocity};
use mocomp_experiment::{ExperimentConfig, LoopEvent, TrialStart};
use mocomp_record::{Compression, Item, RecordOptions, Recorder, RunInfo};
// ---------------------------------------------------------------- configs

pub(super) const TOML_TOKENS: &[&str] = &[
    "[motion]\n",
    "[task]\n",
    "[controller]\n",
    "[supervisor]\n",
    "[faults]\n",
    "[segmenter]\n",
    "[twin]\n",
    "[oct]\n",
    "[oct.geometry]\n",
    "[robot]\n",
    "[node]\n",
    "[ros]\n",
    "[[a]]\n",
    "kind = \"sinusoid\"\n",
    "kind = \"hold_distance\"\n",
    "extends = \"paper-fig4a\"\n",
    "extends = [\"paper-fig4a\", \"paper-calibrated\"]\n",
    "extends = \"paper-calibrated\"\n",
    "extends = []\n",
    "extends = 3\n",
    "duration_s = ",
    "seed = ",
    " = ",
    "=",
    "[",
    "]",
    "{",
    "}",
    ",",
    ".",
    "\"",
    "\"\"\"",
    "'''",
    "#",
    "true",
    "false",
    "inf",
    "-inf",
    "nan",
    "1e308",
    "-0.0",
    "1979-05-27T07:32:00Z",
    "\\u0000",
    "\\",
];

pub(super) fn experiment_seeds() -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for (name, text) in mocomp_experiment::presets::PRESETS {
        out.push(text.as_bytes().to_vec());
        if let Ok(cfg) = mocomp_experiment::presets::preset(name) {
            out.push(cfg.to_toml().into_bytes());
        }
    }
    for (_, text) in mocomp_experiment::presets::PROFILES {
        out.push(text.as_bytes().to_vec());
    }
    out.push(
        b"extends = \"paper-fig4a\"\nduration_s = 3.0\n[motion]\namplitude_um = 50.0\n".to_vec(),
    );
    out.push(
        b"extends = [\"paper-fig4b\", \"paper-calibrated\"]\nseed = 9\n[controller]\nkind = \"paper\"\n"
            .to_vec(),
    );
    out
}

pub(super) fn experiment_run(b: &[u8]) -> String {
    let text = String::from_utf8_lossy(b);
    let r = ExperimentConfig::from_toml(&text);
    if let Ok(cfg) = &r {
        let again = cfg.to_toml();
        if let Err(e) = ExperimentConfig::from_toml(&again) {
            panic!("an accepted config's to_toml does not parse again: {e}");
        }
    }
    ok_or_class(&r)
}

pub(super) fn node_seeds() -> Vec<Vec<u8>> {
    let default = toml::to_string(&mocomp_node::NodeConfig::default()).expect("serialise");
    vec![
        default.into_bytes(),
        b"[oct]\nmono16_shift = 4\nscan_period_s = 0.11\n[oct.geometry]\nn_bscans = 5\na_scans = 256\nrows = 512\num_per_row = 3.5\num_per_col = 10.0\nbscan_spacing_um = 20.0\n[robot]\nz_sign = 1.0\npose_timeout_s = 0.3\n[node]\nname = \"mocomp\"\nduration_s = 10.0\n[ros]\nmaster_uri = \"http://localhost:11311/\"\nimage_topic = \"/oct/b_scan\"\ncrtk = true\nconnect_timeout_s = 5.0\n".to_vec(),
        b"".to_vec(),
    ]
}

pub(super) fn node_run(b: &[u8]) -> String {
    let text = String::from_utf8_lossy(b);
    match mocomp_node::NodeConfig::from_toml(&text) {
        Ok(c) => format!("parsed, {}", ok_or_class(&c.validate())),
        Err(e) => crate::class_of(&e.to_string()),
    }
}

// ---------------------------------------------------------------- MCAP

fn tiny_scan(seq: u64, n: usize) -> B5Scan {
    let bscans: Vec<BScan> = (0..n)
        .map(|b| {
            let px: Vec<u8> = (0..24)
                .map(|i| (i * 11 + b * 7 + seq as usize) as u8)
                .collect();
            BScan::from_row_major(6, 4, &px).expect("6 x 4")
        })
        .collect();
    B5Scan {
        seq,
        t_start_s: seq as f64 * 0.11,
        t_end_s: seq as f64 * 0.11 + 0.1,
        t_bscan_s: (0..n)
            .map(|b| seq as f64 * 0.11 + b as f64 * 0.02)
            .collect(),
        bscans,
        truth: None,
    }
}

/// A small real recording, written by [`Recorder`] and read back as bytes.
pub fn recording(compression: Compression) -> Vec<u8> {
    let path = crate::temp_path("seed", "mcap");
    let info = RunInfo {
        source: "twin".into(),
        config_toml: "name = \"fuzz\"\nseed = 1\n".into(),
    };
    let opts = RecordOptions {
        compression,
        ..RecordOptions::default()
    };
    let mut r = Recorder::create_with(&path, &info, &opts).expect("create recording");
    r.record_trial(&TrialStart {
        trial: 0,
        seed: 7,
        tool_axis: [0.6, 0.8],
    })
    .expect("trial");
    for seq in 0..2 {
        r.record_robot(TipPosition {
            t_s: seq as f64 * 0.11,
            x_um: 10.0,
            z_um: -200.0 + seq as f64,
        })
        .expect("robot");
        r.record_scan(0, &tiny_scan(seq, 2)).expect("scan");
        r.record_command(
            seq as f64 * 0.11 + 0.05,
            TipVelocity {
                vx_mm_per_s: 0.0,
                vz_mm_per_s: 0.1,
            },
        )
        .expect("command");
    }
    r.record_event(&LoopEvent::Supervisor {
        trial: 0,
        t_s: 0.3,
        reason: "stale_data".into(),
    })
    .expect("event");
    r.finish().expect("finish");
    let bytes = std::fs::read(&path).expect("read recording");
    let _ = std::fs::remove_file(&path);
    bytes
}

pub(super) fn mcap_seeds() -> Vec<Vec<u8>> {
    let plain = recording(Compression::None);
    let zstd = recording(Compression::Zstd { level: 1 });
    // A cut file (a killed recorder).
    let cut = plain[..plain.len() * 2 / 3].to_vec();
    vec![plain, zstd, cut]
}

pub(super) fn mcap_run(b: &[u8]) -> String {
    let path = crate::temp_path("input", "mcap");
    std::fs::write(&path, b).expect("write the input to a temp file");
    let class = match mocomp_record::open(&path) {
        Err(e) => crate::class_of(&e.to_string()),
        Ok(rec) => {
            let info = ok_or_class(&rec.info());
            let mut items = [0usize; 3];
            let end = rec.read(&mut |i| {
                items[match i {
                    Item::TrialStart(_) => 0,
                    Item::Scan(..) => 1,
                    Item::Event(_) => 2,
                }] += 1;
                Ok(())
            });
            let end = match end {
                Ok(e) => format!(
                    "complete {} cut {}",
                    e.complete,
                    e.cut.as_deref().map(crate::class_of).unwrap_or_default()
                ),
                Err(e) => crate::class_of(&e.to_string()),
            };
            format!(
                "info {info}; items {}{}{}; {end}",
                items[0].min(1),
                items[1].min(2),
                items[2].min(1)
            )
        }
    };
    let _ = std::fs::remove_file(&path);
    class
}
