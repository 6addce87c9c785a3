//! A small linear Kalman filter over fixed-size arrays, generic over its
//! process model; scalar measurements with innovation gating. No
//! allocation; the covariance is kept symmetric.

// Matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

/// A linear process model with `N` states.
pub trait ProcessModel<const N: usize> {
    /// State transition over `dt_s` (row-major).
    fn transition(&self, dt_s: f64) -> [[f64; N]; N];
    /// Process noise covariance accumulated over `dt_s`.
    fn process_noise(&self, dt_s: f64) -> [[f64; N]; N];
}

/// Outcome of a scalar update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Update {
    /// Used; innovation and its standard deviation.
    Accepted { innovation: f64, sd: f64 },
    /// Rejected by the gate; the state is unchanged.
    Rejected { innovation: f64, sd: f64 },
}

/// Kalman filter state: mean and covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kalman<const N: usize> {
    pub x: [f64; N],
    pub p: [[f64; N]; N],
}

fn mat_mul<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
    let mut c = [[0.0; N]; N];
    for i in 0..N {
        for k in 0..N {
            let aik = a[i][k];
            if aik != 0.0 {
                for j in 0..N {
                    c[i][j] += aik * b[k][j];
                }
            }
        }
    }
    c
}

/// A state `x` propagated by `dt_s` under `m` (no noise).
pub fn propagate<M: ProcessModel<N>, const N: usize>(m: &M, x: &[f64; N], dt_s: f64) -> [f64; N] {
    let f = m.transition(dt_s);
    let mut y = [0.0; N];
    for (yi, row) in y.iter_mut().zip(&f) {
        *yi = row.iter().zip(x).map(|(a, b)| a * b).sum();
    }
    y
}

impl<const N: usize> Kalman<N> {
    /// A filter with mean `x` and diagonal covariance `var`.
    pub fn new(x: [f64; N], var: [f64; N]) -> Self {
        let mut p = [[0.0; N]; N];
        for i in 0..N {
            p[i][i] = var[i];
        }
        Self { x, p }
    }

    /// The mean propagated by `dt_s` (the filter is not changed).
    pub fn propagated<M: ProcessModel<N>>(&self, m: &M, dt_s: f64) -> [f64; N] {
        propagate(m, &self.x, dt_s)
    }

    /// Variance of `c . x` after propagating by `dt_s` (the filter is not
    /// changed): `c F P F^T c^T + c Q c^T`.
    pub fn propagated_var_along<M: ProcessModel<N>>(&self, m: &M, dt_s: f64, c: &[f64; N]) -> f64 {
        let f = m.transition(dt_s);
        let q = m.process_noise(dt_s);
        // g = F^T c
        let mut g = [0.0; N];
        for i in 0..N {
            if c[i] != 0.0 {
                for j in 0..N {
                    g[j] += c[i] * f[i][j];
                }
            }
        }
        let mut v = 0.0;
        for i in 0..N {
            let mut pg = 0.0;
            let mut qc = 0.0;
            for j in 0..N {
                pg += self.p[i][j] * g[j];
                qc += q[i][j] * c[j];
            }
            v += g[i] * pg + c[i] * qc;
        }
        v
    }

    /// Time update over `dt_s >= 0`.
    pub fn predict<M: ProcessModel<N>>(&mut self, m: &M, dt_s: f64) {
        if dt_s <= 0.0 {
            return;
        }
        let f = m.transition(dt_s);
        self.x = self.propagated(m, dt_s);
        let fp = mat_mul(&f, &self.p);
        let mut ft = [[0.0; N]; N];
        for i in 0..N {
            for j in 0..N {
                ft[i][j] = f[j][i];
            }
        }
        let mut p = mat_mul(&fp, &ft);
        let q = m.process_noise(dt_s);
        for i in 0..N {
            for j in 0..N {
                p[i][j] += q[i][j];
            }
        }
        self.p = p;
        self.symmetrise();
    }

    /// Innovation of measurement `z = h . x + noise(var r)`, and its SD.
    pub fn innovation(&self, h: &[f64; N], z: f64, r: f64) -> (f64, f64) {
        let ph = self.ph(h);
        let s: f64 = h.iter().zip(&ph).map(|(a, b)| a * b).sum::<f64>() + r;
        let pred: f64 = h.iter().zip(&self.x).map(|(a, b)| a * b).sum();
        (z - pred, s.max(0.0).sqrt())
    }

    fn ph(&self, h: &[f64; N]) -> [f64; N] {
        let mut ph = [0.0; N];
        for (o, row) in ph.iter_mut().zip(&self.p) {
            *o = row.iter().zip(h).map(|(a, b)| a * b).sum();
        }
        ph
    }

    /// Innovation SD of a measurement with (linearised) readout `h`.
    pub fn innovation_sd(&self, h: &[f64; N], r: f64) -> f64 {
        let ph = self.ph(h);
        let s: f64 = h.iter().zip(&ph).map(|(a, b)| a * b).sum::<f64>() + r;
        s.max(0.0).sqrt()
    }

    /// Extended-Kalman measurement update: innovation `nu` (measurement
    /// minus the nonlinear prediction) and the readout's Jacobian `h` at
    /// the predicted state. Returns false (state unchanged) when the
    /// innovation or its variance is not finite.
    pub fn update_linearised(&mut self, h: &[f64; N], nu: f64, r: f64) -> bool {
        let ph = self.ph(h);
        let s: f64 = h.iter().zip(&ph).map(|(a, b)| a * b).sum::<f64>() + r;
        if !(nu.is_finite() && s.is_finite() && s > 0.0) {
            return false;
        }
        for i in 0..N {
            self.x[i] += ph[i] / s * nu;
        }
        for i in 0..N {
            for j in 0..N {
                self.p[i][j] -= ph[i] * ph[j] / s;
            }
        }
        self.symmetrise();
        true
    }

    /// Measurement update, rejected when the innovation exceeds both
    /// `gate_sigmas` standard deviations and `gate_floor` (absolute).
    pub fn update(
        &mut self,
        h: &[f64; N],
        z: f64,
        r: f64,
        gate_sigmas: f64,
        gate_floor: f64,
    ) -> Update {
        let (nu, sd) = self.innovation(h, z, r);
        if !(nu.is_finite() && sd.is_finite() && sd > 0.0) {
            return Update::Rejected { innovation: nu, sd };
        }
        if nu.abs() > gate_sigmas * sd && nu.abs() > gate_floor {
            return Update::Rejected { innovation: nu, sd };
        }
        let ph = self.ph(h);
        let s = sd * sd;
        let mut k = [0.0; N];
        for i in 0..N {
            k[i] = ph[i] / s;
            self.x[i] += k[i] * nu;
        }
        // Joseph-free form P -= K (P h)^T, then symmetrise (stable enough
        // for these small, well-conditioned filters).
        for i in 0..N {
            for j in 0..N {
                self.p[i][j] -= k[i] * ph[j];
            }
        }
        self.symmetrise();
        Update::Accepted { innovation: nu, sd }
    }

    fn symmetrise(&mut self) {
        for i in 0..N {
            for j in (i + 1)..N {
                let v = 0.5 * (self.p[i][j] + self.p[j][i]);
                self.p[i][j] = v;
                self.p[j][i] = v;
            }
            if self.p[i][i].is_nan() || self.p[i][i] <= 0.0 {
                self.p[i][i] = 1e-12;
            }
        }
    }

    /// Whether every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.x.iter().all(|v| v.is_finite()) && self.p.iter().flatten().all(|v| v.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct ConstVel(f64);
    impl ProcessModel<2> for ConstVel {
        fn transition(&self, dt: f64) -> [[f64; 2]; 2] {
            [[1.0, dt], [0.0, 1.0]]
        }
        fn process_noise(&self, dt: f64) -> [[f64; 2]; 2] {
            let q = self.0;
            [
                [q * dt.powi(3) / 3.0, q * dt * dt / 2.0],
                [q * dt * dt / 2.0, q * dt],
            ]
        }
    }

    #[test]
    fn tracks_a_ramp_and_gates_an_outlier() {
        let m = ConstVel(1.0);
        let mut kf = Kalman::new([0.0, 0.0], [100.0, 100.0]);
        let h = [1.0, 0.0];
        for i in 1..=100 {
            kf.predict(&m, 0.1);
            let z = 2.0 * i as f64 * 0.1;
            assert!(matches!(
                kf.update(&h, z, 0.01, 4.0, 0.5),
                Update::Accepted { .. }
            ));
        }
        assert!((kf.x[1] - 2.0).abs() < 0.05, "{:?}", kf.x);
        kf.predict(&m, 0.1);
        let before = kf.x;
        assert!(matches!(
            kf.update(&h, 100.0, 0.01, 4.0, 0.5),
            Update::Rejected { .. }
        ));
        assert_eq!(kf.x, before);
        assert!(kf.is_finite());
    }
}
