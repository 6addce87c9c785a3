use super::*;
use mocomp_core::Rng;

/// A B5-scan's worth of samples of `f` starting at `t0`.
fn obs(t0: f64, f: &dyn Fn(f64) -> f64, offsets: &[f64; 5], noise: &mut Rng) -> RetinaObservation {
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

/// How well the bank predicted the change over the next 0.1 s of a pulse
/// ([`pulse_run`]).
#[derive(Debug, Clone, Copy)]
struct PulseRun {
    /// RMS error of the predicted change, um.
    rms_um: f64,
    /// RMS of the change itself (the error of holding), um.
    hold_rms_um: f64,
    /// Share of scans the pulse model predicted.
    pulse_share: f64,
    /// Worst error of the predicted change, um.
    worst_um: f64,
}

/// Feeds `wave` at irregular B5 times (0.10-0.13 s apart) with B-scan
/// offsets and noise until `t_end` and scores the bank's 0.1 s-ahead
/// prediction of the change.
fn pulse_run(wave: &dyn Fn(f64) -> f64, t_end: f64, rng: &mut Rng) -> PulseRun {
    pulse_run_with(EstimatorParams::default(), wave, t_end, rng)
}

/// [`pulse_run`] with parameters `p`.
fn pulse_run_with(
    p: EstimatorParams,
    wave: &dyn Fn(f64) -> f64,
    t_end: f64,
    rng: &mut Rng,
) -> PulseRun {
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
    PulseRun {
        rms_um: (e2 / n).sqrt(),
        hold_rms_um: (h2 / n).sqrt(),
        pulse_share: pulse / n,
        worst_um: worst,
    }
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
    let r = pulse_run(&wave, 30.0, &mut Rng::new(3));
    let (e, h) = (r.rms_um, r.hold_rms_um);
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
/// 0.1 s is predicted within 6 um RMS (measured: 2.97 um; 2.90 with
/// the rate's random walk alone; holding the estimate instead: 28.6 um).
#[test]
fn tracks_a_pulse_whose_rate_varies_from_beat_to_beat() {
    let mut rng = Rng::new(11);
    let wave = jittered_pulse(&mut rng, 0.05, 60.0);
    let r = pulse_run(&wave, 38.0, &mut rng);
    let (e, h, pulse) = (r.rms_um, r.hold_rms_um, r.pulse_share);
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
/// random walk. Against a rate that only random-walks, ten times
/// stronger, on six pulses whose period changes by 5 % from beat to
/// beat the worst error of the change predicted 0.1 s ahead is smaller
/// on each (measured 15.7 / 8.3 / 17.6 / 15.3 / 15.1 / 22.7 um against
/// 17.5 / 9.3 / 18.9 / 15.7 / 16.0 / 24.3), the RMS no worse; the weak
/// walk without the per-beat variance falls behind the beats (RMS
/// 1.4-2.1x). A Monte-Carlo study of three parameter sets (seconds).
#[test]
#[ignore = "slow tier: Monte-Carlo study; run with cargo test --workspace -- --ignored"]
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
            renewal.worst_um < old.worst_um,
            "seed {seed}: worst error {:.1} um with the per-beat rate, {:.1} without",
            renewal.worst_um,
            old.worst_um
        );
        assert!(
            weak.rms_um > 1.3 * renewal.rms_um,
            "seed {seed}: weak walk alone {:.2} um RMS, renewal {:.2}",
            weak.rms_um,
            renewal.rms_um
        );
        rms_renewal += renewal.rms_um;
        rms_walk += old.rms_um;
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
/// harmonic's own amplitude; holding: 27.9).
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
    let r = pulse_run(&wave, 38.0, &mut rng);
    let (e, h, pulse) = (r.rms_um, r.hold_rms_um, r.pulse_share);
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
            let ok: Vec<bool> = est
                .early
                .iter()
                .take(5)
                .map(|e| e.unwrap().accepted)
                .collect();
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
