//! The twin runner: an experiment's trials, each a fresh eye, needle and
//! robot in the twin ([`crate::trial`]), and the run's metrics over them.

use crate::config::{ExperimentConfig, TaskConfig};
use crate::metrics::{lag_and_gain, max_and_rms, period_stats, Metrics};
pub use crate::results::{Intervention, RunResult, ScanEvent, TrialOutcome};
use crate::trial::run_trial;
use crate::ExperimentError;
use mocomp_core::Rng;
use mocomp_loop::{LoopObserver, NoObserver, Phase, Sample};

pub use crate::setup::{
    make_controller, make_insertion, place_tip, trial_controller, trials_and_length,
    BuiltinSegmenters, SegmenterFactory,
};

/// Runs an experiment. `progress` receives the completed fraction.
pub fn run(
    cfg: &ExperimentConfig,
    progress: &mut dyn FnMut(f64),
) -> Result<RunResult, ExperimentError> {
    run_with(cfg, &BuiltinSegmenters, progress)
}

/// Runs an experiment with segmenters from `segmenters`.
pub fn run_with(
    cfg: &ExperimentConfig,
    segmenters: &dyn SegmenterFactory,
    progress: &mut dyn FnMut(f64),
) -> Result<RunResult, ExperimentError> {
    run_observed(cfg, segmenters, &mut NoObserver, progress)
}

/// Runs an experiment while `observer` (a recorder) watches every scan and
/// every command decision.
pub fn run_observed(
    cfg: &ExperimentConfig,
    segmenters: &dyn SegmenterFactory,
    observer: &mut dyn LoopObserver,
    progress: &mut dyn FnMut(f64),
) -> Result<RunResult, ExperimentError> {
    cfg.validate()?;
    let (n_trials, trial_len_s) = trials_and_length(cfg);
    let mut out = RunResult {
        samples: Vec::new(),
        scans: Vec::new(),
        trials: Vec::new(),
        interventions: Vec::new(),
        supervisor_counts: None,
        metrics: empty_metrics(cfg),
    };
    let mut acc = Figures::default();
    for trial in 0..n_trials {
        let seed = if n_trials == 1 {
            cfg.seed
        } else {
            Rng::derive(cfg.seed, &format!("trial{trial}")).next_u64()
        };
        let first_sample = out.samples.len();
        let first_scan = out.scans.len();
        let res = run_trial(
            cfg,
            segmenters,
            trial,
            seed,
            trial_len_s,
            &mut out,
            observer,
            &mut |f| progress((trial as f64 + f) / n_trials as f64),
        )?;
        acc.add_trial(cfg, &out, first_sample, first_scan);
        if let Some(r) = res {
            out.trials.push(r);
        }
    }
    acc.write(cfg, &mut out);
    progress(1.0);
    Ok(out)
}

/// The figures of a run, gathered trial by trial.
#[derive(Default)]
struct Figures {
    errors: Vec<f64>,
    drifts: Vec<f64>,
    /// (phase lag s, tracking gain) per trial.
    lags: Vec<(f64, f64)>,
    periods: Vec<f64>,
    periods_p95: Vec<f64>,
    period_max: f64,
    simulated_s: f64,
}

impl Figures {
    /// The trial whose samples and scans start at `first_sample` and
    /// `first_scan` of `out`.
    fn add_trial(
        &mut self,
        cfg: &ExperimentConfig,
        out: &RunResult,
        first_sample: usize,
        first_scan: usize,
    ) {
        let samples = &out.samples[first_sample..];
        if let (Some(a), Some(b)) = (samples.first(), samples.last()) {
            self.simulated_s += b.t_s - a.t_s;
        }
        let window: Vec<&Sample> = match cfg.task {
            TaskConfig::HoldDistance { .. } => {
                samples.iter().filter(|s| s.phase == Phase::Hold).collect()
            }
            TaskConfig::Injection { .. } => samples
                .iter()
                .filter(|s| s.phase == Phase::Inject)
                .collect(),
        };
        self.errors
            .extend(window.iter().map(|s| s.distance_error_um));
        if let Some(last) = window.last() {
            let tail_s = if matches!(cfg.task, TaskConfig::HoldDistance { .. }) {
                10.0
            } else {
                2.0
            };
            let tail: Vec<f64> = window
                .iter()
                .filter(|s| s.t_s >= last.t_s - tail_s)
                .map(|s| s.distance_error_um)
                .collect();
            self.drifts
                .push(tail.iter().sum::<f64>() / tail.len().max(1) as f64);
            let lead: Vec<f64> = window.iter().map(|s| s.retina_z_um).collect();
            let foll: Vec<f64> = window.iter().map(|s| s.needle_tip_z_um).collect();
            if window.len() > 100 {
                self.lags
                    .push(lag_and_gain(&lead, &foll, cfg.output.sample_period_s, 1.0));
            }
        }
        let times: Vec<f64> = out.scans[first_scan..]
            .iter()
            .map(|s| s.t_processed_s)
            .collect();
        let (pm, pp, px) = period_stats(&times);
        self.periods.push(pm);
        self.periods_p95.push(pp);
        self.period_max = self.period_max.max(px);
    }

    /// The run's metrics into `out`.
    fn write(&self, cfg: &ExperimentConfig, out: &mut RunResult) {
        let mean = |v: &[f64]| {
            if v.is_empty() {
                0.0
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let (max_abs, rms) = max_and_rms(&self.errors);
        let m = &mut out.metrics;
        m.max_abs_error_um = round6(max_abs);
        m.rms_error_um = round6(rms);
        m.drift_um = round6(mean(&self.drifts));
        m.phase_lag_s = round6(mean(&self.lags.iter().map(|l| l.0).collect::<Vec<_>>()));
        m.tracking_gain = round6(mean(&self.lags.iter().map(|l| l.1).collect::<Vec<_>>()));
        m.scan_period_mean_s = round6(mean(&self.periods));
        m.scan_period_p95_s = round6(mean(&self.periods_p95));
        m.scan_period_max_s = round6(self.period_max);
        m.scans = out.scans.len();
        m.scans_without_ilm = out
            .scans
            .iter()
            .filter(|s| s.m.ilm_median_um.is_none())
            .count();
        m.simulated_s = round6(self.simulated_s);
        if let TaskConfig::Injection { .. } = cfg.task {
            let t = &out.trials;
            m.injections = Some(t.len());
            m.successes = Some(t.iter().filter(|r| r.success).count());
            m.vitreous_injections = Some(t.iter().filter(|r| r.vitreous).count());
            m.rpe_violations = Some(t.iter().filter(|r| r.rpe_violation).count());
            m.insertion_failures = Some(t.iter().filter(|r| !r.inserted).count());
            m.aborted_injections = Some(t.iter().filter(|r| r.aborted).count());
        }
        if let Some(c) = &out.supervisor_counts {
            m.supervisor_interventions = Some(c.values().sum());
            m.supervisor_by_reason = Some(c.clone());
        }
    }
}

/// Rounds to 6 decimals so that JSON stays short and stable.
fn round6(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

fn empty_metrics(cfg: &ExperimentConfig) -> Metrics {
    Metrics {
        preset: cfg.name.clone(),
        controller: cfg.controller.kind_name().into(),
        segmenter: cfg.segmenter.name().into(),
        seed: cfg.seed,
        simulated_s: 0.0,
        max_abs_error_um: 0.0,
        rms_error_um: 0.0,
        drift_um: 0.0,
        phase_lag_s: 0.0,
        tracking_gain: 0.0,
        scan_period_mean_s: 0.0,
        scan_period_p95_s: 0.0,
        scan_period_max_s: 0.0,
        scans: 0,
        scans_without_ilm: 0,
        injections: None,
        successes: None,
        vitreous_injections: None,
        rpe_violations: None,
        insertion_failures: None,
        supervisor_interventions: None,
        supervisor_by_reason: None,
        aborted_injections: None,
    }
}
