//! The predictive controller as a [`Controller`]: scans feed the
//! estimator and the outer loop, ticks command at the robot rate.

use super::anchor::{Engagement, SpeedSum};
use super::robot::{SentCommand, StillReadings, LOG};
use super::{OuterRef, PredictiveController};
use crate::planner::Planner;
use crate::{Controller, TipPlace};
use mocomp_core::{TipPosition, TipVelocity, UM_PER_MM};
use mocomp_perception::ScanMeasurement;

impl Controller for PredictiveController {
    fn name(&self) -> &'static str {
        "predictive"
    }

    fn on_scan(
        &mut self,
        now_s: f64,
        m: &ScanMeasurement,
        robot: Option<TipPosition>,
    ) -> TipVelocity {
        let t_prev = self.est.scan_time_s();
        self.observe(now_s, m, robot);
        if self.anchor_um.is_some() && self.outer_ref.is_none() {
            // Inside the retina only where the task put the tip there: one
            // scan's relative depth is not enough (physio-supine, calibrated
            // twin, seed 4: the ILM under a tip 300 um above the retina was
            // gap-filled 360 um too high, the depth read 0.10, and the
            // relative-depth loop walked the needle down into the retina).
            self.outer_ref = match m.relative_depth {
                Some(d) if d > 0.0 && self.place == TipPlace::InRetina => {
                    Some(OuterRef::RelativeDepth(d))
                }
                _ => m.tip_distance_um().map(OuterRef::Distance),
            };
        }
        let dt = self.est.scan_time_s() - t_prev;
        self.outer_loop(m, if dt.is_finite() { dt } else { 0.0 });
        self.command(now_s, robot)
    }

    /// At a measured turning point, unless the prediction says the retina
    /// is already fast again (the reversal is seen a scan late: on a
    /// heartbeat the next stroke may be under way), and only once the
    /// estimator has locked on and settled.
    fn ready(&self, now_s: f64, turning_point: bool) -> bool {
        turning_point
            && self.est.is_locked()
            && self.est.model_in_use_for() >= self.p.engage_settled_scans
            && self.quiet_ahead(now_s)
    }

    fn observe(&mut self, _now_s: f64, m: &ScanMeasurement, robot: Option<TipPosition>) {
        if let Some(r) = robot.filter(|r| r.z_um.is_finite() && r.t_s.is_finite()) {
            self.note_still(r);
        }
        self.est.update(&m.retina);
        self.refine_anchor();
        // The mean speed only matters until compensation engages (`ready`).
        if self.anchor_at.is_none() && self.anchor_um.is_none() && self.est.is_ready() {
            if let Some((_, v)) = self.est.predict(self.est.time_s()) {
                if v.is_finite() {
                    self.speed_sum.sum_um_per_s += v.abs();
                    self.speed_sum.count += 1.0;
                }
            }
        }
    }

    fn observe_bscan(&mut self, _now_s: f64, b: usize, t_s: f64, dz_um: f64) {
        self.est.fuse_early(b, t_s, dz_um);
    }

    fn uses_bscans(&self) -> bool {
        true
    }

    fn on_tick(&mut self, now_s: f64, robot: Option<TipPosition>) -> Option<TipVelocity> {
        Some(self.command(now_s, robot))
    }

    fn anchor(
        &mut self,
        now_s: f64,
        _m: &ScanMeasurement,
        robot: Option<TipPosition>,
        place: TipPlace,
    ) {
        self.place = place;
        self.anchor_um = None;
        self.anchor_refine = None;
        let z = robot
            .filter(|r| r.z_um.is_finite() && r.t_s.is_finite())
            .map(|r| r.z_um);
        self.anchor_at = Some(Engagement {
            t_s: now_s,
            z_um: z,
        });
        self.outer_ref = None;
        self.integral_um = 0.0;
    }

    fn retina_velocity_um_per_s(&self, now_s: f64) -> Option<f64> {
        if now_s - self.est.time_s() > self.p.coast_max_s {
            return None;
        }
        self.est.predict(now_s + self.horizon_s()).map(|x| x.1)
    }

    fn retina_prediction_um(&self, now_s: f64) -> Option<f64> {
        if now_s - self.est.time_s() > self.p.coast_max_s {
            return None;
        }
        self.est.predict(now_s + self.horizon_s()).map(|x| x.0)
    }

    fn sent(&mut self, now_s: f64, v: TipVelocity) {
        if v.vz_mm_per_s.is_finite() {
            self.advance_model(now_s);
            self.last_cmd_um_per_s = v.vz_mm_per_s * UM_PER_MM;
            self.log_command(now_s, self.last_cmd_um_per_s);
        }
    }

    fn reset(&mut self) {
        self.est.reset();
        self.anchor_um = None;
        self.outer_ref = None;
        self.integral_um = 0.0;
        self.last_robot = None;
        self.last_cmd_um_per_s = 0.0;
        self.last_t_s = f64::NAN;
        if self.robot_m != self.p.robot_model() {
            self.robot_m = self.p.robot_model();
            self.planner = Planner::new(self.p.planner_model());
        }
        self.id.reset();
        self.planner.reset();
        self.sent_log = [SentCommand::NONE; LOG];
        self.model_v_um_per_s = 0.0;
        self.model_t_s = f64::NAN;
        self.still_um = StillReadings::NONE;
        self.anchor_refine = None;
        self.anchor_at = None;
        self.speed_sum = SpeedSum::ZERO;
    }
}
