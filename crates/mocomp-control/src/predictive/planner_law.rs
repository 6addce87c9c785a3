//! Control law above the retina: a receding-horizon plan of the command
//! over the predicted goal `r(t) - K`, within the acceleration limit, on
//! the planner's robot model (`planner.rs`), hedged by a scenario tree
//! around the expected goal.

use super::{CommandState, PredictiveController};
use crate::planner::{Scenarios, PLAN_STEPS};
use mocomp_core::{TipVelocity, UM_PER_MM};

impl PredictiveController {
    /// The planner's velocity command at `now_s`.
    pub(super) fn planner_command(&mut self, now_s: f64, s: &CommandState) -> TipVelocity {
        let e = (s.r_now - s.k) - s.z_robot;
        self.integrate(e, s.dt);
        let dt = s.dt;
        // Plan on the command period's grid only: a scan arriving between
        // two commands keeps the last one (a fresh plan for a full step
        // would break the acceleration limit). It does not restart the
        // period either: the tick after such a scan would then keep the
        // command too, and every scan would freeze the plan for a whole
        // extra period (max error 30 um instead of 21.5 on a strictly
        // periodic seated pulse, seed 1).
        if dt < 0.75 * self.p.command_period_s && self.last_t_s.is_finite() {
            return TipVelocity {
                vx_mm_per_s: 0.0,
                vz_mm_per_s: self.last_cmd_um_per_s / UM_PER_MM,
            };
        }
        let Some(u) = self.planned(now_s, s.z_robot, s.k, s.r_now) else {
            return self.stop(now_s);
        };
        // The plan assumed a full step since the last command; after a
        // shorter one, change the command only as fast as allowed.
        let dv = self.accel_max_um_per_s2() * dt;
        let u = u.clamp(self.last_cmd_um_per_s - dv, self.last_cmd_um_per_s + dv);
        // No integral term: the plan starts from the last command and
        // corrects the measured position error itself (an integral on top
        // would integrate into the command twice).
        let v = u.clamp(
            -self.p.speed_max_mm_per_s * UM_PER_MM,
            self.p.speed_max_mm_per_s * UM_PER_MM,
        );
        self.send(now_s, v)
    }

    /// The planner's command (um/s) towards the goal `r(t) - k`, before
    /// the integral term and the limits; `None` without a prediction.
    fn planned(&mut self, now_s: f64, z_robot: f64, k: f64, r_now: f64) -> Option<f64> {
        let dt = self.p.command_period_s;
        let n = self.planner.steps();
        let mut sc = Scenarios::one(&[0.0; PLAN_STEPS]);
        if !self
            .est
            .predict_path(now_s, dt, self.p.coast_sd_max_um, &mut sc.goal[0][..n])
        {
            return None;
        }
        for g in sc.goal[0][..n].iter_mut() {
            *g -= k;
        }
        self.add_scenarios(r_now - k, &mut sc);
        let d = self.planner.delay_steps();
        let mut pending = [0.0; PLAN_STEPS];
        for (i, p) in pending.iter_mut().enumerate().take(d) {
            *p = self.command_at(now_s + dt * i as f64);
        }
        Some(self.planner.plan_tree(
            z_robot,
            self.model_v_um_per_s,
            &pending[..d],
            self.last_cmd_um_per_s,
            &sc,
        ))
    }

    /// Adds the scenario tree's other goals around the expected one,
    /// `sc.goal[0]`, from the goal now, `g_now` (see `plan_scenario_scale`,
    /// `plan_scenario_rate`).
    fn add_scenarios(&self, g_now: f64, sc: &mut Scenarios) {
        let (scale, rate) = (self.p.plan_scenario_scale, self.p.plan_scenario_rate);
        if scale <= 0.0 && rate <= 0.0 {
            return;
        }
        let dt = self.p.command_period_s;
        let n = self.planner.steps();
        sc.p[0] = 2.0;
        sc.shared = ((self.p.plan_shared_s / dt).round() as usize).max(1);
        if scale > 0.0 {
            for f in [1.0 - scale, 1.0 + scale] {
                let s = sc.n;
                sc.goal[s] = sc.goal[0];
                for g in sc.goal[s][..n].iter_mut() {
                    *g = g_now + f * (*g - g_now);
                }
                sc.p[s] = 1.0;
                sc.n += 1;
            }
        }
        if rate > 0.0 {
            // The same path run faster or slower: the beat's rate is the
            // least certain part of a heartbeat's prediction, and its
            // error grows with the horizon.
            let g0 = sc.goal[0];
            let at = |q: f64| -> f64 {
                // Step q of the expected path (q = -1: now), held at the end.
                if q <= -1.0 {
                    return g_now;
                }
                let q = q.min((n - 1) as f64);
                let i = q.floor();
                let f = q - i;
                let lo = if i < 0.0 { g_now } else { g0[i as usize] };
                let hi = g0[((i + 1.0) as usize).min(n - 1)];
                lo + f * (hi - lo)
            };
            for f in [1.0 - rate, 1.0 + rate] {
                let s = sc.n;
                for (j, g) in sc.goal[s][..n].iter_mut().enumerate() {
                    *g = at((j + 1) as f64 * f - 1.0);
                }
                sc.p[s] = 1.0;
                sc.n += 1;
            }
        }
    }
}
