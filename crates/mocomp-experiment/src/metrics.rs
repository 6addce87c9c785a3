//! Figures of merit of a run (what `metrics.json` holds).

use mocomp_core::percentile_sorted;
use serde::{Deserialize, Serialize};

/// Metrics of one run. Errors are the tip-to-ILM distance minus its value
/// at the start (hold runs) or at the start of the injection (injections).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub preset: String,
    pub controller: String,
    pub segmenter: String,
    pub seed: u64,
    pub simulated_s: f64,
    pub max_abs_error_um: f64,
    pub rms_error_um: f64,
    /// Mean error over the last 10 s (hold runs) or the last 2 s of each
    /// injection, averaged over trials.
    pub drift_um: f64,
    /// Delay of the needle's motion behind the retina's (cross-correlation
    /// peak; positive = the needle lags).
    pub phase_lag_s: f64,
    /// Regression gain of needle motion on retina motion at that lag (1 =
    /// full amplitude; the paper's 1.0x run at 25 um falls short).
    pub tracking_gain: f64,
    /// Periods between processed B5-scans (velocity updates).
    pub scan_period_mean_s: f64,
    pub scan_period_p95_s: f64,
    pub scan_period_max_s: f64,
    pub scans: usize,
    /// Scans without any ILM point.
    pub scans_without_ilm: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub injections: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub successes: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vitreous_injections: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_violations: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub insertion_failures: Option<usize>,
    /// Injections aborted by a supervisor retraction (pump stopped).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub aborted_injections: Option<usize>,
    /// Supervisor interventions (episodes), supervised runs only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub supervisor_interventions: Option<u64>,
    /// The same, per reason.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub supervisor_by_reason: Option<std::collections::BTreeMap<String, u64>>,
}

/// Max |e| and RMS of e.
pub fn max_and_rms(errors: &[f64]) -> (f64, f64) {
    if errors.is_empty() {
        return (0.0, 0.0);
    }
    let max = errors.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    (max, rms)
}

/// Mean, p95 and max of the successive differences of `times`.
pub fn period_stats(times: &[f64]) -> (f64, f64, f64) {
    let mut d: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    d.sort_by(|a, b| a.total_cmp(b));
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    (
        mean,
        percentile_sorted(&d, 95.0).unwrap_or(0.0),
        *d.last().unwrap_or(&0.0),
    )
}

fn detrend(v: &[f64]) -> Vec<f64> {
    let n = v.len() as f64;
    let tm = (n - 1.0) / 2.0;
    let vm = v.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (i, &y) in v.iter().enumerate() {
        let dx = i as f64 - tm;
        sxy += dx * (y - vm);
        sxx += dx * dx;
    }
    let b = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    v.iter()
        .enumerate()
        .map(|(i, &y)| y - vm - b * (i as f64 - tm))
        .collect()
}

/// Lag (s) of `follower` behind `leader`, both sampled every `dt_s`, by the
/// peak of their cross-correlation within +-`max_lag_s` (parabolic
/// refinement), and the regression gain at that lag. Linear trends (drift)
/// are removed first.
pub fn lag_and_gain(leader: &[f64], follower: &[f64], dt_s: f64, max_lag_s: f64) -> (f64, f64) {
    let n = leader.len().min(follower.len());
    if n < 10 {
        return (0.0, 0.0);
    }
    let a = detrend(&leader[..n]);
    let b = detrend(&follower[..n]);
    let kmax = ((max_lag_s / dt_s).round() as isize).min(n as isize / 4);
    // A fixed leader window, so every lag compares the same samples; the
    // normalised correlation peaks exactly at the true lag of a scaled,
    // shifted copy (Cauchy-Schwarz), free of window-edge bias.
    let w0 = kmax as usize;
    let w1 = n - kmax as usize;
    let energy: f64 = a[w0..w1].iter().map(|x| x * x).sum();
    if energy <= 1e-12 {
        return (0.0, 0.0);
    }
    let dot = |k: isize| -> (f64, f64) {
        let (mut s, mut e) = (0.0, 0.0);
        for i in w0..w1 {
            let y = b[(i as isize + k) as usize];
            s += a[i] * y;
            e += y * y;
        }
        (s, e)
    };
    let ncc: Vec<f64> = (-kmax..=kmax)
        .map(|k| {
            let (s, e) = dot(k);
            if e > 1e-12 {
                s / (energy * e).sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let imax = ncc
        .iter()
        .enumerate()
        .max_by(|x, y| x.1.total_cmp(y.1))
        .map_or(0, |(i, _)| i);
    let mut off = 0.0;
    if imax > 0 && imax + 1 < ncc.len() {
        let (l, c, r) = (ncc[imax - 1], ncc[imax], ncc[imax + 1]);
        let den = l - 2.0 * c + r;
        if den.abs() > 1e-15 {
            off = (0.5 * (l - r) / den).clamp(-0.5, 0.5);
        }
    }
    let k_best = imax as isize - kmax;
    let lag = (k_best as f64 + off) * dt_s;
    let gain = dot(k_best).0 / energy;
    (lag, gain)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn lag_of_a_delayed_sine_with_drift() {
        let dt = 0.01;
        let lead: Vec<f64> = (0..6000).map(|i| (i as f64 * dt * 1.2566).sin()).collect();
        let foll: Vec<f64> = (0..6000)
            .map(|i| 0.8 * ((i as f64 * dt - 0.137) * 1.2566).sin() + 0.001 * i as f64)
            .collect();
        let (lag, gain) = lag_and_gain(&lead, &foll, dt, 1.0);
        assert!((lag - 0.137).abs() < 0.005, "{lag}");
        assert!((gain - 0.8).abs() < 0.03, "{gain}");
    }
    #[test]
    fn stats() {
        assert_eq!(max_and_rms(&[3.0, -4.0]), (4.0, (12.5f64).sqrt()));
        let (m, p, x) = period_stats(&[0.0, 0.1, 0.2, 0.5]);
        assert!((m - 0.5 / 3.0).abs() < 1e-12 && x == 0.3 && p > 0.1);
    }
}
