//! The pulse model's life in the bank: seeding from the best
//! harmonic-series model, the per-beat rate and amplitude variance at the
//! waveform's foot, and the sanity check that drops a lost beat.

use super::{RetinaEstimator, CORE, KINEMATIC_MODELS, N, PULSE};
use crate::estimator::EstimatorParams;
use crate::kalman::Kalman;

/// The pulse model is (re-)seeded from the best harmonic-series model once
/// the bank has scored this many scans, and at most this often.
const PULSE_SEED_SCANS: u32 = 20;
/// Pulse periods outside `PULSE_PERIOD_MIN_S..=PULSE_PERIOD_MAX_S` mean the
/// tracker lost the beat.
const PULSE_PERIOD_MIN_S: f64 = 0.3;
const PULSE_PERIOD_MAX_S: f64 = 3.0;
/// Points of the grid on which the waveform's foot is searched.
const FOOT_GRID: usize = 64;

impl RetinaEstimator {
    /// Seeds the pulse model from the best heartbeat model once the bank
    /// prefers a heartbeat, and again when it falls behind it.
    pub(super) fn seed_pulse_when_due(&mut self) {
        let series = KINEMATIC_MODELS..PULSE;
        let best_series = series
            .clone()
            .min_by(|&a, &b| self.score[a].total_cmp(&self.score[b]))
            .unwrap_or(KINEMATIC_MODELS);
        let behind = !self.pulse_active
            || (self.pulse_age >= PULSE_SEED_SCANS
                && self.score[PULSE] > 1.5 * self.score[best_series]);
        if self.scans >= PULSE_SEED_SCANS
            && behind
            && (series.contains(&self.best) || self.best == PULSE)
        {
            self.seed_pulse(best_series);
        }
    }

    /// Seeds the pulse model from series model `s`: each harmonic `k` of a
    /// series model is `R_k cos(psi_k)` with `psi_k` rotating at `k w`; the
    /// pulse writes the fundamental as `A sin(phi)` (`A = R_1`,
    /// `phi = psi_1 + pi/2`) and harmonic `k` relative to `k phi`. The
    /// offset, the B-scan offsets and their covariances are copied; the
    /// pulse's own states start with a few um / a few % of uncertainty.
    fn seed_pulse(&mut self, s: usize) {
        let Some(kfs) = self.kf.as_mut() else {
            return;
        };
        let src = kfs[s];
        let w = self.models[s].w;
        let (p1, q1) = (src.x[2], src.x[3]);
        let phi = (q1.atan2(p1) + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::TAU);
        let mut x = src.x;
        x[2] = phi;
        x[3] = w;
        let a = p1.hypot(q1);
        x[4] = a;
        for k in 2..=3 {
            let (p, q) = (src.x[2 * k], src.x[2 * k + 1]);
            let d = q.atan2(p) - k as f64 * phi;
            let r = p.hypot(q) / a.max(1e-6);
            x[2 * k + 1] = r * d.cos();
            x[2 * k + 2] = -r * d.sin();
        }
        let keep = |i: usize| !(2..CORE).contains(&i);
        let mut pm = [[0.0; N]; N];
        for (i, row) in pm.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                if keep(i) && keep(j) {
                    *v = src.p[i][j];
                }
            }
        }
        pm[2][2] = 0.1f64.powi(2);
        pm[3][3] = (0.03 * w).powi(2);
        pm[4][4] = 3.0f64.powi(2);
        for (i, row) in pm.iter_mut().enumerate().take(CORE).skip(5) {
            row[i] = (3.0 / a.max(1e-6)).powi(2);
        }
        kfs[PULSE] = Kalman { x, p: pm };
        self.score[PULSE] = self.score[s];
        self.pulse_active = true;
        self.pulse_age = 0;
    }

    /// A beat's period and size are set when it starts (a renewal
    /// process): once the pulse filter `kf`, just predicted from phase
    /// `phi0`, passes the waveform's foot, its rate and amplitude take
    /// their per-beat variance (`pulse_beat_rate_cv`,
    /// `pulse_beat_amplitude_cv`).
    pub(super) fn add_beat_variance(p: &EstimatorParams, kf: &mut Kalman<N>, phi0: f64) {
        let (cv_w, cv_a) = (p.pulse_beat_rate_cv, p.pulse_beat_amplitude_cv);
        if cv_w + cv_a > 0.0 && Self::passes_foot(&kf.x, phi0) {
            kf.p[3][3] += (cv_w * kf.x[3]).powi(2);
            kf.p[4][4] += (cv_a * kf.x[4]).powi(2);
        }
    }

    /// Whether the pulse phase went from `phi0` to `x`'s (not yet wrapped)
    /// past the foot of the learnt waveform (its minimum: a beat's onset).
    fn passes_foot(x: &[f64; N], phi0: f64) -> bool {
        let tau = std::f64::consts::TAU;
        if !(phi0.is_finite() && x[2].is_finite()) || x[2] <= phi0 {
            return false;
        }
        let foot = Self::foot_phase(x);
        let start = phi0.rem_euclid(tau);
        let mut f = foot;
        if f <= start {
            f += tau;
        }
        f <= start + (x[2] - phi0)
    }

    /// The phase of the foot (the minimum of the shape scaled by the
    /// amplitude's sign) of `x`'s waveform, on a coarse grid: it runs per
    /// sample, for the pulse model only, and its cost does not show in the
    /// estimator's (docs/control.md).
    fn foot_phase(x: &[f64; N]) -> f64 {
        let tau = std::f64::consts::TAU;
        let sign = if x[4] < 0.0 { -1.0 } else { 1.0 };
        let (mut foot, mut lo) = (0.0, f64::INFINITY);
        for k in 0..FOOT_GRID {
            let phi = tau * k as f64 / FOOT_GRID as f64;
            // The shape only (`PulseWave` also takes the derivative).
            let (s2, c2) = (2.0 * phi).sin_cos();
            let (s3, c3) = (3.0 * phi).sin_cos();
            let v = sign * (phi.sin() + x[5] * c2 + x[6] * s2 + x[7] * c3 + x[8] * s3);
            if v < lo {
                lo = v;
                foot = phi;
            }
        }
        foot
    }

    /// Whether a pulse state still describes a beat (finite, rate in range).
    pub(super) fn pulse_sane(x: &[f64; N]) -> bool {
        let (lo, hi) = (PULSE_PERIOD_MIN_S, PULSE_PERIOD_MAX_S);
        let tau = std::f64::consts::TAU;
        x.iter().all(|v| v.is_finite()) && x[3] >= tau / hi && x[3] <= tau / lo
    }
}
