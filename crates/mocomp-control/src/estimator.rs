//! Retinal motion estimator: a Kalman filter on the per-B-scan retinal
//! displacement samples of the tracker (`mocomp_perception::RetinaTracker`).
//!
//! Model. State `[r, v, a, b_1 .. b_7]`: the retina's displacement, velocity
//! and acceleration driven by white jerk, plus a constant offset per B-scan
//! (B-scan 0 is the reference). Each B-scan's template was zeroed at its own
//! instant of the first scan and its slice of the retina sits at its own
//! depth, so the five series differ by constants the filter learns.
//!
//! Why a kinematic model and not oscillators: samples arrive at ~45 Hz (5
//! per B5-scan, at their real, irregular acquisition times) and the
//! prediction horizon is ~0.1 s, so the local jerk error `j h^3 / 6` is below
//! 0.5 um even for an 81 um heartbeat at 1 Hz (j = A w^3 ~ 2e4 um/s^3 at
//! h = 0.05 s) and ~0.03 um for the stage sinusoid. A kinematic model needs
//! no frequency to adapt, follows rate variability and non-sinusoidal
//! waveforms, and has no start-up transient while frequencies lock. Its weak
//! spot, long extrapolation, is bounded by the supervisor (coast at most a
//! few scans).
//!
//! Outliers: a sample whose innovation exceeds `gate_sigmas` SDs (and
//! `gate_floor_um`) is rejected, so a wrongly segmented scan does not steer
//! the robot. After `reacquire_after` consecutive scans with every sample
//! rejected the filter re-initialises on the new data (the motion really
//! changed).

use crate::kalman::{Kalman, ProcessModel, Update};
use crate::{check, ControlError};
use mocomp_perception::{RetinaObservation, MAX_BSCANS};
use serde::{Deserialize, Serialize};

const N: usize = 3 + MAX_BSCANS - 1;

/// Parameters of the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// White-jerk power spectral densities of the model bank, um^2/s^5
    /// (smooth stage sinusoids .. heartbeats).
    pub jerk_psd: [f64; MODELS],
    /// Oscillation period of each model, s (0: purely kinematic). A model
    /// with period T has `da/dt = -(2 pi / T)^2 v + jerk`: a sinusoid at
    /// T is then predicted exactly, however far ahead.
    pub period_s: [f64; MODELS],
    /// Per-sample forgetting factor of the models' likelihood scores.
    pub score_forgetting: f64,
    /// Measurement noise SD of one B-scan sample, um.
    pub meas_sd_um: f64,
    /// Random-walk PSD of the per-B-scan offsets, um^2/s.
    pub offset_psd: f64,
    /// Prior SD of the per-B-scan offsets, um.
    pub offset_prior_um: f64,
    /// Gate in innovation SDs.
    pub gate_sigmas: f64,
    /// Innovations below this are never gated, um.
    pub gate_floor_um: f64,
    /// Re-initialise after this many fully rejected scans.
    pub reacquire_after: u32,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            jerk_psd: [
                1.0e4, 1.0e6, 1.0e8, 1e5, 1e5, 1e5, 1e5, 1e5, 1e5, 1e7, 1e7, 1e7,
            ],
            period_s: [0.0, 0.0, 0.0, 5.0, 3.0, 2.0, 1.4, 1.0, 0.7, 5.0, 2.0, 1.0],
            score_forgetting: 0.98,
            meas_sd_um: 0.5,
            offset_psd: 0.01,
            offset_prior_um: 15.0,
            gate_sigmas: 5.0,
            gate_floor_um: 6.0,
            reacquire_after: 4,
        }
    }
}

impl EstimatorParams {
    /// Checks ranges; names the offending field.
    pub fn validate(&self) -> Result<(), ControlError> {
        for q in self.jerk_psd {
            check("estimator.jerk_psd", q, 1e-6, 1e12)?;
        }
        for t in self.period_s {
            if t != 0.0 {
                check("estimator.period_s", t, 0.05, 600.0)?;
            }
        }
        check(
            "estimator.score_forgetting",
            self.score_forgetting,
            0.0,
            0.9999,
        )?;
        check("estimator.meas_sd_um", self.meas_sd_um, 1e-3, 100.0)?;
        check("estimator.offset_psd", self.offset_psd, 0.0, 1e6)?;
        check("estimator.offset_prior_um", self.offset_prior_um, 1e-3, 1e4)?;
        check("estimator.gate_sigmas", self.gate_sigmas, 1.0, 100.0)?;
        check("estimator.gate_floor_um", self.gate_floor_um, 0.0, 1e4)?;
        check(
            "estimator.reacquire_after",
            self.reacquire_after as f64,
            1.0,
            1000.0,
        )
    }
}

struct Model {
    /// Angular frequency (0: kinematic).
    w: f64,
    q: f64,
    qb: f64,
}

impl ProcessModel<N> for Model {
    fn transition(&self, dt: f64) -> [[f64; N]; N] {
        let mut f = [[0.0; N]; N];
        for (i, row) in f.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        if self.w > 0.0 {
            // exp(A dt) for r' = v, v' = a, a' = -w^2 v.
            let (sn, cs) = (self.w * dt).sin_cos();
            let w = self.w;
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
        f
    }
    fn process_noise(&self, dt: f64) -> [[f64; N]; N] {
        let mut m = [[0.0; N]; N];
        let q = self.q;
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
        for (i, row) in m.iter_mut().enumerate().skip(3) {
            row[i] = self.qb * dt;
        }
        m
    }
}

/// What one scan did to the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScanUpdate {
    pub accepted: u32,
    pub rejected: u32,
    /// The filter was (re-)initialised by this scan.
    pub initialised: bool,
}

/// Models in the bank (see `jerk_psd`).
pub const MODELS: usize = 12;

/// The retinal motion estimator (see the module docs): a bank of
/// [`MODELS`] filters that differ only in their jerk PSD; the one with the
/// best recent likelihood predicts.
pub struct RetinaEstimator {
    p: EstimatorParams,
    models: [Model; MODELS],
    kf: Option<[Kalman<N>; MODELS]>,
    /// Exponentially forgotten negative log-likelihood per model.
    score: [f64; MODELS],
    best: usize,
    t_s: f64,
    rejected_scans: u32,
}

impl RetinaEstimator {
    /// An estimator; rejects bad parameters.
    pub fn new(p: EstimatorParams) -> Result<Self, ControlError> {
        p.validate()?;
        Ok(Self {
            p,
            models: std::array::from_fn(|i| Model {
                w: if p.period_s[i] > 0.0 {
                    std::f64::consts::TAU / p.period_s[i]
                } else {
                    0.0
                },
                q: p.jerk_psd[i],
                qb: p.offset_psd,
            }),
            kf: None,
            score: [0.0; MODELS],
            best: 0,
            t_s: f64::NAN,
            rejected_scans: 0,
        })
    }

    /// Forgets everything.
    pub fn reset(&mut self) {
        self.kf = None;
        self.score = [0.0; MODELS];
        self.best = 0;
        self.t_s = f64::NAN;
        self.rejected_scans = 0;
    }

    /// Whether the filter has been initialised.
    pub fn is_ready(&self) -> bool {
        self.kf.is_some()
    }

    /// Time of the latest sample used.
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// Index of the model in use (0 = smoothest).
    pub fn model_in_use(&self) -> usize {
        self.best
    }

    /// (Re-)initialises on a sample of B-scan `b`, keeping learnt per-B-scan
    /// offsets when there are any.
    fn init(&mut self, t: f64, b: usize, z: f64) {
        let old = self.kf.map(|k| k[self.best]);
        let mut var = [self.p.offset_prior_um.powi(2); N];
        let mut x = [0.0; N];
        if let Some(o) = old {
            for i in 3..N {
                x[i] = o.x[i];
                var[i] = o.p[i][i];
            }
        }
        let bias = if b > 0 { x[2 + b] } else { 0.0 };
        x[0] = z - bias;
        var[0] = self.p.meas_sd_um.powi(2) + if b > 0 { var[2 + b] } else { 0.0 };
        var[1] = 150.0f64.powi(2);
        var[2] = 2000.0f64.powi(2);
        let k = Kalman::new(x, var);
        self.kf = Some([k; MODELS]);
        self.score = [0.0; MODELS];
        self.t_s = t;
    }

    /// Folds in one scan's samples (in acquisition order).
    pub fn update(&mut self, obs: &RetinaObservation) -> ScanUpdate {
        let mut u = ScanUpdate::default();
        let r = self.p.meas_sd_um.powi(2);
        let lambda = self.p.score_forgetting;
        let gate = self.p.gate_sigmas;
        let mut pending_init = false;
        for (b, t, z, _cols) in obs.samples() {
            let Some(kfs) = self.kf.as_mut() else {
                self.init(t, b, z);
                u.initialised = true;
                u.accepted += 1;
                continue;
            };
            if t < self.t_s {
                // Out of order (should not happen): ignore the sample.
                u.rejected += 1;
                continue;
            }
            let mut h = [0.0; N];
            h[0] = 1.0;
            if b > 0 {
                h[2 + b] = 1.0;
            }
            let mut verdict = [false; MODELS];
            for (i, kf) in kfs.iter_mut().enumerate() {
                kf.predict(&self.models[i], t - self.t_s);
                let res = kf.update(&h, z, r, gate, self.p.gate_floor_um);
                let (nu, sd, ok) = match res {
                    Update::Accepted { innovation, sd } => (innovation, sd, true),
                    Update::Rejected { innovation, sd } => (innovation, sd, false),
                };
                let nis = if ok { (nu / sd).powi(2) } else { gate * gate };
                let nll = nis + 2.0 * sd.max(1e-6).ln();
                self.score[i] = lambda * self.score[i] + if nll.is_finite() { nll } else { 1e3 };
                verdict[i] = ok;
                if !kf.is_finite() {
                    pending_init = true;
                }
            }
            self.t_s = t;
            if verdict[self.best] {
                u.accepted += 1;
            } else {
                u.rejected += 1;
            }
        }
        // The model with the best recent likelihood predicts.
        self.best = (0..MODELS)
            .min_by(|&a, &b| self.score[a].total_cmp(&self.score[b]))
            .unwrap_or(0);
        if u.accepted == 0 && u.rejected > 0 {
            self.rejected_scans += 1;
        } else if u.accepted > 0 {
            self.rejected_scans = 0;
        }
        if pending_init || self.rejected_scans >= self.p.reacquire_after {
            // Re-acquire on this scan's data.
            self.rejected_scans = 0;
            let mut first = true;
            for (b, t, z, _) in obs.samples() {
                if first {
                    self.init(t, b, z);
                    first = false;
                } else if let Some(kfs) = self.kf.as_mut() {
                    let mut h = [0.0; N];
                    h[0] = 1.0;
                    if b > 0 {
                        h[2 + b] = 1.0;
                    }
                    for (i, kf) in kfs.iter_mut().enumerate() {
                        kf.predict(&self.models[i], t - self.t_s);
                        kf.update(&h, z, r, f64::INFINITY, f64::INFINITY);
                    }
                    self.t_s = t;
                }
            }
            u.initialised = !first;
        }
        u
    }

    /// Predicted displacement and velocity of the retina (B-scan 0's frame)
    /// at time `t_s` (um, um/s), without changing the filter.
    pub fn predict(&self, t_s: f64) -> Option<(f64, f64)> {
        let kf = self.kf.as_ref()?[self.best];
        let dt = (t_s - self.t_s).max(0.0);
        let x = kf.propagated(&self.models[self.best], dt);
        Some((x[0], x[1]))
    }

    /// Like [`RetinaEstimator::predict`], but extrapolates only as far as
    /// the displacement's standard deviation stays within `sd_max_um`
    /// (checked every 10 ms); returns `(r, v, confident)`, with the velocity
    /// zeroed when the prediction had to stop short (coast, then hold).
    pub fn predict_confident(&self, t_s: f64, sd_max_um: f64) -> Option<(f64, f64, bool)> {
        let kf = self.kf.as_ref()?[self.best];
        let m = &self.models[self.best];
        let dt = (t_s - self.t_s).max(0.0);
        let limit = sd_max_um * sd_max_um;
        if kf.propagated_var(m, dt, 0) <= limit {
            let x = kf.propagated(m, dt);
            return Some((x[0], x[1], true));
        }
        let mut ok = 0.0;
        let mut step = 0.01;
        while step < dt && kf.propagated_var(m, step, 0) <= limit {
            ok = step;
            step += 0.01;
        }
        let x = kf.propagated(m, ok);
        Some((x[0], 0.0, false))
    }

    /// Standard deviation of the displacement estimate now (um).
    pub fn position_sd_um(&self) -> Option<f64> {
        self.kf
            .as_ref()
            .map(|k| k[self.best].p[0][0].max(0.0).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_core::Rng;

    /// A B5-scan's worth of samples of `f` starting at `t0`.
    fn obs(
        t0: f64,
        f: &dyn Fn(f64) -> f64,
        offsets: &[f64; 5],
        noise: &mut Rng,
    ) -> RetinaObservation {
        let mut o = RetinaObservation::EMPTY;
        o.n = 5;
        for (b, off) in offsets.iter().enumerate() {
            let t = t0 + 0.01 + 0.02 * b as f64;
            o.t_s[b] = t;
            o.dz_um[b] = f(t) + off + noise.gauss(0.0, 0.4);
            o.columns[b] = 700;
        }
        o
    }

    #[test]
    fn predicts_a_sinusoid_from_irregular_scans() {
        let f = |t: f64| 100.0 * (std::f64::consts::TAU * t / 5.0 + 0.7).sin();
        let offsets = [0.0, 1.3, -2.0, 0.4, 3.1];
        let mut est = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let mut rng = Rng::new(5);
        let mut t = 0.0;
        let mut worst: f64 = 0.0;
        while t < 30.0 {
            let o = obs(t, &f, &offsets, &mut rng);
            est.update(&o);
            // Predict to when a command would take effect: 0.06 s after the
            // last B-scan's mid-time.
            let t_pred = o.t_s[4] + 0.06;
            if t > 10.0 {
                let (z, _) = est.predict(t_pred).unwrap();
                // B-scan 0 frame: its first zero was f(t0) + 0.
                worst = worst.max((z - f(t_pred)).abs());
            }
            // Irregular frame periods: 0.09 .. 0.2 s.
            t += 0.09 + 0.11 * rng.uniform().powi(3);
        }
        assert!(worst < 2.0, "worst prediction error {worst} um");
    }

    #[test]
    fn rejects_a_wrong_scan() {
        let f = |t: f64| 50.0 * (std::f64::consts::TAU * t / 5.0).sin();
        let mut est = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let mut rng = Rng::new(9);
        let offs = [0.0; 5];
        let mut t = 0.0;
        for _ in 0..100 {
            est.update(&obs(t, &f, &offs, &mut rng));
            t += 0.11;
        }
        let before = est.predict(t + 0.05).unwrap().0;
        let mut bad = obs(t, &f, &offs, &mut rng);
        for v in bad.dz_um.iter_mut().take(5) {
            *v += 120.0; // a wrongly segmented scan: 36 rows too deep
        }
        let u = est.update(&bad);
        assert_eq!(u.accepted, 0);
        assert_eq!(u.rejected, 5);
        let after = est.predict(t + 0.05).unwrap().0;
        assert!((after - before).abs() < 1.0, "{before} -> {after}");
        assert!((after - f(t + 0.05)).abs() < 2.0);
    }

    #[test]
    fn reacquires_after_a_real_jump() {
        let mut est = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let mut rng = Rng::new(1);
        let offs = [0.0; 5];
        let mut t = 0.0;
        for k in 0..60 {
            let level = if k < 30 { 0.0 } else { 200.0 };
            est.update(&obs(t, &|_| level, &offs, &mut rng));
            t += 0.11;
        }
        let (z, _) = est.predict(t).unwrap();
        assert!((z - 200.0).abs() < 3.0, "{z}");
    }

    #[test]
    fn bad_parameters_are_rejected() {
        let p = EstimatorParams {
            jerk_psd: [
                1e4,
                f64::NAN,
                1e8,
                1e5,
                1e5,
                1e5,
                1e5,
                1e5,
                1e5,
                1e7,
                1e7,
                1e7,
            ],
            ..Default::default()
        };
        assert!(RetinaEstimator::new(p).is_err());
        let p = EstimatorParams {
            meas_sd_um: -1.0,
            ..Default::default()
        };
        let e = RetinaEstimator::new(p).err().unwrap().to_string();
        assert!(e.contains("meas_sd_um"), "{e}");
    }
}
