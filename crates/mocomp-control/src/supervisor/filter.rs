//! The rules applied to each command, in priority order (see the module
//! docs): stale data, low quality, no-go depth, pose lost, limits; and the
//! count of their episodes.

use super::{Reason, ReasonSet, Supervisor};
use mocomp_core::{TipPosition, TipVelocity, UM_PER_MM};

/// Longest stretch of unchanged commands the acceleration limit counts
/// towards the next change: one command period of the predictive
/// controller, so commands sent at that period are limited per period and
/// only re-sends in between stop counting (a 20 ms window let commands
/// after a held zero jump twice as far: 3 more injections into the
/// vitreous in the fault campaign, seeds 13-15).
const ACCEL_WINDOW_S: f64 = 0.01;

impl Supervisor {
    /// Filters a requested command at `now_s`; returns what to send and the
    /// rules that fired in this call.
    pub fn filter(
        &mut self,
        now_s: f64,
        requested: TipVelocity,
        robot: Option<TipPosition>,
    ) -> (TipVelocity, ReasonSet) {
        if let Some(r) = robot.filter(|r| r.z_um.is_finite()) {
            self.robot_z_um = Some(r.z_um);
            self.last_pose_t_s = now_s;
        }
        let dt = if self.last_t_s.is_finite() {
            (now_s - self.last_t_s).clamp(0.0, 0.1)
        } else {
            0.0
        };
        let mut fired = ReasonSet::EMPTY;
        let mut v = requested;
        if !v.is_finite() {
            v = TipVelocity::ZERO;
            fired.insert(Reason::NonFinite);
        }
        v = self.data_rules(now_s, v, &mut fired);
        v = self.no_go_depth(now_s, v, &mut fired);
        if self.p.pose_timeout_s > 0.0 && now_s - self.last_pose_t_s > self.p.pose_timeout_s {
            fired.insert(Reason::PoseLost);
            v = TipVelocity::ZERO;
        }
        v = Self::speed_limit(self.p.speed_max_mm_per_s, v, &mut fired);
        v = self.accel_limit(now_s, dt, v, &mut fired);
        self.count_episodes(fired);
        if v != self.last_cmd || !self.last_change_t_s.is_finite() {
            self.last_change_t_s = now_s;
        }
        self.last_cmd = v;
        self.last_t_s = now_s;
        (v, fired)
    }

    /// Stale data (ramp to zero, then retract) and low quality (hold).
    fn data_rules(&mut self, now_s: f64, mut v: TipVelocity, fired: &mut ReasonSet) -> TipVelocity {
        let age = now_s - self.last_valid_t_s;
        if age > self.p.retract_after_s {
            fired.insert(Reason::Retract);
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
            fired.insert(Reason::Stale);
            // Ramp the command down to zero over `stale_ramp_s`.
            let f = if self.p.stale_ramp_s > 0.0 {
                (1.0 - (age - self.p.stale_s) / self.p.stale_ramp_s).clamp(0.0, 1.0)
            } else {
                0.0
            };
            v.vz_mm_per_s *= f;
            v.vx_mm_per_s *= f;
        } else if self.bad_scans > self.p.coast_scans {
            fired.insert(Reason::LowQuality);
            v = TipVelocity::ZERO;
        }
        v
    }

    /// Caps a downward command so that the tip stays above the no-go depth
    /// over the horizon, under the worst-case retinal motion; drives it
    /// back up where it may be beyond.
    fn no_go_depth(&self, now_s: f64, mut v: TipVelocity, fired: &mut ReasonSet) -> TipVelocity {
        let (Some(f), Some(z)) = (self.fix, self.robot_z_um) else {
            return v;
        };
        let since = (now_s - f.t_s).max(0.0);
        // Worst-case retinal speed towards the tip: 1.5 x the recent peak
        // seen between good scans (at least the configured minimum), never
        // more than the configured bound; the bound itself until scans have
        // shown the motion.
        let bound = self
            .observed_speed
            .map_or(self.p.retina_speed_bound_um_per_s, |o| {
                (1.5 * o).max(self.p.min_retina_speed_um_per_s)
            })
            .min(self.p.retina_speed_bound_um_per_s);
        // The retina's motion since the fix is measured by every good scan
        // since (the median ILM; depth grows downward, so a retina moving
        // down leaves the tip shallower); only the time since the last good
        // scan needs the worst case (a worst case from the last scan that
        // showed the tip would freeze the robot whenever the tip stays out
        // of view for seconds).
        let (shift, since) = match (f.ilm_median_um, self.last_good) {
            (Some(i0), Some(g)) if g.t_s >= f.t_s => (g.ilm_um - i0, (now_s - g.t_s).max(0.0)),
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
        // worst-case retinal motion may be, beyond the limit; when only the
        // worst case over older data says so (a blackout), just stop going
        // deeper rather than pull out blindly. Upward commands below the
        // cap always pass.
        let recent = depth_measured + bound * since.min(self.p.drive_up_window_s);
        let floor = if recent > limit {
            -self.p.retract_mm_per_s * UM_PER_MM
        } else {
            0.0
        };
        let cap = vmax_down_um.max(floor);
        if vz_um > cap && depth_worst > -50.0 {
            fired.insert(Reason::NoGoDepth);
            v.vz_mm_per_s = cap / UM_PER_MM;
            v.vx_mm_per_s = 0.0;
        }
        v
    }

    /// Clamps each axis to `vmax` (mm/s).
    fn speed_limit(vmax: f64, mut v: TipVelocity, fired: &mut ReasonSet) -> TipVelocity {
        if v.vz_mm_per_s.abs() > vmax || v.vx_mm_per_s.abs() > vmax {
            fired.insert(Reason::SpeedLimit);
            v.vz_mm_per_s = v.vz_mm_per_s.clamp(-vmax, vmax);
            v.vx_mm_per_s = v.vx_mm_per_s.clamp(-vmax, vmax);
        }
        v
    }

    /// Limits the change from the last command to the acceleration limit,
    /// unless a safety rule fired (never slow a stop or a retraction).
    ///
    /// A command re-sent unchanged does not restart the acceleration
    /// budget's clock (a scan between two controller ticks re-sends the
    /// last command; the tick after it would otherwise be clipped, 208
    /// times in physio-seated seed 15). It accumulates over at most
    /// `ACCEL_WINDOW_S`, so a long hold licenses no step.
    fn accel_limit(
        &self,
        now_s: f64,
        dt: f64,
        mut v: TipVelocity,
        fired: &mut ReasonSet,
    ) -> TipVelocity {
        let dt_acc = if self.last_change_t_s.is_finite() {
            dt.max((now_s - self.last_change_t_s).clamp(0.0, ACCEL_WINDOW_S))
        } else {
            dt
        };
        if dt_acc > 0.0 {
            let dv = self.p.accel_max_mm_per_s2 * dt_acc;
            let (lz, lx) = (self.last_cmd.vz_mm_per_s, self.last_cmd.vx_mm_per_s);
            let safety = fired.intersects(ReasonSet::SAFETY);
            if !safety
                && ((v.vz_mm_per_s - lz).abs() > dv + 1e-12
                    || (v.vx_mm_per_s - lx).abs() > dv + 1e-12)
            {
                fired.insert(Reason::AccelLimit);
                v.vz_mm_per_s = v.vz_mm_per_s.clamp(lz - dv, lz + dv);
                v.vx_mm_per_s = v.vx_mm_per_s.clamp(lx - dv, lx + dv);
            }
        }
        v
    }

    /// Counts each rule once per episode: when it becomes active.
    fn count_episodes(&mut self, fired: ReasonSet) {
        for r in fired.without(self.active).iter() {
            self.counts[r as usize] += 1;
        }
        self.active = fired;
    }
}
