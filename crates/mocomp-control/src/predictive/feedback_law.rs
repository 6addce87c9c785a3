//! Control law inside the retina, or with the planner off: velocity
//! feedforward of the predicted retina plus PI feedback on the predicted
//! position error one horizon ahead, then the acceleration and speed
//! limits. Inside the retina the needle drags the tissue; this law does not
//! feed its own fast corrections back through it as the planner would.

use super::{CommandState, PredictiveController};
use mocomp_core::{TipVelocity, UM_PER_MM};

impl PredictiveController {
    /// The feedforward-plus-PI velocity command at `now_s`.
    pub(super) fn feedback_command(&mut self, now_s: f64, s: &CommandState) -> TipVelocity {
        let h = self.horizon_s();
        let z_pred = s.z_robot + self.last_cmd_um_per_s * h;
        let e = (s.r_h - s.k) - z_pred;
        self.integrate(e, s.dt);
        // Velocity feedforward: the acceleration term over the horizon is
        // weighted by `ff_accel_weight` (0: velocity now, 1: full
        // extrapolation); a white-jerk model's acceleration is the noisiest
        // state, and over-extrapolating it overshoots on sharp heartbeats.
        let w = self.p.ff_accel_weight;
        let v_ff = s.v_now + w * (s.v_h - s.v_now);
        let mut v = v_ff + self.p.kp_per_s * e + self.p.ki_per_s2 * self.integral_um;
        let vmax = self.p.speed_max_mm_per_s * UM_PER_MM;
        let amax = self.accel_max_um_per_s2();
        if s.dt > 0.0 {
            let dv = amax * s.dt;
            v = v.clamp(self.last_cmd_um_per_s - dv, self.last_cmd_um_per_s + dv);
        }
        v = v.clamp(-vmax, vmax);
        self.send(now_s, v)
    }
}
