//! `mocomp replay`: a recording's scans and loop calls through a fresh
//! pipeline; prints how the commands compare with the recorded ones. Scans
//! recorded without their B-scans (`--record-bscans one-per-scan|none`)
//! replay with their recorded measurement, and are counted.

use crate::{segmenter_config, segmenters, set_controller, user, CtrlArg, SegOpts};
use anyhow::{Context, Result};
use mocomp_experiment::{ExperimentConfig, ReplayReport, Replayer};
use mocomp_record::{Item, RecordError};
use std::path::Path;

/// Replays `file`; returns the report (also printed).
pub fn run(
    file: &Path,
    seg: &SegOpts,
    controller: Option<CtrlArg>,
    out: Option<&Path>,
) -> Result<()> {
    let rec = mocomp_record::open(file).map_err(user)?;
    let info = rec.info().map_err(user)?;
    let policy = rec.bscan_policy().map_err(user)?;
    let mut cfg = ExperimentConfig::from_toml(&info.config_toml)
        .map_err(|e| user(format!("{}: recorded configuration: {e}", file.display())))?;
    let recorded_segmenter = cfg.segmenter.clone();
    cfg.segmenter = segmenter_config(seg, cfg.segmenter.clone())?;
    let other_segmenter = cfg.segmenter != recorded_segmenter;
    if let Some(c) = controller {
        set_controller(&mut cfg, c);
    }
    cfg.validate().map_err(user)?;
    let mut rp = Replayer::new(&cfg, segmenters()).map_err(user)?;
    let to_rec = |e: mocomp_experiment::ExperimentError| RecordError::Read {
        path: file.to_path_buf(),
        what: e.to_string(),
    };
    let end = rec
        .read(&mut |item| match item {
            Item::TrialStart(t) => rp.trial_start(&t).map_err(to_rec),
            Item::Scan(trial, scan) => match scan.whole() {
                Some(s) => rp.scan(trial, s),
                None => rp.scan_without_images(trial),
            }
            .map_err(to_rec),
            Item::Event(e) => rp.event(&e).map_err(to_rec),
        })
        .map_err(user)?;
    let r: &ReplayReport = &rp.report;
    println!(
        "replayed {} ({} recording, B-scans recorded: {policy}, {} messages{}): {} trial(s), {} scans",
        file.display(),
        info.source,
        end.messages,
        match (&end.cut, end.complete) {
            (Some(why), _) => format!("; cut short, read up to the last complete chunk: {why}"),
            (None, true) => String::new(),
            (None, false) => "; not finalised (no footer)".into(),
        },
        r.trials,
        r.scans
    );
    let pct = if r.commands > 0 {
        100.0 * r.identical as f64 / r.commands as f64
    } else {
        100.0
    };
    println!(
        "  commands: {} compared, {} identical ({pct:.1}%), max |diff| {:.6} mm/s, RMS {:.6} mm/s",
        r.commands, r.identical, r.max_abs_diff_mm_per_s, r.rms_diff_mm_per_s
    );
    println!(
        "  measurements: {} scans with a different median ILM; {} fault-tampered scans reused as recorded",
        r.measurements_differing, r.tampered_reused
    );
    if r.measurements_reused > 0 {
        println!(
            "  {} scans recorded without their B-scans (B-scans recorded: {policy}): their recorded measurement was reused",
            r.measurements_reused
        );
        if other_segmenter {
            println!(
                "  {} scans could not be re-segmented with the {} segmenter (their B-scans were not recorded: record with --record-bscans all to compare segmenters)",
                r.measurements_reused,
                cfg.segmenter.name()
            );
        }
    }
    if let Some(d) = r.first_difference {
        println!(
            "  first difference at t = {:.3} s: recorded {:+.6} mm/s, replayed {:+.6} mm/s",
            d.t_s, d.recorded_mm_per_s, d.replayed_mm_per_s
        );
    }
    if let Some(p) = out {
        let json = serde_json::json!({
            "file": file.display().to_string(),
            "source": info.source,
            "messages": end.messages,
            "complete": end.complete,
            "cut": end.cut,
            "bscans": policy.name(),
            "not_resegmented": if other_segmenter { r.measurements_reused } else { 0 },
            "report": r,
        });
        std::fs::write(p, serde_json::to_string_pretty(&json)? + "\n")
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}
