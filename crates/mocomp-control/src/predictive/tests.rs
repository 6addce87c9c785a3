use super::*;
use crate::Controller;
use mocomp_core::Rng;
use mocomp_perception::{RetinaObservation, ScanMeasurement};

fn scan(t0: f64, f: &dyn Fn(f64) -> f64, rng: &mut Rng) -> ScanMeasurement {
    let mut o = RetinaObservation::EMPTY;
    o.n = 5;
    for b in 0..5 {
        let t = t0 + 0.01 + 0.02 * b as f64;
        o.t_s[b] = t;
        o.dz_um[b] = f(t) + rng.gauss(0.0, 0.4);
        o.columns[b] = 700;
    }
    ScanMeasurement {
        ilm_median_um: Some(f(t0 + 0.05)),
        ilm_points: 1000,
        ilm_coverage: 0.8,
        rpe_coverage: 0.8,
        retina: o,
        ..ScanMeasurement::empty(0, t0 + 0.05)
    }
}

/// The anchor refers to the instant compensation engaged (not to the
/// first command after it), to the mean of the still robot's noisy
/// encoder readings, and to the retina there as the next scan shows
/// it: on a 100 um / 5 s sinusoid engaged at ten phases, the anchored
/// distance is within 0.5 um of the true one (RMS < 0.25 um), a third
/// of the error of the naive anchor (the prediction at the first
/// command, 9 ms later, minus that command's one encoder reading).
#[test]
fn anchors_at_the_engagement_instant_on_the_mean_still_position() {
    let f = |t: f64| 100.0 * (std::f64::consts::TAU * t / 5.0).sin();
    let mut rng = Rng::new(8);
    let z0 = 250.0;
    let reading = |t: f64, rng: &mut Rng| TipPosition {
        t_s: t,
        x_um: 0.0,
        z_um: z0 + rng.gauss(0.0, 0.3),
    };
    let (mut worst, mut e2, mut naive2) = (0.0f64, 0.0, 0.0);
    for trial in 0..10 {
        let mut c = PredictiveController::new(PredictiveParams::default()).unwrap();
        // Warm-up: scans every 0.11 s, robot still; each processed
        // 15 ms after its last B-scan. Engagement at different phases.
        let mut t0 = 0.0;
        let t_end = 4.0 + 0.37 * trial as f64;
        while t0 < t_end {
            let m = scan(t0, &f, &mut rng);
            c.observe(t0 + 0.115, &m, Some(reading(t0 + 0.115, &mut rng)));
            t0 += 0.11;
        }
        let t_e = t0 - 0.11 + 0.116;
        let m = scan(t0 - 0.11, &f, &mut rng);
        c.anchor(t_e, &m, Some(reading(t_e, &mut rng)), TipPlace::AboveRetina);
        let r_tick = reading(t_e + 0.009, &mut rng);
        let naive = c.est.predict(t_e + 0.009).unwrap().0 - r_tick.z_um;
        c.on_tick(t_e + 0.009, Some(r_tick));
        let next = scan(t0, &f, &mut rng);
        c.on_scan(t0 + 0.115, &next, Some(reading(t0 + 0.115, &mut rng)));
        let k = c.anchor_um.expect("anchored");
        let e = k - (f(t_e) - z0);
        worst = worst.max(e.abs());
        e2 += e * e;
        naive2 += (naive - (f(t_e) - z0)).powi(2);
    }
    let (rms, naive_rms) = ((e2 / 10.0).sqrt(), (naive2 / 10.0).sqrt());
    // Measured: worst 0.33, RMS 0.17; the naive anchor (prediction at
    // the first command, one reading): RMS 0.89.
    assert!(
        rms < 0.25 && rms < naive_rms / 3.0,
        "anchor RMS {rms:.2} um (naive {naive_rms:.2})"
    );
    assert!(worst < 0.5, "anchor off by {worst:.2} um");
}

/// The predictive controller declines a measured turning point after
/// which it predicts the retina fast (the stroke a scan-late reversal
/// lands in) and accepts one after which it predicts it slow: on a
/// 100 um / 1 s sinusoid, ready 0.05 s before its top, not ready as it
/// crosses the middle at full speed; with the check off
/// (`engage_quiet_s` 0), ready at both. Never without a measured
/// turning point, nor before the estimator's model has settled.
#[test]
fn engages_only_where_the_predicted_motion_is_slow() {
    let period = 1.0;
    let f = |t: f64| 100.0 * (std::f64::consts::TAU * t / period).sin();
    for quiet in [0.15, 0.0] {
        let mut rng = Rng::new(3);
        let mut c = PredictiveController::new(PredictiveParams {
            engage_quiet_s: quiet,
            ..Default::default()
        })
        .unwrap();
        let mut t0 = 0.0;
        while t0 < 6.0 {
            let m = scan(t0, &f, &mut rng);
            c.observe(t0 + 0.115, &m, None);
            t0 += 0.11;
        }
        assert!(c.est.is_locked(), "locked on the sinusoid");
        // Next top of the sinusoid after the last scan, and the zero
        // crossing (full speed) a quarter period later.
        let top = ((t0 / period).floor() + 1.25) * period;
        let fast = top + 0.25 * period;
        assert!(
            c.ready(top - 0.05, true),
            "quiet {quiet}: slow ahead of the top"
        );
        assert_eq!(
            c.ready(fast - 0.05, true),
            quiet == 0.0,
            "quiet {quiet}: full speed at the zero crossing"
        );
        assert!(
            !c.ready(top - 0.05, false),
            "quiet {quiet}: no turning point"
        );
        // Not before the estimator has kept its model for the scans
        // asked for.
        let settled = c.est.model_in_use_for();
        assert!(settled >= 5, "model in use for {settled} scans");
        c.p.engage_settled_scans = settled + 1;
        assert!(
            !c.ready(top - 0.05, true),
            "quiet {quiet}: bank not settled"
        );
    }
}

/// Where the tip is comes from the task, not from one scan: a scan whose
/// relative depth says "inside" (a gap-filled ILM under a tip held above
/// the retina) keeps a hold on the planner, while after an insertion the
/// same scan starts the relative-depth loop.
#[test]
fn a_hold_stays_above_the_retina_whatever_one_scan_says() {
    let f = |t: f64| 50.0 * (std::f64::consts::TAU * t / 5.0).sin();
    for (place, planning) in [(TipPlace::AboveRetina, true), (TipPlace::InRetina, false)] {
        let mut rng = Rng::new(5);
        let mut c = PredictiveController::new(PredictiveParams::default()).unwrap();
        let robot = |t: f64| {
            Some(TipPosition {
                t_s: t,
                x_um: 0.0,
                z_um: 250.0,
            })
        };
        let mut t0 = 0.0;
        while t0 < 3.0 {
            let m = scan(t0, &f, &mut rng);
            c.observe(t0 + 0.115, &m, robot(t0 + 0.115));
            t0 += 0.11;
        }
        let m = scan(t0, &f, &mut rng);
        c.anchor(t0 + 0.115, &m, robot(t0 + 0.115), place);
        // The first command sets the anchor; the next scan the outer loop.
        c.on_tick(t0 + 0.125, robot(t0 + 0.125));
        assert!(c.anchor_um.is_some());
        t0 += 0.11;
        let mut inside = scan(t0, &f, &mut rng);
        inside.relative_depth = Some(0.1);
        c.on_scan(t0 + 0.115, &inside, robot(t0 + 0.115));
        assert_eq!(c.planning(), planning, "{place:?}");
    }
}
