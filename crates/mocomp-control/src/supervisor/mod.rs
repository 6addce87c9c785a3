//! The safety supervisor: sits between any controller and the robot and
//! overrides commands that the data cannot justify.
//!
//! Rules, in priority order:
//! 1. **Stale data**: no valid scan for more than `stale_s` -> ramp the
//!    command linearly to zero over `stale_ramp_s`; none for more than `retract_after_s`
//!    -> retract `retract_um` upward at `retract_mm_per_s`, then hold.
//! 2. **Low quality** (too few ILM points, coverage too low, or every retinal
//!    sample rejected as an implausible jump): the controller may coast on
//!    its prediction for at most `coast_scans` scans, then the supervisor
//!    holds (zero velocity) until a good scan arrives.
//! 3. **No-go depth**: the tip never goes deeper than `no_go_depth` (relative
//!    depth, 0 ILM, 1 RPE; default 0.85). The tip's depth now is the last
//!    scan's, plus the robot's motion since, plus the worst-case retinal
//!    motion towards the tip since (`retina_speed_bound_um_per_s`); downward
//!    velocity is capped so that the tip stays above the limit over
//!    `horizon_s`, and above the limit it is driven back up.
//! 4. **Pose lost** (only when `pose_timeout_s > 0`, as the ROS node sets
//!    it): no robot position for longer than that -> hold (zero velocity),
//!    since the command can no longer be anchored.
//! 5. **Limits**: speed and acceleration.
//!
//! Every rule that changes a command is counted once per episode (when it
//! becomes active) and reported with its reason.
//!
//! Files: `reason.rs` (the reasons), `params.rs` (the rules' parameters),
//! `scan.rs` (judging scans, locating the tip), `filter.rs` (the rules
//! applied to each command).

mod filter;
mod params;
mod reason;
mod scan;
#[cfg(test)]
mod tests;

pub use params::SupervisorParams;
pub use reason::{Reason, ReasonSet};

use crate::ControlError;
use mocomp_core::TipVelocity;

/// The last scan that showed where the tip is inside the retina.
#[derive(Debug, Clone, Copy, PartialEq)]
struct DepthFix {
    t_s: f64,
    /// Tip depth below the ILM, um.
    depth_um: f64,
    /// ILM -> RPE thickness under the tip, um.
    thickness_um: f64,
    robot_z_um: f64,
    /// Median ILM depth of that scan, um: later good scans tell how far
    /// the retina has moved since, even while the tip is out of view.
    ilm_median_um: Option<f64>,
}

/// The median ILM of a good scan.
#[derive(Debug, Clone, Copy, PartialEq)]
struct GoodScan {
    /// Mid-acquisition time of the scan, s.
    t_s: f64,
    /// Its median ILM depth, um.
    ilm_um: f64,
}

/// The supervisor (see the module docs).
#[derive(Debug, Clone)]
pub struct Supervisor {
    p: SupervisorParams,
    last_valid_t_s: f64,
    bad_scans: u32,
    fix: Option<DepthFix>,
    last_cmd: TipVelocity,
    last_t_s: f64,
    /// When the command last changed value.
    last_change_t_s: f64,
    retract_from_z_um: Option<f64>,
    active: ReasonSet,
    counts: [u64; 8],
    robot_z_um: Option<f64>,
    /// When the last robot position arrived.
    last_pose_t_s: f64,
    /// The last good scan.
    last_good: Option<GoodScan>,
    /// Recent peak retinal speed seen between good scans (decaying max).
    observed_speed: Option<f64>,
}

impl Supervisor {
    /// A supervisor; `start_s` counts as the time of the last valid data.
    pub fn new(p: SupervisorParams, start_s: f64) -> Result<Self, ControlError> {
        p.validate()?;
        Ok(Self {
            p,
            last_valid_t_s: start_s,
            bad_scans: 0,
            fix: None,
            last_cmd: TipVelocity::ZERO,
            last_t_s: f64::NAN,
            last_change_t_s: f64::NAN,
            retract_from_z_um: None,
            active: ReasonSet::EMPTY,
            counts: [0; 8],
            robot_z_um: None,
            last_pose_t_s: start_s,
            last_good: None,
            observed_speed: None,
        })
    }

    /// Interventions so far, per reason (episodes).
    pub fn counts(&self) -> impl Iterator<Item = (Reason, u64)> + '_ {
        Reason::ALL.iter().map(|&r| (r, self.counts[r as usize]))
    }

    /// Total interventions (episodes).
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }
}
