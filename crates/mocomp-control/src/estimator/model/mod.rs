//! The bank's process and measurement models. Every model carries the same
//! state layout: `CORE` motion states (their meaning depends on the model's
//! [`Kind`]) followed by one constant offset per B-scan after the first, so
//! the bank's filters are interchangeable and a re-initialisation can keep
//! the learnt offsets.

mod kinematic;
mod pulse;
mod series;

pub(super) use pulse::PulseWave;

use super::{CORE, N};
use crate::kalman::ProcessModel;

/// The three model families of the bank.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Kind {
    /// `[r, v, a]`, `a' = -w^2 v + jerk` (w = 0: white-jerk kinematics).
    Kinematic,
    /// `[o, o', p1, q1, p2, q2, p3, q3]`: offset with velocity, plus three
    /// harmonics of `w` rotating as `(p, q)` pairs; `r = o + p1 + p2 + p3`.
    Series,
    /// `[o, o', phi, w, A, c2, s2, c3, s3]`: offset with velocity plus a
    /// pulse of learnt shape at a tracked phase and rate (extended Kalman):
    /// `r = o + A (sin phi + sum_k (c_k cos k phi + s_k sin k phi))`,
    /// k = 2, 3 (`c_k`, `s_k` relative to `A`). One phase drives every
    /// harmonic, so a beat that comes early or late is one state to
    /// correct, not six; one amplitude scales them all, so a stronger beat
    /// is one state too.
    Pulse,
}

/// One model of the bank: its family and noise densities.
#[derive(Debug, Clone, Copy)]
pub(super) struct Model {
    pub(super) kind: Kind,
    /// Angular frequency (0: kinematic).
    pub(super) w: f64,
    /// Kinematic: jerk PSD. Series: harmonic-state PSD. Pulse: PSD of the
    /// harmonics relative to the amplitude (1/s).
    q: f64,
    /// Series, pulse: offset acceleration PSD.
    qo: f64,
    /// Pulse: rate random-walk PSD.
    qr: f64,
    /// Pulse: phase PSD.
    qp: f64,
    /// Random-walk PSD of the per-B-scan offsets.
    qb: f64,
    /// Pulse: amplitude random-walk PSD (um^2/s).
    qa: f64,
}

impl Model {
    /// Linear readout of the displacement (kinematic and series models).
    fn pos_lin(&self) -> [f64; N] {
        let mut c = [0.0; N];
        c[0] = 1.0;
        if self.kind == Kind::Series {
            c[2] = 1.0;
            c[4] = 1.0;
            c[6] = 1.0;
        }
        c
    }

    /// Displacement of the retina in state `x`.
    pub(super) fn pos_at(&self, x: &[f64; N]) -> f64 {
        match self.kind {
            Kind::Pulse => x[0] + PulseWave::at(x).value,
            _ => dot(&self.pos_lin(), x),
        }
    }

    /// Velocity of the retina in state `x`.
    pub(super) fn vel_at(&self, x: &[f64; N]) -> f64 {
        match self.kind {
            Kind::Kinematic => x[1],
            Kind::Series => series::velocity(self.w, x),
            Kind::Pulse => x[1] + x[3] * PulseWave::at(x).slope,
        }
    }

    /// Jacobian of the displacement readout at `x`.
    pub(super) fn pos_jac(&self, x: &[f64; N]) -> [f64; N] {
        if self.kind != Kind::Pulse {
            return self.pos_lin();
        }
        pulse::pos_jacobian(x)
    }

    /// Predicted sample of B-scan `b` in state `x`.
    pub(super) fn meas(&self, x: &[f64; N], b: usize) -> f64 {
        let bias = if b > 0 && CORE + b - 1 < N {
            x[CORE + b - 1]
        } else {
            0.0
        };
        self.pos_at(x) + bias
    }

    /// Measurement Jacobian of a B-scan-`b` sample at `x`.
    pub(super) fn h(&self, x: &[f64; N], b: usize) -> [f64; N] {
        let mut h = self.pos_jac(x);
        if b > 0 && CORE + b - 1 < N {
            h[CORE + b - 1] = 1.0;
        }
        h
    }

    /// Prior variances of the motion states at a (re-)initialisation on
    /// one sample (`var`'s position entry is set by the caller). The pulse
    /// model keeps zeros: it is seeded later from a series model.
    pub(super) fn prior_motion_var(&self, var: &mut [f64; N]) {
        match self.kind {
            Kind::Kinematic => kinematic::prior_var(var),
            Kind::Pulse => {}
            Kind::Series => series::prior_var(var),
        }
    }
}

fn dot(a: &[f64; N], b: &[f64; N]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Process noise of an offset driven by white acceleration of PSD `qo`
/// (series and pulse models: breathing under the heartbeat).
fn offset_noise(m: &mut [[f64; N]; N], qo: f64, dt: f64) {
    m[0][0] = qo * dt.powi(3) / 3.0;
    m[0][1] = qo * dt * dt / 2.0;
    m[1][0] = m[0][1];
    m[1][1] = qo * dt;
}

impl ProcessModel<N> for Model {
    fn transition(&self, dt: f64) -> [[f64; N]; N] {
        let mut f = [[0.0; N]; N];
        for (i, row) in f.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        match self.kind {
            Kind::Kinematic => kinematic::transition(&mut f, self.w, dt),
            Kind::Pulse => pulse::transition(&mut f, dt),
            Kind::Series => series::transition(&mut f, self.w, dt),
        }
        f
    }

    fn process_noise(&self, dt: f64) -> [[f64; N]; N] {
        let mut m = [[0.0; N]; N];
        match self.kind {
            Kind::Kinematic => kinematic::process_noise(&mut m, self.q, dt),
            Kind::Series => series::process_noise(&mut m, self.q, self.qo, dt),
            Kind::Pulse => pulse::process_noise(&mut m, self, dt),
        }
        for (i, row) in m.iter_mut().enumerate().skip(CORE) {
            row[i] = self.qb * dt;
        }
        m
    }
}
