//! The command loop's task rules, driven by hand-made scans: engagement
//! at turning points (and not across acquisition gaps), the longest wait
//! and its grace, and a bad scan during a supervised insertion.

use mocomp_control::{Controller, PaperController, PaperParams};
use mocomp_core::{TipPosition, TipVelocity};
use mocomp_experiment::runner::{make_insertion, trial_controller};
use mocomp_experiment::{presets, ControllerConfig};
use mocomp_loop::engage::{EngageRule, GRACE_S, MAX_WAIT_S};
use mocomp_loop::{CommandLoop, Fired, Phase};
use mocomp_perception::ScanMeasurement;

fn scan(t_mid_s: f64, ilm_um: f64) -> ScanMeasurement {
    ScanMeasurement {
        ilm_median_um: Some(ilm_um),
        ilm_points: 1000,
        ilm_coverage: 0.8,
        rpe_coverage: 0.8,
        ..ScanMeasurement::empty(0, t_mid_s)
    }
}

fn hold_loop() -> CommandLoop {
    let cfg = presets::preset("paper-fig4a").unwrap();
    let c = PaperController::new(PaperParams {
        speed_um_per_s: 80.0,
        threshold_um: 1.0,
    })
    .unwrap();
    CommandLoop::new(&cfg.loop_config(), Box::new(c), None).unwrap()
}

/// The median ILM turns (deeper, then shallower) between two regular
/// scans: compensation engages. The same turn seen across a 0.3 s
/// acquisition gap is long past: it does not, and the next regular
/// turn does.
#[test]
fn engages_at_a_turning_point_but_not_one_seen_across_a_gap() {
    let mut none = |_: Fired| {};
    let mut lp = hold_loop();
    for (t, z) in [(1.2, 800.0), (1.31, 803.3), (1.42, 800.0)] {
        lp.on_scan(t, &scan(t - 0.06, z), None, &mut none).unwrap();
    }
    assert!(lp.engage_due(1.43), "a regular turning point");

    let mut lp = hold_loop();
    for (t, z) in [(1.2, 800.0), (1.31, 803.3), (1.61, 800.0)] {
        lp.on_scan(t, &scan(t - 0.06, z), None, &mut none).unwrap();
    }
    assert!(!lp.engage_due(1.62), "a turning point across a gap");
    for (t, z) in [(1.72, 796.7), (1.83, 800.0)] {
        lp.on_scan(t, &scan(t - 0.06, z), None, &mut none).unwrap();
    }
    assert!(lp.engage_due(1.84), "the next regular turning point");
}

/// A controller that finds the motion slow only from `slow_from_s` on
/// (and then, as every controller, only at a turning point).
struct SlowFrom {
    slow_from_s: f64,
}
impl Controller for SlowFrom {
    fn name(&self) -> &'static str {
        "slow-from"
    }
    fn on_scan(&mut self, _: f64, _: &ScanMeasurement, _: Option<TipPosition>) -> TipVelocity {
        TipVelocity::ZERO
    }
    fn reset(&mut self) {}
    fn ready(&self, now_s: f64, turning_point: bool) -> bool {
        turning_point && now_s >= self.slow_from_s
    }
}

/// The retina never turns (a steady descent): compensation does not
/// engage at the end of the longest wait for a turning point whatever
/// the retina does. From then on every scan counts as a turning point,
/// so a controller that judges the motion slow engages at the first
/// such scan; one that never does engages at the end of the grace.
#[test]
fn past_the_longest_wait_the_controller_picks_a_slow_moment() {
    let mut none = |_: Fired| {};
    let cfg = presets::preset("paper-fig4a").unwrap();
    let warmup_s = EngageRule::new(&cfg.task, cfg.twin.timing.frame_period_s).warmup_s();
    let overdue_s = warmup_s + MAX_WAIT_S;
    for (slow_from_s, engaged_s) in [
        (0.0, overdue_s),
        (overdue_s + 1.0, overdue_s + 1.0),
        (f64::INFINITY, overdue_s + GRACE_S),
    ] {
        let c = SlowFrom { slow_from_s };
        let mut lp = CommandLoop::new(&cfg.loop_config(), Box::new(c), None).unwrap();
        assert_eq!(lp.max_warmup_s(), overdue_s + GRACE_S);
        let mut at = None;
        for k in 1..200 {
            let t = 0.1 * k as f64;
            lp.on_scan(t, &scan(t - 0.05, 800.0 + t), None, &mut none)
                .unwrap();
            // The loop asks at every command tick; scans come every 0.1 s.
            if lp.engage_due(t + 0.005) {
                at = Some(t);
                break;
            }
        }
        let at = at.expect("engages");
        // At the first scan from then on (scans every 0.1 s).
        assert!(
            at >= engaged_s - 0.006 && at < engaged_s + 0.1,
            "slow from {slow_from_s}: engaged at {at:.2} s, expected {engaged_s:.2}"
        );
    }
}

/// A wrongly segmented scan (the median ILM 180 um off in 0.1 s) that
/// reads the tip at the target depth does not end a supervised
/// insertion; the next good scan at that depth does. Unsupervised (the
/// paper's loop, as published) the wrong scan ends it.
#[test]
fn a_bad_scan_does_not_end_a_supervised_insertion() {
    let mut none = |_: Fired| {};
    let at = |t: f64, ilm_um: f64, depth: f64| ScanMeasurement {
        relative_depth: Some(depth),
        ..scan(t, ilm_um)
    };
    for predictive in [true, false] {
        let mut cfg = presets::preset("paper-injection").unwrap();
        if predictive {
            cfg.controller = ControllerConfig::Predictive(Box::default());
        }
        let c = trial_controller(&cfg, 1).unwrap();
        let ins = make_insertion(&cfg, (0.0, 1.0)).unwrap();
        let mut lp = CommandLoop::new(&cfg.loop_config(), c, ins).unwrap();
        assert_eq!(lp.supervisor().is_some(), predictive);
        for (k, d) in [-0.3, -0.2, -0.1].into_iter().enumerate() {
            let t = 0.1 * (k + 1) as f64;
            lp.on_scan(t, &at(t - 0.05, 800.0, d), None, &mut none)
                .unwrap();
        }
        assert_eq!(lp.phase(), Phase::Insert);
        let step = lp
            .on_scan(0.4, &at(0.35, 620.0, 0.4), None, &mut none)
            .unwrap();
        if predictive {
            assert!(!step.inserted);
            assert_eq!(lp.phase(), Phase::Insert, "a bad scan ended the insertion");
            let step = lp
                .on_scan(0.5, &at(0.45, 801.0, 0.4), None, &mut none)
                .unwrap();
            assert!(step.inserted);
        } else {
            assert!(step.inserted, "unsupervised, every scan counts");
        }
        assert_eq!(lp.phase(), Phase::Inject);
    }
}
