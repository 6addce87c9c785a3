//! Parameters of the predictive controller and their ranges.

use super::identify::RobotModel;
use crate::estimator::EstimatorParams;
use crate::planner::{PlannerModel, PLAN_STEPS};
use crate::{check, ControlError};
use mocomp_core::UM_PER_MM;
use serde::{Deserialize, Serialize};

/// Default weight of the predicted acceleration in the velocity
/// feedforward: full extrapolation over the horizon.
const FFW: f64 = 1.0;

/// Parameters of the predictive controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredictiveParams {
    /// The retinal motion estimator.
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
    /// Identify the robot's latency, time constant and acceleration limit
    /// online from the encoder against the commands (`identify.rs`) and
    /// use them instead of `robot_latency_s`, `robot_tau_s`, `horizon_s`
    /// (their sum) and, where lower, `accel_max_mm_per_s2`; until the robot
    /// has moved enough to tell, the configured ones.
    pub identify_robot: bool,
    /// Planner: weights along the plan fall off with this time constant, s.
    pub plan_trust_s: f64,
    /// Planner: how far ahead it plans, s (whole command periods, at most
    /// `PLAN_STEPS` of them).
    pub plan_horizon_s: f64,
    /// Planner: cost of a full-acceleration step, um^2 (smoothness).
    pub plan_accel_cost_um2: f64,
    /// Engage only at a turning point after which the predicted retinal
    /// speed stays at most the motion's mean speed for this long, s (0:
    /// at any turning point). The measured turning point comes a scan
    /// late; on a heartbeat the stroke after it may then be under way and
    /// a still robot cannot catch it (physio-seated, engaging at any
    /// turning point: 7 of 20 seeds had their max error within 1 s of
    /// engaging).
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
            identify_robot: true,
            plan_trust_s: 0.2,
            plan_horizon_s: 0.32,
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
        check(
            "controller.plan_horizon_s",
            self.plan_horizon_s,
            0.001,
            10.0,
        )?;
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

    /// The planner's robot model and cost, in the planner's units.
    pub(super) fn planner_model(&self) -> PlannerModel {
        self.planner_model_for(self.robot_model())
    }

    /// The configured robot model.
    pub(super) fn robot_model(&self) -> RobotModel {
        RobotModel {
            latency_s: self.robot_latency_s,
            tau_s: self.robot_tau_s,
            accel_max_mm_per_s2: self.accel_max_mm_per_s2,
        }
    }

    /// The planner's model and cost for robot `m` (its acceleration limit
    /// capped by the configured one). A robot with less acceleration than
    /// configured needs proportionally longer for the same change of
    /// speed, so the plan looks ahead that much further, and further by
    /// any latency beyond the configured one (the plan's first steps are
    /// commands already in flight), up to `PLAN_STEPS`: a plan shorter than
    /// the manoeuvre brakes too late and overshoots.
    pub(super) fn planner_model_for(&self, m: RobotModel) -> PlannerModel {
        let accel = self.accel_max_mm_per_s2.min(m.accel_max_mm_per_s2);
        let horizon_s = self.plan_horizon_s * self.accel_max_mm_per_s2 / accel
            + (m.latency_s - self.robot_latency_s).max(0.0);
        PlannerModel {
            dt_s: self.command_period_s,
            latency_s: m.latency_s,
            tau_s: m.tau_s,
            accel_max_um_per_s2: accel * UM_PER_MM,
            trust_s: self.plan_trust_s,
            accel_cost_um2: self.plan_accel_cost_um2,
            steps: ((horizon_s / self.command_period_s).round() as usize).clamp(1, PLAN_STEPS),
        }
    }
}
