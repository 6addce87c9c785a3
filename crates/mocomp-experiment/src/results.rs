//! What a run produced: the time series, the processed scans, the
//! injection outcomes, the supervisor's interventions and the metrics.

use crate::metrics::Metrics;
use mocomp_core::TipVelocity;
use mocomp_loop::{Phase, Sample};
use mocomp_perception::ScanMeasurement;
use std::collections::BTreeMap;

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

impl TrialOutcome {
    /// Nothing happened yet.
    pub fn new(trial: usize) -> Self {
        TrialOutcome {
            trial,
            inserted: false,
            insertion_time_s: f64::NAN,
            success: false,
            vitreous: false,
            rpe_violation: false,
            min_relative_depth: f64::INFINITY,
            max_relative_depth: f64::NEG_INFINITY,
            aborted: false,
        }
    }
}
