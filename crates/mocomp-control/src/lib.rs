//! Controllers: from a B5-scan measurement (and the robot's measured pose) to
//! a tip velocity. Pure algorithms: time arrives as an argument.

mod insertion;
mod paper;

pub use insertion::{InsertionController, InsertionParams, InsertionState};
pub use paper::{PaperController, PaperParams};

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
