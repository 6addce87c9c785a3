//! The prior work's insertion controller (arXiv 2411.06557, as coded:
//! `../shared/reference/authors-setup.md`): advance along the needle axis
//! with v = clip(vmax (1 - d / d_target), 0, vmax) on the tip's relative
//! depth d (0 ILM, 1 RPE), stop within 10% of the target, retract at a fixed
//! speed on overshoot.

use crate::{check, ControlError};
use mocomp_core::TipVelocity;
use mocomp_perception::ScanMeasurement;

/// Parameters of the insertion controller.
#[derive(Debug, Clone, PartialEq)]
pub struct InsertionParams {
    /// Target relative depth (authors' code: 0.4).
    pub target_depth: f64,
    /// Maximum speed along the needle axis (authors: 0.4, taken as mm/s).
    pub vmax_mm_per_s: f64,
    /// Stop when |d - target| <= tolerance * target (authors: 10%).
    pub tolerance: f64,
    /// Retraction speed on overshoot (authors: 0.2 mm/s).
    pub retract_mm_per_s: f64,
    /// Unit tool axis in the image plane (x, z), pointing to the tip.
    pub axis: (f64, f64),
}

/// Where the insertion stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InsertionState {
    Advancing,
    Retracting,
    Reached,
}

/// The insertion controller.
#[derive(Debug, Clone)]
pub struct InsertionController {
    p: InsertionParams,
    state: InsertionState,
}

impl InsertionController {
    /// Validates the parameters.
    pub fn new(p: InsertionParams) -> Result<Self, ControlError> {
        check("task.target_depth", p.target_depth, 0.01, 0.99)?;
        check("task.vmax_mm_per_s", p.vmax_mm_per_s, 0.0, 5.0)?;
        check("task.tolerance", p.tolerance, 0.0, 1.0)?;
        check("task.retract_mm_per_s", p.retract_mm_per_s, 0.0, 5.0)?;
        let n = (p.axis.0 * p.axis.0 + p.axis.1 * p.axis.1).sqrt();
        if !(n.is_finite() && (n - 1.0).abs() < 1e-6) {
            return Err(ControlError::Param(format!(
                "tool axis must be a unit vector (got {:?})",
                p.axis
            )));
        }
        Ok(Self {
            p,
            state: InsertionState::Advancing,
        })
    }
    /// Current state.
    pub fn state(&self) -> InsertionState {
        self.state
    }
    /// One update; zero velocity when the depth is not measurable.
    pub fn on_scan(&mut self, m: &ScanMeasurement) -> TipVelocity {
        if self.state == InsertionState::Reached {
            return TipVelocity::ZERO;
        }
        let Some(d) = m.relative_depth.filter(|d| d.is_finite()) else {
            return TipVelocity::ZERO;
        };
        let t = self.p.target_depth;
        let speed = if (d - t).abs() <= self.p.tolerance * t {
            self.state = InsertionState::Reached;
            0.0
        } else if d > t {
            self.state = InsertionState::Retracting;
            -self.p.retract_mm_per_s
        } else {
            self.state = InsertionState::Advancing;
            (self.p.vmax_mm_per_s * (1.0 - d / t)).clamp(0.0, self.p.vmax_mm_per_s)
        };
        TipVelocity {
            vx_mm_per_s: speed * self.p.axis.0,
            vz_mm_per_s: speed * self.p.axis.1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn m(d: Option<f64>) -> ScanMeasurement {
        ScanMeasurement {
            relative_depth: d,
            ..ScanMeasurement::empty(0, 0.0)
        }
    }
    #[test]
    fn advances_slows_stops_and_retracts() {
        let p = InsertionParams {
            target_depth: 0.4,
            vmax_mm_per_s: 0.4,
            tolerance: 0.1,
            retract_mm_per_s: 0.2,
            axis: (0.6, 0.8),
        };
        let mut c = InsertionController::new(p.clone()).unwrap();
        let v = c.on_scan(&m(Some(-0.5)));
        assert!((v.vz_mm_per_s - 0.32).abs() < 1e-12, "clipped to vmax");
        let v = c.on_scan(&m(Some(0.2)));
        assert!((v.vz_mm_per_s - 0.16).abs() < 1e-12);
        assert_eq!(c.on_scan(&m(None)), TipVelocity::ZERO);
        let v = c.on_scan(&m(Some(0.5)));
        assert!((v.vz_mm_per_s + 0.16).abs() < 1e-12);
        assert_eq!(c.state(), InsertionState::Retracting);
        c.on_scan(&m(Some(0.42)));
        assert_eq!(c.state(), InsertionState::Reached);
        assert_eq!(c.on_scan(&m(Some(0.1))), TipVelocity::ZERO);
        assert!(InsertionController::new(InsertionParams {
            target_depth: 1.5,
            ..p
        })
        .is_err());
    }
}
