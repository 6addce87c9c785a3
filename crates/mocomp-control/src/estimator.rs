//! Retinal motion estimator: a bank of Kalman filters on the per-B-scan
//! retinal displacement samples of the tracker
//! (`mocomp_perception::RetinaTracker`), fused at their real, irregular
//! acquisition times (docs/control.md, section 2).
//!
//! Every model shares a constant offset per B-scan (B-scan 0 is the
//! reference): each B-scan's template was zeroed at its own instant of the
//! first scan and its slice of the retina sits at its own depth, so the five
//! series differ by constants the filter learns. The motion part differs:
//! white-jerk kinematics (any smooth motion, locally), single oscillators
//! (a stage sinusoid is predicted exactly however far ahead), harmonic
//! series on a grid of heartbeat periods (breathing offset + three
//! harmonics), and one phase-tracking pulse model (an extended Kalman
//! filter whose phase and rate follow beat-to-beat heart-rate changes).
//! The model with the best record of predicting `score_horizon_s` ahead
//! predicts; long extrapolation is bounded by the controller (coast only
//! while the predicted SD stays small) and the supervisor.
//!
//! Outliers: a sample whose innovation exceeds `gate_sigmas` SDs (and
//! `gate_floor_um`) is rejected, so a wrongly segmented scan does not steer
//! the robot; a later sample of the same scan off the same way is that
//! scan's outlier too (see `fuse`). After `reacquire_after` consecutive scans with every sample
//! rejected the filter re-initialises on the new data (the motion really
//! changed).

use crate::kalman::{Kalman, ProcessModel};
use crate::{check, ControlError};
use mocomp_perception::{RetinaObservation, MAX_BSCANS};
use serde::{Deserialize, Serialize};

/// Motion states (the rest are the per-B-scan offsets).
const CORE: usize = 9;
const N: usize = CORE + MAX_BSCANS - 1;
/// Kinematic / single-oscillator models in the bank.
pub const KINEMATIC_MODELS: usize = 12;
/// Harmonic-series (heartbeat) models in the bank.
pub const SERIES_MODELS: usize = 32;
/// Index of the phase-tracking pulse model (the last in the bank).
const PULSE: usize = KINEMATIC_MODELS + SERIES_MODELS;
/// The pulse model is (re-)seeded from the best harmonic-series model once
/// the bank has scored this many scans, and at most this often.
const PULSE_SEED_SCANS: u32 = 20;
/// Pulse periods outside this range (s) mean the tracker lost the beat.
const PULSE_PERIOD_RANGE_S: (f64, f64) = (0.3, 3.0);

/// Parameters of the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// White-jerk power spectral densities of the model bank, um^2/s^5
    /// (smooth stage sinusoids .. heartbeats).
    pub jerk_psd: [f64; KINEMATIC_MODELS],
    /// Oscillation period of each model, s (0: purely kinematic). A model
    /// with period T has `da/dt = -(2 pi / T)^2 v + jerk`: a sinusoid at
    /// T is then predicted exactly, however far ahead.
    pub period_s: [f64; KINEMATIC_MODELS],
    /// Fundamental periods of the harmonic-series models, s. Such a model
    /// holds a slowly moving offset (position and velocity: breathing) plus
    /// the first three harmonics of a quasi-periodic pulse (heartbeat).
    pub series_period_s: [f64; SERIES_MODELS],
    /// Random-walk PSD of each harmonic's two states, um^2/s (amplitude and
    /// phase wander from beat to beat).
    pub series_harmonic_psd: f64,
    /// White-acceleration PSD of the series models' offset, um^2/s^3.
    pub series_offset_psd: f64,
    /// Pulse model: random-walk PSD of the beat rate, rad^2/s^3 (heart-rate
    /// variability: a 5 % beat-to-beat change of a 1 Hz beat is ~0.3 rad/s
    /// per beat).
    pub pulse_rate_psd: f64,
    /// Pulse model: white phase-noise PSD, rad^2/s.
    pub pulse_phase_psd: f64,
    /// Pulse model: coefficient of variation of each beat's rate, added to
    /// the rate's variance once per beat, as the phase passes the learnt
    /// waveform's foot (the beat's onset: a renewal process, where a beat's
    /// period is drawn when it starts). 0: off (the rate only random-walks).
    pub pulse_beat_rate_cv: f64,
    /// Pulse model: coefficient of variation of each beat's size, added to
    /// the amplitude's variance at the same moment. 0: off.
    pub pulse_beat_amplitude_cv: f64,
    /// Pulse model: random-walk PSD of the pulse amplitude, um^2/s
    /// (beat-to-beat stroke changes: the twin's 10 % of ~57 um per beat
    /// is ~30 um^2/s).
    pub pulse_amplitude_psd: f64,
    /// Pulse model: random-walk PSD of the harmonics relative to the
    /// amplitude, 1/s (the waveform's shape, nearly fixed from beat to
    /// beat).
    pub pulse_shape_psd_per_s: f64,
    /// Per-scan forgetting factor of the models' prediction scores.
    pub score_forgetting: f64,
    /// Horizon over which the models' predictions are scored, s.
    pub score_horizon_s: f64,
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
    /// Scans after a (re-)initialisation before the bank counts as locked
    /// (compensation engages only then) ...
    pub lock_scans: u32,
    /// ... unless the model in use already predicts within this RMS, um
    /// (after at least 16 scored scans).
    pub lock_rms_um: f64,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            // Oscillators at PSD 1e2: a driven stage's sinusoid hardly
            // wanders, and a stiffer model holds its phase and amplitude
            // through a 0.4 s processing gap (1e4 until session 6: 1.9 um
            // error after such a gap on the 25 um sinusoid, 0.7 um now). The
            // 1e6 ones cover oscillations that do wander.
            jerk_psd: [
                1.0e4, 1.0e6, 1.0e8, 1e2, 1e2, 1e2, 1e2, 1e2, 1e2, 1e6, 1e6, 1e6,
            ],
            period_s: [0.0, 0.0, 0.0, 5.0, 3.0, 2.0, 1.4, 1.0, 0.7, 5.0, 2.0, 1.0],
            // Geometric grid over 0.6-1.5 s (100-40 beats per minute), 3 %
            // apart: a heartbeat is then within 1.5 % of some model.
            series_period_s: std::array::from_fn(|i| {
                0.6 * (1.5f64 / 0.6).powf(i as f64 / (SERIES_MODELS - 1) as f64)
            }),
            series_harmonic_psd: 30.0,
            series_offset_psd: 2000.0,
            pulse_rate_psd: 0.03,
            pulse_phase_psd: 1e-4,
            pulse_beat_rate_cv: 0.05,
            pulse_beat_amplitude_cv: 0.0,
            // Session 9: one amplitude scales the whole waveform (until
            // then each harmonic had its own absolute random walk at
            // 1 um^2/s, and a stronger beat had to be learnt in five
            // states; 0.2 s-ahead error on physio-seated seeds 1-3:
            // 8.7 / 9.6 / 7.7 um -> 7.2 / 6.8 / 7.1).
            pulse_amplitude_psd: 30.0,
            pulse_shape_psd_per_s: 1e-5,
            score_forgetting: 0.95,
            score_horizon_s: 0.15,
            meas_sd_um: 0.5,
            offset_psd: 0.01,
            offset_prior_um: 15.0,
            gate_sigmas: 5.0,
            gate_floor_um: 6.0,
            reacquire_after: 4,
            lock_scans: 25,
            lock_rms_um: 1.0,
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
        for t in self.series_period_s {
            check("estimator.series_period_s", t, 0.1, 60.0)?;
        }
        check(
            "estimator.series_harmonic_psd",
            self.series_harmonic_psd,
            0.0,
            1e9,
        )?;
        check(
            "estimator.series_offset_psd",
            self.series_offset_psd,
            0.0,
            1e9,
        )?;
        check("estimator.pulse_rate_psd", self.pulse_rate_psd, 0.0, 1e4)?;
        check("estimator.pulse_phase_psd", self.pulse_phase_psd, 0.0, 1e4)?;
        check(
            "estimator.pulse_beat_rate_cv",
            self.pulse_beat_rate_cv,
            0.0,
            0.5,
        )?;
        check(
            "estimator.pulse_beat_amplitude_cv",
            self.pulse_beat_amplitude_cv,
            0.0,
            1.0,
        )?;
        check(
            "estimator.pulse_amplitude_psd",
            self.pulse_amplitude_psd,
            0.0,
            1e9,
        )?;
        check(
            "estimator.pulse_shape_psd_per_s",
            self.pulse_shape_psd_per_s,
            0.0,
            1e3,
        )?;
        check(
            "estimator.score_forgetting",
            self.score_forgetting,
            0.0,
            0.9999,
        )?;
        check("estimator.score_horizon_s", self.score_horizon_s, 0.0, 5.0)?;
        check("estimator.meas_sd_um", self.meas_sd_um, 1e-3, 100.0)?;
        check("estimator.offset_psd", self.offset_psd, 0.0, 1e6)?;
        check("estimator.offset_prior_um", self.offset_prior_um, 1e-3, 1e4)?;
        check("estimator.gate_sigmas", self.gate_sigmas, 1.0, 100.0)?;
        check("estimator.gate_floor_um", self.gate_floor_um, 0.0, 1e4)?;
        check("estimator.lock_scans", self.lock_scans as f64, 0.0, 1e4)?;
        check("estimator.lock_rms_um", self.lock_rms_um, 0.0, 1e4)?;
        check(
            "estimator.reacquire_after",
            self.reacquire_after as f64,
            1.0,
            1000.0,
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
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

#[derive(Debug, Clone, Copy)]
struct Model {
    kind: Kind,
    /// Angular frequency (0: kinematic).
    w: f64,
    /// Kinematic: jerk PSD. Series: harmonic-state PSD.
    q: f64,
    /// Series, pulse: offset acceleration PSD.
    qo: f64,
    /// Pulse: rate random-walk and phase PSDs.
    qr: f64,
    qp: f64,
    qb: f64,
    /// Pulse: amplitude random-walk PSD (um^2/s); `q` is then the PSD of
    /// the harmonics relative to it (1/s).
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
    /// Pulse waveform at `x`'s phase: value and derivative by phase.
    fn pulse_wave(x: &[f64; N]) -> (f64, f64) {
        let phi = x[2];
        let (s1, c1) = phi.sin_cos();
        let (s2, c2) = (2.0 * phi).sin_cos();
        let (s3, c3) = (3.0 * phi).sin_cos();
        let a = x[4];
        let v = a * (s1 + x[5] * c2 + x[6] * s2 + x[7] * c3 + x[8] * s3);
        let d = a * (c1 + 2.0 * (x[6] * c2 - x[5] * s2) + 3.0 * (x[8] * c3 - x[7] * s3));
        (v, d)
    }
    /// Displacement of the retina in state `x`.
    fn pos_at(&self, x: &[f64; N]) -> f64 {
        match self.kind {
            Kind::Pulse => x[0] + Self::pulse_wave(x).0,
            _ => dot(&self.pos_lin(), x),
        }
    }
    /// Velocity of the retina in state `x`.
    fn vel_at(&self, x: &[f64; N]) -> f64 {
        match self.kind {
            Kind::Kinematic => x[1],
            // d p_k / dt = -k w q_k.
            Kind::Series => x[1] - self.w * (x[3] + 2.0 * x[5] + 3.0 * x[7]),
            Kind::Pulse => x[1] + x[3] * Self::pulse_wave(x).1,
        }
    }
    /// Jacobian of the displacement readout at `x`.
    fn pos_jac(&self, x: &[f64; N]) -> [f64; N] {
        if self.kind != Kind::Pulse {
            return self.pos_lin();
        }
        let phi = x[2];
        let mut c = [0.0; N];
        c[0] = 1.0;
        c[2] = Self::pulse_wave(x).1;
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
    /// Predicted sample of B-scan `b` in state `x`.
    fn meas(&self, x: &[f64; N], b: usize) -> f64 {
        let bias = if b > 0 && CORE + b - 1 < N {
            x[CORE + b - 1]
        } else {
            0.0
        };
        self.pos_at(x) + bias
    }
    /// Measurement Jacobian of a B-scan-`b` sample at `x`.
    fn h(&self, x: &[f64; N], b: usize) -> [f64; N] {
        let mut h = self.pos_jac(x);
        if b > 0 && CORE + b - 1 < N {
            h[CORE + b - 1] = 1.0;
        }
        h
    }
}

fn dot(a: &[f64; N], b: &[f64; N]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl ProcessModel<N> for Model {
    fn transition(&self, dt: f64) -> [[f64; N]; N] {
        let mut f = [[0.0; N]; N];
        for (i, row) in f.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        match self.kind {
            Kind::Kinematic if self.w > 0.0 => {
                // exp(A dt) for r' = v, v' = a, a' = -w^2 v.
                let (sn, cs) = (self.w * dt).sin_cos();
                let w = self.w;
                f[0][1] = sn / w;
                f[0][2] = (1.0 - cs) / (w * w);
                f[1][1] = cs;
                f[1][2] = sn / w;
                f[2][1] = -w * sn;
                f[2][2] = cs;
            }
            Kind::Kinematic => {
                f[0][1] = dt;
                f[0][2] = 0.5 * dt * dt;
                f[1][2] = dt;
            }
            Kind::Pulse => {
                f[0][1] = dt;
                f[2][3] = dt;
            }
            Kind::Series => {
                f[0][1] = dt;
                for k in 1..=3 {
                    let (sn, cs) = (k as f64 * self.w * dt).sin_cos();
                    let (ip, iq) = (2 * k, 2 * k + 1);
                    f[ip][ip] = cs;
                    f[ip][iq] = -sn;
                    f[iq][ip] = sn;
                    f[iq][iq] = cs;
                }
            }
        }
        f
    }
    fn process_noise(&self, dt: f64) -> [[f64; N]; N] {
        let mut m = [[0.0; N]; N];
        let q = self.q;
        match self.kind {
            Kind::Kinematic => {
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
            Kind::Series => {
                let qo = self.qo;
                m[0][0] = qo * dt.powi(3) / 3.0;
                m[0][1] = qo * dt * dt / 2.0;
                m[1][0] = m[0][1];
                m[1][1] = qo * dt;
                for (i, row) in m.iter_mut().enumerate().take(CORE).skip(2) {
                    row[i] = q * dt;
                }
            }
            Kind::Pulse => {
                let qo = self.qo;
                m[0][0] = qo * dt.powi(3) / 3.0;
                m[0][1] = qo * dt * dt / 2.0;
                m[1][0] = m[0][1];
                m[1][1] = qo * dt;
                let qr = self.qr;
                m[2][2] = self.qp * dt + qr * dt.powi(3) / 3.0;
                m[2][3] = qr * dt * dt / 2.0;
                m[3][2] = m[2][3];
                m[3][3] = qr * dt;
                m[4][4] = self.qa * dt;
                for (i, row) in m.iter_mut().enumerate().take(CORE).skip(5) {
                    row[i] = q * dt;
                }
            }
        }
        for (i, row) in m.iter_mut().enumerate().skip(CORE) {
            row[i] = self.qb * dt;
        }
        m
    }
}

/// The model in use and its mean state at one moment
/// ([`RetinaEstimator::snapshot`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateSnapshot {
    best: usize,
    x: [f64; N],
    t_s: f64,
}

/// What one scan did to the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ScanUpdate {
    pub accepted: u32,
    pub rejected: u32,
    /// The filter was (re-)initialised by this scan.
    pub initialised: bool,
}

/// Models in the bank: kinematic, harmonic-series, and one pulse tracker.
pub const MODELS: usize = KINEMATIC_MODELS + SERIES_MODELS + 1;

/// The retinal motion estimator (see the module docs): a bank of
/// [`MODELS`] filters that differ only in their jerk PSD; the one with the
/// best recent likelihood predicts.
pub struct RetinaEstimator {
    p: EstimatorParams,
    models: [Model; MODELS],
    kf: Option<[Kalman<N>; MODELS]>,
    /// Exponentially forgotten squared prediction error per model.
    score: [f64; MODELS],
    /// The time, `score_horizon_s` after the last scan's newest sample,
    /// at which the next scan scores the models.
    score_at_s: Option<f64>,
    best: usize,
    t_s: f64,
    rejected_scans: u32,
    /// Whether the pulse model has been seeded (it is not scored, updated
    /// or chosen before).
    pulse_active: bool,
    /// Scans since the bank was (re-)initialised, and since the pulse
    /// model was seeded.
    scans: u32,
    pulse_age: u32,
    /// Scans since the model in use last changed.
    best_for: u32,
    /// Scans that scored the bank since the last (re-)initialisation.
    scored: u32,
    /// Scans folded in since construction (never reset).
    updates: u64,
    /// For [`RetinaEstimator::surprise_at`]: the model in use and its mean
    /// state (at the time the filter had) before the last scan, and that
    /// scan, if all its samples were accepted. Kept, not evaluated: it is
    /// asked for once per anchoring, not per scan.
    before_last: Option<(usize, [f64; N], f64, RetinaObservation)>,
    /// Samples of the scan now being acquired that were fused ahead of it
    /// ([`RetinaEstimator::fuse_early`]): per B-scan slot its time and
    /// whether it was accepted.
    early: [Option<(f64, bool)>; MAX_BSCANS],
    /// The bank as the last whole scan left it (mean states, time, model in
    /// use), kept at the first early sample so that the scan still scores
    /// the models on the prediction they made before it.
    early_from: Option<([[f64; N]; MODELS], f64, usize)>,
    /// An early sample left a filter non-finite: re-initialise at the scan.
    early_pending_init: bool,
    /// The innovation (for the model in use, um) of the last sample of the
    /// scan being fused that was rejected as an outlier, if any: later
    /// samples of that scan off the same way are the same wrong
    /// segmentation (see [`RetinaEstimator::fuse`]).
    scan_outlier_um: Option<f64>,
    /// Time of the newest sample as the last whole scan left it.
    t_scan_s: f64,
}

impl RetinaEstimator {
    /// An estimator; rejects bad parameters.
    pub fn new(p: EstimatorParams) -> Result<Self, ControlError> {
        p.validate()?;
        Ok(Self {
            p,
            models: std::array::from_fn(|i| {
                if i < KINEMATIC_MODELS {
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
                } else if i < PULSE {
                    Model {
                        kind: Kind::Series,
                        w: std::f64::consts::TAU / p.series_period_s[i - KINEMATIC_MODELS],
                        q: p.series_harmonic_psd,
                        qo: p.series_offset_psd,
                        qr: 0.0,
                        qp: 0.0,
                        qb: p.offset_psd,
                        qa: 0.0,
                    }
                } else {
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
            }),
            kf: None,
            score: Self::fresh_scores(),
            score_at_s: None,
            best: 0,
            t_s: f64::NAN,
            rejected_scans: 0,
            pulse_active: false,
            scans: 0,
            pulse_age: 0,
            best_for: 0,
            scored: 0,
            updates: 0,
            before_last: None,
            early: [None; MAX_BSCANS],
            early_from: None,
            early_pending_init: false,
            scan_outlier_um: None,
            t_scan_s: f64::NAN,
        })
    }

    /// Scores of a fresh bank: the unseeded pulse model cannot be chosen.
    fn fresh_scores() -> [f64; MODELS] {
        let mut s = [0.0; MODELS];
        s[PULSE] = f64::INFINITY;
        s
    }

    /// Forgets everything.
    pub fn reset(&mut self) {
        self.kf = None;
        self.score_at_s = None;
        self.score = Self::fresh_scores();
        self.best = 0;
        self.best_for = 0;
        self.t_s = f64::NAN;
        self.rejected_scans = 0;
        self.pulse_active = false;
        self.scans = 0;
        self.pulse_age = 0;
        self.scored = 0;
        self.before_last = None;
        self.clear_early();
        self.t_scan_s = f64::NAN;
    }

    fn clear_early(&mut self) {
        self.early = [None; MAX_BSCANS];
        self.early_from = None;
        self.early_pending_init = false;
        self.scan_outlier_um = None;
    }

    /// Whether the filter has been initialised.
    pub fn is_ready(&self) -> bool {
        self.kf.is_some()
    }

    /// Whether the bank has scored enough scans since its last
    /// (re-)initialisation for its choice of model to mean something
    /// (`lock_scans`; a heartbeat model needs a few beats).
    /// Locked early if a periodic model (oscillator, series, pulse) is in
    /// use and has predicted the last scans within `lock_rms_um` (a stage
    /// sinusoid locks in ~1-2 s). A kinematic model does not lock early: it
    /// predicts the next 0.15 s of a smooth motion well but has no memory
    /// to coast through an acquisition gap with.
    pub fn is_locked(&self) -> bool {
        if self.kf.is_none() {
            return false;
        }
        if self.scans >= self.p.lock_scans {
            return true;
        }
        let n = self.scored as i32;
        let periodic = self.best >= KINEMATIC_MODELS || self.p.period_s[self.best] > 0.0;
        if n < 16 || !periodic {
            return false;
        }
        let lambda = self.p.score_forgetting;
        let norm = (1.0 - lambda) / (1.0 - lambda.powi(n));
        (self.score[self.best] * norm).sqrt() <= self.p.lock_rms_um
    }

    /// Time of the latest sample used (fused early or with its scan).
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// Time of the newest sample of the last whole scan
    /// ([`RetinaEstimator::update`]); samples fused early do not move it.
    pub fn scan_time_s(&self) -> f64 {
        self.t_scan_s
    }

    /// The models' current likelihood scores (lower is better): kinematic
    /// models first, then the harmonic-series ones.
    pub fn scores(&self) -> &[f64; MODELS] {
        &self.score
    }

    /// Index of the model in use (0 = smoothest).
    pub fn model_in_use(&self) -> usize {
        self.best
    }

    /// (Re-)initialises on a sample of B-scan `b`, keeping learnt per-B-scan
    /// offsets when there are any.
    fn init(&mut self, t: f64, b: usize, z: f64) {
        let old = self.kf.map(|k| k[self.best]);
        let mut bias_x = [0.0; N];
        let mut bias_var = [self.p.offset_prior_um.powi(2); N];
        if let Some(o) = old {
            for i in CORE..N {
                bias_x[i] = o.x[i];
                bias_var[i] = o.p[i][i];
            }
        }
        let bias = if b > 0 { bias_x[CORE + b - 1] } else { 0.0 };
        let bias_v = if b > 0 { bias_var[CORE + b - 1] } else { 0.0 };
        let kfs: [Kalman<N>; MODELS] = std::array::from_fn(|i| {
            let mut x = bias_x;
            let mut var = bias_var;
            for v in var.iter_mut().take(CORE) {
                *v = 0.0;
            }
            x[0] = z - bias;
            var[0] = self.p.meas_sd_um.powi(2) + bias_v;
            match self.models[i].kind {
                Kind::Kinematic => {
                    var[1] = 150.0f64.powi(2);
                    var[2] = 2000.0f64.powi(2);
                }
                // Seeded later from a series model (`seed_pulse`).
                Kind::Pulse => {}
                Kind::Series => {
                    var[1] = 50.0f64.powi(2);
                    for v in var.iter_mut().take(CORE).skip(2) {
                        *v = 40.0f64.powi(2);
                    }
                }
            }
            Kalman::new(x, var)
        });
        self.kf = Some(kfs);
        self.score = Self::fresh_scores();
        self.score_at_s = None;
        self.t_s = t;
        self.pulse_active = false;
        self.scans = 0;
        self.pulse_age = 0;
        self.scored = 0;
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

    /// Whether the pulse phase went from `phi0` to `x`'s (not yet wrapped)
    /// past the foot of the learnt waveform (its minimum: a beat's onset).
    fn passes_foot(x: &[f64; N], phi0: f64) -> bool {
        let tau = std::f64::consts::TAU;
        if !(phi0.is_finite() && x[2].is_finite()) || x[2] <= phi0 {
            return false;
        }
        // The foot (the waveform's minimum, of the shape scaled by the
        // amplitude's sign), on a 64-point grid (per sample, pulse model
        // only; not visible in the estimator's cost, docs/control.md,
        // session 18).
        let sign = if x[4] < 0.0 { -1.0 } else { 1.0 };
        let (mut foot, mut lo) = (0.0, f64::INFINITY);
        for k in 0..64 {
            let phi = tau * k as f64 / 64.0;
            // The shape only (`pulse_wave` also takes the derivative).
            let (s2, c2) = (2.0 * phi).sin_cos();
            let (s3, c3) = (3.0 * phi).sin_cos();
            let v = sign * (phi.sin() + x[5] * c2 + x[6] * s2 + x[7] * c3 + x[8] * s3);
            if v < lo {
                lo = v;
                foot = phi;
            }
        }
        let start = phi0.rem_euclid(tau);
        let mut f = foot;
        if f <= start {
            f += tau;
        }
        f <= start + (x[2] - phi0)
    }

    /// Whether a pulse state still describes a beat (finite, rate in range).
    fn pulse_sane(x: &[f64; N]) -> bool {
        let (lo, hi) = PULSE_PERIOD_RANGE_S;
        let tau = std::f64::consts::TAU;
        x.iter().all(|v| v.is_finite()) && x[3] >= tau / hi && x[3] <= tau / lo
    }

    /// Fuses one sample of B-scan `b` at `t` (not before the filter's
    /// time) into every model; returns whether it was accepted and whether
    /// a series or kinematic filter went non-finite (re-initialise).
    fn fuse(&mut self, b: usize, t: f64, z: f64) -> (bool, bool) {
        let Some(kfs) = self.kf.as_mut() else {
            return (false, false);
        };
        let r = self.p.meas_sd_um.powi(2);
        let gate = self.p.gate_sigmas;
        // A sample is an outlier only if every model finds it implausible
        // (beyond `gate_sigmas` SDs and `gate_floor_um`): a wrongly
        // segmented scan then steers no model, while a fast true motion
        // that one model did not expect is still followed.
        let dt = t - self.t_s;
        let mut ok = false;
        let mut pending_init = false;
        // The innovation of the model in use (the best-scored active model:
        // the pulse model may have been dropped since the scan began).
        let (mut nu_best, mut best_score) = (f64::NAN, f64::INFINITY);
        let active = self.pulse_active;
        for (i, kf) in kfs.iter_mut().enumerate() {
            if i == PULSE && !active {
                continue;
            }
            let m = &self.models[i];
            let phi0 = kf.x[2];
            kf.predict(m, dt);
            let (cv_w, cv_a) = (self.p.pulse_beat_rate_cv, self.p.pulse_beat_amplitude_cv);
            if i == PULSE && cv_w + cv_a > 0.0 && Self::passes_foot(&kf.x, phi0) {
                kf.p[3][3] += (cv_w * kf.x[3]).powi(2);
                kf.p[4][4] += (cv_a * kf.x[4]).powi(2);
            }
            let nu = z - m.meas(&kf.x, b);
            if self.score[i] < best_score {
                best_score = self.score[i];
                nu_best = nu;
            }
            let sd = kf.innovation_sd(&m.h(&kf.x, b), r);
            if nu.is_finite() && (nu.abs() <= gate * sd || nu.abs() <= self.p.gate_floor_um) {
                ok = true;
            }
        }
        // A wrongly segmented scan is wrong in all its B-scans, the same
        // way. Its first samples are rejected, but each rejection lets the
        // bank's uncertainty grow, and the widest model may accept a later
        // one, which then steers every model (faults campaign, seed 23
        // trial 3, streamed: B-scans 0-3 rejected at -104 um against a
        // prediction of ~+10, B-scan 4 accepted by one kinematic model at
        // 4.5 SD; the tip left the retina in the blackout that followed). A
        // later sample of the scan off the model in use the same way (same
        // sign, at least half the rejected innovation) corroborates that
        // outlier and is rejected too; one that is not is judged on its own
        // (one bad B-scan does not spoil the rest). A real motion change
        // that every model missed is then rejected whole scans at a time,
        // and re-acquired after `reacquire_after` of them, as before.
        if let Some(nu0) = self.scan_outlier_um {
            if nu_best * nu0 > 0.0 && nu_best.abs() >= 0.5 * nu0.abs() {
                ok = false;
            }
        }
        if !ok && nu_best.is_finite() {
            self.scan_outlier_um = Some(nu_best);
        }
        for (i, kf) in kfs.iter_mut().enumerate() {
            if i == PULSE && !active {
                continue;
            }
            if ok {
                let m = &self.models[i];
                let nu = z - m.meas(&kf.x, b);
                kf.update_linearised(&m.h(&kf.x, b), nu, r);
            }
            if i == PULSE {
                kf.x[2] = kf.x[2].rem_euclid(std::f64::consts::TAU);
                if !Self::pulse_sane(&kf.x) || !kf.is_finite() {
                    // Lost the beat: drop it until it is seeded again.
                    self.pulse_active = false;
                    self.score[PULSE] = f64::INFINITY;
                }
            } else if !kf.is_finite() {
                pending_init = true;
            }
        }
        self.t_s = t;
        (ok, pending_init)
    }

    /// Fuses one B-scan's sample as soon as that B-scan is processed,
    /// before the rest of its B5-scan (`b`: its slot, `t_s`: its
    /// acquisition time). The scan-level work (scoring, model choice,
    /// seeding, re-acquisition) waits for [`RetinaEstimator::update`] with
    /// the whole scan, which skips the samples fused here. Returns whether
    /// the sample was fused: not before the filter is initialised, not out
    /// of order, not a non-finite value.
    pub fn fuse_early(&mut self, b: usize, t_s: f64, z_um: f64) -> bool {
        let Some(kfs) = self.kf.as_ref() else {
            return false;
        };
        if b >= MAX_BSCANS || !t_s.is_finite() || !z_um.is_finite() || t_s < self.t_s {
            return false;
        }
        if self.early_from.is_none() {
            let mut x = [[0.0; N]; MODELS];
            for (xi, ki) in x.iter_mut().zip(kfs) {
                *xi = ki.x;
            }
            self.early_from = Some((x, self.t_s, self.best));
        }
        let (ok, bad) = self.fuse(b, t_s, z_um);
        self.early_pending_init |= bad;
        self.early[b] = Some((t_s, ok));
        true
    }

    /// Folds in one scan's samples (in acquisition order).
    pub fn update(&mut self, obs: &RetinaObservation) -> ScanUpdate {
        let mut u = ScanUpdate::default();
        self.updates += 1;
        // The bank before this scan: as the last whole scan left it, also
        // when some of this scan's samples were fused early (no copy of
        // the bank otherwise).
        let early = self.early_from.take();
        let (t_from, best_from) = early.as_ref().map_or((self.t_s, self.best), |e| (e.1, e.2));
        let x_from =
            |kfs: &[Kalman<N>; MODELS], i: usize| early.as_ref().map_or(kfs[i].x, |e| e.0[i]);
        self.before_last = self
            .kf
            .as_ref()
            .map(|k| (best_from, x_from(k, best_from), t_from, *obs));
        let r = self.p.meas_sd_um.powi(2);
        let lambda = self.p.score_forgetting;
        // Score each model on the prediction it made at the previous scan
        // for `score_horizon_s` ahead (the horizon that matters for control
        // and coasting), against this scan's sample closest to that time.
        if let (Some(kfs), Some(t_target)) = (self.kf.as_ref(), self.score_at_s.take()) {
            let best = obs
                .samples()
                .min_by(|a, b| (a.1 - t_target).abs().total_cmp(&(b.1 - t_target).abs()));
            if let Some((b, t, z, _)) = best.filter(|s| (s.1 - t_target).abs() <= 0.06) {
                // Each model's prediction, made from its state at the
                // previous scan, for this sample's own time and B-scan.
                let mut err = [f64::INFINITY; MODELS];
                for (i, err_i) in err.iter_mut().enumerate() {
                    if i == PULSE && !self.pulse_active {
                        continue;
                    }
                    let x0 = x_from(kfs, i);
                    let x = crate::kalman::propagate(&self.models[i], &x0, (t - t_from).max(0.0));
                    let e = self.models[i].meas(&x, b) - z;
                    *err_i = if e.is_finite() {
                        e.abs()
                    } else {
                        f64::INFINITY
                    };
                }
                // Score only on a plausible sample (some model expected it:
                // a wrongly segmented scan must not reshuffle the bank). Not
                // "the model in use expected it": a bad model in use would
                // then never be demoted.
                let closest = err.iter().copied().fold(f64::INFINITY, f64::min);
                if closest <= 4.0 * self.p.gate_floor_um {
                    self.scored = self.scored.saturating_add(1);
                    for (i, e) in err.iter().enumerate() {
                        if i == PULSE && !self.pulse_active {
                            continue;
                        }
                        self.score[i] = lambda * self.score[i] + (e * e).min(1e6);
                    }
                }
            }
        }
        let mut pending_init = std::mem::take(&mut self.early_pending_init);
        for (b, t, z, _cols) in obs.samples() {
            if let Some((te, ok)) = self.early[b] {
                if te == t {
                    // Fused ahead of its scan.
                    if ok {
                        u.accepted += 1;
                    } else {
                        u.rejected += 1;
                    }
                    continue;
                }
            }
            if self.kf.is_none() {
                self.init(t, b, z);
                u.initialised = true;
                u.accepted += 1;
                continue;
            }
            if t < self.t_s {
                // Out of order (should not happen): ignore the sample.
                u.rejected += 1;
                continue;
            }
            let (ok, bad) = self.fuse(b, t, z);
            pending_init |= bad;
            if ok {
                u.accepted += 1;
            } else {
                u.rejected += 1;
            }
        }
        self.early = [None; MAX_BSCANS];
        self.scan_outlier_um = None;
        if u.rejected > 0 || u.initialised {
            self.before_last = None;
        }
        if self.kf.is_some() {
            self.scans = self.scans.saturating_add(1);
            self.pulse_age = self.pulse_age.saturating_add(1);
            // Seed the pulse model from the best heartbeat model once the
            // bank prefers a heartbeat, and again when it falls behind it.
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
        if self.kf.is_some() {
            self.score_at_s = Some(self.t_s + self.p.score_horizon_s);
        }
        // The model with the best recent prediction record predicts.
        let best = (0..MODELS)
            .min_by(|&a, &b| self.score[a].total_cmp(&self.score[b]))
            .unwrap_or(0);
        self.best_for = if best == self.best {
            self.best_for.saturating_add(1)
        } else {
            0
        };
        self.best = best;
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
                    for (i, kf) in kfs.iter_mut().enumerate() {
                        if i == PULSE {
                            continue; // not seeded after a re-initialisation
                        }
                        let m = &self.models[i];
                        kf.predict(m, t - self.t_s);
                        let nu = z - m.meas(&kf.x, b);
                        kf.update_linearised(&m.h(&kf.x, b), nu, r);
                    }
                    self.t_s = t;
                }
            }
            u.initialised = !first;
        }
        self.t_scan_s = self.t_s;
        u
    }

    /// Predicted displacement and velocity of the retina (B-scan 0's frame)
    /// at time `t_s` (um, um/s), without changing the filter.
    pub fn predict(&self, t_s: f64) -> Option<(f64, f64)> {
        let kf = self.kf.as_ref()?[self.best];
        let m = &self.models[self.best];
        let dt = (t_s - self.t_s).max(0.0);
        let x = kf.propagated(m, dt);
        Some((m.pos_at(&x), m.vel_at(&x)))
    }

    /// Like [`RetinaEstimator::predict`], but extrapolates only as far as
    /// the displacement's standard deviation stays within `sd_max_um`
    /// (checked every 10 ms); returns `(r, v, confident)`, with the velocity
    /// zeroed when the prediction had to stop short (coast, then hold).
    pub fn predict_confident(&self, t_s: f64, sd_max_um: f64) -> Option<(f64, f64, bool)> {
        let kf = self.kf.as_ref()?[self.best];
        let m = &self.models[self.best];
        let dt = (t_s - self.t_s).max(0.0);
        match Self::confident_until(&kf, m, sd_max_um, dt, dt) {
            None => {
                let x = kf.propagated(m, dt);
                Some((m.pos_at(&x), m.vel_at(&x), true))
            }
            Some(ok) => {
                let x = kf.propagated(m, ok);
                Some((m.pos_at(&x), 0.0, false))
            }
        }
    }

    /// `None` if the displacement's SD after `at` (from the filter's time)
    /// is within `sd_max_um`; otherwise the last 10 ms step before `until`
    /// up to which it stays within (0 if none).
    fn confident_until(
        kf: &Kalman<N>,
        m: &Model,
        sd_max_um: f64,
        at: f64,
        until: f64,
    ) -> Option<f64> {
        let limit = sd_max_um * sd_max_um;
        // Variance of the (linearised) displacement readout after `h`.
        let var_after = |h: f64| {
            let x = kf.propagated(m, h);
            kf.propagated_var_along(m, h, &m.pos_jac(&x))
        };
        if var_after(at) <= limit {
            return None;
        }
        let mut ok = 0.0;
        let mut step = 0.01;
        while step < until && var_after(step) <= limit {
            ok = step;
            step += 0.01;
        }
        Some(ok)
    }

    /// Predicted displacement at `t0_s + (k + 1) dt_s` for each `k` of
    /// `out`. If the prediction for `t0_s` itself is no longer confident
    /// (SD beyond `sd_max_um`: coasting too long since the last sample),
    /// the whole path holds the last confident displacement (as
    /// [`RetinaEstimator::predict_confident`]); otherwise the path is the
    /// mean prediction (the planner weights it down further ahead; holding
    /// it flat there would make the planner brake before every beat).
    /// Returns false when the filter is not initialised.
    pub fn predict_path(&self, t0_s: f64, dt_s: f64, sd_max_um: f64, out: &mut [f64]) -> bool {
        let Some(kfs) = self.kf.as_ref() else {
            return false;
        };
        let kf = kfs[self.best];
        let m = &self.models[self.best];
        let start = (t0_s - self.t_s).max(0.0);
        let end = start + dt_s * out.len() as f64;
        // Last offset (from the filter's time) still confident.
        let conf = Self::confident_until(&kf, m, sd_max_um, start, end).unwrap_or(end);
        let f = m.transition(dt_s);
        let mut x = kf.propagated(m, start.min(conf));
        let held = m.pos_at(&kf.propagated(m, conf));
        for (k, o) in out.iter_mut().enumerate() {
            if start + dt_s * (k + 1) as f64 > conf {
                // Hold the last confident displacement.
                *o = held;
                continue;
            }
            let mut y = [0.0; N];
            for (yi, row) in y.iter_mut().zip(&f) {
                *yi = row.iter().zip(&x).map(|(a, b)| a * b).sum();
            }
            x = y;
            *o = m.pos_at(&x);
        }
        true
    }

    /// Scans since the model in use last changed (0: it changed on the
    /// last scan).
    pub fn model_in_use_for(&self) -> u32 {
        self.best_for
    }

    /// Scans folded in so far (a change means a new scan).
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// How wrong the prediction for `t_s` was, as the last scan shows: the
    /// mean error of the model in use's prediction (from its state before
    /// that scan, the same state a prediction for `t_s` made between the
    /// two scans came from) against that scan's samples within
    /// `half_window_s` of `t_s`. `None` without such samples (a gap) or if
    /// the scan had a rejected sample or re-initialised the bank. The
    /// controller refines its anchor with it: a prediction between scans
    /// errs by ~1 um on a stage sinusoid and by several um on a jittered
    /// heartbeat, and the anchor would keep that error for the whole run.
    pub fn surprise_at(&self, t_s: f64, half_window_s: f64) -> Option<f64> {
        let (best, x0, t0, obs) = self.before_last.as_ref()?;
        self.surprise(*best, x0, *t0, obs, t_s, half_window_s)
    }

    /// The model in use and its mean state now, for
    /// [`RetinaEstimator::surprise_since`].
    pub fn snapshot(&self) -> Option<EstimateSnapshot> {
        let kf = self.kf.as_ref()?[self.best];
        Some(EstimateSnapshot {
            best: self.best,
            x: kf.x,
            t_s: self.t_s,
        })
    }

    /// Like [`RetinaEstimator::surprise_at`], for a prediction made from
    /// `from` (taken between scans, possibly after some of the last scan's
    /// samples were fused early): how wrong it was, as the last scan's
    /// samples after `from`'s time show. Between whole scans it equals
    /// `surprise_at`.
    pub fn surprise_since(
        &self,
        from: &EstimateSnapshot,
        t_s: f64,
        half_window_s: f64,
    ) -> Option<f64> {
        let (_, _, _, obs) = self.before_last.as_ref()?;
        self.surprise(from.best, &from.x, from.t_s, obs, t_s, half_window_s)
    }

    fn surprise(
        &self,
        best: usize,
        x0: &[f64; N],
        t0: f64,
        obs: &RetinaObservation,
        t_s: f64,
        half_window_s: f64,
    ) -> Option<f64> {
        if t0 > t_s {
            return None;
        }
        // The error grows from ~0 at the state's time: fit e = c (t - t0)
        // to the samples in the window and evaluate it at `t_s`.
        let m = &self.models[best];
        let (mut se, mut ss, mut n) = (0.0, 0.0, 0);
        for (b, t, z, _) in obs.samples().filter(|s| s.1 > t0) {
            let x = crate::kalman::propagate(m, x0, t - t0);
            let e = z - m.meas(&x, b);
            if !e.is_finite() || (t - t_s).abs() > half_window_s {
                continue;
            }
            se += e * (t - t0);
            ss += (t - t0) * (t - t0);
            n += 1;
        }
        (n > 0 && ss > 0.0).then(|| se / ss * (t_s - t0))
    }

    /// Standard deviation of the displacement estimate now (um).
    pub fn position_sd_um(&self) -> Option<f64> {
        let kf = self.kf.as_ref()?[self.best];
        let m = &self.models[self.best];
        Some(
            kf.propagated_var_along(m, 0.0, &m.pos_jac(&kf.x))
                .max(0.0)
                .sqrt(),
        )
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

    /// Feeds `wave` at irregular B5 times (0.10-0.13 s apart) with B-scan
    /// offsets and noise until `t_end`; returns the RMS error of the
    /// predicted change over the next 0.1 s, the RMS change itself (the
    /// error of holding), and the share of scans the pulse model predicted.
    fn pulse_run(wave: &dyn Fn(f64) -> f64, t_end: f64, rng: &mut Rng) -> (f64, f64, f64) {
        let r = pulse_run_with(EstimatorParams::default(), wave, t_end, rng);
        (r.0, r.1, r.2)
    }

    /// [`pulse_run`] with parameters `p`; also returns the worst error of
    /// the predicted change.
    fn pulse_run_with(
        p: EstimatorParams,
        wave: &dyn Fn(f64) -> f64,
        t_end: f64,
        rng: &mut Rng,
    ) -> (f64, f64, f64, f64) {
        let mut est = RetinaEstimator::new(p).unwrap();
        let offsets = [0.0, 2.0, -1.5, 3.0, 0.5];
        let (mut t0, mut e2, mut h2, mut n, mut pulse) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut worst: f64 = 0.0;
        let mut k = 0;
        while t0 < t_end {
            est.update(&obs(t0, wave, &offsets, rng));
            let tn = t0 + 0.1;
            if k > 90 {
                let now = est.predict(tn).unwrap().0;
                let fut = est.predict(tn + 0.1).unwrap().0;
                let e = (fut - now) - (wave(tn + 0.1) - wave(tn));
                e2 += e * e;
                worst = worst.max(e.abs());
                h2 += (wave(tn + 0.1) - wave(tn)).powi(2);
                n += 1.0;
                if est.model_in_use() == PULSE {
                    pulse += 1.0;
                }
            }
            k += 1;
            // Irregular B5 periods: 0.10-0.13 s.
            t0 += 0.1 + 0.03 * rng.range(0.0, 1.0);
        }
        ((e2 / n).sqrt(), (h2 / n).sqrt(), pulse / n, worst)
    }

    /// A cardiac pulse (three harmonics, 81 um, 1 Hz: the twin's seated
    /// heartbeat without its beat-to-beat jitter), sampled at B5 times with
    /// per-B-scan offsets and noise: the bank's heartbeat models lock on and
    /// the change over the next 0.1 s is predicted within 3 um RMS (holding
    /// the estimate would be off by ~37 um RMS). Regression test for model
    /// scoring at each sample's own time and the dense period grid.
    #[test]
    fn predicts_a_heartbeat_pulse_a_tenth_of_a_second_ahead() {
        let wave = |t: f64| {
            let ph = std::f64::consts::TAU * t / 0.97;
            81.0 * (0.8 * ph.sin() + 0.3 * (2.0 * ph - 0.6).sin() + 0.12 * (3.0 * ph - 1.2).sin())
        };
        let (e, h, _) = pulse_run(&wave, 30.0, &mut Rng::new(3));
        assert!(h > 30.0, "the test signal moves: {h}");
        assert!(
            e < 3.0,
            "0.1 s-ahead change error {e:.2} um RMS (holding: {h:.2})"
        );
    }

    /// A cardiac-like pulse (three harmonics, `amp_um`) whose period
    /// (0.95 s) changes from beat to beat by `cv` (SD, relative): phase
    /// advances linearly within each beat.
    fn jittered_pulse(rng: &mut Rng, cv: f64, amp_um: f64) -> impl Fn(f64) -> f64 {
        let mut edges = vec![0.0];
        while *edges.last().unwrap() < 40.0 {
            let p = 0.95 * (1.0 + cv * rng.normal());
            edges.push(edges.last().unwrap() + p);
        }
        move |t: f64| {
            let i = edges.partition_point(|&e| e <= t).max(1) - 1;
            let ph = std::f64::consts::TAU * (t - edges[i]) / (edges[i + 1] - edges[i]);
            amp_um * (0.8 * ph.sin() + 0.3 * (2.0 * ph - 0.6).sin() + 0.12 * (3.0 * ph - 1.2).sin())
        }
    }

    /// A pulse whose period changes from beat to beat (5 % SD, as heart
    /// rate variability) is tracked by the phase-tracking pulse model: it
    /// is the model in use most of the time, and the change over the next
    /// 0.1 s is predicted within 6 um RMS (measured: 2.97 um, 2.90 with
    /// the rate's random walk alone as until session 18; holding the
    /// estimate instead: 28.6 um).
    #[test]
    fn tracks_a_pulse_whose_rate_varies_from_beat_to_beat() {
        let mut rng = Rng::new(11);
        let wave = jittered_pulse(&mut rng, 0.05, 60.0);
        let (e, h, pulse) = pulse_run(&wave, 38.0, &mut rng);
        assert!(h > 25.0, "the test signal moves: {h}");
        assert!(
            pulse > 0.5,
            "pulse model in use {:.0} % of the time",
            100.0 * pulse
        );
        assert!(
            e < 6.0,
            "0.1 s-ahead change error {e:.2} um RMS (holding: {h:.2})"
        );
    }

    /// A beat's period is set when the beat starts (a renewal process), so
    /// the pulse model's rate takes its beat-to-beat variance at each foot
    /// of the learnt waveform (`pulse_beat_rate_cv`), on top of a weak
    /// random walk; until session 18 the rate only random-walked, ten times
    /// stronger. On six pulses whose period changes by 5 % from beat to
    /// beat the worst error of the change predicted 0.1 s ahead is smaller
    /// on each (measured 15.7 / 8.3 / 17.6 / 15.3 / 15.1 / 22.7 um against
    /// 17.5 / 9.3 / 18.9 / 15.7 / 16.0 / 24.3), the RMS no worse; the weak
    /// walk without the per-beat variance falls behind the beats (RMS
    /// 1.4-2.1x).
    #[test]
    fn a_beat_takes_its_new_rate_at_its_foot() {
        let walk = EstimatorParams {
            pulse_rate_psd: 0.3,
            pulse_beat_rate_cv: 0.0,
            ..EstimatorParams::default()
        };
        let weak_walk_only = EstimatorParams {
            pulse_beat_rate_cv: 0.0,
            ..EstimatorParams::default()
        };
        let (mut rms_renewal, mut rms_walk) = (0.0, 0.0);
        for seed in 11..17 {
            let wave = jittered_pulse(&mut Rng::new(seed), 0.05, 60.0);
            let run = |p| pulse_run_with(p, &wave, 38.0, &mut Rng::new(100 + seed));
            let renewal = run(EstimatorParams::default());
            let old = run(walk);
            let weak = run(weak_walk_only);
            assert!(
                renewal.3 < old.3,
                "seed {seed}: worst error {:.1} um with the per-beat rate, {:.1} without",
                renewal.3,
                old.3
            );
            assert!(
                weak.0 > 1.3 * renewal.0,
                "seed {seed}: weak walk alone {:.2} um RMS, renewal {:.2}",
                weak.0,
                renewal.0
            );
            rms_renewal += renewal.0;
            rms_walk += old.0;
        }
        assert!(
            rms_renewal <= 1.02 * rms_walk,
            "mean RMS {:.2} against {:.2} um",
            rms_renewal / 6.0,
            rms_walk / 6.0
        );
    }

    /// A pulse whose amplitude changes from beat to beat (10 % SD, blended
    /// across each beat so it stays continuous) at a steady rate: one
    /// amplitude scales the whole waveform, so the change over the next
    /// 0.1 s stays within 2.5 um RMS (measured 1.85; 3.07 with each
    /// harmonic's own amplitude, as until session 9; holding: 27.9).
    #[test]
    fn tracks_a_pulse_whose_amplitude_varies_from_beat_to_beat() {
        let mut rng = Rng::new(12);
        let amps: Vec<f64> = (0..50).map(|_| 60.0 * (1.0 + 0.1 * rng.normal())).collect();
        let wave = move |t: f64| {
            let (i, f) = ((t / 0.95) as usize, (t / 0.95).fract());
            let a = amps[i] + (amps[i + 1] - amps[i]) * f;
            let ph = std::f64::consts::TAU * f;
            a * (0.8 * ph.sin() + 0.3 * (2.0 * ph - 0.6).sin() + 0.12 * (3.0 * ph - 1.2).sin())
        };
        let (e, h, pulse) = pulse_run(&wave, 38.0, &mut rng);
        assert!(h > 25.0, "the test signal moves: {h}");
        assert!(pulse > 0.5, "pulse model in use {pulse:.2} of the time");
        assert!(
            e < 2.5,
            "0.1 s-ahead change error {e:.2} um RMS (holding: {h:.2})"
        );
    }

    /// Samples fused as their B-scans are processed, then the whole scan:
    /// the same bank, bit for bit, as the whole scan alone (the same
    /// fusions in the same order; the scan still scores, chooses and
    /// seeds), whether all, some or none of a scan's samples came early; a
    /// wrong scan's samples are rejected early as they would be whole.
    #[test]
    fn samples_fused_early_leave_the_bank_as_the_whole_scan_does() {
        let wave = |t: f64| {
            let ph = std::f64::consts::TAU * t / 0.97;
            81.0 * (0.8 * ph.sin() + 0.3 * (2.0 * ph - 0.6).sin()) + 20.0 * (t / 0.8).sin()
        };
        let offsets = [0.0, 2.0, -1.5, 3.0, 0.5];
        let mut whole = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let mut early = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let mut rng = Rng::new(4);
        let mut t0 = 0.0;
        let (mut fused, mut rejected) = (0, 0);
        for k in 0..300 {
            let mut o = obs(t0, &wave, &offsets, &mut rng);
            if k == 250 {
                for v in o.dz_um.iter_mut() {
                    *v += 300.0; // a wrongly segmented scan
                }
            }
            // A prediction made now, between whole scans.
            let snap = whole.snapshot();
            // Scan k: its first `k % 6` samples arrive early (5: all).
            for (b, t, z, _) in o.samples().take(k % 6) {
                fused += early.fuse_early(b, t, z) as usize;
                assert!(early.time_s() == t || !early.is_ready());
                assert_eq!(early.scan_time_s(), whole.scan_time_s());
            }
            let (uw, ue) = (whole.update(&o), early.update(&o));
            assert_eq!(uw, ue, "scan {k}");
            rejected += (k == 250) as usize * ue.rejected as usize;
            assert_eq!(whole.model_in_use(), early.model_in_use(), "scan {k}");
            assert_eq!(whole.scores(), early.scores(), "scan {k}");
            let t = o.t_s[4] + 0.05;
            assert_eq!(whole.predict(t), early.predict(t), "scan {k}");
            assert_eq!(
                whole.surprise_at(t - 0.06, 0.02),
                early.surprise_at(t - 0.06, 0.02)
            );
            if let Some(snap) = snap {
                // Between whole scans the snapshot is the state before them.
                let w = whole.surprise_since(&snap, t - 0.06, 0.02);
                assert_eq!(w, whole.surprise_at(t - 0.06, 0.02), "scan {k}");
            }
            t0 += 0.1 + 0.03 * rng.range(0.0, 1.0);
        }
        assert!(fused > 600, "{fused} samples fused early");
        assert_eq!(rejected, 5, "the wrong scan's samples");
        assert!(
            whole.model_in_use() >= KINEMATIC_MODELS,
            "a heartbeat model predicts"
        );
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

    /// Wrongly segmented scans (all five B-scans 80-120 um off) in a fast
    /// heartbeat, fed B-scan by B-scan as a streaming pipeline does: once a
    /// sample of a wrong scan is rejected, no later sample of that scan is
    /// accepted. Each rejection lets the bank's uncertainty grow; without
    /// the rule that a scan's samples off the same way as its rejected one
    /// are the same outlier, a wide model accepted later B-scans of 24 of
    /// these 30 scans (40 samples, each then moving every model); with it,
    /// none (one scan's first two B-scans were accepted: they lay within
    /// some model's gate, by chance, before any was rejected).
    #[test]
    fn a_wrong_scan_stays_rejected_in_all_its_bscans() {
        let mut rng = Rng::new(5);
        let wave = jittered_pulse(&mut rng, 0.05, 81.0);
        let mut est = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let offsets = [0.0, 2.0, -1.5, 3.0, 0.5];
        let (mut t, mut k, mut wrong_scans, mut whole) = (0.0, 0, 0, 0);
        while t < 38.0 {
            let mut o = obs(t, &wave, &offsets, &mut rng);
            let wrong = k > 90 && k % 8 == 0;
            if wrong {
                let d = [80.0, -100.0, 120.0, -90.0][wrong_scans % 4];
                for v in o.dz_um.iter_mut().take(5) {
                    *v += d;
                }
                wrong_scans += 1;
            }
            for (b, ts, z, _) in o.samples() {
                // Not before the first scan initialised the bank.
                assert!(est.fuse_early(b, ts, z) || k == 0);
            }
            if wrong {
                let ok: Vec<bool> = est.early.iter().take(5).map(|e| e.unwrap().1).collect();
                let first_rejected = ok.iter().position(|a| !a).unwrap_or(5);
                assert!(
                    ok[first_rejected..].iter().all(|a| !a),
                    "wrong scan at {t:.2} s: accepted {ok:?}"
                );
                whole += usize::from(first_rejected == 0);
            }
            est.update(&o);
            k += 1;
            t += 0.1 + 0.03 * rng.range(0.0, 1.0);
        }
        assert!(wrong_scans >= 30, "{wrong_scans} wrong scans");
        // The rest had their first B-scan accepted: it lay within some
        // model's gate (an oscillator's prediction, by chance).
        assert!(
            whole >= wrong_scans - 2,
            "{whole} of {wrong_scans} rejected whole"
        );
    }

    /// A prediction made between two scans, corrected by the next scan's
    /// surprise, is closer to the truth than the prediction alone; no
    /// correction across a gap. A sinusoid off the oscillators' period grid
    /// and a heartbeat whose period jitters from beat to beat: both leave
    /// the prediction between scans some um off.
    #[test]
    fn the_next_scan_corrects_a_prediction_made_between_scans() {
        let mut rng = Rng::new(21);
        let pulse = jittered_pulse(&mut rng, 0.1, 81.0);
        let sine = |t: f64| 100.0 * (std::f64::consts::TAU * t / 3.7).sin();
        let offsets = [0.0, 1.3, -2.0, 0.4, 3.1];
        for (name, f) in [("pulse", &pulse as &dyn Fn(f64) -> f64), ("sine", &sine)] {
            let mut est = RetinaEstimator::new(EstimatorParams::default()).unwrap();
            let (mut t, mut t_prev) = (0.0, -0.1);
            let (mut e_pred, mut e_fix, mut n) = (0.0, 0.0, 0.0);
            for k in 0..300 {
                // Anchored as the controller is, 25 ms after the last
                // B-scan's mid-time (its end plus processing).
                let t_a = t_prev + 0.09 + 0.025;
                let pred = est.predict(t_a).map(|x| x.0);
                est.update(&obs(t, f, &offsets, &mut rng));
                if let (Some(p), true) = (pred, k > 50) {
                    let e = est.surprise_at(t_a, 0.05).expect("next scan brackets it");
                    e_pred += (p - f(t_a)).powi(2);
                    e_fix += (p + e - f(t_a)).powi(2);
                    n += 1.0;
                }
                t_prev = t;
                t += 0.1 + 0.03 * rng.range(0.0, 1.0);
            }
            let (rp, rf) = ((e_pred / n).sqrt(), (e_fix / n).sqrt());
            assert!(
                rf < 0.6 * rp,
                "{name}: corrected {rf:.2} um RMS, predicted {rp:.2}"
            );
            // An acquisition gap: no sample of the next scan near the instant.
            est.update(&obs(t + 0.3, f, &offsets, &mut rng));
            assert!(est.surprise_at(t + 0.2, 0.05).is_none(), "{name}");
        }
    }

    /// Until `lock_scans` scans, only a periodic model locks the bank
    /// early: a kinematic model predicts 0.15 s well but cannot coast.
    #[test]
    fn only_a_periodic_model_locks_early() {
        let f = |t: f64| 50.0 * (std::f64::consts::TAU * t / 5.0).sin();
        let mut est = RetinaEstimator::new(EstimatorParams::default()).unwrap();
        let mut rng = Rng::new(4);
        let mut t = 0.0;
        let mut locked_at = None;
        for k in 0..40 {
            est.update(&obs(t, &f, &[0.0; 5], &mut rng));
            if est.is_locked() && k < 24 {
                let best = est.model_in_use();
                assert!(
                    best >= KINEMATIC_MODELS || est.p.period_s[best] > 0.0,
                    "locked early on kinematic model {best}"
                );
            }
            if est.is_locked() && locked_at.is_none() {
                locked_at = Some(k);
            }
            t += 0.11;
        }
        assert!(locked_at.is_some_and(|k| k < 24), "{locked_at:?}");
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
        for (p, name) in [
            (
                EstimatorParams {
                    pulse_beat_rate_cv: f64::NAN,
                    ..Default::default()
                },
                "pulse_beat_rate_cv",
            ),
            (
                EstimatorParams {
                    pulse_beat_amplitude_cv: -0.1,
                    ..Default::default()
                },
                "pulse_beat_amplitude_cv",
            ),
        ] {
            let e = RetinaEstimator::new(p).err().unwrap().to_string();
            assert!(e.contains(name), "{e}");
        }
    }
}
