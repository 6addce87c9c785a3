//! A SHER-2.0-like Cartesian tip-velocity axis.
//!
//! The SHER 2.0 takes tip velocities over ROS/TCP, turned into joint
//! velocities on a Galil 4088 (`../shared/reference/authors-setup.md`). Per
//! axis the twin models: command latency (network + servo cycle), a
//! first-order velocity response, an acceleration limit, and poor tracking at
//! low speed — the paper (Sec. V) attributes the 25 um / 0.2 mm/s shortfall to
//! "limitations of our robot's ability to move at low velocities". We model
//! that as joint friction under a proportional velocity loop, which leaves a
//! constant speed deficit (v_ss = sign(v) max(0, |v| - deficit)). The measured
//! position is the encoder reading: true position plus noise, quantised.

use crate::TwinError;
use mocomp_core::Rng;
use serde::{Deserialize, Serialize};

/// Robot axis parameters (applied to both the X and the Z axis).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotSpec {
    /// Command latency: ROS/TCP transport plus one servo cycle.
    pub latency_s: f64,
    /// Time constant of the velocity loop.
    pub tau_s: f64,
    /// Acceleration limit.
    pub accel_max_mm_per_s2: f64,
    /// Steady-state speed deficit from friction at low speed.
    pub low_speed_deficit_um_per_s: f64,
    /// How much larger the deficit is moving up (-z) than down (+z): a
    /// load such as gravity under a proportional velocity loop helps one
    /// direction and hinders the other (the deficit is `d - a/2` down and
    /// `d + a/2` up, at least 0). 0: symmetric.
    pub deficit_asymmetry_um_per_s: f64,
    /// Encoder noise (SD).
    pub meas_noise_um: f64,
    /// Encoder quantisation step.
    pub meas_resolution_um: f64,
    /// Hard speed limit of the axis.
    pub speed_max_mm_per_s: f64,
}

impl Default for RobotSpec {
    fn default() -> Self {
        Self {
            latency_s: 0.02,
            tau_s: 0.03,
            accel_max_mm_per_s2: 5.0,
            low_speed_deficit_um_per_s: 3.0,
            deficit_asymmetry_um_per_s: 0.0,
            meas_noise_um: 0.3,
            meas_resolution_um: 0.1,
            speed_max_mm_per_s: 2.0,
        }
    }
}

impl RobotSpec {
    /// Checks ranges; names the offending field.
    pub fn validate(&self) -> Result<(), TwinError> {
        for (f, v, pos) in [
            ("latency_s", self.latency_s, false),
            ("tau_s", self.tau_s, true),
            ("accel_max_mm_per_s2", self.accel_max_mm_per_s2, true),
            (
                "low_speed_deficit_um_per_s",
                self.low_speed_deficit_um_per_s,
                false,
            ),
            (
                "deficit_asymmetry_um_per_s",
                self.deficit_asymmetry_um_per_s.abs(),
                false,
            ),
            ("meas_noise_um", self.meas_noise_um, false),
            ("meas_resolution_um", self.meas_resolution_um, false),
            ("speed_max_mm_per_s", self.speed_max_mm_per_s, true),
        ] {
            if !v.is_finite() || v < 0.0 || (pos && v == 0.0) {
                let need = if pos { "> 0" } else { ">= 0" };
                return Err(TwinError::Config(format!(
                    "robot.{f} must be finite and {need} (got {v})"
                )));
            }
        }
        Ok(())
    }
}

/// One simulated axis.
#[derive(Debug, Clone)]
pub struct Axis {
    spec: RobotSpec,
    pending: std::collections::VecDeque<(f64, f64)>,
    target_um_per_s: f64,
    v_um_per_s: f64,
    pos_um: f64,
}

impl Axis {
    /// An axis at rest at position 0.
    pub fn new(spec: &RobotSpec) -> Self {
        Self {
            spec: spec.clone(),
            pending: std::collections::VecDeque::with_capacity(64),
            target_um_per_s: 0.0,
            v_um_per_s: 0.0,
            pos_um: 0.0,
        }
    }
    /// Queues a velocity command sent at `t_s`; it takes effect after the
    /// latency. Non-finite commands are replaced by zero (the safe state).
    pub fn command(&mut self, t_s: f64, v_um_per_s: f64) {
        let v = if v_um_per_s.is_finite() {
            v_um_per_s
        } else {
            0.0
        };
        let vmax = self.spec.speed_max_mm_per_s * 1000.0;
        self.pending
            .push_back((t_s + self.spec.latency_s, v.clamp(-vmax, vmax)));
    }
    /// Advances the dynamics from `t_s` by `dt_s`.
    pub fn step(&mut self, t_s: f64, dt_s: f64) {
        while let Some(&(ta, v)) = self.pending.front() {
            if ta > t_s {
                break;
            }
            self.target_um_per_s = v;
            self.pending.pop_front();
        }
        let half = 0.5 * self.spec.deficit_asymmetry_um_per_s;
        let d = if self.target_um_per_s > 0.0 {
            (self.spec.low_speed_deficit_um_per_s - half).max(0.0)
        } else {
            (self.spec.low_speed_deficit_um_per_s + half).max(0.0)
        };
        let tgt = self.target_um_per_s.signum() * (self.target_um_per_s.abs() - d).max(0.0);
        let amax = self.spec.accel_max_mm_per_s2 * 1000.0 * dt_s;
        let dv = ((tgt - self.v_um_per_s) * (dt_s / self.spec.tau_s).min(1.0)).clamp(-amax, amax);
        let v0 = self.v_um_per_s;
        self.v_um_per_s += dv;
        self.pos_um += 0.5 * (v0 + self.v_um_per_s) * dt_s;
    }
    /// True position (um).
    pub fn position_um(&self) -> f64 {
        self.pos_um
    }
    /// True velocity (um/s).
    pub fn velocity_um_per_s(&self) -> f64 {
        self.v_um_per_s
    }
    /// The encoder reading.
    pub fn measure(&self, rng: &mut Rng) -> f64 {
        let raw = self.pos_um + self.spec.meas_noise_um * rng.normal();
        let q = self.spec.meas_resolution_um;
        if q > 0.0 {
            (raw / q).round() * q
        } else {
            raw
        }
    }
    /// Moves the axis origin (used to place the needle at the start).
    pub fn set_position_um(&mut self, p: f64) {
        self.pos_um = p;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn run(axis: &mut Axis, v: f64, secs: f64) -> f64 {
        let p0 = axis.position_um();
        axis.command(0.0, v);
        let dt = 1e-3;
        let n = (secs / dt) as usize;
        for i in 0..n {
            axis.step(i as f64 * dt, dt);
        }
        axis.position_um() - p0
    }
    #[test]
    fn latency_then_first_order_response() {
        let spec = RobotSpec {
            low_speed_deficit_um_per_s: 0.0,
            ..Default::default()
        };
        let mut a = Axis::new(&spec);
        a.command(0.0, 100.0);
        for i in 0..15 {
            a.step(i as f64 * 1e-3, 1e-3);
        }
        assert_eq!(a.velocity_um_per_s(), 0.0, "latency");
        let d = run(&mut Axis::new(&spec), 100.0, 2.0);
        // 2 s at 100 um/s minus latency and ~tau of lag.
        assert!((d - 100.0 * (2.0 - 0.02 - 0.03)).abs() < 2.0, "{d}");
    }
    #[test]
    fn low_speed_deficit_and_nan_command() {
        let spec = RobotSpec::default();
        let slow = run(&mut Axis::new(&spec), 20.0, 5.0) / 5.0;
        assert!(slow < 17.5 && slow > 15.0, "{slow}");
        let mut a = Axis::new(&spec);
        a.command(0.0, f64::NAN);
        a.step(1.0, 1e-3);
        assert_eq!(a.velocity_um_per_s(), 0.0);
    }
    #[test]
    fn acceleration_is_limited() {
        let spec = RobotSpec::default();
        let mut a = Axis::new(&spec);
        a.command(0.0, 2000.0);
        a.step(0.03, 1e-3);
        assert!(a.velocity_um_per_s() <= 5.0 + 1e-9);
    }
}
