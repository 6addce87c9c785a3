//! Retinal motion estimator: a bank of Kalman filters on the per-B-scan
//! retinal displacement samples of the tracker
//! (`mocomp_perception::RetinaTracker`), fused at their real, irregular
//! acquisition times (docs/control.md, section 2).
//!
//! Every model shares a constant offset per B-scan (B-scan 0 is the
//! reference): each B-scan's template was zeroed at its own instant of the
//! first scan and its slice of the retina sits at its own depth, so the five
//! series differ by constants the filter learns. The motion part differs:
//! white-jerk kinematics (any smooth motion, locally), single oscillators
//! (a stage sinusoid is predicted exactly however far ahead), harmonic
//! series on a grid of heartbeat periods (breathing offset + three
//! harmonics), and one phase-tracking pulse model (an extended Kalman
//! filter whose phase and rate follow beat-to-beat heart-rate changes).
//! The model with the best record of predicting `score_horizon_s` ahead
//! predicts; long extrapolation is bounded by the controller (coast only
//! while the predicted SD stays small) and the supervisor.
//!
//! Outliers: a sample whose innovation exceeds `gate_sigmas` SDs (and
//! `gate_floor_um`) is rejected, so a wrongly segmented scan does not steer
//! the robot; a later sample of the same scan off the same way is that
//! scan's outlier too (see `bank.rs`). After `reacquire_after` consecutive
//! scans with every sample rejected the filter re-initialises on the new
//! data (the motion really changed).
//!
//! Files: `params.rs` (parameters), `model/` (the three model families),
//! `bank.rs` (fusion, gating, scoring, model choice), `pulse.rs` (seeding
//! and per-beat noise of the pulse model), `predict.rs` (predictions,
//! confidence, surprise).

mod bank;
mod model;
mod params;
mod predict;
mod pulse;
#[cfg(test)]
mod tests;

pub use params::EstimatorParams;

use crate::kalman::Kalman;
use crate::ControlError;
use mocomp_perception::{RetinaObservation, MAX_BSCANS};
use model::Model;

/// Motion states (the rest are the per-B-scan offsets).
const CORE: usize = 9;
const N: usize = CORE + MAX_BSCANS - 1;
/// Kinematic / single-oscillator models in the bank.
pub const KINEMATIC_MODELS: usize = 12;
/// Harmonic-series (heartbeat) models in the bank.
pub const SERIES_MODELS: usize = 32;
/// Index of the phase-tracking pulse model (the last in the bank).
const PULSE: usize = KINEMATIC_MODELS + SERIES_MODELS;
/// Models in the bank: kinematic, harmonic-series, and one pulse tracker.
pub const MODELS: usize = KINEMATIC_MODELS + SERIES_MODELS + 1;

/// The model in use and its mean state at one moment
/// ([`RetinaEstimator::snapshot`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateSnapshot {
    best: usize,
    x: [f64; N],
    t_s: f64,
}

/// What one scan did to the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScanUpdate {
    pub accepted: u32,
    pub rejected: u32,
    /// The filter was (re-)initialised by this scan.
    pub initialised: bool,
}

impl ScanUpdate {
    /// Counts one sample as accepted or rejected.
    fn count(&mut self, accepted: bool) {
        if accepted {
            self.accepted += 1;
        } else {
            self.rejected += 1;
        }
    }
}

/// The last whole scan and the state of the model in use before it, for
/// [`RetinaEstimator::surprise_at`].
#[derive(Debug, Clone, Copy)]
struct LastScan {
    /// The model in use and its mean state (at the time the filter had)
    /// before the scan.
    from: EstimateSnapshot,
    obs: RetinaObservation,
}

/// A sample fused ahead of its scan ([`RetinaEstimator::fuse_early`]).
#[derive(Debug, Clone, Copy)]
struct EarlySample {
    t_s: f64,
    accepted: bool,
}

/// The bank as the last whole scan left it, kept at the first early
/// sample of the next scan so that the scan still scores the models on
/// the prediction they made before it.
#[derive(Debug, Clone, Copy)]
struct BankBefore {
    /// Mean state of each model.
    x: [[f64; N]; MODELS],
    /// The filter's time.
    t_s: f64,
    /// The model in use.
    best: usize,
}

/// The retinal motion estimator (see the module docs): a bank of
/// [`MODELS`] filters of three families; the one with the best recent
/// prediction record predicts.
pub struct RetinaEstimator {
    p: EstimatorParams,
    models: [Model; MODELS],
    kf: Option<[Kalman<N>; MODELS]>,
    /// Exponentially forgotten squared prediction error per model.
    score: [f64; MODELS],
    /// The time, `score_horizon_s` after the last scan's newest sample,
    /// at which the next scan scores the models.
    score_at_s: Option<f64>,
    best: usize,
    t_s: f64,
    rejected_scans: u32,
    /// Whether the pulse model has been seeded (it is not scored, updated
    /// or chosen before).
    pulse_active: bool,
    /// Scans since the bank was (re-)initialised, and since the pulse
    /// model was seeded.
    scans: u32,
    pulse_age: u32,
    /// Scans since the model in use last changed.
    best_for: u32,
    /// Scans that scored the bank since the last (re-)initialisation.
    scored: u32,
    /// Scans folded in since construction (never reset).
    updates: u64,
    /// The last scan, if all its samples were accepted. Kept, not
    /// evaluated: the surprise is asked for once per anchoring, not per
    /// scan.
    before_last: Option<LastScan>,
    /// Samples of the scan now being acquired that were fused ahead of it,
    /// per B-scan slot.
    early: [Option<EarlySample>; MAX_BSCANS],
    /// The bank before the scan now being acquired, once one of its
    /// samples came early.
    early_from: Option<BankBefore>,
    /// An early sample left a filter non-finite: re-initialise at the scan.
    early_pending_init: bool,
    /// The innovation (for the model in use, um) of the last sample of the
    /// scan being fused that was rejected as an outlier, if any: later
    /// samples of that scan off the same way are the same wrong
    /// segmentation (see [`RetinaEstimator::fuse`]).
    scan_outlier_um: Option<f64>,
    /// Time of the newest sample as the last whole scan left it.
    t_scan_s: f64,
}

impl RetinaEstimator {
    /// An estimator; rejects bad parameters.
    pub fn new(p: EstimatorParams) -> Result<Self, ControlError> {
        p.validate()?;
        Ok(Self {
            p,
            models: std::array::from_fn(|i| {
                if i < KINEMATIC_MODELS {
                    Model::kinematic(&p, i)
                } else if i < PULSE {
                    Model::series(&p, i - KINEMATIC_MODELS)
                } else {
                    Model::pulse(&p)
                }
            }),
            kf: None,
            score: Self::fresh_scores(),
            score_at_s: None,
            best: 0,
            t_s: f64::NAN,
            rejected_scans: 0,
            pulse_active: false,
            scans: 0,
            pulse_age: 0,
            best_for: 0,
            scored: 0,
            updates: 0,
            before_last: None,
            early: [None; MAX_BSCANS],
            early_from: None,
            early_pending_init: false,
            scan_outlier_um: None,
            t_scan_s: f64::NAN,
        })
    }

    /// Scores of a fresh bank: the unseeded pulse model cannot be chosen.
    fn fresh_scores() -> [f64; MODELS] {
        let mut s = [0.0; MODELS];
        s[PULSE] = f64::INFINITY;
        s
    }

    /// Forgets everything.
    pub fn reset(&mut self) {
        self.kf = None;
        self.score_at_s = None;
        self.score = Self::fresh_scores();
        self.best = 0;
        self.best_for = 0;
        self.t_s = f64::NAN;
        self.rejected_scans = 0;
        self.pulse_active = false;
        self.scans = 0;
        self.pulse_age = 0;
        self.scored = 0;
        self.before_last = None;
        self.clear_early();
        self.t_scan_s = f64::NAN;
    }

    fn clear_early(&mut self) {
        self.early = [None; MAX_BSCANS];
        self.early_from = None;
        self.early_pending_init = false;
        self.scan_outlier_um = None;
    }

    /// Whether the filter has been initialised.
    pub fn is_ready(&self) -> bool {
        self.kf.is_some()
    }

    /// Whether the bank has scored enough scans since its last
    /// (re-)initialisation for its choice of model to mean something
    /// (`lock_scans`; a heartbeat model needs a few beats).
    /// Locked early if a periodic model (oscillator, series, pulse) is in
    /// use and has predicted the last scans within `lock_rms_um` (a stage
    /// sinusoid locks in ~1-2 s). A kinematic model does not lock early: it
    /// predicts the next 0.15 s of a smooth motion well but has no memory
    /// to coast through an acquisition gap with.
    pub fn is_locked(&self) -> bool {
        if self.kf.is_none() {
            return false;
        }
        if self.scans >= self.p.lock_scans {
            return true;
        }
        let n = self.scored as i32;
        let periodic = self.best >= KINEMATIC_MODELS || self.p.period_s[self.best] > 0.0;
        if n < 16 || !periodic {
            return false;
        }
        let lambda = self.p.score_forgetting;
        let norm = (1.0 - lambda) / (1.0 - lambda.powi(n));
        (self.score[self.best] * norm).sqrt() <= self.p.lock_rms_um
    }

    /// Time of the latest sample used (fused early or with its scan).
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// Time of the newest sample of the last whole scan
    /// ([`RetinaEstimator::update`]); samples fused early do not move it.
    pub fn scan_time_s(&self) -> f64 {
        self.t_scan_s
    }

    /// The models' current likelihood scores (lower is better): kinematic
    /// models first, then the harmonic-series ones.
    pub fn scores(&self) -> &[f64; MODELS] {
        &self.score
    }

    /// Index of the model in use (0 = smoothest).
    pub fn model_in_use(&self) -> usize {
        self.best
    }

    /// Scans since the model in use last changed (0: it changed on the
    /// last scan).
    pub fn model_in_use_for(&self) -> u32 {
        self.best_for
    }

    /// Scans folded in so far (a change means a new scan).
    pub fn updates(&self) -> u64 {
        self.updates
    }
}
