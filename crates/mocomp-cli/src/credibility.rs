//! `mocomp credibility`: runs the paper's experiments with the paper's
//! controller over many seeds and writes the paper-vs-twin table.
//!
//! The paper's figures are quoted from `../shared/paper/` (abstract and
//! Results) and `../shared/reference/anchors.md`.

use anyhow::{Context, Result};
use mocomp_experiment::{presets, ControllerConfig, ExperimentConfig, Metrics, SegmenterConfig};
use std::fmt::Write as _;
use std::path::Path;

/// The experiments of the table, in order.
const EXPERIMENTS: [&str; 5] = [
    "paper-fig4a",
    "paper-fig4b",
    "paper-fig4c",
    "paper-fig4d",
    "paper-injection",
];

fn ms(v: &[f64], digits: usize) -> String {
    let (m, s) = crate::batch::mean_sd(v);
    format!("{m:.digits$} ± {s:.digits$}")
}

fn range(v: &[f64], digits: usize) -> String {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    format!("{lo:.digits$} … {hi:.digits$}")
}

/// The preset of experiment `name` (`paper-fig4a`, ...) on the sourced
/// twin, or on the calibrated one (`paper-calibrated-fig4a`, ...).
fn preset_name(name: &str, calibrated: bool) -> String {
    if calibrated {
        name.replacen("paper-", "paper-calibrated-", 1)
    } else {
        name.to_string()
    }
}

/// The configs to run: every experiment with seeds 1..=n, paper controller.
fn configs(seeds: u64, seg: &SegmenterConfig, calibrated: bool) -> Result<Vec<ExperimentConfig>> {
    let mut v = Vec::new();
    for name in EXPERIMENTS {
        let base = presets::preset(&preset_name(name, calibrated))?;
        if !matches!(base.controller, ControllerConfig::Paper { .. }) {
            anyhow::bail!("preset {name} does not use the paper's controller");
        }
        for s in 1..=seeds {
            let mut c = base.clone();
            c.seed = s;
            c.segmenter = seg.clone();
            v.push(c);
        }
    }
    Ok(v)
}

/// Runs the command.
pub fn run(seeds: u64, seg: SegmenterConfig, calibrated: bool, out: &Path) -> Result<()> {
    let cfgs = configs(seeds, &seg, calibrated)?;
    let n = cfgs.len();
    let (metrics, _, wall) = crate::batch::run_all(&cfgs, |_| false, false)?;
    let mut by_exp: Vec<Vec<Metrics>> = vec![Vec::new(); EXPERIMENTS.len()];
    for (c, m) in cfgs.iter().zip(metrics) {
        let k = EXPERIMENTS
            .iter()
            .position(|e| preset_name(e, calibrated) == c.name)
            .unwrap_or(0);
        by_exp[k].push(m);
    }
    let md = table(seeds, &seg, calibrated, &by_exp);
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(out, &md).with_context(|| format!("cannot write {}", out.display()))?;
    print!("{md}");
    println!("\n{n} runs in {wall:.0} s wall; wrote {}", out.display());
    Ok(())
}

fn col(ms: &[Metrics], f: impl Fn(&Metrics) -> f64) -> Vec<f64> {
    ms.iter().map(f).collect()
}

/// The markdown table (deterministic for given results).
fn table(seeds: u64, seg: &SegmenterConfig, calibrated: bool, by_exp: &[Vec<Metrics>]) -> String {
    let seg_name = match seg {
        SegmenterConfig::Classical => "classical".to_string(),
        SegmenterConfig::Oracle { error_rate } => format!("oracle (error rate {error_rate})"),
        SegmenterConfig::Unet { model, mode, .. } => format!(
            "unet ({}, {mode:?})",
            model.as_deref().unwrap_or("shipped model")
        ),
    };
    let mut s = String::new();
    let (title, flag) = if calibrated {
        (
            "the twin calibrated against the paper (profile `paper-calibrated`, docs/calibration.md)",
            " --calibrated",
        )
    } else {
        ("the twin's", "")
    };
    let _ = writeln!(s, "# Credibility: the paper's outcomes vs {title}\n");
    let _ = writeln!(
        s,
        "Produced by `mocomp credibility --seeds {seeds}{flag}` (paper controller, {seg_name} segmenter, seeds 1..={seeds}; \
         mean ± sample sd over seeds, range in brackets). Errors are tip-to-ILM distance minus its start value; \
         |drift| is the magnitude of the mean error over the last 10 s; lag and gain from the cross-correlation of \
         needle and retina motion. Paper figures: `../shared/paper/` (abstract, Results, Discussion).\n"
    );
    let _ = writeln!(s, "| Experiment | Figure | Paper | Twin |");
    let _ = writeln!(s, "|---|---|---|---|");
    let paper_max = [
        "~200 um (from ~40 s on)",
        "smaller than (a) (\"performs better\")",
        "> 80 um (abstract, 25 um runs)",
        "max vertical shift 80 um",
    ];
    let paper_gain = [
        "matches the stage",
        "matches the stage",
        "falls short of the stage amplitude",
        "better matches the amplitude",
    ];
    for (k, name) in EXPERIMENTS.iter().take(4).enumerate() {
        let m = &by_exp[k];
        let maxe = col(m, |x| x.max_abs_error_um);
        let rms = col(m, |x| x.rms_error_um);
        let drift = col(m, |x| x.drift_um.abs());
        let lag = col(m, |x| x.phase_lag_s);
        let gain = col(m, |x| x.tracking_gain);
        let per = col(m, |x| x.scan_period_mean_s);
        let _ = writeln!(
            s,
            "| {} | max \\|error\\| (um) | {} | {} [{}] |",
            preset_name(name, calibrated),
            paper_max[k],
            ms(&maxe, 1),
            range(&maxe, 0)
        );
        let _ = writeln!(s, "| | RMS error (um) | — | {} |", ms(&rms, 1));
        let _ = writeln!(
            s,
            "| | \\|drift\\| (um) | drift present (\"gradual vertical drift\") | {} [{}] |",
            ms(&drift, 1),
            range(&drift, 0)
        );
        let _ = writeln!(
            s,
            "| | phase lag (s) | about one scan (~0.1 s) | {} |",
            ms(&lag, 3)
        );
        let _ = writeln!(
            s,
            "| | tracking gain | {} | {} |",
            paper_gain[k],
            ms(&gain, 2)
        );
        let _ = writeln!(s, "| | scan period mean (s) | ~0.1 | {} |", ms(&per, 3));
    }
    let m = &by_exp[4];
    let succ = col(m, |x| x.successes.unwrap_or(0) as f64);
    let n_inj = m.first().and_then(|x| x.injections).unwrap_or(0);
    let vit = col(m, |x| x.vitreous_injections.unwrap_or(0) as f64);
    let rpe = col(m, |x| x.rpe_violations.unwrap_or(0) as f64);
    let fail = col(m, |x| x.insertion_failures.unwrap_or(0) as f64);
    let maxe = col(m, |x| x.max_abs_error_um);
    let _ = writeln!(
        s,
        "| {} | successes of {n_inj} | 4 of 7 | {} [{}] |",
        preset_name("paper-injection", calibrated),
        ms(&succ, 2),
        range(&succ, 0)
    );
    let _ = writeln!(
        s,
        "| | into the vitreous | some (Discussion) | {} |",
        ms(&vit, 2)
    );
    let _ = writeln!(s, "| | RPE violations | — | {} |", ms(&rpe, 2));
    let _ = writeln!(
        s,
        "| | insertions that never reached the target | — | {} |",
        ms(&fail, 2)
    );
    let _ = writeln!(s, "| | max \\|error\\| during injection (um) | needle \"leaves the tissue by around 100 um\" on the stage plot | {} |", ms(&maxe, 1));
    s
}
