//! The closed loop in the twin: a discrete-time simulation at the twin's
//! physics step, with B5-scans processed through a FIFO pipeline stage whose
//! latency comes from the twin's timing model (never from the wall clock, so
//! runs are bit-reproducible).

use crate::config::{ControllerConfig, ExperimentConfig, FaultConfig, SegmenterConfig, TaskConfig};
use crate::metrics::{lag_and_gain, max_and_rms, period_stats, Metrics};
pub use crate::pipeline::Phase;
use crate::pipeline::{
    max_warmup_s, CommandLoop, Fired, LoopEvent, LoopObserver, NoObserver, Perception, TrialStart,
};
use crate::ExperimentError;
use mocomp_control::{
    Controller, InsertionController, InsertionParams, PaperController, PaperParams,
    PredictiveController,
};
use mocomp_core::{B5Scan, LabelMap, Rng, ScanSource, TipPosition, TipRobot, TipVelocity};
use mocomp_perception::{
    corrupt_scan, ClassicalSegmenter, Corruption, OracleSegmenter, ScanMeasurement, Segmenter,
};
use mocomp_twin::{Motion, Twin};
use std::collections::{BTreeMap, VecDeque};

/// One row of the time series (ground truth from the twin).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Sample {
    pub trial: usize,
    pub t_s: f64,
    pub phase: Phase,
    pub stage_z_um: f64,
    /// ILM depth under the tip (lab frame, downward).
    pub retina_z_um: f64,
    pub needle_tip_z_um: f64,
    /// Tip-to-ILM distance (positive: tip above the ILM).
    pub distance_um: f64,
    /// Distance minus its reference value (start of run / of injection).
    pub distance_error_um: f64,
    /// Relative depth of the tip (0 ILM, 1 RPE).
    pub relative_depth: f64,
    /// The Z command in force (mm/s, downward positive).
    pub command_mm_per_s: f64,
    /// Sequence number of a scan whose command was issued in this interval.
    pub scan_seq: Option<u64>,
    /// Its measured median ILM depth (um).
    pub ilm_measured_um: Option<f64>,
}

/// One processed B5-scan.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanEvent {
    pub trial: usize,
    pub phase: Phase,
    pub m: ScanMeasurement,
    pub t_start_s: f64,
    pub t_end_s: f64,
    pub t_processed_s: f64,
    pub command: TipVelocity,
}

/// Outcome of one injection trial.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialOutcome {
    pub trial: usize,
    pub inserted: bool,
    pub insertion_time_s: f64,
    pub success: bool,
    pub vitreous: bool,
    pub rpe_violation: bool,
    pub min_relative_depth: f64,
    pub max_relative_depth: f64,
    /// The supervisor retracted during the injection: the pump was stopped
    /// and the injection aborted (neither a success nor a vitreous one).
    pub aborted: bool,
}

/// A supervisor intervention (logged when a rule becomes active).
#[derive(Debug, Clone, PartialEq)]
pub struct Intervention {
    pub trial: usize,
    pub t_s: f64,
    pub reason: &'static str,
}

/// Everything a run produced.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub samples: Vec<Sample>,
    pub scans: Vec<ScanEvent>,
    pub trials: Vec<TrialOutcome>,
    /// Supervisor interventions, in time order per trial.
    pub interventions: Vec<Intervention>,
    /// Interventions per reason (supervised runs only).
    pub supervisor_counts: Option<BTreeMap<String, u64>>,
    pub metrics: Metrics,
}

/// Builds the segmenter a config names. The runner's own builds the
/// classical and oracle segmenters; the CLI adds the UNet (whose crate this
/// one does not depend on, so that experiments build without burn).
pub trait SegmenterFactory {
    fn make(&self, cfg: &SegmenterConfig, seed: u64)
        -> Result<Box<dyn Segmenter>, ExperimentError>;
}

/// The classical and oracle segmenters.
pub struct BuiltinSegmenters;

impl SegmenterFactory for BuiltinSegmenters {
    fn make(
        &self,
        cfg: &SegmenterConfig,
        seed: u64,
    ) -> Result<Box<dyn Segmenter>, ExperimentError> {
        match cfg {
            SegmenterConfig::Classical => Ok(Box::new(ClassicalSegmenter::default())),
            SegmenterConfig::Oracle { error_rate } => {
                Ok(Box::new(OracleSegmenter::new(*error_rate, seed)))
            }
            SegmenterConfig::Unet { .. } => Err(ExperimentError::Config(
                "segmenter.kind = \"unet\" needs the `mocomp` binary built with its `unet` feature"
                    .into(),
            )),
        }
    }
}

/// The controller a config names (the paper's speed comes from `motion`).
pub fn make_controller(
    cfg: &ControllerConfig,
    motion: &Motion,
    duration_s: f64,
) -> Result<Box<dyn Controller>, ExperimentError> {
    match cfg {
        ControllerConfig::Paper {
            speed_factor,
            speed_mm_per_s,
            threshold_um,
        } => {
            let base = match speed_mm_per_s {
                Some(v) => v * 1000.0,
                None => motion.mean_abs_velocity_um_per_s(duration_s),
            };
            let c = PaperController::new(PaperParams {
                speed_um_per_s: speed_factor * base,
                threshold_um: *threshold_um,
            })
            .map_err(|e| ExperimentError::Config(e.to_string()))?;
            Ok(Box::new(c))
        }
        ControllerConfig::Predictive(p) => Ok(Box::new(
            PredictiveController::new(**p).map_err(|e| ExperimentError::Config(e.to_string()))?,
        )),
    }
}

/// Name of the segmenter a config selects.
pub fn segmenter_name(cfg: &SegmenterConfig) -> &'static str {
    match cfg {
        SegmenterConfig::Classical => "classical",
        SegmenterConfig::Oracle { .. } => "oracle",
        SegmenterConfig::Unet { .. } => "unet",
    }
}

/// Number of trials and the longest a trial can last (s).
pub fn trials_and_length(cfg: &ExperimentConfig) -> (usize, f64) {
    match &cfg.task {
        TaskConfig::HoldDistance { .. } => (1, cfg.duration_s),
        TaskConfig::Injection {
            trials,
            volume_ml,
            rate_ml_per_min,
            insertion_timeout_s,
            ..
        } => (
            *trials,
            insertion_timeout_s + 60.0 * volume_ml / rate_ml_per_min + 1.0,
        ),
    }
}

/// The retina's motion for one trial. It covers the whole trial, warm-up
/// included (until session 9 it covered the trial's length plus 3 s, and
/// the retina froze in the last seconds of runs that engaged late).
fn trial_motion(
    cfg: &ExperimentConfig,
    seed: u64,
    max_len_s: f64,
) -> Result<Motion, ExperimentError> {
    Motion::new(&cfg.motion, seed, max_len_s + max_warmup_s(cfg) + 1.0)
        .map_err(|e| ExperimentError::Config(e.to_string()))
}

/// The controller of one trial, as the runner builds it.
pub fn trial_controller(
    cfg: &ExperimentConfig,
    seed: u64,
) -> Result<Box<dyn Controller>, ExperimentError> {
    let (_, max_len_s) = trials_and_length(cfg);
    let motion = trial_motion(cfg, seed, max_len_s)?;
    make_controller(&cfg.controller, &motion, cfg.duration_s.max(max_len_s))
}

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
    let mut errors: Vec<f64> = Vec::new();
    let mut drifts: Vec<f64> = Vec::new();
    let mut lags: Vec<(f64, f64)> = Vec::new();
    let mut periods: Vec<f64> = Vec::new();
    let mut periods_p95: Vec<f64> = Vec::new();
    let mut period_max = 0.0f64;
    let mut simulated_s = 0.0f64;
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
        // Errors of this trial.
        let samples = &out.samples[first_sample..];
        if let (Some(a), Some(b)) = (samples.first(), samples.last()) {
            simulated_s += b.t_s - a.t_s;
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
        errors.extend(window.iter().map(|s| s.distance_error_um));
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
            drifts.push(tail.iter().sum::<f64>() / tail.len().max(1) as f64);
            let lead: Vec<f64> = window.iter().map(|s| s.retina_z_um).collect();
            let foll: Vec<f64> = window.iter().map(|s| s.needle_tip_z_um).collect();
            if window.len() > 100 {
                lags.push(lag_and_gain(&lead, &foll, cfg.output.sample_period_s, 1.0));
            }
        }
        let times: Vec<f64> = out.scans[first_scan..]
            .iter()
            .map(|s| s.t_processed_s)
            .collect();
        let (pm, pp, px) = period_stats(&times);
        periods.push(pm);
        periods_p95.push(pp);
        period_max = period_max.max(px);
        if let Some(r) = res {
            out.trials.push(r);
        }
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let (max_abs, rms) = max_and_rms(&errors);
    let m = &mut out.metrics;
    m.max_abs_error_um = round6(max_abs);
    m.rms_error_um = round6(rms);
    m.drift_um = round6(mean(&drifts));
    m.phase_lag_s = round6(mean(&lags.iter().map(|l| l.0).collect::<Vec<_>>()));
    m.tracking_gain = round6(mean(&lags.iter().map(|l| l.1).collect::<Vec<_>>()));
    m.scan_period_mean_s = round6(mean(&periods));
    m.scan_period_p95_s = round6(mean(&periods_p95));
    m.scan_period_max_s = round6(period_max);
    m.scans = out.scans.len();
    m.scans_without_ilm = out
        .scans
        .iter()
        .filter(|s| s.m.ilm_median_um.is_none())
        .count();
    m.simulated_s = round6(simulated_s);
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
    progress(1.0);
    Ok(out)
}

/// Rounds to 6 decimals so that JSON stays short and stable.
fn round6(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

fn empty_metrics(cfg: &ExperimentConfig) -> Metrics {
    Metrics {
        preset: cfg.name.clone(),
        controller: cfg.controller.kind_name().into(),
        segmenter: segmenter_name(&cfg.segmenter).into(),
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

/// Injected faults of one trial, on their own RNG stream.
struct Faults {
    cfg: FaultConfig,
    rng: Rng,
    scratch: Vec<u8>,
    dropout_until_s: f64,
    next_dropout_draw_s: f64,
}

impl Faults {
    fn new(cfg: &FaultConfig, seed: u64) -> Self {
        Self {
            cfg: cfg.clone(),
            rng: Rng::derive(seed, "faults"),
            scratch: Vec::new(),
            dropout_until_s: f64::NEG_INFINITY,
            next_dropout_draw_s: 0.0,
        }
    }
    fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.rng.chance(p)
    }
    /// Whether a scan acquired at `t_s` is lost.
    fn drop_scan(&mut self, t_s: f64) -> bool {
        if let Some(b) = self.cfg.blackout {
            if t_s >= b.start_s && t_s < b.start_s + b.duration_s {
                return true;
            }
        }
        let p = self.cfg.dropped_scan_rate;
        self.chance(p)
    }
    fn latency_spike_s(&mut self) -> f64 {
        let p = self.cfg.latency_spike_rate;
        if self.chance(p) {
            let [lo, hi] = self.cfg.latency_spike_s;
            self.rng.range(lo, hi)
        } else {
            0.0
        }
    }
    fn wrong_scan(&mut self, labels: &mut [LabelMap]) -> bool {
        let p = self.cfg.wrong_scan_rate;
        if self.chance(p) {
            corrupt_scan(labels, &mut self.rng, &mut self.scratch);
            true
        } else {
            false
        }
    }
    /// The wrong segmentation of a B5-scan streaming in (drawn at its first
    /// B-scan, as [`Faults::wrong_scan`] draws it for a whole scan).
    fn wrong_draw(&mut self, a_scans: usize) -> Option<Corruption> {
        let p = self.cfg.wrong_scan_rate;
        if self.chance(p) {
            Corruption::draw(a_scans, &mut self.rng)
        } else {
            None
        }
    }
    fn lose_command(&mut self) -> bool {
        let p = self.cfg.lost_command_rate;
        self.chance(p)
    }
    /// The encoder reading, or `None` during a dropout (drawn every 10 ms).
    fn robot(&mut self, t_s: f64, reading: Option<TipPosition>) -> Option<TipPosition> {
        if self.cfg.robot_dropout_rate > 0.0 && t_s >= self.next_dropout_draw_s {
            self.next_dropout_draw_s = t_s + 0.01;
            if t_s >= self.dropout_until_s {
                let p = self.cfg.robot_dropout_rate;
                if self.chance(p) {
                    let [lo, hi] = self.cfg.robot_dropout_s;
                    self.dropout_until_s = t_s + self.rng.range(lo, hi);
                }
            }
        }
        if t_s < self.dropout_until_s {
            None
        } else {
            reading
        }
    }
}

/// A B5-scan streaming through the pipeline B-scan by B-scan.
struct StreamFrame {
    seq: u64,
    /// A fault drops the whole scan (decided at its first B-scan).
    dropped: bool,
    corrupt: Option<Corruption>,
    /// A latency spike (fault), drawn at its first B-scan: it holds up the
    /// B-scans from there on and the whole scan.
    spike_s: f64,
    /// B-scans measured so far.
    next: usize,
    /// When the pipeline is free for its next B-scan.
    free_s: f64,
}

/// A B-scan's retinal sample on its way to the controller: when it gets
/// there, its B5-scan, slot, acquisition time and displacement.
type EarlySample = (f64, u64, usize, f64, f64);

/// One trial: a fresh eye, needle and robot.
#[allow(clippy::too_many_arguments)]
fn run_trial(
    cfg: &ExperimentConfig,
    segmenters: &dyn SegmenterFactory,
    trial: usize,
    seed: u64,
    max_len_s: f64,
    out: &mut RunResult,
    observer: &mut dyn LoopObserver,
    progress: &mut dyn FnMut(f64),
) -> Result<Option<TrialOutcome>, ExperimentError> {
    let motion = trial_motion(cfg, seed, max_len_s)?;
    let controller = make_controller(&cfg.controller, &motion, cfg.duration_s.max(max_len_s))?;
    let segmenter = segmenters.make(&cfg.segmenter, seed)?;
    let mut twin = Twin::new(&cfg.twin, motion, seed, segmenter.needs_pixels())
        .map_err(|e| ExperimentError::Config(e.to_string()))?;
    let g = *twin.geometry();
    place_tip(cfg, &mut twin, seed);
    let tool_axis = twin.tool_axis();
    let insertion = make_insertion(cfg, tool_axis)?;
    let mut lp = CommandLoop::new(cfg, controller, insertion)?;
    let mut perception = Perception::new(segmenter, &g, seed);
    observer.trial_start(&TrialStart {
        trial,
        seed,
        tool_axis: [tool_axis.0, tool_axis.1],
    })?;
    let mut faults = Faults::new(&cfg.faults, seed);
    let mut scan = B5Scan::allocate(&g, true);
    let mut pending: VecDeque<(f64, ScanMeasurement, bool, f64, f64)> = VecDeque::with_capacity(16);
    let mut pipeline_free_s = 0.0f64;
    // Streaming: each B-scan takes its share of the B5-scan's mean
    // processing time (twin timing) as soon as it is acquired.
    let stream =
        cfg.pipeline.stream_bscans && perception.streams() && lp.controller().uses_bscans();
    let bscan_s = cfg.twin.timing.bscan_s;
    let share_s = cfg.twin.timing.processing_s / g.n_bscans.max(1) as f64;
    let mut frame: Option<StreamFrame> = None;
    let mut early: VecDeque<EarlySample> = VecDeque::with_capacity(16);
    let mut command = TipVelocity::ZERO;
    let dt = mocomp_twin::DT_S;
    let sample_every = ((cfg.output.sample_period_s / dt).round() as usize).max(1);
    let n_steps = ((max_len_s + lp.max_warmup_s()) / dt).round() as usize;
    let mut t_engage = if lp.phase() == Phase::Hold {
        0.0
    } else {
        f64::INFINITY
    };
    let mut ref_distance = twin.truth().distance_um();
    let mut pending_event: Option<(u64, Option<f64>)> = None;
    let mut outcome = TrialOutcome {
        trial,
        inserted: false,
        insertion_time_s: f64::NAN,
        success: false,
        vitreous: false,
        rpe_violation: false,
        min_relative_depth: f64::INFINITY,
        max_relative_depth: f64::NEG_INFINITY,
        aborted: false,
    };
    let mut fired: Vec<Fired> = Vec::with_capacity(8);
    // The robot is told `v` unless the lost-command fault eats it.
    let deliver = |twin: &mut Twin, faults: &mut Faults, t: f64, v: TipVelocity| {
        if !faults.lose_command() {
            twin.command(t, v)
                .map_err(|e| ExperimentError::Runtime(e.to_string()))?;
        }
        Ok::<(), ExperimentError>(())
    };
    let progress_every = (n_steps / 200).max(1);
    for k in 0..=n_steps {
        let t = k as f64 * dt;
        if k > 0 {
            twin.advance_to(t);
        }
        // Streaming: each B-scan enters the pipeline once acquired.
        while let Some((b, f)) = stream.then(|| twin.poll_bscan()).flatten() {
            if b == 0 {
                let dropped = faults.drop_scan(f.t_start_s);
                let corrupt = if dropped {
                    None
                } else {
                    faults.wrong_draw(g.a_scans)
                };
                let spike_s = if dropped {
                    0.0
                } else {
                    faults.latency_spike_s()
                };
                frame = Some(StreamFrame {
                    seq: f.seq,
                    dropped,
                    corrupt,
                    spike_s,
                    next: 0,
                    free_s: pipeline_free_s + spike_s,
                });
            }
            if let Some(fr) = frame.as_mut().filter(|fr| fr.seq == f.seq && !fr.dropped) {
                stream_bscan(&mut perception, fr, f, b, bscan_s, share_s, &mut early)?;
            }
        }
        // A completed B5-scan enters the pipeline (unless a fault drops it).
        if twin
            .poll_scan(t, &mut scan)
            .map_err(|e| ExperimentError::Runtime(e.to_string()))?
        {
            // The measurement, whether a fault altered it, its processing time.
            let measured = if stream {
                match frame.take() {
                    Some(fr) if fr.seq == scan.seq && fr.dropped => None,
                    Some(mut fr) if fr.seq == scan.seq => {
                        for b in fr.next..g.n_bscans {
                            stream_bscan(
                                &mut perception,
                                &mut fr,
                                &scan,
                                b,
                                bscan_s,
                                share_s,
                                &mut early,
                            )?;
                        }
                        let m = perception.finish(&scan)?;
                        let d_s = twin.draw_processing_s() + fr.spike_s;
                        Some((m, fr.corrupt.is_some(), d_s))
                    }
                    _ => {
                        return Err(ExperimentError::Runtime(format!(
                            "scan {} arrived without its B-scans streaming in",
                            scan.seq
                        )))
                    }
                }
            } else if !faults.drop_scan(scan.t_start_s) {
                let (m, tampered) = perception.measure(&scan, &mut |l| faults.wrong_scan(l))?;
                let d_s = twin.draw_processing_s() + faults.latency_spike_s();
                Some((m, tampered, d_s))
            } else {
                None
            };
            if let Some((m, tampered, d_s)) = measured {
                observer.scan(trial, &scan)?;
                // The B5-scan's measurement comes at the batch time, and
                // none of its B-scans' samples after it.
                let done = pipeline_free_s.max(t) + d_s;
                for e in early.iter_mut().filter(|e| e.1 == scan.seq) {
                    e.0 = e.0.min(done);
                }
                pipeline_free_s = done;
                pending.push_back((done, m, tampered, scan.t_start_s, scan.t_end_s));
            }
        }
        // Compensation starts after the warm-up.
        if lp.engage_due(t) {
            t_engage = t;
            ref_distance = twin.truth().distance_um();
            let robot = faults.robot(t, twin.measured(t));
            lp.engage(t, robot);
            observer.event(&LoopEvent::Engage {
                trial,
                t_s: t,
                robot,
            })?;
        }
        // Processed B-scans and scans reach the controller in order.
        loop {
            let next_scan = pending.front().map(|p| p.0).filter(|&d| d <= t);
            if let Some(&(at, seq, b, ts, dz)) = early.front() {
                if at <= t && next_scan.is_none_or(|d| at <= d) {
                    early.pop_front();
                    lp.on_bscan(t, b, ts, dz);
                    if observer.active() {
                        observer.event(&LoopEvent::Bscan {
                            trial,
                            t_s: t,
                            seq,
                            b,
                            sample_t_s: ts,
                            dz_um: dz,
                        })?;
                    }
                    continue;
                }
            }
            if next_scan.is_none() {
                break;
            }
            let Some((done, m, tampered, t0, t1)) = pending.pop_front() else {
                break;
            };
            let robot = faults.robot(t, twin.measured(t));
            let step = lp.on_scan(t, &m, robot, &mut |f| fired.push(f))?;
            report_fired(trial, &mut fired, &mut out.interventions, observer)?;
            if step.inserted {
                outcome.inserted = true;
                outcome.insertion_time_s = t;
                ref_distance = twin.truth().distance_um();
            }
            command = step.command;
            deliver(&mut twin, &mut faults, t, command)?;
            if observer.active() {
                observer.event(&LoopEvent::Scan {
                    trial,
                    t_s: t,
                    seq: m.seq,
                    robot,
                    tampered,
                    measurement: Box::new(m),
                    command,
                    predicted_um: lp.controller().retina_prediction_um(t),
                })?;
            }
            pending_event = Some((m.seq, m.ilm_median_um));
            out.scans.push(ScanEvent {
                trial,
                phase: lp.phase(),
                m,
                t_start_s: t0,
                t_end_s: t1,
                t_processed_s: done,
                command,
            });
        }
        // Commands between scans.
        if lp.tick_due(t) {
            let robot = faults.robot(t, twin.measured(t));
            let sent = lp.on_tick(t, robot, &mut |f| fired.push(f));
            report_fired(trial, &mut fired, &mut out.interventions, observer)?;
            if let Some(v) = sent {
                command = v;
                deliver(&mut twin, &mut faults, t, v)?;
            }
            if observer.active() {
                observer.event(&LoopEvent::Tick {
                    trial,
                    t_s: t,
                    robot,
                    command: sent,
                    predicted_um: lp.controller().retina_prediction_um(t),
                })?;
            }
        }
        let truth = twin.truth();
        let end = lp.end_step(t);
        if end.stop || end.aborted {
            observer.event(&LoopEvent::EndStep {
                trial,
                t_s: t,
                stop: end.stop,
                aborted: end.aborted,
            })?;
        }
        if end.stop {
            twin.command(t, TipVelocity::ZERO).ok();
            command = TipVelocity::ZERO;
        }
        outcome.aborted |= end.aborted;
        if lp.phase() == Phase::Inject {
            let d = truth.relative_depth();
            outcome.min_relative_depth = outcome.min_relative_depth.min(d);
            outcome.max_relative_depth = outcome.max_relative_depth.max(d);
            if d < 0.0 {
                outcome.vitreous = true;
            }
            if d > 1.0 {
                outcome.rpe_violation = true;
            }
            if lp.end_injection(t) {
                observer.event(&LoopEvent::EndInjection { trial, t_s: t })?;
                twin.command(t, TipVelocity::ZERO).ok();
                command = TipVelocity::ZERO;
            }
        }
        if k % sample_every == 0 {
            let (seq, ilm) = pending_event
                .take()
                .map_or((None, None), |(s, i)| (Some(s), i));
            let distance = truth.distance_um();
            let sample = Sample {
                trial,
                t_s: t,
                phase: lp.phase(),
                stage_z_um: truth.stage_z_um,
                retina_z_um: truth.ilm_under_tip_um,
                needle_tip_z_um: truth.tip_z_um,
                distance_um: distance,
                distance_error_um: distance - ref_distance,
                relative_depth: truth.relative_depth(),
                command_mm_per_s: command.vz_mm_per_s,
                scan_seq: seq,
                ilm_measured_um: ilm,
            };
            observer.sample(&sample)?;
            out.samples.push(sample);
        }
        if k % progress_every == 0 {
            progress(k as f64 / n_steps as f64);
        }
        let phase = lp.phase();
        let inject_over = t > lp.inject_start_s() + lp.inject_len_s() + 0.5;
        if lp.is_injection() && phase == Phase::Done && inject_over {
            break;
        }
        if phase == Phase::Done && !outcome.inserted {
            break;
        }
        if phase == Phase::Hold && t >= t_engage + max_len_s - 1e-9 {
            break;
        }
    }
    if let Some(s) = lp.supervisor() {
        let m = out.supervisor_counts.get_or_insert_with(BTreeMap::new);
        for (r, n) in s.counts() {
            *m.entry(r.name().to_string()).or_insert(0) += n;
        }
    }
    if lp.is_injection() {
        outcome.success =
            outcome.inserted && !outcome.aborted && !outcome.vitreous && !outcome.rpe_violation;
        Ok(Some(outcome))
    } else {
        Ok(None)
    }
}

/// Measures B-scan `b` of a streaming frame and queues its sample for when
/// the pipeline is done with it.
fn stream_bscan(
    perception: &mut Perception,
    fr: &mut StreamFrame,
    scan: &B5Scan,
    b: usize,
    bscan_s: f64,
    share_s: f64,
    early: &mut VecDeque<EarlySample>,
) -> Result<(), ExperimentError> {
    let sample = perception.measure_bscan(scan, b, fr.corrupt.as_ref())?;
    let acquired = scan
        .t_bscan_s
        .get(b)
        .map_or(f64::NAN, |t| t + 0.5 * bscan_s);
    fr.free_s = fr.free_s.max(acquired) + share_s;
    fr.next = b + 1;
    if let Some((ts, dz)) = sample {
        early.push_back((fr.free_s, scan.seq, b, ts, dz));
    }
    Ok(())
}

/// Puts the needle tip at the trial's start height above the ILM (drawn
/// from the task's range on the trial's own stream).
pub fn place_tip(cfg: &ExperimentConfig, twin: &mut Twin, seed: u64) {
    let mut rng = Rng::derive(seed, "task");
    let (lo, hi) = match &cfg.task {
        TaskConfig::HoldDistance {
            start_height_um, ..
        }
        | TaskConfig::Injection {
            start_height_um, ..
        } => (start_height_um[0], start_height_um[1]),
    };
    twin.place_tip_above_ilm(rng.range(lo, hi));
}

/// The insertion controller of an injection task (`None` for a hold task).
pub fn make_insertion(
    cfg: &ExperimentConfig,
    tool_axis: (f64, f64),
) -> Result<Option<InsertionController>, ExperimentError> {
    match &cfg.task {
        TaskConfig::HoldDistance { .. } => Ok(None),
        TaskConfig::Injection {
            target_depth,
            vmax_mm_per_s,
            tolerance,
            retract_mm_per_s,
            ..
        } => Ok(Some(
            InsertionController::new(InsertionParams {
                target_depth: *target_depth,
                vmax_mm_per_s: *vmax_mm_per_s,
                tolerance: *tolerance,
                retract_mm_per_s: *retract_mm_per_s,
                axis: tool_axis,
            })
            .map_err(|e| ExperimentError::Config(e.to_string()))?,
        )),
    }
}

/// Moves the interventions of the last command into the run's log and the
/// observer's.
fn report_fired(
    trial: usize,
    fired: &mut Vec<Fired>,
    log: &mut Vec<Intervention>,
    observer: &mut dyn LoopObserver,
) -> Result<(), ExperimentError> {
    for f in fired.drain(..) {
        observer.event(&LoopEvent::Supervisor {
            trial,
            t_s: f.t_s,
            reason: f.reason.to_string(),
        })?;
        log.push(Intervention {
            trial,
            t_s: f.t_s,
            reason: f.reason,
        });
    }
    Ok(())
}
