//! Controllers: from a B5-scan measurement (and the robot's measured pose) to
//! a tip velocity. Pure algorithms: time arrives as an argument.

mod estimator;
mod insertion;
mod kalman;
mod paper;
mod planner;
mod predictive;
mod supervisor;

pub use estimator::{
    EstimateSnapshot, EstimatorParams, RetinaEstimator, ScanUpdate, KINEMATIC_MODELS, MODELS,
    SERIES_MODELS,
};
pub use insertion::{InsertionController, InsertionParams, InsertionState};
pub use kalman::{Kalman, ProcessModel, Update};
pub use paper::{PaperController, PaperParams};
pub use planner::{Planner, PlannerModel, PLAN_STEPS};
pub use predictive::{PredictiveController, PredictiveParams};
pub use supervisor::{Reason, ReasonSet, Supervisor, SupervisorParams};

use mocomp_core::{TipPosition, TipVelocity};
use mocomp_perception::ScanMeasurement;
use thiserror::Error;

/// Errors of the control crate.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ControlError {
    /// A parameter is out of range (the message names it).
    #[error("invalid controller parameter: {0}")]
    Param(String),
}

/// Where the task has put the needle tip when compensation starts. The
/// task knows it (hold above the retina, or compensate after an insertion);
/// one scan does not: a gap-filled ILM under the tip can put a tip 300 um
/// above the retina "inside" it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TipPlace {
    /// Above the ILM (holding a distance).
    AboveRetina,
    /// Inside the retina (after an insertion, while injecting).
    InRetina,
}

/// A motion-compensation controller, updated once per processed B5-scan.
pub trait Controller: Send {
    /// Short name for logs and metrics.
    fn name(&self) -> &'static str;
    /// Computes the Z velocity command after a scan has been processed at
    /// `now_s`. Must return zero velocity when it cannot decide (safe state).
    fn on_scan(
        &mut self,
        now_s: f64,
        m: &ScanMeasurement,
        robot: Option<TipPosition>,
    ) -> TipVelocity;
    /// Forgets all history (a new trial).
    fn reset(&mut self);
    /// Sees a processed scan while another controller (the insertion)
    /// drives, so that estimators stay warm. Default: ignore it.
    fn observe(&mut self, _now_s: f64, _m: &ScanMeasurement, _robot: Option<TipPosition>) {}
    /// One B-scan's retinal displacement sample (slot `b`, acquired at
    /// `t_s`), processed at `now_s` before the rest of its B5-scan, which
    /// still follows through [`Controller::on_scan`] or
    /// [`Controller::observe`] with all its samples. A controller that
    /// predicts the motion gets younger data; default: ignore it (the
    /// paper's rule compares whole scans).
    fn observe_bscan(&mut self, _now_s: f64, _b: usize, _t_s: f64, _dz_um: f64) {}
    /// Whether it uses [`Controller::observe_bscan`] (a pipeline streams
    /// B-scans only for a controller that does).
    fn uses_bscans(&self) -> bool {
        false
    }
    /// Called at the robot command rate between scans; `None` keeps the
    /// last command (the paper's controller only acts per scan).
    fn on_tick(&mut self, _now_s: f64, _robot: Option<TipPosition>) -> Option<TipVelocity> {
        None
    }
    /// Compensation (re)starts now: the current tip-to-retina distance
    /// becomes the reference. `m` is the scan that triggered the switch
    /// (already passed to [`Controller::observe`]); `place`: where the task
    /// has put the tip (above the retina to hold, inside it after an
    /// insertion). Default: forget history and take `m` as the first
    /// reference scan, as the paper's rule does.
    fn anchor(
        &mut self,
        now_s: f64,
        m: &ScanMeasurement,
        robot: Option<TipPosition>,
        place: TipPlace,
    ) {
        let _ = place;
        self.reset();
        let _ = self.on_scan(now_s, m, robot);
    }
    /// Predicted retinal velocity (um/s, downward positive) at the moment a
    /// command sent now takes effect, for feedforward during insertion.
    fn retina_velocity_um_per_s(&self, _now_s: f64) -> Option<f64> {
        None
    }
    /// Predicted retinal displacement (um, downward positive, relative to
    /// the registration template) at the moment a command sent now takes
    /// effect; for state topics and recordings.
    fn retina_prediction_um(&self, _now_s: f64) -> Option<f64> {
        None
    }
    /// Whether compensation may engage at `now_s` (asked at each scan after
    /// the warm-up); `turning_point`: the measured median ILM just reversed
    /// its direction. By default at such a turning point, as a surgeon
    /// engages at end-expiration (no catch-up transient).
    fn ready(&self, _now_s: f64, turning_point: bool) -> bool {
        turning_point
    }
    /// The command actually sent to the robot (after the supervisor), so
    /// that dead reckoning uses what the robot was told.
    fn sent(&mut self, _now_s: f64, _v: TipVelocity) {}
}

pub(crate) fn check(name: &str, v: f64, lo: f64, hi: f64) -> Result<(), ControlError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ControlError::Param(format!(
            "{name} must be in {lo}..={hi} (got {v})"
        )))
    }
}
