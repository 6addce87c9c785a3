//! The per-scan pipeline without the twin: perception (segmenter -> surfaces
//! -> measurement) and the command loop (task phases, controller, insertion,
//! supervisor). The twin runner, the ROS node and replay drive the same
//! code, so a recording replays to the same commands.
//!
//! The command loop is driven by four calls, which are also what a recording
//! logs: [`CommandLoop::try_engage`] (every step during the warm-up),
//! [`CommandLoop::on_scan`] (a processed scan reaches the controller),
//! [`CommandLoop::on_tick`] (the command rate between scans) and
//! [`CommandLoop::end_step`] (time-outs, aborts, the end of an injection).

use crate::config::{ControllerConfig, Engage, ExperimentConfig, TaskConfig};
use crate::ExperimentError;
use mocomp_control::{Controller, InsertionController, InsertionState, Reason, Supervisor};
use mocomp_core::{B5Scan, LabelMap, ScanGeometry, TipPosition, TipVelocity};
use mocomp_perception::{Corruption, ScanMeasurement, Segmenter, SurfaceAnalyzer, Surfaces};
use serde::{Deserialize, Serialize};

/// What the robot is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The OCT and pipeline run, the robot is still (before a hold).
    Warmup,
    /// Holding the distance (experiment 1).
    Hold,
    /// Inserting towards the target depth.
    Insert,
    /// Compensating while the pump injects.
    Inject,
    /// After the injection.
    Done,
}

impl Phase {
    /// Name used in CSV files and recordings.
    pub fn as_str(&self) -> &'static str {
        match self {
            Phase::Warmup => "warmup",
            Phase::Hold => "hold",
            Phase::Insert => "insert",
            Phase::Inject => "inject",
            Phase::Done => "done",
        }
    }
}

/// Segmentation and surface analysis of B5-scans, with buffers owned here
/// (nothing is allocated per scan).
pub struct Perception {
    segmenter: Box<dyn Segmenter>,
    labels: Vec<LabelMap>,
    surfaces: Surfaces,
    analyzer: SurfaceAnalyzer,
    /// The B5-scan measured B-scan by B-scan: its sequence number and the
    /// next B-scan due.
    stream: Option<(u64, usize)>,
    scratch: Vec<u8>,
}

impl Perception {
    /// Perception for scans of geometry `g`; `seed` seeds the RANSAC of the
    /// needle fit (a recording stores it so replay draws the same).
    pub fn new(segmenter: Box<dyn Segmenter>, g: &ScanGeometry, seed: u64) -> Self {
        Perception {
            segmenter,
            labels: (0..g.n_bscans)
                .map(|_| LabelMap::zeros(g.a_scans, g.rows))
                .collect(),
            surfaces: Surfaces::new(g.n_bscans, g.a_scans),
            analyzer: SurfaceAnalyzer::new(g, seed),
            stream: None,
            scratch: Vec::new(),
        }
    }

    /// Measures one B5-scan. `tamper` may alter the label maps before the
    /// surfaces are extracted (fault injection) and says whether it did.
    pub fn measure(
        &mut self,
        scan: &B5Scan,
        tamper: &mut dyn FnMut(&mut [LabelMap]) -> bool,
    ) -> Result<(ScanMeasurement, bool), ExperimentError> {
        self.stream = None;
        self.segmenter
            .segment(scan, &mut self.labels)
            .map_err(|e| ExperimentError::Runtime(e.to_string()))?;
        let tampered = tamper(&mut self.labels);
        self.surfaces.extract(&self.labels);
        let m =
            self.analyzer
                .analyze_timed(&self.surfaces, scan.seq, scan.t_mid_s(), &scan.t_bscan_s);
        Ok((m, tampered))
    }

    /// Whether B-scans can be measured one at a time as they are acquired
    /// ([`Perception::measure_bscan`]): the segmenter must say so.
    pub fn streams(&self) -> bool {
        self.segmenter.streams()
    }

    /// Segments and registers B-scan `b` of the B5-scan `scan` under way
    /// (`b` = 0, 1, .. in order; only `scan.bscans[b]` and
    /// `scan.t_bscan_s[b]` need to be there yet), with `corrupt` applied to
    /// its labels (fault injection). Returns its retinal sample
    /// `(t_s, dz_um)`. [`Perception::finish`] then measures the whole scan
    /// from the labels made here; the result equals [`Perception::measure`].
    pub fn measure_bscan(
        &mut self,
        scan: &B5Scan,
        b: usize,
        corrupt: Option<&Corruption>,
    ) -> Result<Option<(f64, f64)>, ExperimentError> {
        let expected = match self.stream {
            Some((seq, next)) if seq == scan.seq => next,
            _ => 0,
        };
        if b != expected || b >= self.labels.len() {
            return Err(ExperimentError::Runtime(format!(
                "B-scan {b} of scan {} out of order (expected B-scan {expected} of {})",
                scan.seq,
                self.labels.len()
            )));
        }
        let t_s = *scan.t_bscan_s.get(b).ok_or_else(|| {
            ExperimentError::Runtime(format!("scan {} has no time for B-scan {b}", scan.seq))
        })?;
        if b == 0 {
            self.analyzer.begin_scan();
        }
        let lab = &mut self.labels[b];
        self.segmenter
            .segment_bscan(scan, b, lab)
            .map_err(|e| ExperimentError::Runtime(e.to_string()))?;
        if let Some(c) = corrupt {
            c.apply(lab, &mut self.scratch);
        }
        self.surfaces.extract_bscan(b, lab);
        self.stream = Some((scan.seq, b + 1));
        Ok(self.analyzer.observe_bscan(&self.surfaces, b, t_s))
    }

    /// Measures the B5-scan whose B-scans all went through
    /// [`Perception::measure_bscan`].
    pub fn finish(&mut self, scan: &B5Scan) -> Result<ScanMeasurement, ExperimentError> {
        match self.stream.take() {
            Some((seq, next)) if seq == scan.seq && next == self.labels.len() => {}
            _ => {
                return Err(ExperimentError::Runtime(format!(
                    "scan {} finished before all its B-scans were measured",
                    scan.seq
                )))
            }
        }
        self.surfaces.extract(&self.labels);
        self.analyzer
            .finish_scan(&self.surfaces, scan.seq, scan.t_mid_s())
            .ok_or_else(|| ExperimentError::Runtime(format!("scan {} was not begun", scan.seq)))
    }
}

/// What a processed scan did to the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanStep {
    /// The command to send (already through the supervisor).
    pub command: TipVelocity,
    /// The insertion reached its target with this scan (the injection starts).
    pub inserted: bool,
}

/// What [`CommandLoop::end_step`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepEnd {
    /// The task ended now: the robot must be stopped (zero, not supervised).
    pub stop: bool,
    /// A supervisor retraction aborted the injection.
    pub aborted: bool,
}

/// A supervisor intervention, as the command loop logs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fired {
    pub t_s: f64,
    pub reason: &'static str,
}

/// Longest interval between two scans (acquisition mid-times, s) across
/// which a change of direction of the median ILM counts as a turning point
/// for engagement (the B5-scan period is ~0.11 s; p95 0.13 s in the twin).
const ENGAGE_MAX_GAP_S: f64 = 0.15;

/// The command side of the loop: task phases, controller, insertion,
/// supervisor. Pure: time and robot readings come in as arguments.
pub struct CommandLoop {
    phase: Phase,
    controller: Box<dyn Controller>,
    insertion: Option<InsertionController>,
    supervisor: Option<Supervisor>,
    prev_fired: u8,
    warmup_s: f64,
    engage: Engage,
    /// The longest wait for a turning point after the warm-up and the grace
    /// after it (`ENGAGE_MAX_S`, `ENGAGE_GRACE_S`).
    engage_max_s: f64,
    engage_grace_s: f64,
    engage_prev_ilm: Option<f64>,
    /// Acquisition mid-time of the scan behind `engage_prev_ilm`.
    engage_prev_t_s: f64,
    engage_last_delta: f64,
    engage_now: bool,
    timeout_s: f64,
    inject_len_s: f64,
    t_inject_start: f64,
    insertion_ff: bool,
    tick_period_s: Option<f64>,
    next_tick_s: f64,
    requested: TipVelocity,
    insertion_cmd: TipVelocity,
    last_scan: Option<ScanMeasurement>,
}

/// The insertion command plus, if enabled, the predicted retinal velocity.
fn with_feedforward(v: TipVelocity, enabled: bool, c: &dyn Controller, t: f64) -> TipVelocity {
    match c.retina_velocity_um_per_s(t).filter(|_| enabled) {
        Some(ff) if ff.is_finite() => TipVelocity {
            vx_mm_per_s: v.vx_mm_per_s,
            vz_mm_per_s: v.vz_mm_per_s + ff / 1000.0,
        },
        _ => v,
    }
}

/// Longest wait for a turning point after the warm-up; after it the
/// controller may engage without one (where it judges the motion slow) ...
const ENGAGE_MAX_S: f64 = 6.0;
/// ... and after this much longer compensation engages anyway. Until
/// session 18 it engaged at `ENGAGE_MAX_S` whatever the retina did: 6 of
/// 20 physio-seated seeds timed out, and seed 6 engaged at the start of a
/// systolic stroke (max error 54 um within 0.15 s, the still robot
/// accelerating at its limit).
const ENGAGE_GRACE_S: f64 = 2.0;

/// The warm-up and engagement rule of `cfg`'s task.
fn warmup_of(cfg: &ExperimentConfig) -> (f64, Engage) {
    match &cfg.task {
        TaskConfig::HoldDistance {
            warmup_s, engage, ..
        } => (*warmup_s, *engage),
        TaskConfig::Injection { .. } => (0.0, Engage::Immediately),
    }
}

/// The wait for a turning point after the warm-up and the grace after it,
/// s (both 0 where compensation engages as the warm-up ends).
fn engage_waits_s(warmup_s: f64, engage: Engage) -> (f64, f64) {
    if warmup_s > 0.0 && engage == Engage::AtTurningPoint {
        (ENGAGE_MAX_S, ENGAGE_GRACE_S)
    } else {
        (0.0, 0.0)
    }
}

/// Longest time before compensation engages (warm-up plus the longest
/// wait for a turning point and the grace): a trial lasts at most this
/// plus its length.
pub fn max_warmup_s(cfg: &ExperimentConfig) -> f64 {
    let (warmup_s, engage) = warmup_of(cfg);
    let (wait_s, grace_s) = engage_waits_s(warmup_s, engage);
    warmup_s + wait_s + grace_s
}

impl CommandLoop {
    /// The loop of `cfg`'s task around `controller`; `insertion` is required
    /// for an injection task.
    pub fn new(
        cfg: &ExperimentConfig,
        controller: Box<dyn Controller>,
        insertion: Option<InsertionController>,
    ) -> Result<Self, ExperimentError> {
        let (warmup_s, engage) = warmup_of(cfg);
        let (engage_max_s, engage_grace_s) = engage_waits_s(warmup_s, engage);
        let (timeout_s, inject_len_s) = match &cfg.task {
            TaskConfig::Injection {
                insertion_timeout_s,
                volume_ml,
                rate_ml_per_min,
                ..
            } => (*insertion_timeout_s, 60.0 * volume_ml / rate_ml_per_min),
            TaskConfig::HoldDistance { .. } => (f64::INFINITY, 0.0),
        };
        let is_injection = matches!(cfg.task, TaskConfig::Injection { .. });
        if is_injection != insertion.is_some() {
            return Err(ExperimentError::Config(
                "an injection task needs an insertion controller (and a hold task none)".into(),
            ));
        }
        let is_paper = matches!(cfg.controller, ControllerConfig::Paper { .. });
        let supervised = cfg.supervisor.enabled && (!is_paper || cfg.supervisor.supervise_paper);
        let supervisor = if supervised {
            Some(
                Supervisor::new(cfg.supervisor.rules, 0.0)
                    .map_err(|e| ExperimentError::Config(e.to_string()))?,
            )
        } else {
            None
        };
        // Commands between scans: the predictive controller's rate; a
        // supervised paper controller is re-checked at 100 Hz.
        let (tick_period_s, insertion_ff) = match &cfg.controller {
            ControllerConfig::Predictive(p) => (Some(p.command_period_s), p.insertion_feedforward),
            ControllerConfig::Paper { .. } => (supervised.then_some(0.01), false),
        };
        let phase = if is_injection {
            Phase::Insert
        } else if warmup_s > 0.0 {
            Phase::Warmup
        } else {
            Phase::Hold
        };
        Ok(CommandLoop {
            phase,
            controller,
            insertion,
            supervisor,
            prev_fired: 0,
            warmup_s,
            engage,
            engage_max_s,
            engage_grace_s,
            engage_prev_ilm: None,
            engage_prev_t_s: f64::NEG_INFINITY,
            engage_last_delta: 0.0,
            engage_now: false,
            timeout_s,
            inject_len_s,
            t_inject_start: f64::NAN,
            insertion_ff,
            tick_period_s,
            next_tick_s: 0.0,
            requested: TipVelocity::ZERO,
            insertion_cmd: TipVelocity::ZERO,
            last_scan: None,
        })
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }
    /// Longest warm-up including the wait for a turning point (s).
    pub fn max_warmup_s(&self) -> f64 {
        self.warmup_s + self.engage_max_s + self.engage_grace_s
    }
    /// When the injection started (NaN before).
    pub fn inject_start_s(&self) -> f64 {
        self.t_inject_start
    }
    pub fn inject_len_s(&self) -> f64 {
        self.inject_len_s
    }
    pub fn controller(&self) -> &dyn Controller {
        self.controller.as_ref()
    }
    /// The supervisor, if this loop is supervised.
    pub fn supervisor(&self) -> Option<&Supervisor> {
        self.supervisor.as_ref()
    }
    /// Rules active at the last command (bit mask of [`Reason`]).
    pub fn fired(&self) -> u8 {
        self.prev_fired
    }

    /// Whether compensation engages now (warm-up over and, if asked, the
    /// retina at a turning point). `robot` is read only if it does.
    pub fn engage_due(&self, t: f64) -> bool {
        let due = match self.engage {
            Engage::Immediately => true,
            Engage::AtTurningPoint => self.engage_now || t >= self.max_warmup_s(),
        };
        self.phase == Phase::Warmup && t >= self.warmup_s && due
    }

    /// Engages compensation at `t` (call when [`Self::engage_due`]).
    pub fn engage(&mut self, t: f64, robot: Option<TipPosition>) {
        self.phase = Phase::Hold;
        if let Some(m) = self.last_scan {
            self.controller.anchor(t, &m, robot);
        }
    }

    /// The supervisor (if any) filters `requested`; new interventions go to
    /// `log`. The controller learns what was sent.
    fn supervise(
        &mut self,
        t: f64,
        requested: TipVelocity,
        robot: Option<TipPosition>,
        log: &mut dyn FnMut(Fired),
    ) -> TipVelocity {
        let v = match self.supervisor.as_mut() {
            Some(s) => {
                let (v, fired) = s.filter(t, requested, robot);
                for r in Supervisor::reasons(fired & !self.prev_fired) {
                    log(Fired {
                        t_s: t,
                        reason: r.name(),
                    });
                }
                self.prev_fired = fired;
                v
            }
            None if requested.is_finite() => requested,
            None => TipVelocity::ZERO,
        };
        self.controller.sent(t, v);
        v
    }

    /// A processed scan reaches the controller at `t`.
    pub fn on_scan(
        &mut self,
        t: f64,
        m: &ScanMeasurement,
        robot: Option<TipPosition>,
        log: &mut dyn FnMut(Fired),
    ) -> Result<ScanStep, ExperimentError> {
        let mut inserted = false;
        // The supervisor judges the scan first: a scan it finds bad (too
        // little ILM, an implausible jump) must not end the insertion. A
        // wrongly segmented scan can put the tip's relative depth at the
        // target while the tip is still above the ILM (faults campaign, seed
        // 2 trial 5, streamed: the median ILM jumped 175 um, the depth read
        // 0.39 at -0.1, and the pump started in the vitreous).
        let good = match self.supervisor.as_mut() {
            Some(s) => s.on_scan(t, m, robot),
            None => true,
        };
        self.requested = match self.phase {
            Phase::Warmup => {
                self.controller.observe(t, m, robot);
                // A turning point seen across an acquisition gap is already
                // long past: the retina moves again, and engaging then
                // starts every controller with a catch-up transient.
                if m.t_mid_s - self.engage_prev_t_s > ENGAGE_MAX_GAP_S {
                    self.engage_last_delta = 0.0;
                }
                let mut turning = false;
                if let (Some(z), Some(z0)) = (m.ilm_median_um, self.engage_prev_ilm) {
                    let d = z - z0;
                    if d != 0.0 {
                        turning = d * self.engage_last_delta < 0.0;
                        self.engage_last_delta = d;
                    }
                }
                // The controller decides, told whether the measured median
                // ILM just reversed (a controller that predicts the motion
                // can tell a slow moment itself). Past the longest wait
                // every scan counts as one (`ENGAGE_GRACE_S`).
                let overdue = t >= self.warmup_s + self.engage_max_s;
                if t >= self.warmup_s && self.controller.ready(t, turning || overdue) {
                    self.engage_now = true;
                }
                if m.ilm_median_um.is_some() {
                    self.engage_prev_ilm = m.ilm_median_um;
                    self.engage_prev_t_s = m.t_mid_s;
                }
                TipVelocity::ZERO
            }
            Phase::Hold | Phase::Inject => self.controller.on_scan(t, m, robot),
            Phase::Insert => {
                self.controller.observe(t, m, robot);
                let ins = self.insertion.as_mut().ok_or_else(|| {
                    ExperimentError::Runtime("insert phase without insertion controller".into())
                })?;
                // On a bad scan the insertion coasts on its last command
                // (the supervisor holds after `coast_scans` of them).
                if good {
                    self.insertion_cmd = ins.on_scan(m);
                }
                if ins.state() == InsertionState::Reached {
                    self.phase = Phase::Inject;
                    inserted = true;
                    self.t_inject_start = t;
                    self.controller.anchor(t, m, robot);
                    self.controller
                        .on_tick(t, robot)
                        .unwrap_or(TipVelocity::ZERO)
                } else {
                    with_feedforward(
                        self.insertion_cmd,
                        self.insertion_ff,
                        self.controller.as_ref(),
                        t,
                    )
                }
            }
            Phase::Done => TipVelocity::ZERO,
        };
        self.last_scan = Some(*m);
        let command = self.supervise(t, self.requested, robot, log);
        Ok(ScanStep { command, inserted })
    }

    /// One B-scan's retinal sample (slot `b`, acquired at `t_s`) reaches
    /// the controller at `t`, ahead of its B5-scan (a streaming pipeline).
    /// It changes no command by itself: the controller folds it into its
    /// estimate, and the next tick or scan acts on it.
    pub fn on_bscan(&mut self, t: f64, b: usize, t_s: f64, dz_um: f64) {
        if self.phase != Phase::Done {
            self.controller.observe_bscan(t, b, t_s, dz_um);
        }
    }

    /// Whether a between-scan command is due at `t` (advances the schedule).
    pub fn tick_due(&mut self, t: f64) -> bool {
        match self.tick_period_s {
            Some(tp) if t + 1e-9 >= self.next_tick_s => {
                while self.next_tick_s <= t + 1e-9 {
                    self.next_tick_s += tp;
                }
                true
            }
            _ => false,
        }
    }

    /// The between-scan command at `t` (call when [`Self::tick_due`]);
    /// `None` once the task is done (nothing is sent).
    pub fn on_tick(
        &mut self,
        t: f64,
        robot: Option<TipPosition>,
        log: &mut dyn FnMut(Fired),
    ) -> Option<TipVelocity> {
        self.requested = match self.phase {
            Phase::Hold | Phase::Inject => {
                self.controller.on_tick(t, robot).unwrap_or(self.requested)
            }
            Phase::Insert => with_feedforward(
                self.insertion_cmd,
                self.insertion_ff,
                self.controller.as_ref(),
                t,
            ),
            Phase::Warmup | Phase::Done => TipVelocity::ZERO,
        };
        if self.phase == Phase::Done {
            None
        } else {
            Some(self.supervise(t, self.requested, robot, log))
        }
    }

    /// End of a time step, before the caller's bookkeeping of the injection:
    /// the insertion time-out and a supervisor abort.
    pub fn end_step(&mut self, t: f64) -> StepEnd {
        let mut e = StepEnd::default();
        if self.phase == Phase::Insert && t > self.timeout_s {
            self.phase = Phase::Done;
            e.stop = true;
        }
        // A supervisor retraction stops the pump: the injection is aborted.
        if self.phase == Phase::Inject && self.prev_fired & Reason::Retract.bit_mask() != 0 {
            e.aborted = true;
            self.phase = Phase::Done;
        }
        e
    }

    /// After the caller's bookkeeping: the injection ends when the pump has
    /// delivered the volume. Returns whether the robot must be stopped.
    pub fn end_injection(&mut self, t: f64) -> bool {
        if self.phase == Phase::Inject && t >= self.t_inject_start + self.inject_len_s {
            self.phase = Phase::Done;
            true
        } else {
            false
        }
    }
}

impl CommandLoop {
    /// Whether this is an injection task.
    pub fn is_injection(&self) -> bool {
        self.insertion.is_some()
    }
}

/// The start of a trial: what replay needs to rebuild its loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrialStart {
    pub trial: usize,
    /// The trial's seed (perception's RANSAC, the paper controller's speed).
    pub seed: u64,
    /// Unit tool axis (x, z) in the image plane (the insertion direction).
    pub tool_axis: [f64; 2],
}

/// What the command loop was told and what it answered, in order. A
/// recording logs these; replay issues the same calls and compares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum LoopEvent {
    /// Compensation engaged after the warm-up.
    Engage {
        trial: usize,
        t_s: f64,
        robot: Option<TipPosition>,
    },
    /// A processed scan reached the controller.
    Scan {
        trial: usize,
        t_s: f64,
        seq: u64,
        robot: Option<TipPosition>,
        /// The fault injector altered this scan's labels (replay reuses the
        /// recorded measurement instead of re-segmenting).
        tampered: bool,
        measurement: Box<ScanMeasurement>,
        command: TipVelocity,
        /// The controller's predicted retinal displacement (um, downward).
        predicted_um: Option<f64>,
    },
    /// One B-scan's retinal sample reached the controller ahead of its
    /// B5-scan (a streaming pipeline, `pipeline.stream_bscans`).
    Bscan {
        trial: usize,
        t_s: f64,
        /// The B5-scan it belongs to, its slot, and the sample.
        seq: u64,
        b: usize,
        sample_t_s: f64,
        dz_um: f64,
    },
    /// A between-scan command (`None`: the task was over, nothing sent).
    Tick {
        trial: usize,
        t_s: f64,
        robot: Option<TipPosition>,
        command: Option<TipVelocity>,
        predicted_um: Option<f64>,
    },
    /// The insertion timed out (`stop`) or the supervisor aborted.
    EndStep {
        trial: usize,
        t_s: f64,
        stop: bool,
        aborted: bool,
    },
    /// The pump finished: the injection is over.
    EndInjection { trial: usize, t_s: f64 },
    /// A supervisor rule became active.
    Supervisor {
        trial: usize,
        t_s: f64,
        reason: String,
    },
}

impl LoopEvent {
    pub fn t_s(&self) -> f64 {
        match self {
            LoopEvent::Engage { t_s, .. }
            | LoopEvent::Scan { t_s, .. }
            | LoopEvent::Bscan { t_s, .. }
            | LoopEvent::Tick { t_s, .. }
            | LoopEvent::EndStep { t_s, .. }
            | LoopEvent::EndInjection { t_s, .. }
            | LoopEvent::Supervisor { t_s, .. } => *t_s,
        }
    }
    /// The command this event sent, if any.
    pub fn command(&self) -> Option<TipVelocity> {
        match self {
            LoopEvent::Scan { command, .. } => Some(*command),
            LoopEvent::Tick { command, .. } => *command,
            _ => None,
        }
    }
}

/// Watches a run as it happens (a recorder). Errors stop the run: a
/// recording is never truncated silently.
pub trait LoopObserver {
    /// Whether this observer wants events at all (lets the runner skip
    /// building them: no allocation or prediction per scan for nothing).
    fn active(&self) -> bool {
        true
    }
    fn trial_start(&mut self, _t: &TrialStart) -> Result<(), ExperimentError> {
        Ok(())
    }
    /// A B5-scan entered the pipeline.
    fn scan(&mut self, _trial: usize, _scan: &B5Scan) -> Result<(), ExperimentError> {
        Ok(())
    }
    fn event(&mut self, _e: &LoopEvent) -> Result<(), ExperimentError> {
        Ok(())
    }
    /// A ground-truth sample of the twin (absent on real hardware).
    fn sample(&mut self, _s: &crate::runner::Sample) -> Result<(), ExperimentError> {
        Ok(())
    }
}

/// Observes nothing.
pub struct NoObserver;
impl LoopObserver for NoObserver {
    fn active(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_control::{PaperController, PaperParams};

    fn scan(t_mid_s: f64, ilm_um: f64) -> ScanMeasurement {
        ScanMeasurement {
            ilm_median_um: Some(ilm_um),
            ilm_points: 1000,
            ilm_coverage: 0.8,
            rpe_coverage: 0.8,
            ..ScanMeasurement::empty(0, t_mid_s)
        }
    }

    fn hold_loop() -> CommandLoop {
        let cfg = crate::presets::preset("paper-fig4a").unwrap();
        let c = PaperController::new(PaperParams {
            speed_um_per_s: 80.0,
            threshold_um: 1.0,
        })
        .unwrap();
        CommandLoop::new(&cfg, Box::new(c), None).unwrap()
    }

    /// The median ILM turns (deeper, then shallower) between two regular
    /// scans: compensation engages. The same turn seen across a 0.3 s
    /// acquisition gap is long past: it does not, and the next regular
    /// turn does.
    #[test]
    fn engages_at_a_turning_point_but_not_one_seen_across_a_gap() {
        let mut none = |_: Fired| {};
        let mut lp = hold_loop();
        for (t, z) in [(1.2, 800.0), (1.31, 803.3), (1.42, 800.0)] {
            lp.on_scan(t, &scan(t - 0.06, z), None, &mut none).unwrap();
        }
        assert!(lp.engage_due(1.43), "a regular turning point");

        let mut lp = hold_loop();
        for (t, z) in [(1.2, 800.0), (1.31, 803.3), (1.61, 800.0)] {
            lp.on_scan(t, &scan(t - 0.06, z), None, &mut none).unwrap();
        }
        assert!(!lp.engage_due(1.62), "a turning point across a gap");
        for (t, z) in [(1.72, 796.7), (1.83, 800.0)] {
            lp.on_scan(t, &scan(t - 0.06, z), None, &mut none).unwrap();
        }
        assert!(lp.engage_due(1.84), "the next regular turning point");
    }

    /// A controller that finds the motion slow only from `slow_from_s` on
    /// (and then, as every controller, only at a turning point).
    struct SlowFrom {
        slow_from_s: f64,
    }
    impl Controller for SlowFrom {
        fn name(&self) -> &'static str {
            "slow-from"
        }
        fn on_scan(&mut self, _: f64, _: &ScanMeasurement, _: Option<TipPosition>) -> TipVelocity {
            TipVelocity::ZERO
        }
        fn reset(&mut self) {}
        fn ready(&self, now_s: f64, turning_point: bool) -> bool {
            turning_point && now_s >= self.slow_from_s
        }
    }

    /// The retina never turns (a steady descent): compensation does not
    /// engage at the end of the longest wait for a turning point whatever
    /// the retina does. From then on every scan counts as a turning point,
    /// so a controller that judges the motion slow engages at the first
    /// such scan; one that never does engages at the end of the grace.
    #[test]
    fn past_the_longest_wait_the_controller_picks_a_slow_moment() {
        let mut none = |_: Fired| {};
        let cfg = crate::presets::preset("paper-fig4a").unwrap();
        let (warmup_s, _) = warmup_of(&cfg);
        let overdue_s = warmup_s + ENGAGE_MAX_S;
        for (slow_from_s, engaged_s) in [
            (0.0, overdue_s),
            (overdue_s + 1.0, overdue_s + 1.0),
            (f64::INFINITY, overdue_s + ENGAGE_GRACE_S),
        ] {
            let c = SlowFrom { slow_from_s };
            let mut lp = CommandLoop::new(&cfg, Box::new(c), None).unwrap();
            assert_eq!(lp.max_warmup_s(), overdue_s + ENGAGE_GRACE_S);
            let mut at = None;
            for k in 1..200 {
                let t = 0.1 * k as f64;
                lp.on_scan(t, &scan(t - 0.05, 800.0 + t), None, &mut none)
                    .unwrap();
                // The loop asks at every command tick; scans come every 0.1 s.
                if lp.engage_due(t + 0.005) {
                    at = Some(t);
                    break;
                }
            }
            let at = at.expect("engages");
            // At the first scan from then on (scans every 0.1 s).
            assert!(
                at >= engaged_s - 0.006 && at < engaged_s + 0.1,
                "slow from {slow_from_s}: engaged at {at:.2} s, expected {engaged_s:.2}"
            );
        }
    }

    /// A wrongly segmented scan (the median ILM 180 um off in 0.1 s) that
    /// reads the tip at the target depth does not end a supervised
    /// insertion; the next good scan at that depth does. Unsupervised (the
    /// paper's loop, as published) the wrong scan ends it.
    #[test]
    fn a_bad_scan_does_not_end_a_supervised_insertion() {
        let mut none = |_: Fired| {};
        let at = |t: f64, ilm_um: f64, depth: f64| ScanMeasurement {
            relative_depth: Some(depth),
            ..scan(t, ilm_um)
        };
        for predictive in [true, false] {
            let mut cfg = crate::presets::preset("paper-injection").unwrap();
            if predictive {
                cfg.controller = crate::ControllerConfig::Predictive(Box::default());
            }
            let c = crate::runner::trial_controller(&cfg, 1).unwrap();
            let ins = crate::runner::make_insertion(&cfg, (0.0, 1.0)).unwrap();
            let mut lp = CommandLoop::new(&cfg, c, ins).unwrap();
            assert_eq!(lp.supervisor().is_some(), predictive);
            for (k, d) in [-0.3, -0.2, -0.1].into_iter().enumerate() {
                let t = 0.1 * (k + 1) as f64;
                lp.on_scan(t, &at(t - 0.05, 800.0, d), None, &mut none)
                    .unwrap();
            }
            assert_eq!(lp.phase(), Phase::Insert);
            let step = lp
                .on_scan(0.4, &at(0.35, 620.0, 0.4), None, &mut none)
                .unwrap();
            if predictive {
                assert!(!step.inserted);
                assert_eq!(lp.phase(), Phase::Insert, "a bad scan ended the insertion");
                let step = lp
                    .on_scan(0.5, &at(0.45, 801.0, 0.4), None, &mut none)
                    .unwrap();
                assert!(step.inserted);
            } else {
                assert!(step.inserted, "unsupervised, every scan counts");
            }
            assert_eq!(lp.phase(), Phase::Inject);
        }
    }
}
