//! `mocomp eval-segmenter`: a segmenter on held-out twin scenes.

use anyhow::{Context, Result};
use mocomp_experiment::scenes::{evaluate_segmenter, SegmenterEval};
use mocomp_experiment::SegmenterConfig;
use mocomp_twin::TwinSpec;
use std::path::Path;
use std::time::Instant;

use crate::user;

/// Prints the figures and writes `eval.json` when `out` is given.
pub fn run(
    cfg: &SegmenterConfig,
    scenes: usize,
    seed: u64,
    out: Option<&Path>,
    overlays: usize,
) -> Result<()> {
    let mut seg = crate::segmenters().make(cfg, seed).map_err(user)?;
    let spec = TwinSpec::default();
    let pb = crate::progress_bar(false, &format!("{} on {scenes} scenes", seg.name()));
    pb.set_length(scenes as u64);
    if let Some(dir) = out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create output folder {}", dir.display()))?;
    }
    let mut write_err: Option<String> = None;
    let t0 = Instant::now();
    let e = evaluate_segmenter(
        seg.as_mut(),
        &spec,
        seed,
        scenes,
        &mut || t0.elapsed().as_secs_f64() * 1e3,
        &mut |i, scan, labels| {
            pb.set_position(i as u64 + 1);
            if let Some(dir) = out.filter(|_| i < overlays) {
                let b = scan.bscans.len() / 2;
                let p = dir.join(format!("scene{i:03}_overlay.png"));
                let img = crate::segment::overlay(&scan.bscans[b], &labels[b]);
                if let Err(e) = img.save_with_format(&p, image::ImageFormat::Png) {
                    write_err.get_or_insert(format!("cannot write {}: {e}", p.display()));
                }
            }
        },
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    pb.finish_and_clear();
    if let Some(w) = write_err {
        anyhow::bail!(w);
    }
    print_eval(cfg, &e, seed);
    if let Some(dir) = out {
        let p = dir.join("eval.json");
        let json = serde_json::to_string_pretty(&e)?;
        std::fs::write(&p, json).with_context(|| format!("cannot write {}", p.display()))?;
        println!(
            "  wrote {} and the centre B-scan overlay of the first {} scene(s)",
            p.display(),
            overlays.min(scenes)
        );
    }
    Ok(())
}

fn print_eval(cfg: &SegmenterConfig, e: &SegmenterEval, seed: u64) {
    let what = match cfg {
        SegmenterConfig::Unet { model, arch, mode } => format!(
            "unet ({}, arch {}, {:?})",
            model.as_deref().unwrap_or("shipped model"),
            arch.as_deref().unwrap_or("from model card"),
            mode
        ),
        other => other.name().to_string(),
    };
    println!(
        "{what} on {} held-out twin scenes (first {seed}):",
        e.scenes
    );
    println!(
        "  ILM surface: median {:.2} rows, p95 {:.2}, max {:.0} (missing {:.1}% of A-scans)",
        e.ilm_rows.median,
        e.ilm_rows.p95,
        e.ilm_rows.max,
        100.0 * e.ilm_missing
    );
    println!(
        "  RPE surface: median {:.2} rows, p95 {:.2}, max {:.0} (missing {:.1}%)",
        e.rpe_rows.median,
        e.rpe_rows.p95,
        e.rpe_rows.max,
        100.0 * e.rpe_missing
    );
    println!(
        "  needle tip: median {:.2} rows, p95 {:.2}, max {:.2} ({} scenes without a tip)",
        e.tip_rows.median, e.tip_rows.p95, e.tip_rows.max, e.tip_missing
    );
    println!(
        "  median ILM of each B5-scan (the paper's retina depth): error median {:.2} rows, p95 {:.2}, max {:.2}; {} of {} scans off by > 3 rows",
        e.median_ilm_rows.median, e.median_ilm_rows.p95, e.median_ilm_rows.max, e.wrong_scans, e.scenes
    );
    println!(
        "  Dice: needle {:.3}, ILM {:.3}, RPE {:.3}; {:.1} ms per B5-scan",
        e.dice[0], e.dice[1], e.dice[2], e.ms_per_scan
    );
}
