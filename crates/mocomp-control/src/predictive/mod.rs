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
//!
//! Two control laws share the measurement, estimation and anchoring:
//! `planner_law.rs` (receding-horizon plan over the predicted goal, above
//! the retina) and `feedback_law.rs` (feedforward plus PI feedback, inside
//! it or with the planner off). `robot.rs` models the robot between
//! encoder readings, `anchor.rs` sets, refines and corrects the anchor,
//! `controller.rs` wires it all to [`Controller`](crate::Controller).

mod anchor;
mod controller;
mod feedback_law;
mod identify;
mod params;
mod planner_law;
mod robot;
#[cfg(test)]
mod tests;

pub use params::PredictiveParams;

use crate::estimator::RetinaEstimator;
use crate::planner::Planner;
use crate::{ControlError, TipPlace};
use anchor::{AnchorRefine, Engagement, SpeedSum};
use identify::{RobotIdentifier, RobotModel};
use mocomp_core::{TipPosition, TipVelocity, UM_PER_MM};
use robot::{SentCommand, StillReadings, LOG};

/// The predictive controller (see the module docs).
pub struct PredictiveController {
    p: PredictiveParams,
    est: RetinaEstimator,
    /// Anchor `K = r - z_robot` (um), set when compensation starts.
    anchor_um: Option<f64>,
    /// Reference of the outer loop: OCT distance or relative depth at start.
    outer_ref: Option<OuterRef>,
    /// Where the task put the tip at the last anchoring.
    place: TipPlace,
    integral_um: f64,
    last_robot: Option<TipPosition>,
    last_cmd_um_per_s: f64,
    last_t_s: f64,
    planner: Planner,
    /// The robot model in use: the configured one, or the identified one.
    robot_m: RobotModel,
    /// Online identification of the robot (`identify_robot`).
    id: Box<RobotIdentifier>,
    /// Commands sent, newest last, for the robot model.
    sent_log: [SentCommand; LOG],
    /// The robot model's actual velocity (um/s) at `model_t_s`.
    model_v_um_per_s: f64,
    model_t_s: f64,
    /// Encoder readings since the robot was last told to move. A still
    /// robot's position is their mean, so the anchor does not inherit one
    /// reading's noise.
    still_um: StillReadings,
    /// The anchor awaits refinement by the next scan.
    anchor_refine: Option<AnchorRefine>,
    /// Compensation was (re)started (`anchor`); the anchor refers to that
    /// instant, not to the first command after it (up to a command period
    /// later: ~5 um of heartbeat).
    anchor_at: Option<Engagement>,
    /// The estimated retinal speed at each scan from the estimator being
    /// ready to engagement: the motion's mean speed.
    speed_sum: SpeedSum,
}

/// What the outer loop holds.
#[derive(Debug, Clone, Copy, PartialEq)]
enum OuterRef {
    /// Tip-to-ILM distance (um) measured by the OCT.
    Distance(f64),
    /// Relative depth (0 ILM, 1 RPE) measured by the OCT.
    RelativeDepth(f64),
}

/// What both control laws act on at one command instant.
#[derive(Debug, Clone, Copy)]
struct CommandState {
    /// The robot's tip depth now (encoder or dead reckoning), um.
    z_robot: f64,
    /// Predicted retinal displacement and velocity now.
    r_now: f64,
    v_now: f64,
    /// Predicted retinal displacement and velocity one horizon ahead.
    r_h: f64,
    v_h: f64,
    /// The anchor `K`, um.
    k: f64,
    /// Time since the last command, s (0 for the first).
    dt: f64,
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
            place: TipPlace::AboveRetina,
            integral_um: 0.0,
            last_robot: None,
            last_cmd_um_per_s: 0.0,
            last_t_s: f64::NAN,
            planner: Planner::new(p.planner_model()),
            robot_m: p.robot_model(),
            id: Box::new(RobotIdentifier::new()),
            sent_log: [SentCommand::NONE; LOG],
            model_v_um_per_s: 0.0,
            model_t_s: f64::NAN,
            still_um: StillReadings::NONE,
            anchor_refine: None,
            anchor_at: None,
            speed_sum: SpeedSum::ZERO,
        })
    }

    /// The estimator (read-only), e.g. for logging.
    pub fn estimator(&self) -> &RetinaEstimator {
        &self.est
    }

    /// Whether the planner commands: above the retina only. Inside it the
    /// needle drags the tissue, so the measured retina responds to the
    /// robot's own motion; the planner's fast corrections then feed back
    /// through the tissue (200 injections: 2 into the vitreous, one of them
    /// a full-speed oscillation), the proportional law does not.
    fn planning(&self) -> bool {
        self.p.planner && !matches!(self.outer_ref, Some(OuterRef::RelativeDepth(_)))
    }

    /// The velocity command at `now_s`, by the control law in force.
    fn command(&mut self, now_s: f64, robot: Option<TipPosition>) -> TipVelocity {
        let Some(s) = self.command_state(now_s, robot) else {
            return self.stop(now_s);
        };
        if self.planning() {
            self.planner_command(now_s, &s)
        } else {
            self.feedback_command(now_s, &s)
        }
    }

    /// The robot's depth, the retina's prediction and the anchor at
    /// `now_s` (anchoring now if compensation just started); `None` where
    /// the controller must stop: no robot depth, no recent retina sample,
    /// no prediction.
    fn command_state(&mut self, now_s: f64, robot: Option<TipPosition>) -> Option<CommandState> {
        self.advance_model(now_s);
        let z_robot = self.robot_z(now_s, robot)?;
        if !self.est.is_ready() || now_s - self.est.time_s() > self.p.coast_max_s {
            return None;
        }
        let h = self.horizon_s();
        let sd = self.p.coast_sd_max_um;
        let (Some(now), Some(ahead)) = (
            self.est.predict_confidently(now_s, sd),
            self.est.predict_confidently(now_s + h, sd),
        ) else {
            return None;
        };
        let r_now = now.r_um;
        if self.anchor_um.is_none() {
            self.set_anchor(now_s, z_robot, r_now);
        }
        let k = self.anchor_um.unwrap_or(r_now - z_robot);
        let dt = if self.last_t_s.is_finite() {
            (now_s - self.last_t_s).clamp(0.0, 0.1)
        } else {
            0.0
        };
        Some(CommandState {
            z_robot,
            r_now,
            v_now: now.v_um_per_s,
            r_h: ahead.r_um,
            v_h: ahead.v_um_per_s,
            k,
            dt,
        })
    }

    /// Command-to-effect horizon, s: the configured one, or the identified
    /// robot's latency plus time constant.
    fn horizon_s(&self) -> f64 {
        if self.robot_m == self.p.robot_model() {
            self.p.horizon_s
        } else {
            self.robot_m.latency_s + self.robot_m.tau_s
        }
    }

    /// The acceleration limit of the commands, um/s^2: the configured one,
    /// or the identified robot's where lower.
    fn accel_max_um_per_s2(&self) -> f64 {
        self.p
            .accel_max_mm_per_s2
            .min(self.robot_m.accel_max_mm_per_s2)
            * UM_PER_MM
    }

    /// Feeds an encoder reading to the identifier and, with
    /// `identify_robot`, adopts a newly identified model (the planner is
    /// rebuilt for it: no allocation, a few tens of microseconds).
    fn identify(&mut self, r: TipPosition) {
        if !self.p.identify_robot {
            return;
        }
        self.id.update(r.t_s, r.z_um, &self.sent_log);
        if let Some(m) = self.id.model().filter(|m| *m != self.robot_m) {
            self.robot_m = m;
            self.planner = self.planner.remodelled(self.p.planner_model_for(m));
        }
    }

    /// Integrates the position error `e` over `dt`, clamped so that the
    /// integral term stays within `integral_max_um_per_s`.
    fn integrate(&mut self, e: f64, dt: f64) {
        if self.p.ki_per_s2 > 0.0 {
            let lim = self.p.integral_max_um_per_s / self.p.ki_per_s2;
            self.integral_um = (self.integral_um + e * dt).clamp(-lim, lim);
        }
    }

    /// Sends `v` (um/s, already limited): records it for the robot model
    /// and the next command's limits; a non-finite one stops.
    fn send(&mut self, now_s: f64, v: f64) -> TipVelocity {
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

    /// Zero velocity (the safe state), remembered as the last command.
    fn stop(&mut self, now_s: f64) -> TipVelocity {
        self.last_cmd_um_per_s = 0.0;
        self.last_t_s = now_s;
        self.log_command(now_s, 0.0);
        self.planner.reset();
        TipVelocity::ZERO
    }
}
