//! Reading the bank: predictions of the model in use, how far they can be
//! trusted (confidence), and how wrong an earlier one was (surprise).

use super::model::Model;
use super::{EstimateSnapshot, RetinaEstimator, N};
use crate::kalman::{Kalman, ProcessModel};
use mocomp_perception::RetinaObservation;

/// A prediction that extrapolates only while it is confident
/// ([`RetinaEstimator::predict_confident`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ConfidentPrediction {
    /// Displacement, um.
    pub(crate) r_um: f64,
    /// Velocity, um/s (zero when the prediction stopped short).
    pub(crate) v_um_per_s: f64,
    /// The prediction reached the time asked for.
    pub(crate) confident: bool,
}

impl RetinaEstimator {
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
        self.predict_confidently(t_s, sd_max_um)
            .map(|c| (c.r_um, c.v_um_per_s, c.confident))
    }

    /// [`RetinaEstimator::predict_confident`] with named fields.
    pub(crate) fn predict_confidently(
        &self,
        t_s: f64,
        sd_max_um: f64,
    ) -> Option<ConfidentPrediction> {
        let kf = self.kf.as_ref()?[self.best];
        let m = &self.models[self.best];
        let dt = (t_s - self.t_s).max(0.0);
        match Self::confident_until(&kf, m, sd_max_um, dt, dt) {
            None => {
                let x = kf.propagated(m, dt);
                Some(ConfidentPrediction {
                    r_um: m.pos_at(&x),
                    v_um_per_s: m.vel_at(&x),
                    confident: true,
                })
            }
            Some(ok) => {
                let x = kf.propagated(m, ok);
                Some(ConfidentPrediction {
                    r_um: m.pos_at(&x),
                    v_um_per_s: 0.0,
                    confident: false,
                })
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
        let last = self.before_last.as_ref()?;
        self.surprise(&last.from, &last.obs, t_s, half_window_s)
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
        let last = self.before_last.as_ref()?;
        self.surprise(from, &last.obs, t_s, half_window_s)
    }

    /// The error of `from`'s prediction for `t_s`, as `obs` shows it.
    fn surprise(
        &self,
        from: &EstimateSnapshot,
        obs: &RetinaObservation,
        t_s: f64,
        half_window_s: f64,
    ) -> Option<f64> {
        let (x0, t0) = (&from.x, from.t_s);
        if t0 > t_s {
            return None;
        }
        // The error grows from ~0 at the state's time: fit e = c (t - t0)
        // to the samples in the window and evaluate it at `t_s`.
        let m = &self.models[from.best];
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
