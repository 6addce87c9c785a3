//! The controller's model of the robot between encoder readings: the
//! commands it was sent, its first-order velocity response to them after
//! the latency, dead reckoning, and whether it stands still.

use super::PredictiveController;
use mocomp_core::TipPosition;

/// Commands remembered for the robot model (covers its latency).
pub(super) const LOG: usize = 32;

/// A command sent to the robot.
#[derive(Debug, Clone, Copy)]
pub(super) struct SentCommand {
    pub(super) t_s: f64,
    pub(super) v_um_per_s: f64,
}

impl SentCommand {
    /// An empty log slot: older than any command.
    pub(super) const NONE: Self = SentCommand {
        t_s: f64::NEG_INFINITY,
        v_um_per_s: 0.0,
    };
}

/// Encoder readings since the robot was last told to move.
#[derive(Debug, Clone, Copy)]
pub(super) struct StillReadings {
    /// Sum of their z, um.
    pub(super) sum_um: f64,
    pub(super) count: f64,
    /// Time of the last one (a reading is counted once).
    pub(super) last_t_s: f64,
}

impl StillReadings {
    /// No reading yet.
    pub(super) const NONE: Self = StillReadings {
        sum_um: 0.0,
        count: 0.0,
        last_t_s: f64::NEG_INFINITY,
    };
}

/// The command in force at `t_s` in `log` (the newest sent at or before
/// it; 0 before the first).
pub(super) fn command_in_force(log: &[SentCommand; LOG], t_s: f64) -> f64 {
    log.iter()
        .rev()
        .find(|c| c.t_s <= t_s + 1e-9)
        .map_or(0.0, |c| c.v_um_per_s)
}

impl PredictiveController {
    /// The command the robot acts on at `t_s` (sent one latency earlier).
    pub(super) fn command_at(&self, t_s: f64) -> f64 {
        command_in_force(&self.sent_log, t_s - self.robot_m.latency_s)
    }

    /// Advances the robot model's velocity to `now_s` (1st-order response
    /// to the latency-delayed commands, in steps of at most 2 ms).
    pub(super) fn advance_model(&mut self, now_s: f64) {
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
            let a = 1.0 - (-h / self.robot_m.tau_s).exp();
            self.model_v_um_per_s += a * (c - self.model_v_um_per_s);
            t += h;
        }
        self.model_t_s = now_s;
    }

    /// Records command `v` (um/s) sent at `now_s`; a second one at the same
    /// instant replaces the first.
    pub(super) fn log_command(&mut self, now_s: f64, v: f64) {
        if let Some(last) = self.sent_log.last_mut().filter(|l| l.t_s == now_s) {
            last.v_um_per_s = v;
            return;
        }
        self.sent_log.rotate_left(1);
        self.sent_log[LOG - 1] = SentCommand {
            t_s: now_s,
            v_um_per_s: v,
        };
    }

    /// The robot's tip depth now: the encoder, or dead reckoning from the
    /// last reading with the last command for a short while.
    pub(super) fn robot_z(&mut self, now_s: f64, robot: Option<TipPosition>) -> Option<f64> {
        let v = if self.planning() {
            self.model_v_um_per_s
        } else {
            self.last_cmd_um_per_s
        };
        if let Some(r) = robot.filter(|r| r.z_um.is_finite() && r.t_s.is_finite()) {
            self.identify(r);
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
    pub(super) fn note_still(&mut self, r: TipPosition) {
        let settle = self.robot_m.latency_s + 10.0 * self.robot_m.tau_s;
        if r.t_s == self.still_um.last_t_s {
            return;
        }
        let moving = self.model_v_um_per_s.abs() > 1e-6
            || self
                .sent_log
                .iter()
                .any(|c| c.v_um_per_s != 0.0 && c.t_s >= r.t_s - settle);
        self.still_um = if moving {
            StillReadings {
                sum_um: 0.0,
                count: 0.0,
                last_t_s: r.t_s,
            }
        } else {
            StillReadings {
                sum_um: self.still_um.sum_um + r.z_um,
                count: self.still_um.count + 1.0,
                last_t_s: r.t_s,
            }
        };
    }
}
