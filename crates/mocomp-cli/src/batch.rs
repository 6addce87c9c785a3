//! Many independent, seeded runs on the machine's cores (shared by
//! `compare` and `credibility`).

use anyhow::Result;
use mocomp_experiment::{ExperimentConfig, Metrics, RunResult};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// Metrics of every run (in `cfgs` order), the full results of the runs
/// `keep` selects, and the wall time. Runs are independent and seeded: the
/// split over threads cannot change any result.
pub fn run_all(
    cfgs: &[ExperimentConfig],
    keep: impl Fn(usize) -> bool + Sync,
    quiet: bool,
) -> Result<(Vec<Metrics>, Vec<Option<RunResult>>, f64)> {
    let n = cfgs.len();
    let pb = crate::progress_bar(quiet, &format!("{n} runs"));
    pb.set_length(n as u64);
    let done = AtomicUsize::new(0);
    let metrics: Mutex<Vec<Option<Result<Metrics, String>>>> = Mutex::new(vec![None; n]);
    let full: Mutex<Vec<Option<RunResult>>> = Mutex::new(vec![None; n]);
    let t0 = Instant::now();
    mocomp_core::parallel_for_each(cfgs.iter().enumerate().collect(), 2, |(i, c)| {
        let r = mocomp_experiment::run_with(c, crate::segmenters(), &mut |_| {});
        if let Ok(mut g) = metrics.lock() {
            g[i] = Some(
                r.as_ref()
                    .map(|r| r.metrics.clone())
                    .map_err(|e| e.to_string()),
            );
        }
        if keep(i) {
            if let (Ok(res), Ok(mut f)) = (r, full.lock()) {
                f[i] = Some(res);
            }
        }
        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
        pb.set_position(d as u64);
    });
    pb.finish_and_clear();
    let wall = t0.elapsed().as_secs_f64();
    let metrics = metrics
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a run panicked"))?;
    let full = full
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a run panicked"))?;
    let mut out = Vec::with_capacity(n);
    for (i, r) in metrics.into_iter().enumerate() {
        let c = &cfgs[i];
        let m = r
            .ok_or_else(|| anyhow::anyhow!("run {} seed {} produced nothing", c.name, c.seed))?
            .map_err(|e| {
                anyhow::anyhow!(
                    "run {} ({}) seed {} failed: {e}",
                    c.name,
                    c.controller.kind_name(),
                    c.seed
                )
            })?;
        out.push(m);
    }
    Ok((out, full, wall))
}

/// Mean and sample standard deviation (NaN when empty).
pub fn mean_sd(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}
