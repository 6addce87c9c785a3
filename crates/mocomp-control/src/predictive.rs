//! The predictive, drift-free controller.
//!
//! - **Measure** the retina's displacement per B-scan by template
//!   registration (perception's `RetinaTracker`): anchored to the first
//!   scans, so it cannot drift, and sub-row precise.
//! - **Estimate and predict** it with [`RetinaEstimator`] to the instant the
//!   command takes effect (`now + horizon_s`: robot latency and response), so
//!   the phase lag of the paper's scan-to-scan rule disappears; wrongly
//!   segmented scans are gated out.
//! - **Anchor**: when compensation starts, the offset `K = r - z_robot`
//!   between the retina's displacement and the robot's measured tip depth is
//!   recorded; the goal is `z_robot(t) = r(t) - K`, i.e. the tip-to-retina
//!   distance at the start. Both terms are absolute (OCT frame, encoders), so
//!   the loop has no integrator of its own errors: no drift.
//! - **Command** at the robot rate (not only per scan), fusing the encoder
//!   between scans: `v = v_retina(t+h) + kp e + ki integral(e)` with
//!   `e = (r(t+h) - K) - (z_robot + v_last h)`, then speed and acceleration
//!   limits. The integral removes the robot's low-speed deficit (friction:
//!   it moves slower than commanded at low speed), which a pure feedforward
//!   would leave as a tracking error.
//! - Optionally, a slow outer loop moves `K` so that the OCT-measured tip
//!   distance (or, once inserted, the relative depth) returns to its value at
//!   the start, closing the loop on what the OCT sees if the robot-to-OCT
//!   registration drifts.

use crate::estimator::{EstimateSnapshot, EstimatorParams, RetinaEstimator};
use crate::planner::{Planner, PlannerModel, Scenarios, PLAN_STEPS};
use crate::{check, ControlError, Controller};
use mocomp_core::{TipPosition, TipVelocity, UM_PER_MM};
use mocomp_perception::ScanMeasurement;
use serde::{Deserialize, Serialize};

const FFW: f64 = 1.0;

/// Parameters of the predictive controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredictiveParams {
    pub estimator: EstimatorParams,
    /// Proportional gain on the predicted position error, 1/s.
    pub kp_per_s: f64,
    /// Integral gain, 1/s^2.
    pub ki_per_s2: f64,
    /// Clamp of the integral term's velocity, um/s.
    pub integral_max_um_per_s: f64,
    /// Command-to-effect horizon (robot latency + response), s.
    pub horizon_s: f64,
    /// Speed limit, mm/s.
    pub speed_max_mm_per_s: f64,
    /// Acceleration limit, mm/s^2.
    pub accel_max_mm_per_s2: f64,
    /// Stop (zero velocity) when the newest retina sample is older, s.
    pub coast_max_s: f64,
    /// Dead-reckon the robot position without encoder readings for at most
    /// this long, s.
    pub dead_reckon_max_s: f64,
    /// Rate of the outer loop on the OCT-measured tip distance above the
    /// retina, 1/s (0: off; the encoders and the registered retina are more
    /// precise than the image's tip and gap-filled ILM under it).
    pub image_correction_per_s: f64,
    /// Rate of the outer loop on the OCT-measured relative depth once the
    /// tip is inside the retina, 1/s: holds the virtual target layer while
    /// the tissue relaxes around the needle.
    pub relative_depth_correction_per_s: f64,
    /// Command period at the robot (between scans too), s.
    pub command_period_s: f64,
    /// Weight of the predicted acceleration in the velocity feedforward.
    pub ff_accel_weight: f64,
    /// Extrapolate the retina only while its predicted SD stays below this
    /// (um); beyond, hold the last confident prediction.
    pub coast_sd_max_um: f64,
    /// Add the predicted retinal velocity to the insertion controller's
    /// command while inserting.
    pub insertion_feedforward: bool,
    /// Plan the command over the predicted goal with the acceleration limit
    /// (receding horizon, `planner.rs`) instead of feedforward plus
    /// proportional feedback.
    pub planner: bool,
    /// The robot model of the planner: command latency, s (the twin's
    /// robot: ROS/TCP plus a servo cycle).
    pub robot_latency_s: f64,
    /// The robot model of the planner: velocity time constant, s.
    pub robot_tau_s: f64,
    /// Planner: weights along the plan fall off with this time constant, s.
    pub plan_trust_s: f64,
    /// Planner: cost of a full-acceleration step, um^2 (smoothness).
    pub plan_accel_cost_um2: f64,
    /// Engage only at a turning point after which the predicted retinal
    /// speed stays at most the motion's mean speed for this long, s (0:
    /// at any turning point). The measured turning point comes a scan
    /// late; on a heartbeat the stroke after it may then be under way and
    /// a still robot cannot catch it (physio-seated, session 9: 7 of 20
    /// seeds had their max error within 1 s of engaging).
    pub engage_quiet_s: f64,
    /// Engage only once the estimator has predicted with the same model
    /// for this many scans: while the bank still hands over from model to
    /// model its predictions jump (physio-seated seed 11 engaged among
    /// such handovers and chased a 100 um beat that never came).
    pub engage_settled_scans: u32,
    /// Planner scenario tree (`Planner::plan_tree`): besides the expected
    /// goal, plan for the predicted change from now scaled by `1 +- this`
    /// (0: off).
    pub plan_scenario_scale: f64,
    /// Planner scenario tree: also plan for the expected path run this
    /// much faster and slower, relative (0: off).
    pub plan_scenario_rate: f64,
    /// Planner scenario tree: steps common to all scenarios, s (the
    /// time until the next scan can tell them apart).
    pub plan_shared_s: f64,
}

impl Default for PredictiveParams {
    fn default() -> Self {
        Self {
            estimator: EstimatorParams::default(),
            kp_per_s: 8.0,
            ki_per_s2: 10.0,
            integral_max_um_per_s: 20.0,
            horizon_s: 0.05,
            speed_max_mm_per_s: 1.0,
            accel_max_mm_per_s2: 5.0,
            coast_max_s: 0.6,
            dead_reckon_max_s: 0.2,
            image_correction_per_s: 0.0,
            relative_depth_correction_per_s: 1.0,
            command_period_s: 0.01,
            ff_accel_weight: FFW,
            coast_sd_max_um: 30.0,
            insertion_feedforward: true,
            planner: true,
            robot_latency_s: 0.02,
            robot_tau_s: 0.03,
            plan_trust_s: 0.2,
            plan_accel_cost_um2: 0.1,
            engage_quiet_s: 0.15,
            engage_settled_scans: 5,
            plan_scenario_scale: 0.6,
            plan_scenario_rate: 0.5,
            plan_shared_s: 0.1,
        }
    }
}

impl PredictiveParams {
    /// Checks ranges; names the offending field.
    pub fn validate(&self) -> Result<(), ControlError> {
        self.estimator.validate()?;
        check("controller.kp_per_s", self.kp_per_s, 0.0, 200.0)?;
        check("controller.ki_per_s2", self.ki_per_s2, 0.0, 1e4)?;
        check(
            "controller.integral_max_um_per_s",
            self.integral_max_um_per_s,
            0.0,
            1e4,
        )?;
        check("controller.horizon_s", self.horizon_s, 0.0, 2.0)?;
        check(
            "controller.speed_max_mm_per_s",
            self.speed_max_mm_per_s,
            1e-6,
            10.0,
        )?;
        check(
            "controller.accel_max_mm_per_s2",
            self.accel_max_mm_per_s2,
            1e-6,
            1e3,
        )?;
        check("controller.coast_max_s", self.coast_max_s, 0.0, 10.0)?;
        check(
            "controller.dead_reckon_max_s",
            self.dead_reckon_max_s,
            0.0,
            10.0,
        )?;
        check(
            "controller.image_correction_per_s",
            self.image_correction_per_s,
            0.0,
            10.0,
        )?;
        check(
            "controller.relative_depth_correction_per_s",
            self.relative_depth_correction_per_s,
            0.0,
            10.0,
        )?;
        check(
            "controller.command_period_s",
            self.command_period_s,
            0.001,
            0.5,
        )?;
        check("controller.ff_accel_weight", self.ff_accel_weight, 0.0, 2.0)?;
        check("controller.robot_latency_s", self.robot_latency_s, 0.0, 0.2)?;
        check("controller.robot_tau_s", self.robot_tau_s, 1e-3, 1.0)?;
        check("controller.plan_trust_s", self.plan_trust_s, 0.01, 10.0)?;
        check("controller.engage_quiet_s", self.engage_quiet_s, 0.0, 1.0)?;
        check(
            "controller.plan_scenario_scale",
            self.plan_scenario_scale,
            0.0,
            1.0,
        )?;
        check(
            "controller.plan_scenario_rate",
            self.plan_scenario_rate,
            0.0,
            0.5,
        )?;
        check("controller.plan_shared_s", self.plan_shared_s, 0.0, 1.0)?;
        check(
            "controller.engage_settled_scans",
            self.engage_settled_scans as f64,
            0.0,
            1000.0,
        )?;
        check(
            "controller.plan_accel_cost_um2",
            self.plan_accel_cost_um2,
            0.0,
            1e6,
        )?;
        check(
            "controller.coast_sd_max_um",
            self.coast_sd_max_um,
            0.01,
            1e4,
        )
    }

    fn planner_model(&self) -> PlannerModel {
        PlannerModel {
            dt_s: self.command_period_s,
            latency_s: self.robot_latency_s,
            tau_s: self.robot_tau_s,
            accel_max_um_per_s2: self.accel_max_mm_per_s2 * UM_PER_MM,
            trust_s: self.plan_trust_s,
            accel_cost_um2: self.plan_accel_cost_um2,
        }
    }
}

/// The predictive controller (see the module docs).
pub struct PredictiveController {
    p: PredictiveParams,
    est: RetinaEstimator,
    /// Anchor `K = r - z_robot` (um), set when compensation starts.
    anchor_um: Option<f64>,
    /// Reference of the outer loop: OCT distance or relative depth at start.
    outer_ref: Option<OuterRef>,
    integral_um: f64,
    last_robot: Option<TipPosition>,
    last_cmd_um_per_s: f64,
    last_t_s: f64,
    planner: Planner,
    /// Commands sent (time, um/s), newest last, for the robot model.
    sent_log: [(f64, f64); LOG],
    /// The robot model's actual velocity (um/s) at `model_t_s`.
    model_v_um_per_s: f64,
    model_t_s: f64,
    /// Encoder readings since the robot was last told to move: (sum of z,
    /// count, time of the last one). A still robot's position is their
    /// mean, so the anchor does not inherit one reading's noise.
    still_um: (f64, f64, f64),
    /// The anchor awaits refinement: (the instant it refers to, the
    /// estimator's scan count then).
    anchor_refine: Option<(f64, u64, EstimateSnapshot)>,
    /// Compensation was (re)started at this time with this encoder reading
    /// (`anchor`); the anchor refers to that instant, not to the first
    /// command after it (up to a command period later: ~5 um of heartbeat).
    anchor_at: Option<(f64, Option<f64>)>,
    /// Sum and count of the estimated retinal speed at each scan from the
    /// estimator being ready to engagement: the motion's mean speed (um/s).
    speed_sum: (f64, f64),
}

/// Half-width of the window of the next scan's samples around the
/// anchoring instant that refine the anchor (s): two B-scans either side.
const ANCHOR_WINDOW_S: f64 = 0.05;

/// Commands remembered for the robot model (covers its latency).
const LOG: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq)]
enum OuterRef {
    /// Tip-to-ILM distance (um) measured by the OCT.
    Distance(f64),
    /// Relative depth (0 ILM, 1 RPE) measured by the OCT.
    RelativeDepth(f64),
}

impl PredictiveController {
    /// A controller; rejects bad parameters with a message naming them.
    pub fn new(p: PredictiveParams) -> Result<Self, ControlError> {
        p.validate()?;
        Ok(Self {
            p,
            est: RetinaEstimator::new(p.estimator)?,
            anchor_um: None,
            outer_ref: None,
            integral_um: 0.0,
            last_robot: None,
            last_cmd_um_per_s: 0.0,
            last_t_s: f64::NAN,
            planner: Planner::new(p.planner_model()),
            sent_log: [(f64::NEG_INFINITY, 0.0); LOG],
            model_v_um_per_s: 0.0,
            model_t_s: f64::NAN,
            still_um: (0.0, 0.0, f64::NEG_INFINITY),
            anchor_refine: None,
            anchor_at: None,
            speed_sum: (0.0, 0.0),
        })
    }

    /// Whether the planner commands: above the retina only. Inside it the
    /// needle drags the tissue, so the measured retina responds to the
    /// robot's own motion; the planner's fast corrections then feed back
    /// through the tissue (200 injections: 2 into the vitreous, one of them
    /// a full-speed oscillation), the proportional law does not.
    fn planning(&self) -> bool {
        self.p.planner && !matches!(self.outer_ref, Some(OuterRef::RelativeDepth(_)))
    }

    /// The command the robot acts on at `t_s` (sent one latency earlier).
    fn command_at(&self, t_s: f64) -> f64 {
        let s = t_s - self.p.robot_latency_s;
        self.sent_log
            .iter()
            .rev()
            .find(|(t, _)| *t <= s + 1e-9)
            .map_or(0.0, |x| x.1)
    }

    /// Advances the robot model's velocity to `now_s` (1st-order response
    /// to the latency-delayed commands, in steps of at most 2 ms).
    fn advance_model(&mut self, now_s: f64) {
        if !self.model_t_s.is_finite() || now_s <= self.model_t_s {
            self.model_t_s = if self.model_t_s.is_finite() {
                self.model_t_s.max(now_s)
            } else {
                now_s
            };
            return;
        }
        let mut t = self.model_t_s.max(now_s - 1.0);
        while t < now_s {
            let h = (now_s - t).min(0.002);
            let c = self.command_at(t + 0.5 * h);
            let a = 1.0 - (-h / self.p.robot_tau_s).exp();
            self.model_v_um_per_s += a * (c - self.model_v_um_per_s);
            t += h;
        }
        self.model_t_s = now_s;
    }

    fn log_command(&mut self, now_s: f64, v: f64) {
        if let Some(last) = self.sent_log.last_mut().filter(|l| l.0 == now_s) {
            last.1 = v;
            return;
        }
        self.sent_log.rotate_left(1);
        self.sent_log[LOG - 1] = (now_s, v);
    }

    /// The estimator (read-only), e.g. for logging.
    pub fn estimator(&self) -> &RetinaEstimator {
        &self.est
    }

    /// The robot's tip depth now: the encoder, or dead reckoning from the
    /// last reading with the last command for a short while.
    fn robot_z(&mut self, now_s: f64, robot: Option<TipPosition>) -> Option<f64> {
        let v = if self.planning() {
            self.model_v_um_per_s
        } else {
            self.last_cmd_um_per_s
        };
        if let Some(r) = robot.filter(|r| r.z_um.is_finite() && r.t_s.is_finite()) {
            self.note_still(r);
            self.last_robot = Some(r);
            return Some(r.z_um + v * (now_s - r.t_s).max(0.0));
        }
        let r = self.last_robot?;
        let age = now_s - r.t_s;
        (age <= self.p.dead_reckon_max_s).then(|| r.z_um + v * age.max(0.0))
    }

    /// Accumulates encoder readings while the robot is still: every command
    /// it may still be acting on (one latency plus ten time constants) was
    /// zero, and the model says it stopped.
    fn note_still(&mut self, r: TipPosition) {
        let settle = self.p.robot_latency_s + 10.0 * self.p.robot_tau_s;
        if r.t_s == self.still_um.2 {
            return;
        }
        let moving = self.model_v_um_per_s.abs() > 1e-6
            || self
                .sent_log
                .iter()
                .any(|(t, v)| *v != 0.0 && *t >= r.t_s - settle);
        self.still_um = if moving {
            (0.0, 0.0, r.t_s)
        } else {
            (self.still_um.0 + r.z_um, self.still_um.1 + 1.0, r.t_s)
        };
    }

    /// Corrects the anchor's predicted retina by how wrong the next scan
    /// shows that prediction was (`RetinaEstimator::surprise_since` the
    /// state it came from, which may hold some of that scan's samples
    /// already, fused early): the
    /// anchor would otherwise keep that error for the whole run. Only on
    /// the first scan after anchoring (it tests the state the prediction
    /// came from); nothing after a gap.
    fn refine_anchor(&mut self) {
        let Some((t_a, updates, from)) = self.anchor_refine else {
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
    fn quiet_ahead(&self, now_s: f64) -> bool {
        let window = self.p.engage_quiet_s;
        let (sum, n) = self.speed_sum;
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
        let (sum, n, _) = self.still_um;
        if n >= 3.0 {
            sum / n
        } else {
            z_robot
        }
    }

    fn stop(&mut self, now_s: f64) -> TipVelocity {
        self.last_cmd_um_per_s = 0.0;
        self.last_t_s = now_s;
        self.log_command(now_s, 0.0);
        self.planner.reset();
        TipVelocity::ZERO
    }

    /// The planner's command (um/s) towards the goal `r(t) - k`, before
    /// the integral term and the limits; `None` without a prediction.
    fn planned(&mut self, now_s: f64, z_robot: f64, k: f64, r_now: f64) -> Option<f64> {
        let dt = self.p.command_period_s;
        let mut sc = Scenarios::one(&[0.0; PLAN_STEPS]);
        if !self
            .est
            .predict_path(now_s, dt, self.p.coast_sd_max_um, &mut sc.goal[0])
        {
            return None;
        }
        for g in sc.goal[0].iter_mut() {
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
        sc.p[0] = 2.0;
        sc.shared = ((self.p.plan_shared_s / dt).round() as usize).max(1);
        if scale > 0.0 {
            for f in [1.0 - scale, 1.0 + scale] {
                let s = sc.n;
                sc.goal[s] = sc.goal[0];
                for g in sc.goal[s].iter_mut() {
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
                let q = q.min((PLAN_STEPS - 1) as f64);
                let i = q.floor();
                let f = q - i;
                let lo = if i < 0.0 { g_now } else { g0[i as usize] };
                let hi = g0[((i + 1.0) as usize).min(PLAN_STEPS - 1)];
                lo + f * (hi - lo)
            };
            for f in [1.0 - rate, 1.0 + rate] {
                let s = sc.n;
                for (j, g) in sc.goal[s].iter_mut().enumerate() {
                    *g = at((j + 1) as f64 * f - 1.0);
                }
                sc.p[s] = 1.0;
                sc.n += 1;
            }
        }
    }

    /// The velocity command at `now_s`.
    fn command(&mut self, now_s: f64, robot: Option<TipPosition>) -> TipVelocity {
        self.advance_model(now_s);
        let Some(z_robot) = self.robot_z(now_s, robot) else {
            return self.stop(now_s);
        };
        if !self.est.is_ready() || now_s - self.est.time_s() > self.p.coast_max_s {
            return self.stop(now_s);
        }
        let h = self.p.horizon_s;
        let sd = self.p.coast_sd_max_um;
        let (Some((r_now, v_now, _)), Some((r_h, v_h, _))) = (
            self.est.predict_confident(now_s, sd),
            self.est.predict_confident(now_s + h, sd),
        ) else {
            return self.stop(now_s);
        };
        if self.anchor_um.is_none() {
            let (t_a, z_a) = match self.anchor_at.take() {
                Some((t, z)) if t <= now_s => (t, z.unwrap_or(z_robot)),
                _ => (now_s, z_robot),
            };
            let r_a = self.est.predict_confident(t_a, sd).map_or(r_now, |x| x.0);
            self.anchor_um = Some(r_a - self.anchor_z(z_a));
            self.anchor_refine = self
                .est
                .snapshot()
                .map(|from| (t_a, self.est.updates(), from));
        }
        let k = self.anchor_um.unwrap_or(r_now - z_robot);
        let dt = if self.last_t_s.is_finite() {
            (now_s - self.last_t_s).clamp(0.0, 0.1)
        } else {
            0.0
        };
        let z_pred = z_robot + self.last_cmd_um_per_s * h;
        let e = if self.planning() {
            (r_now - k) - z_robot
        } else {
            (r_h - k) - z_pred
        };
        if self.p.ki_per_s2 > 0.0 {
            let lim = self.p.integral_max_um_per_s / self.p.ki_per_s2;
            self.integral_um = (self.integral_um + e * dt).clamp(-lim, lim);
        }
        if self.planning() {
            // Plan on the command period's grid only: a scan arriving
            // between two commands keeps the last one (a fresh plan for a
            // full step would break the acceleration limit). It does not
            // restart the period: until session 9 it did, so the tick
            // after such a scan kept the command too, and every scan
            // froze the plan for a whole extra period (30 -> 21.5 um max
            // on a strictly periodic seated pulse, seed 1).
            if dt < 0.75 * self.p.command_period_s && self.last_t_s.is_finite() {
                return TipVelocity {
                    vx_mm_per_s: 0.0,
                    vz_mm_per_s: self.last_cmd_um_per_s / UM_PER_MM,
                };
            }
            let Some(u) = self.planned(now_s, z_robot, k, r_now) else {
                return self.stop(now_s);
            };
            // The plan assumed a full step since the last command; after a
            // shorter one, change the command only as fast as allowed.
            let dv = self.p.accel_max_mm_per_s2 * UM_PER_MM * dt;
            let u = u.clamp(self.last_cmd_um_per_s - dv, self.last_cmd_um_per_s + dv);
            // No integral term: the plan starts from the last command and
            // corrects the measured position error itself (an integral on
            // top would integrate into the command twice).
            let v = u.clamp(
                -self.p.speed_max_mm_per_s * UM_PER_MM,
                self.p.speed_max_mm_per_s * UM_PER_MM,
            );
            if !v.is_finite() {
                return self.stop(now_s);
            }
            self.last_cmd_um_per_s = v;
            self.last_t_s = now_s;
            self.log_command(now_s, v);
            return TipVelocity {
                vx_mm_per_s: 0.0,
                vz_mm_per_s: v / UM_PER_MM,
            };
        }
        // Velocity feedforward: the acceleration term over the horizon is
        // weighted by `ff_accel_weight` (0: velocity now, 1: full
        // extrapolation); a white-jerk model's acceleration is the noisiest
        // state, and over-extrapolating it overshoots on sharp heartbeats.
        let w = self.p.ff_accel_weight;
        let v_ff = v_now + w * (v_h - v_now);
        let mut v = v_ff + self.p.kp_per_s * e + self.p.ki_per_s2 * self.integral_um;
        let vmax = self.p.speed_max_mm_per_s * UM_PER_MM;
        let amax = self.p.accel_max_mm_per_s2 * UM_PER_MM;
        if dt > 0.0 {
            let dv = amax * dt;
            v = v.clamp(self.last_cmd_um_per_s - dv, self.last_cmd_um_per_s + dv);
        }
        v = v.clamp(-vmax, vmax);
        if !v.is_finite() {
            return self.stop(now_s);
        }
        self.last_cmd_um_per_s = v;
        self.last_t_s = now_s;
        self.log_command(now_s, v);
        TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: v / UM_PER_MM,
        }
    }

    /// The slow outer loop: shifts the anchor so that the OCT-measured
    /// distance (or relative depth) returns to its reference.
    fn outer_loop(&mut self, m: &ScanMeasurement, dt_s: f64) {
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
            self.outer_ref = match m.relative_depth {
                Some(d) if d > 0.0 => Some(OuterRef::RelativeDepth(d)),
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
                    self.speed_sum.0 += v.abs();
                    self.speed_sum.1 += 1.0;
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

    fn anchor(&mut self, now_s: f64, _m: &ScanMeasurement, robot: Option<TipPosition>) {
        self.anchor_um = None;
        self.anchor_refine = None;
        let z = robot
            .filter(|r| r.z_um.is_finite() && r.t_s.is_finite())
            .map(|r| r.z_um);
        self.anchor_at = Some((now_s, z));
        self.outer_ref = None;
        self.integral_um = 0.0;
    }

    fn retina_velocity_um_per_s(&self, now_s: f64) -> Option<f64> {
        if now_s - self.est.time_s() > self.p.coast_max_s {
            return None;
        }
        self.est.predict(now_s + self.p.horizon_s).map(|x| x.1)
    }

    fn retina_prediction_um(&self, now_s: f64) -> Option<f64> {
        if now_s - self.est.time_s() > self.p.coast_max_s {
            return None;
        }
        self.est.predict(now_s + self.p.horizon_s).map(|x| x.0)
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
        self.planner.reset();
        self.sent_log = [(f64::NEG_INFINITY, 0.0); LOG];
        self.model_v_um_per_s = 0.0;
        self.model_t_s = f64::NAN;
        self.still_um = (0.0, 0.0, f64::NEG_INFINITY);
        self.anchor_refine = None;
        self.anchor_at = None;
        self.speed_sum = (0.0, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_core::Rng;
    use mocomp_perception::RetinaObservation;

    fn scan(t0: f64, f: &dyn Fn(f64) -> f64, rng: &mut Rng) -> ScanMeasurement {
        let mut o = RetinaObservation::EMPTY;
        o.n = 5;
        for b in 0..5 {
            let t = t0 + 0.01 + 0.02 * b as f64;
            o.t_s[b] = t;
            o.dz_um[b] = f(t) + rng.gauss(0.0, 0.4);
            o.columns[b] = 700;
        }
        ScanMeasurement {
            ilm_median_um: Some(f(t0 + 0.05)),
            ilm_points: 1000,
            ilm_coverage: 0.8,
            rpe_coverage: 0.8,
            retina: o,
            ..ScanMeasurement::empty(0, t0 + 0.05)
        }
    }

    /// The anchor refers to the instant compensation engaged (not to the
    /// first command after it), to the mean of the still robot's noisy
    /// encoder readings, and to the retina there as the next scan shows
    /// it: on a 100 um / 5 s sinusoid engaged at ten phases, the anchored
    /// distance is within 0.5 um of the true one (RMS < 0.25 um), a third
    /// of the error of the naive anchor (the prediction at the first
    /// command, 9 ms later, minus that command's one encoder reading).
    #[test]
    fn anchors_at_the_engagement_instant_on_the_mean_still_position() {
        let f = |t: f64| 100.0 * (std::f64::consts::TAU * t / 5.0).sin();
        let mut rng = Rng::new(8);
        let z0 = 250.0;
        let reading = |t: f64, rng: &mut Rng| TipPosition {
            t_s: t,
            x_um: 0.0,
            z_um: z0 + rng.gauss(0.0, 0.3),
        };
        let (mut worst, mut e2, mut naive2) = (0.0f64, 0.0, 0.0);
        for trial in 0..10 {
            let mut c = PredictiveController::new(PredictiveParams::default()).unwrap();
            // Warm-up: scans every 0.11 s, robot still; each processed
            // 15 ms after its last B-scan. Engagement at different phases.
            let mut t0 = 0.0;
            let t_end = 4.0 + 0.37 * trial as f64;
            while t0 < t_end {
                let m = scan(t0, &f, &mut rng);
                c.observe(t0 + 0.115, &m, Some(reading(t0 + 0.115, &mut rng)));
                t0 += 0.11;
            }
            let t_e = t0 - 0.11 + 0.116;
            let m = scan(t0 - 0.11, &f, &mut rng);
            c.anchor(t_e, &m, Some(reading(t_e, &mut rng)));
            let r_tick = reading(t_e + 0.009, &mut rng);
            let naive = c.est.predict(t_e + 0.009).unwrap().0 - r_tick.z_um;
            c.on_tick(t_e + 0.009, Some(r_tick));
            let next = scan(t0, &f, &mut rng);
            c.on_scan(t0 + 0.115, &next, Some(reading(t0 + 0.115, &mut rng)));
            let k = c.anchor_um.expect("anchored");
            let e = k - (f(t_e) - z0);
            worst = worst.max(e.abs());
            e2 += e * e;
            naive2 += (naive - (f(t_e) - z0)).powi(2);
        }
        let (rms, naive_rms) = ((e2 / 10.0).sqrt(), (naive2 / 10.0).sqrt());
        // Measured: worst 0.33, RMS 0.17; the naive anchor (prediction at
        // the first command, one reading): RMS 0.89.
        assert!(
            rms < 0.25 && rms < naive_rms / 3.0,
            "anchor RMS {rms:.2} um (naive {naive_rms:.2})"
        );
        assert!(worst < 0.5, "anchor off by {worst:.2} um");
    }

    /// The predictive controller declines a measured turning point after
    /// which it predicts the retina fast (the stroke a scan-late reversal
    /// lands in) and accepts one after which it predicts it slow: on a
    /// 100 um / 1 s sinusoid, ready 0.05 s before its top, not ready as it
    /// crosses the middle at full speed; with the check off
    /// (`engage_quiet_s` 0), ready at both. Never without a measured
    /// turning point, nor before the estimator's model has settled.
    #[test]
    fn engages_only_where_the_predicted_motion_is_slow() {
        let period = 1.0;
        let f = |t: f64| 100.0 * (std::f64::consts::TAU * t / period).sin();
        for quiet in [0.15, 0.0] {
            let mut rng = Rng::new(3);
            let mut c = PredictiveController::new(PredictiveParams {
                engage_quiet_s: quiet,
                ..Default::default()
            })
            .unwrap();
            let mut t0 = 0.0;
            while t0 < 6.0 {
                let m = scan(t0, &f, &mut rng);
                c.observe(t0 + 0.115, &m, None);
                t0 += 0.11;
            }
            assert!(c.est.is_locked(), "locked on the sinusoid");
            // Next top of the sinusoid after the last scan, and the zero
            // crossing (full speed) a quarter period later.
            let top = ((t0 / period).floor() + 1.25) * period;
            let fast = top + 0.25 * period;
            assert!(
                c.ready(top - 0.05, true),
                "quiet {quiet}: slow ahead of the top"
            );
            assert_eq!(
                c.ready(fast - 0.05, true),
                quiet == 0.0,
                "quiet {quiet}: full speed at the zero crossing"
            );
            assert!(
                !c.ready(top - 0.05, false),
                "quiet {quiet}: no turning point"
            );
            // Not before the estimator has kept its model for the scans
            // asked for.
            let settled = c.est.model_in_use_for();
            assert!(settled >= 5, "model in use for {settled} scans");
            c.p.engage_settled_scans = settled + 1;
            assert!(
                !c.ready(top - 0.05, true),
                "quiet {quiet}: bank not settled"
            );
        }
    }
}
