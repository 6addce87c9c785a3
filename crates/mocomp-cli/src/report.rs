//! `mocomp report`: the standard comparisons (every built-in hold preset,
//! the injections and the fault campaign; the paper's controller against
//! the predictive one on the same seeds) written as `docs/results.md`, with
//! the command, the commit and the machine on top. The docs cite these
//! figures; none are typed by hand.

use crate::batch::{mean_sd, run_all};
use crate::{set_controller, CtrlArg};
use anyhow::{Context, Result};
use mocomp_experiment::{presets, ExperimentConfig, Metrics, TaskConfig};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// The presets the report covers, in its order.
pub const STANDARD: [&str; 10] = [
    "paper-fig4a",
    "paper-fig4b",
    "paper-fig4c",
    "paper-fig4d",
    "physio-supine",
    "physio-seated",
    "physio-supine-windkessel",
    "physio-seated-windkessel",
    "paper-injection",
    "faults-campaign",
];

/// What the report runs.
pub struct ReportArgs<'a> {
    pub presets: &'a [String],
    pub first_seed: u64,
    pub seeds: u64,
    /// Injections per run of an injection preset (`None`: the preset's).
    pub trials: Option<usize>,
    pub out: &'a Path,
    pub quiet: bool,
    /// The command line, as the report's header shows it.
    pub command: String,
}

/// `mean ± sd` of `f` over `ms`, or a dash where no run has it.
fn cell(ms: &[Metrics], f: impl Fn(&Metrics) -> Option<f64>, digits: usize) -> String {
    let v: Vec<f64> = ms.iter().filter_map(f).collect();
    if v.is_empty() {
        return "—".into();
    }
    let (m, s) = mean_sd(&v);
    format!("{m:.digits$} ± {s:.digits$}")
}

/// Sum of `f` over `ms` (injection counts).
fn total(ms: &[Metrics], f: impl Fn(&Metrics) -> Option<usize>) -> usize {
    ms.iter().filter_map(f).sum()
}

fn git(args: &[&str]) -> Option<String> {
    let out = std::process::Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// The commit (with `+dirty` for uncommitted changes) and the machine.
fn provenance() -> (String, String) {
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    (
        format!("{commit}{}", if dirty { "+dirty" } else { "" }),
        format!("{cpu}, {cores} cores"),
    )
}

/// Runs the comparisons and writes the report.
pub fn run(a: &ReportArgs) -> Result<()> {
    let t0 = Instant::now();
    let (commit, machine) = provenance();
    let mut hold = String::new();
    let mut inject = String::new();
    for name in a.presets {
        let base = presets::preset(name).map_err(crate::user)?;
        let mut cfgs: Vec<ExperimentConfig> = Vec::new();
        for c in [CtrlArg::Paper, CtrlArg::Predictive] {
            for s in 0..a.seeds {
                let mut cfg = base.clone();
                set_controller(&mut cfg, c);
                cfg.seed = a.first_seed + s;
                if let (Some(n), TaskConfig::Injection { trials, .. }) = (a.trials, &mut cfg.task) {
                    *trials = n;
                }
                cfg.validate().map_err(crate::user)?;
                cfgs.push(cfg);
            }
        }
        let (metrics, _, wall) = run_all(&cfgs, |_| false, a.quiet)?;
        let (paper, pred) = metrics.split_at(a.seeds as usize);
        if !a.quiet {
            eprintln!("{name}: {} runs in {wall:.0} s", metrics.len());
        }
        if matches!(base.task, TaskConfig::Injection { .. }) {
            for (ctrl, ms) in [("paper", paper), ("predictive", pred)] {
                let n = total(ms, |m| m.injections);
                writeln!(
                    inject,
                    "| {name} | {ctrl} | {n} | {} | {} | {} | {} | {} | {} |",
                    total(ms, |m| m.successes),
                    total(ms, |m| m.vitreous_injections),
                    total(ms, |m| m.rpe_violations),
                    total(ms, |m| m.aborted_injections),
                    cell(ms, |m| Some(m.max_abs_error_um), 2),
                    cell(ms, |m| Some(m.rms_error_um), 2),
                )?;
            }
            continue;
        }
        let ratio = pred
            .iter()
            .zip(paper)
            .map(|(p, q)| p.max_abs_error_um / q.max_abs_error_um.max(1e-9))
            .fold(0.0f64, f64::max);
        writeln!(
            hold,
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {ratio:.3} |",
            cell(paper, |m| Some(m.max_abs_error_um), 2),
            cell(paper, |m| Some(m.rms_error_um), 2),
            cell(paper, |m| Some(m.drift_um.abs()), 2),
            cell(pred, |m| Some(m.max_abs_error_um), 2),
            cell(pred, |m| Some(m.rms_error_um), 2),
            cell(pred, |m| Some(m.drift_um.abs()), 2),
            cell(pred, |m| Some(m.phase_lag_s), 3),
        )?;
    }
    let mut doc = String::new();
    writeln!(doc, "# Results\n")?;
    writeln!(
        doc,
        "Generated by `{}` at commit `{commit}` on {machine}, in {:.0} s. \
         Classical segmenter; seeds {}..={}; each figure is mean ± sd over \
         the seeds. Rerun the command to refresh this page; do not edit it \
         by hand.\n",
        a.command,
        t0.elapsed().as_secs_f64(),
        a.first_seed,
        a.first_seed + a.seeds - 1
    )?;
    if !hold.is_empty() {
        writeln!(doc, "## Holding the distance\n")?;
        writeln!(
            doc,
            "Errors in um from the engagement instant on; the ratio is the \
             worst per-seed ratio of the predictive controller's max error \
             to the paper's.\n"
        )?;
        writeln!(
            doc,
            "| preset | paper max | paper RMS | paper abs drift | predictive max | predictive RMS | predictive abs drift | predictive lag (s) | worst ratio |"
        )?;
        writeln!(doc, "|---|---|---|---|---|---|---|---|---|")?;
        doc.push_str(&hold);
        doc.push('\n');
    }
    if !inject.is_empty() {
        writeln!(doc, "## Injections\n")?;
        writeln!(
            doc,
            "Counts summed over the seeds; errors in um during the injections.\n"
        )?;
        writeln!(
            doc,
            "| preset | controller | injections | successes | into the vitreous | RPE violations | aborted | max | RMS |"
        )?;
        writeln!(doc, "|---|---|---|---|---|---|---|---|---|")?;
        doc.push_str(&inject);
    }
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(a.out, &doc).with_context(|| format!("cannot write {}", a.out.display()))?;
    print!("{doc}");
    eprintln!("wrote {}", a.out.display());
    Ok(())
}
