//! Judging each processed scan (enough ILM, no implausible jump) and
//! recording where it showed the tip, for the rules of `filter.rs`.

use super::{DepthFix, GoodScan, Supervisor};
use mocomp_core::TipPosition;
use mocomp_perception::ScanMeasurement;

impl Supervisor {
    /// Takes a processed scan: judges its quality (enough ILM, and no
    /// implausible jump of the median ILM: more than the retina could move
    /// at `retina_speed_bound_um_per_s` since the last good scan, plus
    /// `jump_margin_um`) and records where the tip is. Returns whether the
    /// scan was good (a task's own state machine, such as the insertion's,
    /// must not act on a bad one).
    pub fn on_scan(&mut self, now_s: f64, m: &ScanMeasurement, robot: Option<TipPosition>) -> bool {
        let enough =
            m.ilm_points >= self.p.min_ilm_points && m.ilm_coverage >= self.p.min_ilm_coverage;
        let good = enough && self.plausible(m);
        if good {
            self.observe_speed(m);
        }
        let this_scan = m.ilm_median_um.map(|z| GoodScan {
            t_s: m.t_mid_s,
            ilm_um: z,
        });
        if good {
            self.last_valid_t_s = now_s;
            self.bad_scans = 0;
            self.retract_from_z_um = None;
            self.last_good = this_scan;
        } else {
            self.bad_scans = self.bad_scans.saturating_add(1);
            // A persistent new level is real: re-baseline on it.
            if enough && self.bad_scans > self.p.coast_scans + 1 {
                self.last_good = this_scan;
            }
        }
        if let Some(r) = robot {
            self.robot_z_um = Some(r.z_um);
        }
        if good {
            self.locate_tip(now_s, m);
        }
        good
    }

    /// Whether the scan's median ILM lies within what the retina could
    /// have moved since the last good scan (any, without one; none without
    /// a median).
    fn plausible(&self, m: &ScanMeasurement) -> bool {
        match (m.ilm_median_um, self.last_good) {
            (Some(z), Some(g)) => {
                (z - g.ilm_um).abs()
                    <= self.p.retina_speed_bound_um_per_s * (m.t_mid_s - g.t_s).abs()
                        + self.p.jump_margin_um
            }
            (Some(_), None) => true,
            (None, _) => false,
        }
    }

    /// Updates the decaying peak of the retinal speed seen between the last
    /// good scan and this good one `m`.
    fn observe_speed(&mut self, m: &ScanMeasurement) {
        if let (Some(z), Some(g)) = (m.ilm_median_um, self.last_good) {
            let dt = (m.t_mid_s - g.t_s).abs();
            if dt > 1e-3 {
                let speed = (z - g.ilm_um).abs() / dt;
                self.observed_speed =
                    Some(self.observed_speed.map_or(speed, |o| speed.max(o * 0.99)));
            }
        }
    }

    /// Records where the good scan `m` shows the tip inside the retina.
    fn locate_tip(&mut self, now_s: f64, m: &ScanMeasurement) {
        if let (Some(tip), Some(i), Some(r), Some(z)) = (
            m.tip,
            m.ilm_under_tip_um,
            m.rpe_under_tip_um,
            self.robot_z_um,
        ) {
            if r - i > 1.0 {
                self.fix = Some(DepthFix {
                    t_s: m.t_mid_s.min(now_s),
                    depth_um: tip.z_um - i,
                    thickness_um: r - i,
                    robot_z_um: z,
                    ilm_median_um: m.ilm_median_um,
                });
            }
        }
    }
}
