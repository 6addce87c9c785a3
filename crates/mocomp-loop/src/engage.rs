//! When compensation engages after the warm-up: the one place that decides.
//!
//! A surgeon engages compensation at end-expiration, when the retina is
//! slow: engaging mid-stroke starts every controller with a catch-up
//! transient. So after the warm-up the loop waits for a turning point of
//! the measured median ILM and lets the controller judge it
//! (`Controller::ready`: the paper's controller engages at the measured
//! reversal, the predictive one where its own prediction says the retina
//! stays slow). A wait without end is no option either, hence a longest
//! wait and a grace after it.

use crate::config::{Engage, TaskConfig};
use mocomp_control::Controller;
use mocomp_perception::ScanMeasurement;

/// Longest wait for a turning point after the warm-up (s); after it every
/// scan counts as one, and the controller may engage where it judges the
/// motion slow.
pub const MAX_WAIT_S: f64 = 6.0;
/// After the longest wait, this much longer (s) compensation engages
/// regardless. Without the grace, 6 of 20 physio-seated seeds engaged at
/// the limit whatever the retina did; one of them at the start of a
/// systolic stroke (max error 54 um within 0.15 s, the still robot
/// accelerating at its limit).
pub const GRACE_S: f64 = 2.0;
/// A change of direction of the median ILM seen across a gap longer than
/// this many B5-scan periods is no turning point: it is long past, and the
/// retina moves again. 15/11 periods (0.15 s at the twin's 0.11 s period)
/// lies above the p95 scan interval (0.13 s, 1.18 periods).
pub const TURN_GAP_PERIODS: f64 = 15.0 / 11.0;

/// The engagement rule of a task, with its state.
#[derive(Debug, Clone, PartialEq)]
pub struct EngageRule {
    /// When the task started (s): the warm-up counts from here.
    start_s: f64,
    warmup_s: f64,
    mode: Engage,
    /// The longest wait after the warm-up and the grace after it (both 0
    /// where compensation engages as the warm-up ends).
    max_wait_s: f64,
    grace_s: f64,
    /// Longest interval between two scans (acquisition mid-times, s)
    /// across which a reversal counts as a turning point.
    max_turn_gap_s: f64,
    prev_ilm_um: Option<f64>,
    /// Acquisition mid-time of the scan behind `prev_ilm_um`.
    prev_t_s: f64,
    last_delta_um: f64,
    /// The controller said it is ready at a scan since the warm-up.
    ready: bool,
}

impl EngageRule {
    /// The rule of `task` for an OCT whose B5-scans come every
    /// `scan_period_s`. An injection engages at once (its insertion is the
    /// compensation's start).
    pub fn new(task: &TaskConfig, scan_period_s: f64) -> Self {
        let (warmup_s, mode) = match task {
            TaskConfig::HoldDistance {
                warmup_s, engage, ..
            } => (*warmup_s, *engage),
            TaskConfig::Injection { .. } => (0.0, Engage::Immediately),
        };
        let (max_wait_s, grace_s) = if warmup_s > 0.0 && mode == Engage::AtTurningPoint {
            (MAX_WAIT_S, GRACE_S)
        } else {
            (0.0, 0.0)
        };
        EngageRule {
            start_s: 0.0,
            warmup_s,
            mode,
            max_wait_s,
            grace_s,
            max_turn_gap_s: scan_period_s * TURN_GAP_PERIODS,
            prev_ilm_um: None,
            prev_t_s: f64::NEG_INFINITY,
            last_delta_um: 0.0,
            ready: false,
        }
    }

    /// The warm-up (s): the OCT and pipeline run, the robot is still.
    pub fn warmup_s(&self) -> f64 {
        self.warmup_s
    }

    /// Longest time before compensation engages (warm-up, the longest wait
    /// and the grace): a trial lasts at most this plus its length.
    pub fn max_warmup_s(&self) -> f64 {
        self.warmup_s + self.max_wait_s + self.grace_s
    }

    /// The same rule for a task that starts at `start_s` (its warm-up and
    /// waits count from then).
    pub fn starting_at(mut self, start_s: f64) -> Self {
        self.start_s = start_s;
        self
    }

    /// Whether compensation engages at `t` (in the warm-up phase).
    pub fn due(&self, t: f64) -> bool {
        let t = t - self.start_s;
        let due = match self.mode {
            Engage::Immediately => true,
            Engage::AtTurningPoint => self.ready || t >= self.max_warmup_s(),
        };
        t >= self.warmup_s && due
    }

    /// A warm-up scan `m` reached the loop at `t`: is the median ILM at a
    /// turning point, and does the controller take it?
    pub fn observe(&mut self, t: f64, m: &ScanMeasurement, controller: &dyn Controller) {
        if m.t_mid_s - self.prev_t_s > self.max_turn_gap_s {
            self.last_delta_um = 0.0;
        }
        let mut turning = false;
        if let (Some(z), Some(z0)) = (m.ilm_median_um, self.prev_ilm_um) {
            let d = z - z0;
            if d != 0.0 {
                turning = d * self.last_delta_um < 0.0;
                self.last_delta_um = d;
            }
        }
        // Past the longest wait every scan counts as a turning point.
        let t = t - self.start_s;
        let overdue = t >= self.warmup_s + self.max_wait_s;
        if t >= self.warmup_s && controller.ready(t + self.start_s, turning || overdue) {
            self.ready = true;
        }
        if m.ilm_median_um.is_some() {
            self.prev_ilm_um = m.ilm_median_um;
            self.prev_t_s = m.t_mid_s;
        }
    }
}
