//! Parameters of the safety supervisor and their ranges.

use crate::{check, ControlError};
use serde::{Deserialize, Serialize};

/// Supervisor parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorParams {
    /// No valid scan for longer than this, s: ramp the command to zero.
    pub stale_s: f64,
    /// Duration of that ramp, s.
    pub stale_ramp_s: f64,
    /// No valid scan for longer than this, s: retract.
    pub retract_after_s: f64,
    /// How far to retract upward, um.
    pub retract_um: f64,
    /// Speed of the retraction and of driving the tip back up from the
    /// no-go depth, mm/s.
    pub retract_mm_per_s: f64,
    /// A scan with fewer ILM points is of low quality.
    pub min_ilm_points: usize,
    /// A scan with a smaller share of A-scans with an ILM point is of low
    /// quality.
    pub min_ilm_coverage: f64,
    /// Low-quality scans in a row the controller may coast through on its
    /// prediction before the supervisor holds.
    pub coast_scans: u32,
    /// Deepest relative depth of the tip (0 ILM, 1 RPE).
    pub no_go_depth: f64,
    /// Bound of the retina's speed, um/s: the worst case towards the tip
    /// between scans, and the largest plausible motion of the median ILM.
    pub retina_speed_bound_um_per_s: f64,
    /// Least worst-case retinal speed, however still the scans show the
    /// retina, um/s.
    pub min_retina_speed_um_per_s: f64,
    /// Jump of the median ILM allowed beyond the speed bound, um.
    pub jump_margin_um: f64,
    /// The tip must stay above the no-go depth over this horizon, s.
    pub horizon_s: f64,
    /// Worst-case motion window for driving the tip back up, s.
    pub drive_up_window_s: f64,
    pub speed_max_mm_per_s: f64,
    pub accel_max_mm_per_s2: f64,
    /// Hold when no robot position arrived for this long (s); 0: off (the
    /// twin's controllers dead-reckon through encoder dropouts).
    pub pose_timeout_s: f64,
}

impl Default for SupervisorParams {
    fn default() -> Self {
        Self {
            stale_s: 0.3,
            stale_ramp_s: 0.7,
            retract_after_s: 1.0,
            retract_um: 300.0,
            retract_mm_per_s: 0.3,
            min_ilm_points: 300,
            min_ilm_coverage: 0.05,
            coast_scans: 3,
            no_go_depth: 0.85,
            retina_speed_bound_um_per_s: 600.0,
            min_retina_speed_um_per_s: 50.0,
            jump_margin_um: 30.0,
            horizon_s: 0.1,
            drive_up_window_s: 0.15,
            speed_max_mm_per_s: 1.0,
            accel_max_mm_per_s2: 6.0,
            pose_timeout_s: 0.0,
        }
    }
}

impl SupervisorParams {
    /// Checks ranges; names the offending field.
    pub fn validate(&self) -> Result<(), ControlError> {
        check("supervisor.stale_s", self.stale_s, 0.0, 60.0)?;
        check("supervisor.pose_timeout_s", self.pose_timeout_s, 0.0, 60.0)?;
        check("supervisor.stale_ramp_s", self.stale_ramp_s, 0.0, 60.0)?;
        check(
            "supervisor.retract_after_s",
            self.retract_after_s,
            self.stale_s,
            600.0,
        )?;
        check("supervisor.retract_um", self.retract_um, 0.0, 10_000.0)?;
        check(
            "supervisor.retract_mm_per_s",
            self.retract_mm_per_s,
            1e-6,
            10.0,
        )?;
        check(
            "supervisor.min_ilm_coverage",
            self.min_ilm_coverage,
            0.0,
            1.0,
        )?;
        check(
            "supervisor.coast_scans",
            self.coast_scans as f64,
            0.0,
            1000.0,
        )?;
        if !(self.no_go_depth > 0.0 && self.no_go_depth < 1.0) {
            return Err(ControlError::Param(format!(
                "supervisor.no_go_depth must be a relative depth strictly between 0 (ILM) and 1 (RPE) (got {})",
                self.no_go_depth
            )));
        }
        check(
            "supervisor.retina_speed_bound_um_per_s",
            self.retina_speed_bound_um_per_s,
            0.0,
            1e5,
        )?;
        check(
            "supervisor.min_retina_speed_um_per_s",
            self.min_retina_speed_um_per_s,
            0.0,
            self.retina_speed_bound_um_per_s,
        )?;
        check("supervisor.jump_margin_um", self.jump_margin_um, 0.0, 1e4)?;
        check("supervisor.horizon_s", self.horizon_s, 1e-3, 10.0)?;
        check(
            "supervisor.drive_up_window_s",
            self.drive_up_window_s,
            0.0,
            10.0,
        )?;
        check(
            "supervisor.speed_max_mm_per_s",
            self.speed_max_mm_per_s,
            1e-6,
            10.0,
        )?;
        check(
            "supervisor.accel_max_mm_per_s2",
            self.accel_max_mm_per_s2,
            1e-6,
            1e4,
        )
    }
}
