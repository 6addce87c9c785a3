//! Harmonic-series models, `[o, o', p1, q1, p2, q2, p3, q3]`: a slowly
//! moving offset (breathing) plus the first three harmonics of a
//! quasi-periodic pulse (heartbeat) at one fundamental of the bank's
//! period grid.

use super::{offset_noise, Kind, Model};
use crate::estimator::{EstimatorParams, CORE, N};

impl Model {
    /// Series model `j` of the bank (fundamental `series_period_s[j]`).
    pub(in crate::estimator) fn series(p: &EstimatorParams, j: usize) -> Self {
        Model {
            kind: Kind::Series,
            w: std::f64::consts::TAU / p.series_period_s[j],
            q: p.series_harmonic_psd,
            qo: p.series_offset_psd,
            qr: 0.0,
            qp: 0.0,
            qb: p.offset_psd,
            qa: 0.0,
        }
    }
}

/// Velocity of the retina in state `x`: `d p_k / dt = -k w q_k`.
pub(super) fn velocity(w: f64, x: &[f64; N]) -> f64 {
    x[1] - w * (x[3] + 2.0 * x[5] + 3.0 * x[7])
}

/// Fills the motion block of the transition over `dt`: the offset moves
/// at its velocity, harmonic `k` rotates by `k w dt`.
pub(super) fn transition(f: &mut [[f64; N]; N], w: f64, dt: f64) {
    f[0][1] = dt;
    for k in 1..=3 {
        let (sn, cs) = (k as f64 * w * dt).sin_cos();
        let (ip, iq) = (2 * k, 2 * k + 1);
        f[ip][ip] = cs;
        f[ip][iq] = -sn;
        f[iq][ip] = sn;
        f[iq][iq] = cs;
    }
}

/// Fills the motion block of the process noise: the offset's white
/// acceleration (`qo`) and each harmonic state's random walk (`q`).
pub(super) fn process_noise(m: &mut [[f64; N]; N], q: f64, qo: f64, dt: f64) {
    offset_noise(m, qo, dt);
    for (i, row) in m.iter_mut().enumerate().take(CORE).skip(2) {
        row[i] = q * dt;
    }
}

/// Prior variances of the offset's velocity and of the harmonics.
pub(super) fn prior_var(var: &mut [f64; N]) {
    var[1] = 50.0f64.powi(2);
    for v in var.iter_mut().take(CORE).skip(2) {
        *v = 40.0f64.powi(2);
    }
}
