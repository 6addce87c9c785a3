use super::*;
use mocomp_core::{TipPosition, UM_PER_MM};
use mocomp_perception::{RetinaObservation, ScanMeasurement, TipEstimate};

fn scan(t: f64, ilm_points: usize, tip_depth_um: Option<f64>) -> ScanMeasurement {
    ScanMeasurement {
        seq: 0,
        t_mid_s: t,
        ilm_median_um: Some(1000.0),
        ilm_points,
        ilm_coverage: ilm_points as f64 / 5000.0,
        rpe_coverage: 0.5,
        needle_points: 100,
        tip: tip_depth_um.map(|d| TipEstimate {
            x_um: 2000.0,
            z_um: 1000.0 + d,
            inliers: 100,
            slope_dx_dz: 0.6,
        }),
        ilm_under_tip_um: Some(1000.0),
        rpe_under_tip_um: Some(1400.0),
        relative_depth: tip_depth_um.map(|d| d / 400.0),
        retina: RetinaObservation::EMPTY,
    }
}

fn robot(t: f64, z: f64) -> Option<TipPosition> {
    Some(TipPosition {
        t_s: t,
        x_um: 0.0,
        z_um: z,
    })
}

const DOWN: TipVelocity = TipVelocity {
    vx_mm_per_s: 0.0,
    vz_mm_per_s: 0.1,
};

#[test]
fn stale_data_ramps_to_zero_then_retracts() {
    let p = SupervisorParams {
        stale_ramp_s: 0.3,
        ..Default::default()
    };
    let mut s = Supervisor::new(p, 0.0).unwrap();
    s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
    let (v, f) = s.filter(0.2, DOWN, robot(0.2, 0.0));
    assert_eq!((v, f), (DOWN, ReasonSet::EMPTY));
    let (v, f) = s.filter(0.45, DOWN, robot(0.45, 0.0));
    assert!(
        (v.vz_mm_per_s - 0.05).abs() < 1e-9,
        "half-way down the ramp: {v:?}"
    );
    assert!(f.contains(Reason::Stale));
    let (v, _) = s.filter(0.7, DOWN, robot(0.7, 0.0));
    assert_eq!(v, TipVelocity::ZERO);
    let (v, f) = s.filter(1.1, DOWN, robot(1.1, 0.0));
    assert!(v.vz_mm_per_s < 0.0, "retracts upward: {v:?}");
    assert!(f.contains(Reason::Retract));
    // Retracted far enough: holds.
    let (v, _) = s.filter(2.5, DOWN, robot(2.5, -301.0));
    assert_eq!(v, TipVelocity::ZERO);
    let c: Vec<_> = s.counts().filter(|c| c.1 > 0).collect();
    assert_eq!(c, vec![(Reason::Stale, 1), (Reason::Retract, 1)]);
}

#[test]
fn a_pose_that_stops_arriving_holds_the_robot() {
    let p = SupervisorParams {
        pose_timeout_s: 0.3,
        ..Default::default()
    };
    let mut s = Supervisor::new(p, 0.0).unwrap();
    let mut t = 0.0;
    s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
    let (v, f) = s.filter(0.05, DOWN, robot(0.05, 0.0));
    assert_eq!((v, f), (DOWN, ReasonSet::EMPTY));
    // Scans keep coming, the pose stops.
    for _ in 0..6 {
        t += 0.1;
        s.on_scan(t, &scan(t, 3000, None), None);
        let (v, f) = s.filter(t, DOWN, None);
        if t - 0.05 > 0.3 + 1e-9 {
            assert_eq!(v, TipVelocity::ZERO, "holds at t = {t}");
            assert!(f.contains(Reason::PoseLost));
        } else {
            assert_eq!(v, DOWN, "still within the timeout at t = {t}");
        }
    }
    // The pose is back: commands pass again (ramping up at the
    // acceleration limit, not jumping).
    let (v, _) = s.filter(t + 0.01, DOWN, robot(t + 0.01, 0.0));
    assert!(v.vz_mm_per_s > 0.0 && v.vz_mm_per_s <= DOWN.vz_mm_per_s);
    assert_eq!(
        s.counts().find(|c| c.0 == Reason::PoseLost).map(|c| c.1),
        Some(1)
    );
    // Off by default: the twin's controllers ride through dropouts.
    let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
    s.on_scan(0.0, &scan(0.0, 3000, None), None);
    assert_eq!(s.filter(0.2, DOWN, None).0, DOWN);
    let bad = SupervisorParams {
        pose_timeout_s: -1.0,
        ..Default::default()
    };
    assert!(Supervisor::new(bad, 0.0).is_err());
}

#[test]
fn an_unchanged_resend_does_not_restart_the_acceleration_clock() {
    let step = TipVelocity {
        vx_mm_per_s: 0.0,
        vz_mm_per_s: 0.05,
    };
    let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
    s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
    assert_eq!(
        s.filter(0.0, TipVelocity::ZERO, robot(0.0, 0.0)).1,
        ReasonSet::EMPTY
    );
    // A scan 5 ms later re-sends zero; the tick 10 ms after the last
    // change may change the command by 6 mm/s^2 x 10 ms = 0.06 mm/s.
    assert_eq!(
        s.filter(0.005, TipVelocity::ZERO, robot(0.005, 0.0)).1,
        ReasonSet::EMPTY
    );
    assert_eq!(
        s.filter(0.01, step, robot(0.01, 0.0)),
        (step, ReasonSet::EMPTY)
    );
    // After a long hold only the window counts: 6 x 0.01 = 0.06 mm/s.
    let big = TipVelocity {
        vx_mm_per_s: 0.0,
        vz_mm_per_s: 1.0,
    };
    for k in 1..=10 {
        let t = 0.01 + 0.1 * k as f64;
        s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
        s.filter(t, step, robot(t, 0.0));
    }
    let (v, f) = s.filter(1.02, big, robot(1.02, 0.0));
    assert!(f.contains(Reason::AccelLimit));
    assert!((v.vz_mm_per_s - (0.05 + 6.0 * 0.01)).abs() < 1e-9, "{v:?}");
}

#[test]
fn low_quality_coasts_then_holds() {
    let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
    let mut t = 0.0;
    s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
    for k in 0..5 {
        t += 0.05;
        s.on_scan(t, &scan(t, 10, None), robot(t, 0.0));
        let (v, _) = s.filter(t, DOWN, robot(t, 0.0));
        if k < 3 {
            assert_eq!(v, DOWN, "coasts on scan {k}");
        } else {
            assert_eq!(v, TipVelocity::ZERO, "holds on scan {k}");
        }
    }
    // An implausible jump of the median ILM counts as low quality too.
    let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
    s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
    for k in 1..=4 {
        let t = 0.05 * k as f64;
        let mut m = scan(t, 3000, None);
        m.ilm_median_um = Some(1200.0); // 200 um in 50 ms: impossible
        s.on_scan(t, &m, robot(t, 0.0));
    }
    assert_eq!(s.filter(0.2, DOWN, robot(0.2, 0.0)).0, TipVelocity::ZERO);
    t = 0.25;
    s.on_scan(t, &scan(t, 3000, None), robot(t, 0.0));
    assert_eq!(s.filter(t, DOWN, robot(t, 0.0)).0, DOWN);
}

#[test]
fn no_go_depth_holds_against_a_controller_that_pushes_deeper() {
    let p = SupervisorParams {
        accel_max_mm_per_s2: 100.0,
        ..Default::default()
    };
    let mut s = Supervisor::new(p, 0.0).unwrap();
    // Tip 200 um below the ILM of a 400 um retina (relative depth 0.5).
    let (mut z, mut t) = (0.0, 0.0);
    s.on_scan(t, &scan(t, 3000, Some(200.0)), robot(t, z));
    let mut deepest: f64 = 0.0;
    for _ in 0..5000 {
        t += 0.001;
        let (v, _) = s.filter(t, DOWN, robot(t, z));
        z += v.vz_mm_per_s * UM_PER_MM * 0.001;
        // New scans every 0.1 s show the true depth (static retina).
        if ((t * 1000.0).round() as u64).is_multiple_of(100) {
            s.on_scan(t, &scan(t, 3000, Some(200.0 + z)), robot(t, z));
        }
        deepest = deepest.max(200.0 + z);
    }
    assert!(
        deepest / 400.0 <= 0.85,
        "reached relative depth {}",
        deepest / 400.0
    );
    assert!(deepest / 400.0 > 0.5, "it did move down first");
    assert!(s.counts().any(|(r, n)| r == Reason::NoGoDepth && n > 0));
}

/// The tip leaves the image (no tip in the scans) 300 um above the
/// retina while the retina keeps moving and good scans keep coming: the
/// retina's measured motion keeps the depth estimate current, so the
/// robot may keep following it (it froze when the worst case ran from
/// the last scan that showed the tip).
#[test]
fn a_tip_out_of_view_above_a_moving_retina_is_not_frozen() {
    let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
    s.on_scan(0.0, &scan(0.0, 3000, Some(-300.0)), robot(0.0, 0.0));
    let mut t = 0.0;
    let mut blocked = 0;
    for k in 1..=100 {
        t = 0.1 * k as f64;
        // The retina moves +-40 um; the tip is never seen again.
        let mut m = scan(t, 3000, None);
        let ilm = 1000.0 + 40.0 * (std::f64::consts::TAU * t).sin();
        m.ilm_median_um = Some(ilm);
        s.on_scan(t, &m, robot(t, 0.0));
        let (v, _) = s.filter(t + 0.01, DOWN, robot(t + 0.01, 0.0));
        if v.vz_mm_per_s < DOWN.vz_mm_per_s {
            blocked += 1;
        }
    }
    assert_eq!(blocked, 0, "{blocked} of 100 downward commands blocked");
    // Upward commands always pass the no-go rule (0.1 s later, so the
    // acceleration limit does not bind either).
    let up = TipVelocity {
        vx_mm_per_s: 0.0,
        vz_mm_per_s: -0.05,
    };
    let (v, f) = s.filter(t + 0.11, up, robot(t + 0.11, 0.0));
    assert_eq!((v, f), (up, ReasonSet::EMPTY));
}

#[test]
fn limits_and_non_finite() {
    let mut s = Supervisor::new(SupervisorParams::default(), 0.0).unwrap();
    s.on_scan(0.0, &scan(0.0, 3000, None), robot(0.0, 0.0));
    let fast = TipVelocity {
        vx_mm_per_s: 0.0,
        vz_mm_per_s: 5.0,
    };
    let (v, f) = s.filter(0.0, fast, robot(0.0, 0.0));
    assert_eq!(v.vz_mm_per_s, 1.0);
    assert!(f.contains(Reason::SpeedLimit));
    let (v, f) = s.filter(
        0.01,
        TipVelocity {
            vx_mm_per_s: 0.0,
            vz_mm_per_s: -1.0,
        },
        robot(0.01, 0.0),
    );
    assert!((v.vz_mm_per_s - 0.94).abs() < 1e-9, "{v:?}");
    assert!(f.contains(Reason::AccelLimit));
    let (v, f) = s.filter(
        0.02,
        TipVelocity {
            vx_mm_per_s: f64::NAN,
            vz_mm_per_s: 0.0,
        },
        robot(0.02, 0.0),
    );
    assert!(v.is_finite());
    assert!(f.contains(Reason::NonFinite));
}

#[test]
fn bad_parameters_are_named() {
    for (p, name) in [
        (
            SupervisorParams {
                no_go_depth: 1.2,
                ..Default::default()
            },
            "no_go_depth",
        ),
        (
            SupervisorParams {
                stale_s: -1.0,
                ..Default::default()
            },
            "stale_s",
        ),
        (
            SupervisorParams {
                speed_max_mm_per_s: f64::NAN,
                ..Default::default()
            },
            "speed_max",
        ),
    ] {
        let e = Supervisor::new(p, 0.0).unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
    }
}

/// A set of reasons reads as the node publishes it: `ok`, or the rules'
/// names in report order; `without` gives the rules that just fired.
#[test]
fn reason_sets_name_their_rules() {
    assert_eq!(ReasonSet::EMPTY.to_string(), "ok");
    let s: ReasonSet = [Reason::SpeedLimit, Reason::Stale].into_iter().collect();
    assert_eq!(s.to_string(), "stale_data,speed_limit");
    assert!(s.contains(Reason::Stale) && !s.contains(Reason::Retract));
    assert!(s.intersects(ReasonSet::SAFETY));
    let only_speed: ReasonSet = [Reason::SpeedLimit].into_iter().collect();
    assert_eq!(
        s.without(only_speed).iter().collect::<Vec<_>>(),
        [Reason::Stale]
    );
    assert!(!only_speed.intersects(ReasonSet::SAFETY));
}
