//! Axial motion of the eye (depth, downward positive, um).
//!
//! - [`MotionSpec::Sinusoid`]: the paper's piezo linear stage, "closely
//!   following a perfect sine wave" (period 5 s; 25, 50, 100 um).
//! - [`MotionSpec::Physiological`]: breathing plus heartbeat with cycle-to-
//!   cycle rate and amplitude variability; the heartbeat either stretches
//!   its whole waveform to each beat's period or comes from a windkessel
//!   whose ejection keeps its duration ([`HeartModel`]). Defaults from the paper's
//!   introduction (`../shared/reference/authors-setup.md`, Physiology): total
//!   axial amplitude 81 +- 3.5 um seated or 21.3 +- 8 um lying down, heartbeat
//!   ~1 Hz, breathing ~5 s.
//! - [`MotionSpec::Recorded`]: a recorded trajectory (t_s, z_um) from CSV,
//!   linearly interpolated and held at its ends.

use crate::TwinError;
use mocomp_core::Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// How the heartbeat's waveform follows the beat-to-beat period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeartModel {
    /// Each beat's whole waveform stretches to its own period (the
    /// default). The progress of a beat's rise then tells when
    /// the next beat will come, which a real heart does not.
    #[default]
    Stretched,
    /// A two-element windkessel driven by each beat's ejection: the
    /// ejection keeps its duration from beat to beat, the volume decays
    /// between beats, and the next beat starts after its own period. A
    /// beat's rise and fall carry nothing about when the next one comes.
    Windkessel,
}

/// Configuration of the eye's axial motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum MotionSpec {
    /// z(t) = amplitude * sin(2 pi t / period + phase).
    Sinusoid {
        amplitude_um: f64,
        period_s: f64,
        #[serde(default)]
        phase_rad: f64,
        /// Draw the phase uniformly per seed instead of using `phase_rad`.
        #[serde(default)]
        random_phase: bool,
    },
    /// Breathing + heartbeat, randomised per seed.
    Physiological {
        /// Mean total amplitude (half of the peak-to-peak excursion).
        total_amplitude_um: f64,
        /// Between-subject SD of the total amplitude (drawn once per seed).
        total_amplitude_sd_um: f64,
        /// Share of the total amplitude due to the heartbeat (rest: breathing).
        heart_share: f64,
        /// Mean breathing period.
        breathing_period_s: f64,
        /// Mean heart period.
        heart_period_s: f64,
        /// Cycle-to-cycle coefficient of variation of both periods.
        period_cv: f64,
        /// Cycle-to-cycle coefficient of variation of both amplitudes.
        amplitude_cv: f64,
        /// How a beat's timing varies (see [`HeartModel`]).
        #[serde(default)]
        heart_model: HeartModel,
        /// Correlation of successive beats' periods (lag 1, in 0..1): each
        /// beat's deviation from the mean period is this times the last
        /// one's plus a fresh draw (first-order autoregressive, the SD kept
        /// at `period_cv`). 0 (the default): independent beats. Resting
        /// heart-rate variability is mostly slow: the short-term norms of
        /// Nunan et al. (Pacing Clin Electrophysiol 33:1407, 2010; 44
        /// studies, 21,438 adults), SDNN 50 ms and RMSSD 42 ms, give
        /// 1 - RMSSD^2 / (2 SDNN^2) = 0.65; independent beats of the same
        /// SD have an RMSSD of sqrt(2) SDNN, 71 ms.
        #[serde(default)]
        heart_period_correlation: f64,
    },
    /// A recorded trajectory.
    Recorded {
        /// Samples (t_s, z_um), strictly increasing in time.
        samples: Vec<(f64, f64)>,
    },
}

impl MotionSpec {
    /// Checks ranges; names the offending field.
    pub fn validate(&self) -> Result<(), TwinError> {
        let bad = |f: &str, v: f64, need: &str| {
            Err(TwinError::Config(format!(
                "motion.{f} must be {need} (got {v})"
            )))
        };
        match self {
            MotionSpec::Sinusoid {
                amplitude_um,
                period_s,
                phase_rad,
                ..
            } => {
                if !(amplitude_um.is_finite() && *amplitude_um >= 0.0) {
                    return bad("amplitude_um", *amplitude_um, "finite and >= 0");
                }
                if !(period_s.is_finite() && *period_s > 0.0) {
                    return bad("period_s", *period_s, "finite and > 0");
                }
                if !phase_rad.is_finite() {
                    return bad("phase_rad", *phase_rad, "finite");
                }
            }
            MotionSpec::Physiological {
                total_amplitude_um,
                total_amplitude_sd_um,
                heart_share,
                breathing_period_s,
                heart_period_s,
                period_cv,
                amplitude_cv,
                heart_period_correlation,
                ..
            } => {
                let r = *heart_period_correlation;
                if !(r.is_finite() && (0.0..1.0).contains(&r)) {
                    return bad("heart_period_correlation", r, "in 0..1 (1 excluded)");
                }
                for (f, v) in [
                    ("total_amplitude_um", *total_amplitude_um),
                    ("total_amplitude_sd_um", *total_amplitude_sd_um),
                ] {
                    if !(v.is_finite() && v >= 0.0) {
                        return bad(f, v, "finite and >= 0");
                    }
                }
                for (f, v) in [
                    ("breathing_period_s", *breathing_period_s),
                    ("heart_period_s", *heart_period_s),
                ] {
                    if !(v.is_finite() && v > 0.0) {
                        return bad(f, v, "finite and > 0");
                    }
                }
                for (f, v) in [
                    ("heart_share", *heart_share),
                    ("period_cv", *period_cv),
                    ("amplitude_cv", *amplitude_cv),
                ] {
                    if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                        return bad(f, v, "in 0..=1");
                    }
                }
            }
            MotionSpec::Recorded { samples } => {
                if samples.len() < 2 {
                    return Err(TwinError::Config(
                        "motion.samples: a recorded trajectory needs at least 2 samples".into(),
                    ));
                }
                for (i, w) in samples.windows(2).enumerate() {
                    if !(w[0].0.is_finite()
                        && w[0].1.is_finite()
                        && w[1].0.is_finite()
                        && w[1].1.is_finite())
                    {
                        return Err(TwinError::Config(format!(
                            "motion.samples[{i}]: non-finite value"
                        )));
                    }
                    if w[1].0 <= w[0].0 {
                        // (values are finite: checked above)
                        return Err(TwinError::Config(format!(
                            "motion.samples[{}]: time {} s is not after {} s",
                            i + 1,
                            w[1].0,
                            w[0].0
                        )));
                    }
                }
            }
        }
        Ok(())
    }
}

/// Parses a recorded trajectory CSV with columns `t_s,z_um` (a header line
/// is optional; `#` starts a comment).
pub fn parse_trajectory_csv(text: &str) -> Result<Vec<(f64, f64)>, TwinError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split(',').map(str::trim);
        let (a, b) = (it.next().unwrap_or(""), it.next().unwrap_or(""));
        match (a.parse::<f64>(), b.parse::<f64>()) {
            (Ok(t), Ok(z)) => out.push((t, z)),
            _ if out.is_empty() && n == 0 => continue, // header
            _ => {
                return Err(TwinError::Config(format!(
                    "trajectory CSV line {}: expected `t_s,z_um`, got `{line}`",
                    n + 1
                )))
            }
        }
    }
    let spec = MotionSpec::Recorded { samples: out };
    spec.validate()?;
    match spec {
        MotionSpec::Recorded { samples } => Ok(samples),
        _ => unreachable!(),
    }
}

/// A motion profile realised for one seed: z(t) and dz/dt, sampled densely
/// so that evaluation is cheap and exactly reproducible.
#[derive(Debug, Clone)]
pub struct Motion {
    kind: Realised,
}

#[derive(Debug, Clone)]
enum Realised {
    Sine { a_um: f64, w: f64, phase: f64 },
    Table { dt_s: f64, z_um: Vec<f64> },
    Points(Vec<(f64, f64)>),
}

/// Sample rate of tabulated physiological motion.
const TABLE_DT_S: f64 = 1e-3;

impl Motion {
    /// Realises `spec` for `seed` over `[0, duration_s]`.
    pub fn new(spec: &MotionSpec, seed: u64, duration_s: f64) -> Result<Self, TwinError> {
        spec.validate()?;
        let mut rng = Rng::derive(seed, "motion");
        let kind = match spec {
            MotionSpec::Sinusoid {
                amplitude_um,
                period_s,
                phase_rad,
                random_phase,
            } => Realised::Sine {
                a_um: *amplitude_um,
                w: TAU / period_s,
                phase: if *random_phase {
                    rng.range(0.0, TAU)
                } else {
                    *phase_rad
                },
            },
            MotionSpec::Physiological {
                total_amplitude_um,
                total_amplitude_sd_um,
                heart_share,
                breathing_period_s,
                heart_period_s,
                period_cv,
                amplitude_cv,
                heart_model,
                heart_period_correlation,
            } => {
                let total = rng
                    .gauss(*total_amplitude_um, *total_amplitude_sd_um)
                    .max(0.25 * total_amplitude_um);
                let n = ((duration_s + 2.0) / TABLE_DT_S).ceil() as usize + 1;
                let breath = quasi_periodic(
                    &mut rng,
                    n,
                    &mut Cycles {
                        amp: total * (1.0 - heart_share),
                        period_s: *breathing_period_s,
                        period_cv: *period_cv,
                        amp_cv: *amplitude_cv,
                        period_corr: 0.0,
                        period_dev: None,
                    },
                    breath_wave,
                );
                // Its own stream: the heartbeat does not depend on how
                // many breaths the table holds (its length).
                let heart_rng = &mut Rng::derive(seed, "motion-heart");
                let beats = &mut Cycles {
                    amp: total * heart_share,
                    period_s: *heart_period_s,
                    period_cv: *period_cv,
                    amp_cv: *amplitude_cv,
                    period_corr: *heart_period_correlation,
                    period_dev: None,
                };
                let heart = match heart_model {
                    HeartModel::Stretched => quasi_periodic(heart_rng, n, beats, heart_wave),
                    HeartModel::Windkessel => windkessel(heart_rng, n, beats),
                };
                Realised::Table {
                    dt_s: TABLE_DT_S,
                    z_um: breath.iter().zip(&heart).map(|(b, h)| b + h).collect(),
                }
            }
            MotionSpec::Recorded { samples } => Realised::Points(samples.clone()),
        };
        Ok(Self { kind })
    }

    /// Displacement at `t_s` (um, downward positive).
    pub fn z_um(&self, t_s: f64) -> f64 {
        match &self.kind {
            Realised::Sine { a_um, w, phase } => a_um * (w * t_s + phase).sin(),
            Realised::Table { dt_s, z_um } => {
                let p = (t_s / dt_s).max(0.0);
                let i = (p as usize).min(z_um.len() - 2);
                let f = (p - i as f64).min(1.0);
                z_um[i] * (1.0 - f) + z_um[i + 1] * f
            }
            Realised::Points(pts) => interp_points(pts, t_s),
        }
    }

    /// Velocity at `t_s` (um/s).
    pub fn v_um_per_s(&self, t_s: f64) -> f64 {
        match &self.kind {
            Realised::Sine { a_um, w, phase } => a_um * w * (w * t_s + phase).cos(),
            _ => {
                let h = 1e-3;
                (self.z_um(t_s + h) - self.z_um(t_s - h)) / (2.0 * h)
            }
        }
    }

    /// Mean absolute velocity over `[0, duration_s]`. For a sinusoid this is
    /// exactly the paper's V_retina = 4 A / T (Eq. 1).
    pub fn mean_abs_velocity_um_per_s(&self, duration_s: f64) -> f64 {
        if let Realised::Sine { a_um, w, .. } = self.kind {
            return 4.0 * a_um * w / TAU;
        }
        let n = (duration_s / 1e-3).max(1.0) as usize;
        let mut acc = 0.0;
        let mut prev = self.z_um(0.0);
        for i in 1..=n {
            let z = self.z_um(i as f64 * 1e-3);
            acc += (z - prev).abs();
            prev = z;
        }
        acc / duration_s.max(1e-9)
    }
}

fn interp_points(pts: &[(f64, f64)], t: f64) -> f64 {
    if t <= pts[0].0 {
        return pts[0].1;
    }
    let last = pts[pts.len() - 1];
    if t >= last.0 {
        return last.1;
    }
    let i = pts.partition_point(|p| p.0 <= t);
    let (a, b) = (pts[i - 1], pts[i]);
    a.1 + (b.1 - a.1) * (t - a.0) / (b.0 - a.0)
}

/// Breathing: a smooth, slightly asymmetric cycle (inspiration shorter than
/// expiration), unit amplitude, zero mean over a cycle.
fn breath_wave(phase: f64) -> f64 {
    (phase).sin() + 0.15 * (2.0 * phase).sin()
}

/// Cardiac pulse: a sharp systolic rise and slower decay, built from the
/// first three harmonics (unit amplitude, approximately).
fn heart_wave(phase: f64) -> f64 {
    0.8 * phase.sin() + 0.3 * (2.0 * phase - 0.6).sin() + 0.12 * (3.0 * phase - 1.2).sin()
}

/// The cycles of a quasi-periodic signal: mean amplitude and period, their
/// cycle-to-cycle coefficients of variation, and the lag-1 correlation of
/// successive periods.
struct Cycles {
    amp: f64,
    period_s: f64,
    period_cv: f64,
    amp_cv: f64,
    period_corr: f64,
    /// The last period's standardised deviation (none drawn yet: `None`).
    period_dev: Option<f64>,
}

impl Cycles {
    /// The next cycle's period (at least 0.3 of the mean): its standardised
    /// deviation is first-order autoregressive (stationary, unit variance;
    /// at correlation 0 exactly the fresh draw).
    fn period(&mut self, rng: &mut Rng) -> f64 {
        let e = rng.normal();
        let r = self.period_corr;
        let dev = match self.period_dev {
            Some(prev) => r * prev + (1.0 - r * r).sqrt() * e,
            None => e,
        };
        self.period_dev = Some(dev);
        (self.period_s * (1.0 + self.period_cv * dev)).max(0.3 * self.period_s)
    }
    /// One cycle's amplitude (not negative).
    fn amplitude(&self, rng: &mut Rng) -> f64 {
        (self.amp * (1.0 + self.amp_cv * rng.normal())).max(0.0)
    }
    /// One cycle's amplitude relative to the mean (not negative).
    fn relative_amplitude(&self, rng: &mut Rng) -> f64 {
        (1.0 + self.amp_cv * rng.normal()).max(0.0)
    }
}

/// A quasi-periodic signal: each cycle draws its period and amplitude.
fn quasi_periodic(rng: &mut Rng, n: usize, c: &mut Cycles, wave: fn(f64) -> f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(n);
    let mut phase = rng.range(0.0, TAU);
    let (mut p, mut a) = (c.period(rng), c.amplitude(rng));
    let (mut a_prev, mut cycle_pos) = (a, phase / TAU);
    for _ in 0..n {
        // Blend amplitude within the cycle so z(t) stays continuous.
        let ai = a_prev + (a - a_prev) * cycle_pos.clamp(0.0, 1.0);
        out.push(ai * wave(phase));
        phase += TAU * TABLE_DT_S / p;
        cycle_pos += TABLE_DT_S / p;
        if phase >= TAU {
            phase -= TAU;
            cycle_pos = 0.0;
            a_prev = a;
            p = c.period(rng);
            a = c.amplitude(rng);
        }
    }
    out
}

/// Left-ventricular ejection time at a heart rate, s: 413 - 1.7 HR ms
/// (men; women 418 - 1.6 HR), the systolic-time-interval regression of
/// Weissler et al. (Circulation 1968; reviewed by Lewis et al., Circulation
/// 56:146, 1977). 311 ms at 60 beats per minute: the same share of the
/// beat as [`heart_wave`]'s rise (0.30).
fn ejection_s(period_s: f64) -> f64 {
    (0.413 - 0.0017 * 60.0 / period_s).clamp(0.1, 0.8 * period_s)
}

/// Decay time constant of the windkessel between beats, s: the order of
/// the arterial tree's RC (1.5-2 s; Westerhof et al., "The arterial
/// Windkessel", Med Biol Eng Comput 47:131, 2009). The choroid's own is
/// not published; assumed.
const WINDKESSEL_TAU_S: f64 = 1.5;

/// Simulated time before `t = 0` so that the windkessel is in its steady
/// state when the run starts (several decay time constants), s.
const WINDKESSEL_WARMUP_S: f64 = 10.0;

/// A heartbeat from a two-element windkessel: `z' = -z / tau + q(t)`, each
/// beat's ejection `q` a half sine of fixed duration ([`ejection_s`] at the
/// mean period) and its own drawn size, beats its own drawn period apart.
/// Scaled so that a strictly periodic train at the mean period has the
/// peak-to-peak excursion of [`heart_wave`] times the mean amplitude, with
/// zero mean. Draws period then amplitude per beat, as [`quasi_periodic`].
fn windkessel(rng: &mut Rng, n: usize, c: &mut Cycles) -> Vec<f64> {
    let (amp, period_s) = (c.amp, c.period_s);
    let t_ej = ejection_s(period_s);
    let dt = TABLE_DT_S;
    let decay = (-dt / WINDKESSEL_TAU_S).exp();
    // One step of the windkessel under ejection flow `q` (exact for q
    // constant over the step).
    let step = |z: f64, q: f64| z * decay + q * WINDKESSEL_TAU_S * (1.0 - decay);
    let flow = |since_onset_s: f64, size: f64| {
        if (0.0..t_ej).contains(&since_onset_s) {
            size * (std::f64::consts::PI * since_onset_s / t_ej).sin()
        } else {
            0.0
        }
    };
    // Unit response: a strictly periodic train at the mean period, run to
    // its steady state; its excursion and mean scale the real train.
    let per = (period_s / dt).round().max(1.0) as usize;
    let (mut z, mut lo, mut hi, mut sum) = (0.0, f64::INFINITY, f64::NEG_INFINITY, 0.0);
    let cycles = (WINDKESSEL_WARMUP_S / period_s).ceil() as usize + 1;
    for c in 0..cycles {
        for k in 0..per {
            z = step(z, flow(k as f64 * dt, 1.0));
            if c + 1 == cycles {
                lo = lo.min(z);
                hi = hi.max(z);
                sum += z;
            }
        }
    }
    let (ptp, mean) = (hi - lo, sum / per as f64);
    let (wlo, whi) = (0..3600).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), i| {
        let w = heart_wave(TAU * i as f64 / 3600.0);
        (a.min(w), b.max(w))
    });
    let scale = if ptp > 0.0 {
        amp * (whi - wlo) / ptp
    } else {
        0.0
    };
    // The real train: the first beat at a random phase before the warm-up.
    let mut out = Vec::with_capacity(n);
    let warm = (WINDKESSEL_WARMUP_S / dt).round() as usize;
    let mut onset_s = -rng.range(0.0, period_s);
    let (mut next_s, mut size) = (onset_s + c.period(rng), c.relative_amplitude(rng));
    let mut z = 0.0;
    for i in 0..warm + n {
        let t = i as f64 * dt;
        if t >= next_s {
            onset_s = next_s;
            next_s = onset_s + c.period(rng);
            size = c.relative_amplitude(rng);
        }
        z = step(z, flow(t - onset_s, size));
        if i >= warm {
            out.push(scale * (z - mean));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sine(a: f64, t: f64) -> MotionSpec {
        MotionSpec::Sinusoid {
            amplitude_um: a,
            period_s: t,
            phase_rad: 0.0,
            random_phase: false,
        }
    }

    #[test]
    fn sinusoid_and_paper_velocity() {
        let m = Motion::new(&sine(100.0, 5.0), 1, 60.0).unwrap();
        assert!((m.z_um(1.25) - 100.0).abs() < 1e-9);
        // Paper Eq. 1: 4 x 100 um / 5 s = 80 um/s = 0.08 mm/s.
        assert!((m.mean_abs_velocity_um_per_s(60.0) - 80.0).abs() < 1e-9);
        assert!((m.v_um_per_s(0.0) - 100.0 * TAU / 5.0).abs() < 1e-9);
    }

    #[test]
    fn physiological_is_deterministic_and_sized() {
        let spec = MotionSpec::Physiological {
            total_amplitude_um: 81.0,
            total_amplitude_sd_um: 3.5,
            heart_share: 0.75,
            breathing_period_s: 5.0,
            heart_period_s: 1.0,
            period_cv: 0.05,
            amplitude_cv: 0.05,
            heart_model: HeartModel::Stretched,
            heart_period_correlation: 0.0,
        };
        let a = Motion::new(&spec, 4, 30.0).unwrap();
        let b = Motion::new(&spec, 4, 30.0).unwrap();
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for i in 0..3000 {
            let t = i as f64 * 0.01;
            assert_eq!(a.z_um(t).to_bits(), b.z_um(t).to_bits());
            lo = lo.min(a.z_um(t));
            hi = hi.max(a.z_um(t));
        }
        let half_pp = 0.5 * (hi - lo);
        assert!(
            half_pp > 50.0 && half_pp < 130.0,
            "half peak-to-peak {half_pp}"
        );
    }

    /// Heart only, 1 s mean period, period varying by `cv` per beat.
    fn heart(model: HeartModel, cv: f64) -> MotionSpec {
        correlated_heart(model, cv, 0.0)
    }

    /// As [`heart`], successive periods correlated by `corr`.
    fn correlated_heart(model: HeartModel, cv: f64, corr: f64) -> MotionSpec {
        MotionSpec::Physiological {
            total_amplitude_um: 60.0,
            total_amplitude_sd_um: 0.0,
            heart_share: 1.0,
            breathing_period_s: 5.0,
            heart_period_s: 1.0,
            period_cv: cv,
            amplitude_cv: 0.0,
            heart_model: model,
            heart_period_correlation: corr,
        }
    }

    /// Correlated periods keep their SD and shrink their successive
    /// differences as a first-order autoregression does: RMSSD / SD =
    /// sqrt(2 (1 - r)), 0.84 at r = 0.65 (Nunan et al. 2010's norms, 42 /
    /// 50 ms) against sqrt(2) for independent beats.
    #[test]
    fn correlated_beats_keep_their_spread_and_change_less_from_beat_to_beat() {
        let ratio = |corr: f64| {
            let m = Motion::new(
                &correlated_heart(HeartModel::Windkessel, 0.05, corr),
                7,
                600.0,
            )
            .unwrap();
            let (_, p) = rises_and_periods(&m, 600.0);
            assert!(p.len() > 500, "{} beats", p.len());
            let d: Vec<f64> = p.windows(2).map(|w| w[1] - w[0]).collect();
            let rmssd = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
            (sd(&p), rmssd / sd(&p))
        };
        let (sd0, r0) = ratio(0.0);
        let (sd1, r1) = ratio(0.65);
        assert!(
            (sd0 - 0.05).abs() < 0.008 && (sd1 - 0.05).abs() < 0.012,
            "SD {sd0} {sd1}"
        );
        assert!(
            (r0 - 2f64.sqrt()).abs() < 0.12,
            "independent: RMSSD/SD {r0}"
        );
        assert!((r1 - 0.837).abs() < 0.12, "correlated: RMSSD/SD {r1}");
        let bad = correlated_heart(HeartModel::Stretched, 0.05, 1.0);
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("heart_period_correlation"), "{e}");
    }

    /// Each beat's rise (foot to peak) and its period, s, from 1 ms samples.
    fn rises_and_periods(m: &Motion, secs: f64) -> (Vec<f64>, Vec<f64>) {
        let n = (secs / 1e-3) as usize;
        let v: Vec<f64> = (0..n).map(|i| m.v_um_per_s(i as f64 * 1e-3)).collect();
        let (mut feet, mut peaks) = (Vec::new(), Vec::new());
        for i in 1..n {
            // The foot: the velocity turns from falling to a fast rise.
            if v[i - 1] < 0.0 && v[i] >= 0.0 {
                feet.push(i as f64 * 1e-3);
            }
            if v[i - 1] > 0.0 && v[i] <= 0.0 {
                peaks.push(i as f64 * 1e-3);
            }
        }
        let mut rises = Vec::new();
        for &f in &feet {
            if let Some(&p) = peaks.iter().find(|&&p| p > f) {
                rises.push(p - f);
            }
        }
        let periods = feet.windows(2).map(|w| w[1] - w[0]).collect();
        (rises, periods)
    }

    #[test]
    fn a_windkessel_beat_keeps_its_rise_whatever_its_period() {
        // Strictly periodic: the same excursion as the stretched waveform.
        let wk = Motion::new(&heart(HeartModel::Windkessel, 0.0), 3, 20.0).unwrap();
        let st = Motion::new(&heart(HeartModel::Stretched, 0.0), 3, 20.0).unwrap();
        let pp = |m: &Motion| {
            let z: Vec<f64> = (0..20000).map(|i| m.z_um(i as f64 * 1e-3)).collect();
            z.iter().cloned().fold(f64::MIN, f64::max) - z.iter().cloned().fold(f64::MAX, f64::min)
        };
        let (a, b) = (pp(&wk), pp(&st));
        assert!((a - b).abs() < 0.02 * b, "peak-to-peak {a} against {b}");
        // Periods varying by 10 %: the windkessel's rise stays within a few
        // ms (its ejection has a fixed duration); the stretched one's
        // follows each period (0.3 of it, mixed with the next one's: its
        // period changes mid-rise, ~19 ms SD here).
        let spread = |model| {
            let m = Motion::new(&heart(model, 0.1), 5, 60.0).unwrap();
            let (r, p) = rises_and_periods(&m, 60.0);
            assert!(p.len() > 40, "{} beats", p.len());
            let sd_p = sd(&p);
            (sd(&r), sd_p)
        };
        let (rise_wk, per_wk) = spread(HeartModel::Windkessel);
        let (rise_st, per_st) = spread(HeartModel::Stretched);
        assert!(
            per_wk > 0.07 && per_st > 0.07,
            "periods vary: {per_wk} {per_st}"
        );
        assert!(rise_wk < 0.005, "windkessel rise SD {rise_wk} s");
        assert!(rise_st > 0.015, "stretched rise SD {rise_st} s");
    }

    fn sd(x: &[f64]) -> f64 {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len() as f64).sqrt()
    }

    #[test]
    fn recorded_csv_interpolates_and_rejects_garbage() {
        let pts = parse_trajectory_csv("t_s,z_um\n0,0\n1,10\n2,0\n").unwrap();
        let m = Motion::new(&MotionSpec::Recorded { samples: pts }, 0, 2.0).unwrap();
        assert!((m.z_um(0.5) - 5.0).abs() < 1e-12);
        assert!((m.z_um(5.0) - 0.0).abs() < 1e-12);
        assert!(parse_trajectory_csv("0,0\n1,x\n").is_err());
        assert!(parse_trajectory_csv("0,0\n0,1\n").is_err());
        assert!(parse_trajectory_csv("0,NaN\n1,1\n").is_err());
    }

    #[test]
    fn bad_sinusoid_values_are_named() {
        let e = sine(f64::NAN, 5.0).validate().unwrap_err().to_string();
        assert!(e.contains("amplitude_um"), "{e}");
        let e = sine(10.0, -1.0).validate().unwrap_err().to_string();
        assert!(e.contains("period_s"), "{e}");
    }
}
