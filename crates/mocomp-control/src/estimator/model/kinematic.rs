//! Kinematic and single-oscillator models, `[r, v, a]`: white-jerk
//! kinematics follow any smooth motion locally; an oscillator
//! (`a' = -w^2 v + jerk`) predicts a stage sinusoid at its period exactly,
//! however far ahead.

use super::{Kind, Model};
use crate::estimator::{EstimatorParams, N};

impl Model {
    /// Kinematic model `i` of the bank (`period_s[i]` 0: pure kinematics).
    pub(in crate::estimator) fn kinematic(p: &EstimatorParams, i: usize) -> Self {
        Model {
            kind: Kind::Kinematic,
            w: if p.period_s[i] > 0.0 {
                std::f64::consts::TAU / p.period_s[i]
            } else {
                0.0
            },
            q: p.jerk_psd[i],
            qo: 0.0,
            qr: 0.0,
            qp: 0.0,
            qb: p.offset_psd,
            qa: 0.0,
        }
    }
}

/// Fills the motion block of the transition over `dt` (`f` starts as the
/// identity).
pub(super) fn transition(f: &mut [[f64; N]; N], w: f64, dt: f64) {
    if w > 0.0 {
        // exp(A dt) for r' = v, v' = a, a' = -w^2 v.
        let (sn, cs) = (w * dt).sin_cos();
        f[0][1] = sn / w;
        f[0][2] = (1.0 - cs) / (w * w);
        f[1][1] = cs;
        f[1][2] = sn / w;
        f[2][1] = -w * sn;
        f[2][2] = cs;
    } else {
        f[0][1] = dt;
        f[0][2] = 0.5 * dt * dt;
        f[1][2] = dt;
    }
}

/// Fills the motion block of the process noise of white jerk of PSD `q`.
pub(super) fn process_noise(m: &mut [[f64; N]; N], q: f64, dt: f64) {
    let (d2, d3, d4, d5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
    m[0][0] = q * d5 / 20.0;
    m[0][1] = q * d4 / 8.0;
    m[0][2] = q * d3 / 6.0;
    m[1][1] = q * d3 / 3.0;
    m[1][2] = q * d2 / 2.0;
    m[2][2] = q * dt;
    m[1][0] = m[0][1];
    m[2][0] = m[0][2];
    m[2][1] = m[1][2];
}

/// Prior variances of velocity and acceleration: wide enough for any
/// physiological motion.
pub(super) fn prior_var(var: &mut [f64; N]) {
    var[1] = 150.0f64.powi(2);
    var[2] = 2000.0f64.powi(2);
}
