//! End-to-end: the supervisor's no-go depth holds in the closed loop against
//! an insertion that asks to go deeper than the limit.

use mocomp_experiment::{presets, run, ControllerConfig, SegmenterConfig, TaskConfig};

#[test]
fn no_go_depth_holds_in_the_loop() {
    let mut cfg = presets::preset("paper-injection").unwrap();
    cfg.controller = ControllerConfig::Predictive(Default::default());
    cfg.segmenter = SegmenterConfig::Oracle { error_rate: 0.0 };
    if let TaskConfig::Injection {
        trials,
        target_depth,
        tolerance,
        insertion_timeout_s,
        ..
    } = &mut cfg.task
    {
        *trials = 2;
        // The insertion aims below the no-go depth (0.85 by default).
        *target_depth = 0.97;
        *tolerance = 0.01;
        *insertion_timeout_s = 12.0;
    }
    let limit = cfg.supervisor.rules.no_go_depth;
    let res = run(&cfg, &mut |_| {}).unwrap();
    let deepest = res
        .samples
        .iter()
        .map(|s| s.relative_depth)
        .filter(|d| d.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    eprintln!("deepest relative depth {deepest:.3} (no-go {limit})");
    assert!(deepest > 0.5, "the needle did go in ({deepest})");
    // Small excursions come from the tissue and the retina moving under a
    // tip held still; the tip itself is never driven past the limit.
    assert!(
        deepest <= limit + 0.03,
        "deepest relative depth {deepest} vs limit {limit}"
    );
    assert_eq!(res.metrics.rpe_violations, Some(0));
    let nogo = res.metrics.supervisor_by_reason.as_ref().unwrap()["no_go_depth"];
    assert!(nogo > 0, "the no-go rule fired");
}
