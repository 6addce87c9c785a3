//! The paper's motion compensation, exactly as published (Sec. II-D) and
//! coded by the authors (`../shared/reference/authors-setup.md`):
//!
//! 1. z_ILM = median row of all ILM points of the B5-scan (in um here);
//! 2. delta = previous z_ILM - current z_ILM;
//! 3. if |delta| > 1 um, command a constant tip Z speed V in the direction
//!    the retina moved (current deeper than previous -> downward); else 0.
//!
//! V = 4 A / T (the paper's Eq. 1, times a configurable factor). The paper's
//! text prints 0.8 / 0.4 / 0.2 / 0.3 mm/s for the 100 / 50 / 25 / 25 um runs,
//! but Eq. 1 gives 0.08 / 0.04 / 0.02 mm/s, and the authors' code hard-codes
//! 0.08 mm/s for the 100 um case: the printed figures are ten times the
//! formula, a units slip. We use the formula; "0.3 instead of 0.2" is a
//! factor of 1.5.

use crate::{check, ControlError, Controller};
use mocomp_core::{mm_per_s_from_um_per_s, TipPosition, TipVelocity};
use mocomp_perception::ScanMeasurement;

/// Parameters of the paper's controller.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperParams {
    /// The constant speed V (um/s).
    pub speed_um_per_s: f64,
    /// Dead band on |delta| (paper: 1 um).
    pub threshold_um: f64,
}

/// The paper's scan-to-scan direction controller.
#[derive(Debug, Clone)]
pub struct PaperController {
    p: PaperParams,
    prev_ilm_um: Option<f64>,
}

impl PaperController {
    /// A controller; rejects non-finite or negative values.
    pub fn new(p: PaperParams) -> Result<Self, ControlError> {
        check("controller speed (um/s)", p.speed_um_per_s, 0.0, 5000.0)?;
        check("controller.threshold_um", p.threshold_um, 0.0, 1000.0)?;
        Ok(Self {
            p,
            prev_ilm_um: None,
        })
    }
    /// V = factor * 4 A / T (paper Eq. 1).
    pub fn paper_speed_um_per_s(amplitude_um: f64, period_s: f64, factor: f64) -> f64 {
        factor * 4.0 * amplitude_um / period_s
    }
}

impl Controller for PaperController {
    fn name(&self) -> &'static str {
        "paper"
    }
    fn on_scan(
        &mut self,
        _now_s: f64,
        m: &ScanMeasurement,
        _robot: Option<TipPosition>,
    ) -> TipVelocity {
        // No ILM points: the authors' median is NaN and the comparison falls
        // through to zero velocity; the next scan has no reference either.
        let Some(cur) = m.ilm_median_um.filter(|v| v.is_finite()) else {
            self.prev_ilm_um = None;
            return TipVelocity::ZERO;
        };
        let Some(prev) = self.prev_ilm_um.replace(cur) else {
            return TipVelocity::ZERO;
        };
        let delta = prev - cur;
        let vz = if delta.abs() > self.p.threshold_um {
            // delta < 0: the ILM is deeper now, the retina moved down (+z).
            -delta.signum() * self.p.speed_um_per_s
        } else {
            0.0
        };
        TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: mm_per_s_from_um_per_s(vz),
        }
    }
    fn reset(&mut self) {
        self.prev_ilm_um = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn meas(ilm: Option<f64>) -> ScanMeasurement {
        ScanMeasurement {
            ilm_median_um: ilm,
            ..ScanMeasurement::empty(0, 0.0)
        }
    }

    #[test]
    fn follows_the_direction_with_a_dead_band() {
        let v = PaperController::paper_speed_um_per_s(100.0, 5.0, 1.0);
        assert_eq!(v, 80.0);
        let mut c = PaperController::new(PaperParams {
            speed_um_per_s: v,
            threshold_um: 1.0,
        })
        .unwrap();
        let vz = |c: &mut PaperController, z| c.on_scan(0.0, &meas(z), None).vz_mm_per_s;
        assert_eq!(vz(&mut c, Some(800.0)), 0.0); // no previous scan
        assert_eq!(vz(&mut c, Some(803.3)), 0.08); // retina deeper: move down
        assert_eq!(vz(&mut c, Some(803.8)), 0.0); // |delta| <= 1 um
        assert_eq!(vz(&mut c, Some(800.0)), -0.08); // retina up
        assert_eq!(vz(&mut c, None), 0.0); // nothing segmented: stop
        assert_eq!(vz(&mut c, Some(790.0)), 0.0); // no reference again
        assert_eq!(vz(&mut c, Some(f64::NAN)), 0.0);
    }

    #[test]
    fn rejects_bad_parameters() {
        assert!(PaperController::new(PaperParams {
            speed_um_per_s: f64::NAN,
            threshold_um: 1.0
        })
        .is_err());
        assert!(PaperController::new(PaperParams {
            speed_um_per_s: 10.0,
            threshold_um: -1.0
        })
        .is_err());
    }
}
