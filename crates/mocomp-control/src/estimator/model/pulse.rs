//! The phase-tracking pulse model, `[o, o', phi, w, A, c2, s2, c3, s3]`:
//! an extended Kalman filter whose phase and rate follow beat-to-beat
//! heart-rate changes, with one amplitude scaling a learnt waveform.

use super::{offset_noise, Kind, Model};
use crate::estimator::{EstimatorParams, CORE, N};

/// The pulse waveform at a state's phase.
#[derive(Debug, Clone, Copy)]
pub(in crate::estimator) struct PulseWave {
    /// Displacement of the pulse (without the offset), um.
    pub(in crate::estimator) value: f64,
    /// Its derivative by phase, um/rad.
    pub(in crate::estimator) slope: f64,
}

impl PulseWave {
    /// The waveform of state `x` at its phase `x[2]`.
    pub(in crate::estimator) fn at(x: &[f64; N]) -> Self {
        let phi = x[2];
        let (s1, c1) = phi.sin_cos();
        let (s2, c2) = (2.0 * phi).sin_cos();
        let (s3, c3) = (3.0 * phi).sin_cos();
        let a = x[4];
        let v = a * (s1 + x[5] * c2 + x[6] * s2 + x[7] * c3 + x[8] * s3);
        let d = a * (c1 + 2.0 * (x[6] * c2 - x[5] * s2) + 3.0 * (x[8] * c3 - x[7] * s3));
        PulseWave { value: v, slope: d }
    }
}

impl Model {
    /// The bank's pulse model.
    pub(in crate::estimator) fn pulse(p: &EstimatorParams) -> Self {
        Model {
            kind: Kind::Pulse,
            w: 0.0,
            q: p.pulse_shape_psd_per_s,
            qo: p.series_offset_psd,
            qr: p.pulse_rate_psd,
            qp: p.pulse_phase_psd,
            qb: p.offset_psd,
            qa: p.pulse_amplitude_psd,
        }
    }
}

/// Jacobian of the displacement readout at `x` (the readout is nonlinear
/// in the phase and the amplitude).
pub(super) fn pos_jacobian(x: &[f64; N]) -> [f64; N] {
    let phi = x[2];
    let mut c = [0.0; N];
    c[0] = 1.0;
    c[2] = PulseWave::at(x).slope;
    let (s2, c2) = (2.0 * phi).sin_cos();
    let (s3, c3) = (3.0 * phi).sin_cos();
    let a = x[4];
    c[4] = phi.sin() + x[5] * c2 + x[6] * s2 + x[7] * c3 + x[8] * s3;
    c[5] = a * c2;
    c[6] = a * s2;
    c[7] = a * c3;
    c[8] = a * s3;
    c
}

/// Fills the motion block of the transition over `dt`: the offset moves
/// at its velocity, the phase at the rate.
pub(super) fn transition(f: &mut [[f64; N]; N], dt: f64) {
    f[0][1] = dt;
    f[2][3] = dt;
}

/// Fills the motion block of the process noise: offset, phase and rate,
/// amplitude, and the waveform's shape.
pub(super) fn process_noise(m: &mut [[f64; N]; N], model: &Model, dt: f64) {
    let q = model.q;
    offset_noise(m, model.qo, dt);
    let qr = model.qr;
    m[2][2] = model.qp * dt + qr * dt.powi(3) / 3.0;
    m[2][3] = qr * dt * dt / 2.0;
    m[3][2] = m[2][3];
    m[3][3] = qr * dt;
    m[4][4] = model.qa * dt;
    for (i, row) in m.iter_mut().enumerate().take(CORE).skip(5) {
        row[i] = q * dt;
    }
}
