//! The anchor `K = r - z_robot`: when to engage, setting it at the
//! engagement instant, refining it with the next scan, and the slow outer
//! loop that moves it to hold what the OCT sees.

use super::{OuterRef, PredictiveController};
use crate::estimator::EstimateSnapshot;
use mocomp_perception::ScanMeasurement;

/// Half-width of the window of the next scan's samples around the
/// anchoring instant that refine the anchor (s): two B-scans either side.
const ANCHOR_WINDOW_S: f64 = 0.05;

/// An anchor waiting for the next scan to refine it.
#[derive(Debug, Clone, Copy)]
pub(super) struct AnchorRefine {
    /// The instant the anchor refers to.
    pub(super) t_s: f64,
    /// The estimator's scan count then.
    pub(super) updates: u64,
    /// The estimator's state the anchor's prediction came from.
    pub(super) from: EstimateSnapshot,
}

/// The instant compensation (re)started.
#[derive(Debug, Clone, Copy)]
pub(super) struct Engagement {
    pub(super) t_s: f64,
    /// The encoder reading then, if any, um.
    pub(super) z_um: Option<f64>,
}

/// Sum and count of estimated retinal speeds (um/s).
#[derive(Debug, Clone, Copy)]
pub(super) struct SpeedSum {
    pub(super) sum_um_per_s: f64,
    pub(super) count: f64,
}

impl SpeedSum {
    pub(super) const ZERO: Self = SpeedSum {
        sum_um_per_s: 0.0,
        count: 0.0,
    };
}

impl PredictiveController {
    /// Sets the anchor at the engagement instant (or now, without one):
    /// the retina predicted there minus the robot's depth there. `z_robot`
    /// and `r_now` are the robot's depth and the retina's prediction now.
    pub(super) fn set_anchor(&mut self, now_s: f64, z_robot: f64, r_now: f64) {
        let sd = self.p.coast_sd_max_um;
        let (t_a, z_a) = match self.anchor_at.take() {
            Some(e) if e.t_s <= now_s => (e.t_s, e.z_um.unwrap_or(z_robot)),
            _ => (now_s, z_robot),
        };
        let r_a = self
            .est
            .predict_confidently(t_a, sd)
            .map_or(r_now, |x| x.r_um);
        self.anchor_um = Some(r_a - self.anchor_z(z_a));
        self.anchor_refine = self.est.snapshot().map(|from| AnchorRefine {
            t_s: t_a,
            updates: self.est.updates(),
            from,
        });
    }

    /// Corrects the anchor's predicted retina by how wrong the next scan
    /// shows that prediction was (`RetinaEstimator::surprise_since` the
    /// state it came from, which may hold some of that scan's samples
    /// already, fused early): the anchor would otherwise keep that error
    /// for the whole run. Only on the first scan after anchoring (it tests
    /// the state the prediction came from); nothing after a gap.
    pub(super) fn refine_anchor(&mut self) {
        let Some(AnchorRefine {
            t_s: t_a,
            updates,
            from,
        }) = self.anchor_refine
        else {
            return;
        };
        if self.est.updates() == updates {
            return;
        }
        self.anchor_refine = None;
        if self.est.updates() != updates + 1 {
            return;
        }
        if let (Some(k), Some(e)) = (
            self.anchor_um.as_mut(),
            self.est.surprise_since(&from, t_a, ANCHOR_WINDOW_S),
        ) {
            *k += e;
        }
    }

    /// Whether the predicted retinal speed stays at most the motion's mean
    /// speed over the next `engage_quiet_s` (see that parameter).
    pub(super) fn quiet_ahead(&self, now_s: f64) -> bool {
        let window = self.p.engage_quiet_s;
        let SpeedSum {
            sum_um_per_s: sum,
            count: n,
        } = self.speed_sum;
        if window <= 0.0 || n < 1.0 {
            return true;
        }
        let mean = sum / n;
        let steps = (window / self.p.command_period_s).ceil() as usize;
        (0..=steps).all(|k| {
            let t = now_s + window * k as f64 / steps as f64;
            self.est
                .predict(t)
                .is_some_and(|(_, v)| v.is_finite() && v.abs() <= mean)
        })
    }

    /// The tip depth for the anchor: the mean encoder reading if the robot
    /// has been still for a few readings, else the current estimate.
    fn anchor_z(&self, z_robot: f64) -> f64 {
        let (sum, n) = (self.still_um.sum_um, self.still_um.count);
        if n >= 3.0 {
            sum / n
        } else {
            z_robot
        }
    }

    /// The slow outer loop: shifts the anchor so that the OCT-measured
    /// distance (or relative depth) returns to its reference.
    pub(super) fn outer_loop(&mut self, m: &ScanMeasurement, dt_s: f64) {
        let (Some(k), Some(r)) = (self.anchor_um.as_mut(), self.outer_ref) else {
            return;
        };
        let rate = match r {
            OuterRef::Distance(_) => self.p.image_correction_per_s,
            OuterRef::RelativeDepth(_) => self.p.relative_depth_correction_per_s,
        };
        if rate <= 0.0 || dt_s.is_nan() || dt_s <= 0.0 {
            return;
        }
        // Error in um of tip depth (positive: tip too deep).
        let err_um = match r {
            OuterRef::Distance(d0) => m.tip_distance_um().map(|d| d0 - d),
            OuterRef::RelativeDepth(d0) => {
                match (m.relative_depth, m.ilm_under_tip_um, m.rpe_under_tip_um) {
                    (Some(d), Some(i), Some(p)) => Some((d - d0) * (p - i)),
                    _ => None,
                }
            }
        };
        if let Some(e) = err_um.filter(|e| e.is_finite()) {
            // Too deep -> raise the goal: z_goal = r - K, so K grows.
            *k += (rate * dt_s).min(1.0) * e.clamp(-20.0, 20.0);
        }
    }
}
