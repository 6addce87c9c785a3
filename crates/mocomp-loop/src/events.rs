//! What the loop was told and what it answered: the events a recording
//! logs and replay re-issues, the observer that watches them, and the
//! twin's ground-truth samples that ride along.

use crate::LoopError;
use mocomp_core::{B5Scan, TipPosition, TipVelocity};
use mocomp_perception::ScanMeasurement;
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

/// A supervisor intervention, as the command loop logs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fired {
    pub t_s: f64,
    pub reason: &'static str,
}

/// One row of the time series: the twin's ground truth (absent on real
/// hardware).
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
    fn trial_start(&mut self, _t: &TrialStart) -> Result<(), LoopError> {
        Ok(())
    }
    /// A B5-scan entered the pipeline.
    fn scan(&mut self, _trial: usize, _scan: &B5Scan) -> Result<(), LoopError> {
        Ok(())
    }
    fn event(&mut self, _e: &LoopEvent) -> Result<(), LoopError> {
        Ok(())
    }
    /// A ground-truth sample of the twin (absent on real hardware).
    fn sample(&mut self, _s: &Sample) -> Result<(), LoopError> {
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
