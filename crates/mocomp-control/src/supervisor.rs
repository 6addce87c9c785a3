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

use crate::{check, ControlError};
use mocomp_core::{TipPosition, TipVelocity, UM_PER_MM};
use mocomp_perception::ScanMeasurement;
use serde::{Deserialize, Serialize};

/// Why the supervisor intervened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// No valid scan for too long: ramping to zero.
    Stale,
    /// Still no valid scan: retracting.
    Retract,
    /// Too many low-quality scans in a row: holding.
    LowQuality,
    /// The no-go depth capped a downward command.
    NoGoDepth,
    /// Speed limit.
    SpeedLimit,
    /// Acceleration limit.
    AccelLimit,
    /// A non-finite command was replaced by zero.
    NonFinite,
    /// No robot position for too long: holding.
    PoseLost,
}

impl Reason {
    /// All reasons, in report order.
    pub const ALL: [Reason; 8] = [
        Reason::Stale,
        Reason::Retract,
        Reason::LowQuality,
        Reason::NoGoDepth,
        Reason::SpeedLimit,
        Reason::AccelLimit,
        Reason::NonFinite,
        Reason::PoseLost,
    ];
    /// Snake-case name for logs and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Reason::Stale => "stale_data",
            Reason::Retract => "retract",
            Reason::LowQuality => "low_quality",
            Reason::NoGoDepth => "no_go_depth",
            Reason::SpeedLimit => "speed_limit",
            Reason::AccelLimit => "accel_limit",
            Reason::NonFinite => "non_finite",
            Reason::PoseLost => "pose_lost",
        }
    }
    fn bit(self) -> u8 {
        1 << (self as u8)
    }
    /// This reason's bit in the `fired` set returned by
    /// [`Supervisor::filter`].
    pub fn bit_mask(self) -> u8 {
        self.bit()
    }
}

/// Supervisor parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorParams {
    pub stale_s: f64,
    pub stale_ramp_s: f64,
    pub retract_after_s: f64,
    pub retract_um: f64,
    pub retract_mm_per_s: f64,
    pub min_ilm_points: usize,
    pub min_ilm_coverage: f64,
    pub coast_scans: u32,
    pub no_go_depth: f64,
    pub retina_speed_bound_um_per_s: f64,
    pub min_retina_speed_um_per_s: f64,
    pub jump_margin_um: f64,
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

/// Longest stretch of unchanged commands the acceleration limit counts
/// towards the next change: one command period of the predictive
/// controller, so commands sent at that period are limited as before and
/// only re-sends in between stop counting (20 ms let commands after a held
/// zero jump twice as far; 3 more injections into the vitreous in the
/// fault campaign, seeds 13-15).
pub const ACCEL_WINDOW_S: f64 = 0.01;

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
    active: u8,
    counts: [u64; 8],
    robot_z_um: Option<f64>,
    /// When the last robot position arrived.
    last_pose_t_s: f64,
    /// (time, median ILM) of the last good scan.
    last_good: Option<(f64, f64)>,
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
            active: 0,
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

    /// Takes a processed scan: judges its quality (enough ILM, and no
    /// implausible jump of the median ILM: more than the retina could move
    /// at `retina_speed_bound_um_per_s` since the last good scan, plus
    /// `jump_margin_um`) and records where the tip is. Returns whether the
    /// scan was good (a task's own state machine, such as the insertion's,
    /// must not act on a bad one).
    pub fn on_scan(&mut self, now_s: f64, m: &ScanMeasurement, robot: Option<TipPosition>) -> bool {
        let enough =
            m.ilm_points >= self.p.min_ilm_points && m.ilm_coverage >= self.p.min_ilm_coverage;
        let plausible = match (m.ilm_median_um, self.last_good) {
            (Some(z), Some((t0, z0))) => {
                (z - z0).abs()
                    <= self.p.retina_speed_bound_um_per_s * (m.t_mid_s - t0).abs()
                        + self.p.jump_margin_um
            }
            (Some(_), None) => true,
            (None, _) => false,
        };
        let good = enough && plausible;
        if let (true, Some(z), Some((t0, z0))) = (good, m.ilm_median_um, self.last_good) {
            let dt = (m.t_mid_s - t0).abs();
            if dt > 1e-3 {
                let speed = (z - z0).abs() / dt;
                self.observed_speed =
                    Some(self.observed_speed.map_or(speed, |o| speed.max(o * 0.99)));
            }
        }
        if good {
            self.last_valid_t_s = now_s;
            self.bad_scans = 0;
            self.retract_from_z_um = None;
            self.last_good = m.ilm_median_um.map(|z| (m.t_mid_s, z));
        } else {
            self.bad_scans = self.bad_scans.saturating_add(1);
            // A persistent new level is real: re-baseline on it.
            if enough && self.bad_scans > self.p.coast_scans + 1 {
                self.last_good = m.ilm_median_um.map(|z| (m.t_mid_s, z));
            }
        }
        if let Some(r) = robot {
            self.robot_z_um = Some(r.z_um);
        }
        if let (Some(tip), Some(i), Some(r), Some(z)) = (
            m.tip,
            m.ilm_under_tip_um,
            m.rpe_under_tip_um,
            self.robot_z_um,
        ) {
            if good && r - i > 1.0 {
                self.fix = Some(DepthFix {
                    t_s: m.t_mid_s.min(now_s),
                    depth_um: tip.z_um - i,
                    thickness_um: r - i,
                    robot_z_um: z,
                    ilm_median_um: m.ilm_median_um,
                });
            }
        }
        good
    }

    /// Filters a requested command at `now_s`; returns what to send and the
    /// rules that fired in this call (bit set).
    pub fn filter(
        &mut self,
        now_s: f64,
        requested: TipVelocity,
        robot: Option<TipPosition>,
    ) -> (TipVelocity, u8) {
        if let Some(r) = robot.filter(|r| r.z_um.is_finite()) {
            self.robot_z_um = Some(r.z_um);
            self.last_pose_t_s = now_s;
        }
        let dt = if self.last_t_s.is_finite() {
            (now_s - self.last_t_s).clamp(0.0, 0.1)
        } else {
            0.0
        };
        let mut fired = 0u8;
        let mut v = requested;
        if !v.is_finite() {
            v = TipVelocity::ZERO;
            fired |= Reason::NonFinite.bit();
        }
        let age = now_s - self.last_valid_t_s;
        if age > self.p.retract_after_s {
            fired |= Reason::Retract.bit();
            let z = self.robot_z_um.unwrap_or(0.0);
            let from = *self.retract_from_z_um.get_or_insert(z);
            // Upward is negative z.
            v = if z > from - self.p.retract_um && self.robot_z_um.is_some() {
                TipVelocity {
                    vx_mm_per_s: 0.0,
                    vz_mm_per_s: -self.p.retract_mm_per_s,
                }
            } else {
                TipVelocity::ZERO
            };
        } else if age > self.p.stale_s {
            fired |= Reason::Stale.bit();
            // Ramp the command down to zero over `stale_ramp_s`.
            let f = if self.p.stale_ramp_s > 0.0 {
                (1.0 - (age - self.p.stale_s) / self.p.stale_ramp_s).clamp(0.0, 1.0)
            } else {
                0.0
            };
            v.vz_mm_per_s *= f;
            v.vx_mm_per_s *= f;
        } else if self.bad_scans > self.p.coast_scans {
            fired |= Reason::LowQuality.bit();
            v = TipVelocity::ZERO;
        }
        // No-go depth.
        if let (Some(f), Some(z)) = (self.fix, self.robot_z_um) {
            let since = (now_s - f.t_s).max(0.0);
            // Worst-case retinal speed towards the tip: 1.5 x the recent
            // peak seen between good scans (at least the configured
            // minimum), never more than the configured bound; the bound
            // itself until scans have shown the motion.
            let bound = self
                .observed_speed
                .map_or(self.p.retina_speed_bound_um_per_s, |o| {
                    (1.5 * o).max(self.p.min_retina_speed_um_per_s)
                })
                .min(self.p.retina_speed_bound_um_per_s);
            // The retina's motion since the fix is measured by every good
            // scan since (the median ILM; depth grows downward, so a retina
            // moving down leaves the tip shallower); only the time since the
            // last good scan needs the worst case. (Until session 5 the
            // worst case ran from the last scan that showed the tip: a tip
            // out of view for seconds then froze the robot.)
            let (shift, since) = match (f.ilm_median_um, self.last_good) {
                (Some(i0), Some((t_ilm, i1))) if t_ilm >= f.t_s => {
                    (i1 - i0, (now_s - t_ilm).max(0.0))
                }
                _ => (0.0, since),
            };
            let depth_measured = f.depth_um + (z - f.robot_z_um) - shift;
            let depth_worst = depth_measured + bound * since;
            let limit = self.p.no_go_depth * f.thickness_um;
            let h = self.p.horizon_s;
            // depth_worst already assumes the worst retinal motion since the
            // fix; over the horizon the tip may then move at most this fast.
            let vmax_down_um = (limit - depth_worst) / h;
            let vz_um = v.vz_mm_per_s * UM_PER_MM;
            // Drive back up when the tip is, or within one scan period of
            // worst-case retinal motion may be, beyond the limit; when only
            // the worst case over older data says so (a blackout), just stop
            // going deeper rather than pull out blindly. Upward commands
            // below the cap always pass.
            let recent = depth_measured + bound * since.min(self.p.drive_up_window_s);
            let floor = if recent > limit {
                -self.p.retract_mm_per_s * UM_PER_MM
            } else {
                0.0
            };
            let cap = vmax_down_um.max(floor);
            if vz_um > cap && depth_worst > -50.0 {
                fired |= Reason::NoGoDepth.bit();
                v.vz_mm_per_s = cap / UM_PER_MM;
                v.vx_mm_per_s = 0.0;
            }
        }
        if self.p.pose_timeout_s > 0.0 && now_s - self.last_pose_t_s > self.p.pose_timeout_s {
            fired |= Reason::PoseLost.bit();
            v = TipVelocity::ZERO;
        }
        // Limits.
        let vmax = self.p.speed_max_mm_per_s;
        if v.vz_mm_per_s.abs() > vmax || v.vx_mm_per_s.abs() > vmax {
            fired |= Reason::SpeedLimit.bit();
            v.vz_mm_per_s = v.vz_mm_per_s.clamp(-vmax, vmax);
            v.vx_mm_per_s = v.vx_mm_per_s.clamp(-vmax, vmax);
        }
        // A command re-sent unchanged does not restart the acceleration
        // budget's clock (a scan between two controller ticks re-sends
        // the last command; the tick after it would otherwise be clipped,
        // 208 times in physio-seated seed 15, session 9). It accumulates
        // over at most `ACCEL_WINDOW_S`, so a long hold licenses no step.
        let dt_acc = if self.last_change_t_s.is_finite() {
            dt.max((now_s - self.last_change_t_s).clamp(0.0, ACCEL_WINDOW_S))
        } else {
            dt
        };
        if dt_acc > 0.0 {
            let dv = self.p.accel_max_mm_per_s2 * dt_acc;
            let (lz, lx) = (self.last_cmd.vz_mm_per_s, self.last_cmd.vx_mm_per_s);
            // Never slow a stop or a retraction: safety rules win.
            let safety = fired
                & (Reason::Stale.bit()
                    | Reason::Retract.bit()
                    | Reason::LowQuality.bit()
                    | Reason::NoGoDepth.bit()
                    | Reason::PoseLost.bit())
                != 0;
            if !safety
                && ((v.vz_mm_per_s - lz).abs() > dv + 1e-12
                    || (v.vx_mm_per_s - lx).abs() > dv + 1e-12)
            {
                fired |= Reason::AccelLimit.bit();
                v.vz_mm_per_s = v.vz_mm_per_s.clamp(lz - dv, lz + dv);
                v.vx_mm_per_s = v.vx_mm_per_s.clamp(lx - dv, lx + dv);
            }
        }
        // Count episodes.
        let new = fired & !self.active;
        for r in Reason::ALL {
            if new & r.bit() != 0 {
                self.counts[r as usize] += 1;
            }
        }
        self.active = fired;
        if v != self.last_cmd || !self.last_change_t_s.is_finite() {
            self.last_change_t_s = now_s;
        }
        self.last_cmd = v;
        self.last_t_s = now_s;
        (v, fired)
    }

    /// The reasons encoded in a `fired` bit set.
    pub fn reasons(fired: u8) -> impl Iterator<Item = Reason> {
        Reason::ALL
            .into_iter()
            .filter(move |r| fired & r.bit() != 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_perception::{RetinaObservation, TipEstimate};

    fn scan(t: f64, ilm_points: usize, tip_depth_um: Option<f64>) -> ScanMeasurement {
        ScanMeasurement {
            seq: 0,
            t_mid_s: t,
            ilm_median_um: Some(1000.0),
            ilm_points,
            ilm_coverage: ilm_points as f64 / 5000.0,
            rpe_coverage: 0.5,
            needle_points: 100,
            tip: tip_depth_um.map(|d| TipEstimate {
                x_um: 2000.0,
                z_um: 1000.0 + d,
                inliers: 100,
                slope_dx_dz: 0.6,
            }),
            ilm_under_tip_um: Some(1000.0),
            rpe_under_tip_um: Some(1400.0),
            relative_depth: tip_depth_um.map(|d| d / 400.0),
            retina: RetinaObservation::EMPTY,
        }
    }

    fn robot(t: f64, z: f64) -> Option<TipPosition> {
        Some(TipPosition {
            t_s: t,
            x_um: 0.0,
            z_um: z,
        })
    }

    const DOWN: TipVelocity = TipVelocity {
        vx_mm_per_s: 0.0,
        vz_mm_per_s: 0.1,
    };

    #[test]
    fn stale_data_ramps_to_zero_then_retracts() {
        let p = SupervisorParams {
            stale_ramp_s: 0.3,
            ..Default::default()
        };
        let mut s = Supervisor::new(p, 0.0).unwrap();
        s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
        let (v, f) = s.filter(0.2, DOWN, robot(0.2, 0.0));
        assert_eq!((v, f), (DOWN, 0));
        let (v, f) = s.filter(0.45, DOWN, robot(0.45, 0.0));
        assert!(
            (v.vz_mm_per_s - 0.05).abs() < 1e-9,
            "half-way down the ramp: {v:?}"
        );
        assert!(Supervisor::reasons(f).any(|r| r == Reason::Stale));
        let (v, _) = s.filter(0.7, DOWN, robot(0.7, 0.0));
        assert_eq!(v, TipVelocity::ZERO);
        let (v, f) = s.filter(1.1, DOWN, robot(1.1, 0.0));
        assert!(v.vz_mm_per_s < 0.0, "retracts upward: {v:?}");
        assert!(Supervisor::reasons(f).any(|r| r == Reason::Retract));
        // Retracted far enough: holds.
        let (v, _) = s.filter(2.5, DOWN, robot(2.5, -301.0));
        assert_eq!(v, TipVelocity::ZERO);
        let c: Vec<_> = s.counts().filter(|c| c.1 > 0).collect();
        assert_eq!(c, vec![(Reason::Stale, 1), (Reason::Retract, 1)]);
    }

    #[test]
    fn a_pose_that_stops_arriving_holds_the_robot() {
        let p = SupervisorParams {
            pose_timeout_s: 0.3,
            ..Default::default()
        };
        let mut s = Supervisor::new(p, 0.0).unwrap();
        let mut t = 0.0;
        s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
        let (v, f) = s.filter(0.05, DOWN, robot(0.05, 0.0));
        assert_eq!((v, f), (DOWN, 0));
        // Scans keep coming, the pose stops.
        for _ in 0..6 {
            t += 0.1;
            s.on_scan(t, &scan(t, 3000, None), None);
            let (v, f) = s.filter(t, DOWN, None);
            if t - 0.05 > 0.3 + 1e-9 {
                assert_eq!(v, TipVelocity::ZERO, "holds at t = {t}");
                assert!(Supervisor::reasons(f).any(|r| r == Reason::PoseLost));
            } else {
                assert_eq!(v, DOWN, "still within the timeout at t = {t}");
            }
        }
        // The pose is back: commands pass again (ramping up at the
        // acceleration limit, not jumping).
        let (v, _) = s.filter(t + 0.01, DOWN, robot(t + 0.01, 0.0));
        assert!(v.vz_mm_per_s > 0.0 && v.vz_mm_per_s <= DOWN.vz_mm_per_s);
        assert_eq!(
            s.counts().find(|c| c.0 == Reason::PoseLost).map(|c| c.1),
            Some(1)
        );
        // Off by default: the twin's controllers ride through dropouts.
        let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
        s.on_scan(0.0, &scan(0.0, 3000, None), None);
        assert_eq!(s.filter(0.2, DOWN, None).0, DOWN);
        let bad = SupervisorParams {
            pose_timeout_s: -1.0,
            ..Default::default()
        };
        assert!(Supervisor::new(bad, 0.0).is_err());
    }

    #[test]
    fn an_unchanged_resend_does_not_restart_the_acceleration_clock() {
        let step = TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: 0.05,
        };
        let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
        s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
        assert_eq!(s.filter(0.0, TipVelocity::ZERO, robot(0.0, 0.0)).1, 0);
        // A scan 5 ms later re-sends zero; the tick 10 ms after the last
        // change may change the command by 6 mm/s^2 x 10 ms = 0.06 mm/s.
        assert_eq!(s.filter(0.005, TipVelocity::ZERO, robot(0.005, 0.0)).1, 0);
        assert_eq!(s.filter(0.01, step, robot(0.01, 0.0)), (step, 0));
        // After a long hold only the window counts: 6 x 0.01 = 0.06 mm/s.
        let big = TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: 1.0,
        };
        for k in 1..=10 {
            let t = 0.01 + 0.1 * k as f64;
            s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
            s.filter(t, step, robot(t, 0.0));
        }
        let (v, f) = s.filter(1.02, big, robot(1.02, 0.0));
        assert!(Supervisor::reasons(f).any(|r| r == Reason::AccelLimit));
        assert!((v.vz_mm_per_s - (0.05 + 6.0 * 0.01)).abs() < 1e-9, "{v:?}");
    }

    #[test]
    fn low_quality_coasts_then_holds() {
        let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
        let mut t = 0.0;
        s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
        for k in 0..5 {
            t += 0.05;
            s.on_scan(t, &scan(t, 10, None), robot(t, 0.0));
            let (v, _) = s.filter(t, DOWN, robot(t, 0.0));
            if k < 3 {
                assert_eq!(v, DOWN, "coasts on scan {k}");
            } else {
                assert_eq!(v, TipVelocity::ZERO, "holds on scan {k}");
            }
        }
        // An implausible jump of the median ILM counts as low quality too.
        let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
        s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
        for k in 1..=4 {
            let t = 0.05 * k as f64;
            let mut m = scan(t, 3000, None);
            m.ilm_median_um = Some(1200.0); // 200 um in 50 ms: impossible
            s.on_scan(t, &m, robot(t, 0.0));
        }
        assert_eq!(s.filter(0.2, DOWN, robot(0.2, 0.0)).0, TipVelocity::ZERO);
        t = 0.25;
        s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
        assert_eq!(s.filter(t, DOWN, robot(t, 0.0)).0, DOWN);
    }

    #[test]
    fn no_go_depth_holds_against_a_controller_that_pushes_deeper() {
        let p = SupervisorParams {
            accel_max_mm_per_s2: 100.0,
            ..Default::default()
        };
        let mut s = Supervisor::new(p, 0.0).unwrap();
        // Tip 200 um below the ILM of a 400 um retina (relative depth 0.5).
        let (mut z, mut t) = (0.0, 0.0);
        s.on_scan(t, &scan(t, 3000, Some(200.0)), robot(t, z));
        let mut deepest: f64 = 0.0;
        for _ in 0..5000 {
            t += 0.001;
            let (v, _) = s.filter(t, DOWN, robot(t, z));
            z += v.vz_mm_per_s * UM_PER_MM * 0.001;
            // New scans every 0.1 s show the true depth (static retina).
            if ((t * 1000.0).round() as u64).is_multiple_of(100) {
                s.on_scan(t, &scan(t, 3000, Some(200.0 + z)), robot(t, z));
            }
            deepest = deepest.max(200.0 + z);
        }
        assert!(
            deepest / 400.0 <= 0.85,
            "reached relative depth {}",
            deepest / 400.0
        );
        assert!(deepest / 400.0 > 0.5, "it did move down first");
        assert!(s.counts().any(|(r, n)| r == Reason::NoGoDepth && n > 0));
    }

    /// The tip leaves the image (no tip in the scans) 300 um above the
    /// retina while the retina keeps moving and good scans keep coming: the
    /// retina's measured motion keeps the depth estimate current, so the
    /// robot may keep following it (it froze when the worst case ran from
    /// the last scan that showed the tip).
    #[test]
    fn a_tip_out_of_view_above_a_moving_retina_is_not_frozen() {
        let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
        s.on_scan(0.0, &scan(0.0, 3000, Some(-300.0)), robot(0.0, 0.0));
        let mut t = 0.0;
        let mut blocked = 0;
        for k in 1..=100 {
            t = 0.1 * k as f64;
            // The retina moves +-40 um; the tip is never seen again.
            let mut m = scan(t, 3000, None);
            let ilm = 1000.0 + 40.0 * (std::f64::consts::TAU * t).sin();
            m.ilm_median_um = Some(ilm);
            s.on_scan(t, &m, robot(t, 0.0));
            let (v, _) = s.filter(t + 0.01, DOWN, robot(t + 0.01, 0.0));
            if v.vz_mm_per_s < DOWN.vz_mm_per_s {
                blocked += 1;
            }
        }
        assert_eq!(blocked, 0, "{blocked} of 100 downward commands blocked");
        // Upward commands always pass the no-go rule (0.1 s later, so the
        // acceleration limit does not bind either).
        let up = TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: -0.05,
        };
        let (v, f) = s.filter(t + 0.11, up, robot(t + 0.11, 0.0));
        assert_eq!((v, f), (up, 0));
    }

    #[test]
    fn limits_and_non_finite() {
        let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
        s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
        let fast = TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: 5.0,
        };
        let (v, f) = s.filter(0.0, fast, robot(0.0, 0.0));
        assert_eq!(v.vz_mm_per_s, 1.0);
        assert!(Supervisor::reasons(f).any(|r| r == Reason::SpeedLimit));
        let (v, f) = s.filter(
            0.01,
            TipVelocity {
                vx_mm_per_s: 0.0,
                vz_mm_per_s: -1.0,
            },
            robot(0.01, 0.0),
        );
        assert!((v.vz_mm_per_s - 0.94).abs() < 1e-9, "{v:?}");
        assert!(Supervisor::reasons(f).any(|r| r == Reason::AccelLimit));
        let (v, f) = s.filter(
            0.02,
            TipVelocity {
                vx_mm_per_s: f64::NAN,
                vz_mm_per_s: 0.0,
            },
            robot(0.02, 0.0),
        );
        assert!(v.is_finite());
        assert!(Supervisor::reasons(f).any(|r| r == Reason::NonFinite));
    }

    #[test]
    fn bad_parameters_are_named() {
        for (p, name) in [
            (
                SupervisorParams {
                    no_go_depth: 1.2,
                    ..Default::default()
                },
                "no_go_depth",
            ),
            (
                SupervisorParams {
                    stale_s: -1.0,
                    ..Default::default()
                },
                "stale_s",
            ),
            (
                SupervisorParams {
                    speed_max_mm_per_s: f64::NAN,
                    ..Default::default()
                },
                "speed_max",
            ),
        ] {
            let e = Supervisor::new(p, 0.0).unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
        }
    }
}
