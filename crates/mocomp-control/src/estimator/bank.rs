//! The model bank at work: (re-)initialisation, fusion of each sample into
//! every model with the outlier gate, and the per-scan scoring and choice
//! of the model that predicts.

use super::{
    BankBefore, EarlySample, EstimateSnapshot, LastScan, RetinaEstimator, ScanUpdate, CORE, MODELS,
    N, PULSE,
};
use crate::kalman::Kalman;
use mocomp_perception::{RetinaObservation, MAX_BSCANS};

/// What fusing one sample did.
#[derive(Debug, Clone, Copy, Default)]
struct Fusion {
    /// Some model found the sample plausible: every model took it.
    accepted: bool,
    /// A series or kinematic filter went non-finite: re-initialise.
    needs_init: bool,
}

/// How the bank judged a sample before fusing it.
#[derive(Debug, Clone, Copy)]
struct Gate {
    /// Within some model's gate.
    plausible: bool,
    /// The innovation of the model in use (NaN if none is active).
    nu_in_use: f64,
}

/// Model `i`'s mean state as the last whole scan left it: `early`'s copy if
/// samples of this scan were fused early, else the filter's own.
fn x_before(kfs: &[Kalman<N>; MODELS], early: Option<&BankBefore>, i: usize) -> [f64; N] {
    early.map_or(kfs[i].x, |e| e.x[i])
}

impl RetinaEstimator {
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
            self.models[i].prior_motion_var(&mut var);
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

    /// Fuses one sample of B-scan `b` at `t` (not before the filter's
    /// time) into every model, unless it is an outlier.
    ///
    /// A sample is an outlier only if every model finds it implausible
    /// (beyond `gate_sigmas` SDs and `gate_floor_um`): a wrongly segmented
    /// scan then steers no model, while a fast true motion that one model
    /// did not expect is still followed. A wrongly segmented scan is wrong
    /// in all its B-scans, the same way. Its first samples are rejected,
    /// but each rejection lets the bank's uncertainty grow, and the widest
    /// model may accept a later one, which then steers every model (faults
    /// campaign, seed 23 trial 3, streamed: B-scans 0-3 rejected at -104 um
    /// against a prediction of ~+10, B-scan 4 accepted by one kinematic
    /// model at 4.5 SD; the tip left the retina in the blackout that
    /// followed). A later sample of the scan off the model in use the same
    /// way (same sign, at least half the rejected innovation) corroborates
    /// that outlier and is rejected too; one that is not is judged on its
    /// own (one bad B-scan does not spoil the rest). A real motion change
    /// that every model missed is then rejected whole scans at a time, and
    /// re-acquired after `reacquire_after` of them.
    fn fuse(&mut self, b: usize, t: f64, z: f64) -> Fusion {
        if self.kf.is_none() {
            return Fusion::default();
        }
        let active = self.pulse_active;
        let gate = self.predict_and_gate(b, t, z, active);
        let mut ok = gate.plausible;
        let nu_best = gate.nu_in_use;
        if let Some(nu0) = self.scan_outlier_um {
            if nu_best * nu0 > 0.0 && nu_best.abs() >= 0.5 * nu0.abs() {
                ok = false;
            }
        }
        if !ok && nu_best.is_finite() {
            self.scan_outlier_um = Some(nu_best);
        }
        let needs_init = self.correct(b, z, ok, active);
        self.t_s = t;
        Fusion {
            accepted: ok,
            needs_init,
        }
    }

    /// Predicts every active model to `t` and gates the sample there.
    fn predict_and_gate(&mut self, b: usize, t: f64, z: f64, active: bool) -> Gate {
        let Some(kfs) = self.kf.as_mut() else {
            return Gate {
                plausible: false,
                nu_in_use: f64::NAN,
            };
        };
        let r = self.p.meas_sd_um.powi(2);
        let gate = self.p.gate_sigmas;
        let dt = t - self.t_s;
        let mut active_models = 0usize;
        // The innovation of the model in use (the best-scored active model:
        // the pulse model may have been dropped since the scan began).
        let (mut nu_best, mut best_score, mut best_ok) = (f64::NAN, f64::INFINITY, false);
        let mut expects = [false; MODELS];
        for (i, kf) in kfs.iter_mut().enumerate() {
            if i == PULSE && !active {
                continue;
            }
            let m = &self.models[i];
            let phi0 = kf.x[2];
            kf.predict(m, dt);
            if i == PULSE {
                Self::add_beat_variance(&self.p, kf, phi0);
            }
            let nu = z - m.meas(&kf.x, b);
            let sd = kf.innovation_sd(&m.h(&kf.x, b), r);
            let expected =
                nu.is_finite() && (nu.abs() <= gate * sd || nu.abs() <= self.p.gate_floor_um);
            expects[i] = expected;
            active_models += 1;
            if self.score[i] < best_score {
                best_score = self.score[i];
                nu_best = nu;
                best_ok = expected;
            }
        }
        // Only models that predict about as well as the one in use may
        // vouch for a sample: the widest model accepts anything (ratio 0:
        // every model may).
        let ratio = self.p.gate_credible_ratio;
        let accepting = (0..MODELS)
            .filter(|&i| expects[i] && (ratio <= 0.0 || self.score[i] <= ratio * best_score))
            .count();
        let quorum = self.p.gate_quorum * active_models as f64;
        Gate {
            plausible: best_ok || (accepting > 0 && accepting as f64 >= quorum),
            nu_in_use: nu_best,
        }
    }

    /// Updates every active model with the sample if it was `accepted`;
    /// drops a pulse model that lost the beat. Returns whether a series or
    /// kinematic filter went non-finite.
    fn correct(&mut self, b: usize, z: f64, accepted: bool, active: bool) -> bool {
        let Some(kfs) = self.kf.as_mut() else {
            return false;
        };
        let r = self.p.meas_sd_um.powi(2);
        let mut pending_init = false;
        for (i, kf) in kfs.iter_mut().enumerate() {
            if i == PULSE && !active {
                continue;
            }
            if accepted {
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
        pending_init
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
            self.early_from = Some(BankBefore {
                x,
                t_s: self.t_s,
                best: self.best,
            });
        }
        let f = self.fuse(b, t_s, z_um);
        self.early_pending_init |= f.needs_init;
        self.early[b] = Some(EarlySample {
            t_s,
            accepted: f.accepted,
        });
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
        let (t_from, best_from) = early
            .as_ref()
            .map_or((self.t_s, self.best), |e| (e.t_s, e.best));
        self.before_last = self.kf.as_ref().map(|k| LastScan {
            from: EstimateSnapshot {
                best: best_from,
                x: x_before(k, early.as_ref(), best_from),
                t_s: t_from,
            },
            obs: *obs,
        });
        self.score_models(obs, early.as_ref(), t_from);
        let early_bad = std::mem::take(&mut self.early_pending_init);
        let scan_bad = self.fuse_scan(obs, &mut u);
        let pending_init = early_bad || scan_bad;
        self.early = [None; MAX_BSCANS];
        self.scan_outlier_um = None;
        if u.rejected > 0 || u.initialised {
            self.before_last = None;
        }
        if self.kf.is_some() {
            self.scans = self.scans.saturating_add(1);
            self.pulse_age = self.pulse_age.saturating_add(1);
            self.seed_pulse_when_due();
        }
        if self.kf.is_some() {
            self.score_at_s = Some(self.t_s + self.p.score_horizon_s);
        }
        self.choose_model();
        if u.accepted == 0 && u.rejected > 0 {
            self.rejected_scans += 1;
        } else if u.accepted > 0 {
            self.rejected_scans = 0;
        }
        if pending_init || self.rejected_scans >= self.p.reacquire_after {
            self.reacquire(obs, &mut u);
        }
        self.t_scan_s = self.t_s;
        u
    }

    /// Scores each model on the prediction it made at the previous scan
    /// for `score_horizon_s` ahead (the horizon that matters for control
    /// and coasting), against this scan's sample closest to that time.
    fn score_models(&mut self, obs: &RetinaObservation, early: Option<&BankBefore>, t_from: f64) {
        let lambda = self.p.score_forgetting;
        let (Some(kfs), Some(t_target)) = (self.kf.as_ref(), self.score_at_s.take()) else {
            return;
        };
        let best = obs
            .samples()
            .min_by(|a, b| (a.1 - t_target).abs().total_cmp(&(b.1 - t_target).abs()));
        let Some((b, t, z, _)) = best.filter(|s| (s.1 - t_target).abs() <= 0.06) else {
            return;
        };
        // Each model's prediction, made from its state at the previous
        // scan, for this sample's own time and B-scan.
        let mut err = [f64::INFINITY; MODELS];
        for (i, err_i) in err.iter_mut().enumerate() {
            if i == PULSE && !self.pulse_active {
                continue;
            }
            let x0 = x_before(kfs, early, i);
            let x = crate::kalman::propagate(&self.models[i], &x0, (t - t_from).max(0.0));
            let e = self.models[i].meas(&x, b) - z;
            *err_i = if e.is_finite() {
                e.abs()
            } else {
                f64::INFINITY
            };
        }
        // Score only on a plausible sample (some model expected it: a
        // wrongly segmented scan must not reshuffle the bank). Not "the
        // model in use expected it": a bad model in use would then never
        // be demoted.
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

    /// Fuses the scan's samples that were not fused early (initialising
    /// the bank on the first if it is not yet); returns whether a filter
    /// went non-finite.
    fn fuse_scan(&mut self, obs: &RetinaObservation, u: &mut ScanUpdate) -> bool {
        let mut pending_init = false;
        for (b, t, z, _cols) in obs.samples() {
            if let Some(e) = self.early[b] {
                if e.t_s == t {
                    // Fused ahead of its scan.
                    u.count(e.accepted);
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
            let f = self.fuse(b, t, z);
            pending_init |= f.needs_init;
            u.count(f.accepted);
        }
        pending_init
    }

    /// The model with the best recent prediction record predicts.
    fn choose_model(&mut self) {
        let best = (0..MODELS)
            .min_by(|&a, &b| self.score[a].total_cmp(&self.score[b]))
            .unwrap_or(0);
        self.best_for = if best == self.best {
            self.best_for.saturating_add(1)
        } else {
            0
        };
        self.best = best;
    }

    /// Re-acquires on this scan's data: initialises on its first sample
    /// and fuses the rest ungated (the pulse model is not seeded after a
    /// re-initialisation).
    fn reacquire(&mut self, obs: &RetinaObservation, u: &mut ScanUpdate) {
        let r = self.p.meas_sd_um.powi(2);
        self.rejected_scans = 0;
        let mut first = true;
        for (b, t, z, _) in obs.samples() {
            if first {
                self.init(t, b, z);
                first = false;
            } else if let Some(kfs) = self.kf.as_mut() {
                for (i, kf) in kfs.iter_mut().enumerate() {
                    if i == PULSE {
                        continue;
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
}
