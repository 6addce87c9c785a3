//! Online identification of the robot's command latency, velocity time
//! constant and acceleration limit, from the encoder against the commands
//! sent.
//!
//! Why: the planner and the robot model between encoder readings need the
//! robot's dynamics, and a real robot's are not on its data sheet (ROS over
//! TCP, the servo cycle, the velocity loop's tuning, the drive's ramp). A
//! planner that assumes a faster robot than it has overshoots: on a twin
//! with 0.07 s latency, 0.055 s time constant and 2.4 mm/s^2 the planner
//! with the sourced model (0.02 s, 0.03 s, 5 mm/s^2) errs 169 um on the
//! seated pulse, with the true model 69 um (docs/calibration.md).
//!
//! Method: a bank of candidate models on a fixed grid (latency x time
//! constant x acceleration limit), each a first-order velocity loop with an
//! acceleration clamp driven by the logged commands one latency late. Each
//! keeps its own tip position, pulled towards every encoder reading by a
//! fixed observer gain; the squared innovation (reading minus the model's
//! prediction) is its score, forgotten over `FORGET_S`. The candidate with
//! the least score is the identified model, once the robot has moved for
//! `EXCITE_S` (before that every candidate predicts a still robot equally
//! well) and only when it beats the one in use by `SWITCH_RATIO` (no
//! flapping between near-equal models). A grid, not a gradient: the
//! acceleration clamp makes the prediction non-smooth in its parameters,
//! and a grid cannot diverge.
//!
//! No allocation after construction; a few tens of microseconds per
//! encoder reading.

use super::robot::{command_in_force, SentCommand, LOG};

/// Candidate latencies, s (the command period's multiples up to 0.15 s).
const LATENCY_S: [f64; 16] = [
    0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.10, 0.11, 0.12, 0.13, 0.14, 0.15,
];
/// Candidate velocity time constants, s.
const TAU_S: [f64; 7] = [0.01, 0.02, 0.03, 0.045, 0.065, 0.09, 0.13];
/// Candidate acceleration limits, mm/s^2, largest first (a tie between
/// limits the commands never reach keeps the largest).
const ACCEL_MM_PER_S2: [f64; 7] = [5.0, 4.0, 2.8, 2.0, 1.4, 1.0, 0.7];
const NL: usize = LATENCY_S.len();
const NT: usize = TAU_S.len();
const NA: usize = ACCEL_MM_PER_S2.len();
const NM: usize = NL * NT * NA;

/// Scores are forgotten with this time constant, s.
const FORGET_S: f64 = 5.0;
/// Observer gain of each candidate's position per encoder reading.
const GAIN: f64 = 0.3;
/// Seconds of motion before the first identification.
const EXCITE_S: f64 = 0.3;
/// A candidate replaces the one in use when its score is below this
/// fraction of the latter's.
const SWITCH_RATIO: f64 = 0.8;
/// The model steps in at most this, s.
const STEP_S: f64 = 0.002;
/// A command faster than this (um/s) counts as motion.
const MOVING_UM_PER_S: f64 = 20.0;
/// A gap between readings longer than this restarts the candidates'
/// positions (their scores stay), s.
const GAP_S: f64 = 0.1;
/// After a loss of readings longer than this the candidates restart
/// from the robot settled on its command, s (older commands may have
/// left the log).
const LOST_S: f64 = 0.25;

/// An identified robot model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotModel {
    pub latency_s: f64,
    pub tau_s: f64,
    pub accel_max_mm_per_s2: f64,
}

/// The candidate bank (see the module docs).
#[derive(Debug, Clone)]
pub(super) struct RobotIdentifier {
    v: [f64; NM],
    z: [f64; NM],
    score: [f64; NM],
    t_s: f64,
    moving_s: f64,
    current: Option<usize>,
}

impl RobotIdentifier {
    /// A bank that has seen nothing.
    pub(super) fn new() -> Self {
        Self {
            v: [0.0; NM],
            z: [0.0; NM],
            score: [0.0; NM],
            t_s: f64::NAN,
            moving_s: 0.0,
            current: None,
        }
    }

    /// Forgets everything.
    pub(super) fn reset(&mut self) {
        *self = Self::new();
    }

    /// The identified model, once there is one.
    pub(super) fn model(&self) -> Option<RobotModel> {
        self.current.map(model_of)
    }

    /// An encoder reading `z_um` at `t_s`, with the commands sent so far
    /// (`log`, newest last). Readings at or before the last one are
    /// ignored.
    pub(super) fn update(&mut self, t_s: f64, z_um: f64, log: &[SentCommand; LOG]) {
        if !t_s.is_finite() || !z_um.is_finite() {
            return;
        }
        let gap = t_s - self.t_s;
        if self.t_s.is_nan() || gap > LOST_S {
            // First reading, or after a long loss: start from the reading,
            // the robot settled on the command in force.
            self.z = [z_um; NM];
            self.v = [command_in_force(log, t_s); NM];
            self.t_s = t_s;
            return;
        }
        if gap <= 0.0 {
            return;
        }
        let steps = (gap / STEP_S).ceil().max(1.0);
        let h = gap / steps;
        let mut t = self.t_s;
        for _ in 0..steps as usize {
            let mid = t + 0.5 * h;
            for (li, lat) in LATENCY_S.iter().enumerate() {
                let c = command_in_force(log, mid - lat);
                for (ti, tau) in TAU_S.iter().enumerate() {
                    let k = (h / tau).min(1.0);
                    for (ai, acc) in ACCEL_MM_PER_S2.iter().enumerate() {
                        let i = index(li, ti, ai);
                        let dv_max = acc * 1000.0 * h;
                        let v0 = self.v[i];
                        let v1 = v0 + ((c - v0) * k).clamp(-dv_max, dv_max);
                        self.z[i] += 0.5 * (v0 + v1) * h;
                        self.v[i] = v1;
                    }
                }
            }
            t += h;
        }
        self.t_s = t_s;
        if gap > GAP_S {
            // A gap in the readings: the positions restart from this one
            // (what drifted over the gap says little about the model).
            self.z = [z_um; NM];
            return;
        }
        let forget = (-gap / FORGET_S).exp();
        for i in 0..NM {
            let e = z_um - self.z[i];
            self.score[i] = forget * self.score[i] + e * e;
            self.z[i] += GAIN * e;
        }
        let moving = log
            .iter()
            .any(|c| c.t_s >= t_s - 0.2 && c.v_um_per_s.abs() > MOVING_UM_PER_S);
        if moving {
            self.moving_s += gap;
        }
        if self.moving_s >= EXCITE_S {
            self.select();
        }
    }

    /// Moves to the best candidate when it is clearly better. Of the
    /// acceleration limits at the best latency and time constant, the
    /// largest within `1 / SWITCH_RATIO` of the best score: a limit the
    /// commands never reach is not seen in the readings, and a slightly
    /// better score of a lower one is then noise (unmodelled friction)
    /// that would slow the planner for nothing (physio-supine on the
    /// sourced twin picked 2 mm/s^2 instead of 5 and erred 49 um).
    fn select(&mut self) {
        let mut best = 0;
        for i in 1..NM {
            if self.score[i] < self.score[best] {
                best = i;
            }
        }
        let base = best - best % NA;
        if let Some(i) = (base..best).find(|&i| self.score[i] * SWITCH_RATIO <= self.score[best]) {
            best = i;
        }
        match self.current {
            Some(c) if self.score[best] >= SWITCH_RATIO * self.score[c] => {}
            _ => self.current = Some(best),
        }
    }
}

fn index(li: usize, ti: usize, ai: usize) -> usize {
    (li * NT + ti) * NA + ai
}

fn model_of(i: usize) -> RobotModel {
    let ai = i % NA;
    let ti = (i / NA) % NT;
    let li = i / (NA * NT);
    RobotModel {
        latency_s: LATENCY_S[li],
        tau_s: TAU_S[ti],
        accel_max_mm_per_s2: ACCEL_MM_PER_S2[ai],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A robot like the twin's axis: latency, first-order loop with an
    /// acceleration clamp, stepped finely.
    struct Axis {
        m: RobotModel,
        pending: Vec<(f64, f64)>,
        target: f64,
        v: f64,
        z: f64,
    }

    impl Axis {
        fn step(&mut self, t: f64, dt: f64) {
            while let Some(&(ta, c)) = self.pending.first() {
                if ta > t {
                    break;
                }
                self.target = c;
                self.pending.remove(0);
            }
            let dv_max = self.m.accel_max_mm_per_s2 * 1000.0 * dt;
            let v0 = self.v;
            self.v += ((self.target - v0) * (dt / self.m.tau_s).min(1.0)).clamp(-dv_max, dv_max);
            self.z += 0.5 * (v0 + self.v) * dt;
        }
    }

    fn identify(m: RobotModel) -> Option<RobotModel> {
        let mut axis = Axis {
            m,
            pending: Vec::new(),
            target: 0.0,
            v: 0.0,
            z: 0.0,
        };
        let mut id = RobotIdentifier::new();
        let mut log = [SentCommand::NONE; LOG];
        let mut t = 0.0;
        for k in 0..600 {
            // A command like a compensating one: a 1.2 Hz sine of 500 um/s
            // (3.8 mm/s^2 at its steepest).
            let c = 500.0 * (2.0 * std::f64::consts::PI * 1.2 * t).sin();
            log.rotate_left(1);
            log[LOG - 1] = SentCommand {
                t_s: t,
                v_um_per_s: c,
            };
            axis.pending.push((t + m.latency_s, c));
            for _ in 0..10 {
                axis.step(t, 0.001);
                t += 0.001;
            }
            // Encoder noise of +-0.3 um, deterministic.
            let noise = 0.3 * ((k * 7919) % 13) as f64 / 6.0 - 0.3;
            id.update(t, axis.z + noise, &log);
        }
        id.model()
    }

    #[test]
    fn finds_the_sourced_robot() {
        let m = RobotModel {
            latency_s: 0.02,
            tau_s: 0.03,
            accel_max_mm_per_s2: 5.0,
        };
        let got = identify(m).unwrap();
        assert_eq!((got.latency_s, got.tau_s), (m.latency_s, m.tau_s));
        // The commands never exceed 3.8 mm/s^2: any limit above that is
        // as consistent with the readings as the true one.
        assert!(got.accel_max_mm_per_s2 >= 4.0, "{got:?}");
    }

    #[test]
    fn finds_a_slow_robot_near_its_grid_point() {
        let got = identify(RobotModel {
            latency_s: 0.07,
            tau_s: 0.043,
            accel_max_mm_per_s2: 2.1,
        })
        .unwrap();
        assert!((got.latency_s - 0.07).abs() <= 0.011, "{got:?}");
        assert!((got.tau_s - 0.043).abs() <= 0.016, "{got:?}");
        assert!((got.accel_max_mm_per_s2 - 2.1).abs() <= 0.75, "{got:?}");
    }

    #[test]
    fn a_still_robot_is_not_identified() {
        let mut id = RobotIdentifier::new();
        let log = [SentCommand::NONE; LOG];
        for k in 0..300 {
            id.update(k as f64 * 0.01, 0.0, &log);
        }
        assert_eq!(id.model(), None);
        id.update(f64::NAN, 1.0, &log);
        assert_eq!(id.model(), None);
    }
}
