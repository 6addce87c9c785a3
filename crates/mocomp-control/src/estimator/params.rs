//! Parameters of the retinal motion estimator and their ranges.

use super::{KINEMATIC_MODELS, SERIES_MODELS};
use crate::{check, ControlError};
use serde::{Deserialize, Serialize};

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
    /// A sample is plausible if the model in use expects it, or at least
    /// this share of the active models does (0: any one of them, so the
    /// widest model decides).
    pub gate_quorum: f64,
    /// Only models whose score is at most this times the best one's count
    /// towards plausibility besides the model in use (0: every model).
    /// Why: the widest model (a kinematic one with large process noise)
    /// accepts almost anything, so under the any-model rule a wrongly
    /// segmented scan that the model in use rejects still steers the bank
    /// (calibrated set 1, fig4a seed 1: 52 um). 30 keeps a jittered beat
    /// that only a nearly-as-good model expects (a ratio of 4 rejected it).
    pub gate_credible_ratio: f64,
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
            // wanders, and a stiff model holds its phase and amplitude
            // through a 0.4 s processing gap (0.7 um error after such a gap
            // on the 25 um sinusoid; 1.9 um at PSD 1e4). The 1e6 ones cover
            // oscillations that do wander.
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
            // One amplitude scales the whole waveform, so a stronger beat
            // is one state to learn, not five (0.2 s-ahead error on
            // physio-seated seeds 1-3: 7.2 / 6.8 / 7.1 um; 8.7 / 9.6 / 7.7
            // with an absolute 1 um^2/s random walk per harmonic).
            pulse_amplitude_psd: 30.0,
            pulse_shape_psd_per_s: 1e-5,
            score_forgetting: 0.95,
            score_horizon_s: 0.15,
            meas_sd_um: 0.5,
            offset_psd: 0.01,
            offset_prior_um: 15.0,
            gate_sigmas: 5.0,
            gate_floor_um: 6.0,
            gate_quorum: 0.0,
            gate_credible_ratio: 30.0,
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
        check("estimator.gate_quorum", self.gate_quorum, 0.0, 1.0)?;
        check(
            "estimator.gate_credible_ratio",
            self.gate_credible_ratio,
            0.0,
            1e6,
        )?;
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
