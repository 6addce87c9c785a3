//! Acquisition and processing timing.
//!
//! The paper: a B5-scan is acquired in ~0.1 s and the velocity is updated
//! "approximately every 0.11 seconds after the acquisition and processing";
//! acquisitions sometimes take longer, and sometimes several updates arrive
//! in a short time (Sec. V). The twin models: back-to-back B5 frames with a
//! jittered period (B-scans take `bscan_s` each, the rest of the period is
//! galvo fly-back and transfer), occasional slow frames, and a processing
//! stage with a jittered latency and occasional stalls; frames that arrive
//! during a stall queue up and are then processed in a burst.

use crate::TwinError;
use mocomp_core::Rng;
use serde::{Deserialize, Serialize};

/// Timing parameters of the OCT and the processing pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimingSpec {
    /// Acquisition time of one B-scan (5 x 0.02 s = the paper's ~0.1 s).
    pub bscan_s: f64,
    /// Mean B5 frame period (paper: updates every ~0.11 s).
    pub frame_period_s: f64,
    /// Relative SD of the frame period.
    pub frame_jitter: f64,
    /// Probability that a frame is slow, and its period multiplier range.
    pub slow_frame_prob: f64,
    pub slow_frame_factor: [f64; 2],
    /// Mean processing latency (segmentation + point cloud), lognormal.
    pub processing_s: f64,
    /// Log-SD of the processing latency.
    pub processing_log_sd: f64,
    /// Probability of a processing stall, and its added duration range.
    pub stall_prob: f64,
    pub stall_s: [f64; 2],
}

impl Default for TimingSpec {
    fn default() -> Self {
        Self {
            bscan_s: 0.02,
            frame_period_s: 0.11,
            frame_jitter: 0.05,
            slow_frame_prob: 0.02,
            slow_frame_factor: [1.5, 3.0],
            processing_s: 0.015,
            processing_log_sd: 0.3,
            stall_prob: 0.02,
            stall_s: [0.1, 0.3],
        }
    }
}

impl TimingSpec {
    /// Checks ranges; names the offending field.
    pub fn validate(&self, n_bscans: usize) -> Result<(), TwinError> {
        let e = |m: String| Err(TwinError::Config(format!("timing.{m}")));
        for (f, v) in [
            ("bscan_s", self.bscan_s),
            ("frame_period_s", self.frame_period_s),
            ("processing_s", self.processing_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return e(format!("{f} must be finite and > 0 (got {v})"));
            }
        }
        for (f, v) in [
            ("frame_jitter", self.frame_jitter),
            ("processing_log_sd", self.processing_log_sd),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return e(format!("{f} must be in 0..=1 (got {v})"));
            }
        }
        for (f, v) in [
            ("slow_frame_prob", self.slow_frame_prob),
            ("stall_prob", self.stall_prob),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return e(format!("{f} must be a probability in 0..=1 (got {v})"));
            }
        }
        for (f, p) in [
            ("slow_frame_factor", self.slow_frame_factor),
            ("stall_s", self.stall_s),
        ] {
            if !(p.iter().all(|v| v.is_finite() && *v >= 0.0) && p[0] <= p[1]) {
                return e(format!(
                    "{f} must be an ordered pair of values >= 0 (got {p:?})"
                ));
            }
        }
        if self.frame_period_s < n_bscans as f64 * self.bscan_s {
            return e(format!(
                "frame_period_s ({}) is shorter than {} B-scans of {} s",
                self.frame_period_s, n_bscans, self.bscan_s
            ));
        }
        Ok(())
    }

    /// Draws the next frame period.
    pub fn draw_period(&self, n_bscans: usize, rng: &mut Rng) -> f64 {
        let mut p = self.frame_period_s * (1.0 + self.frame_jitter * rng.normal());
        if rng.chance(self.slow_frame_prob) {
            p *= rng.range(self.slow_frame_factor[0], self.slow_frame_factor[1]);
        }
        p.max(n_bscans as f64 * self.bscan_s)
    }

    /// Draws one processing latency.
    pub fn draw_processing(&self, rng: &mut Rng) -> f64 {
        let s = self.processing_log_sd;
        let mut p = self.processing_s * (s * rng.normal() - 0.5 * s * s).exp();
        if rng.chance(self.stall_prob) {
            p += rng.range(self.stall_s[0], self.stall_s[1]);
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn mean_period_and_processing() {
        let t = TimingSpec::default();
        let mut rng = Rng::new(2);
        let n = 20000;
        let mp: f64 = (0..n).map(|_| t.draw_period(5, &mut rng)).sum::<f64>() / n as f64;
        assert!((mp - 0.11 * (1.0 + 0.02 * 1.25)).abs() < 0.004, "{mp}");
        let pr: f64 = (0..n).map(|_| t.draw_processing(&mut rng)).sum::<f64>() / n as f64;
        assert!((pr - (0.015 + 0.02 * 0.2)).abs() < 0.002, "{pr}");
    }
    #[test]
    fn invalid_timing_is_rejected() {
        let t = TimingSpec {
            frame_period_s: 0.05,
            ..Default::default()
        };
        assert!(t
            .validate(5)
            .unwrap_err()
            .to_string()
            .contains("frame_period_s"));
        let t = TimingSpec {
            stall_prob: 2.0,
            ..Default::default()
        };
        assert!(t.validate(5).is_err());
    }
}
