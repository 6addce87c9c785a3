//! The predictive controller on a robot slower than it was configured for
//! (the calibrated profile's latency, time constant and acceleration
//! limit): identifying the robot online and planning with it must beat
//! planning with the configured robot, and the floor bounds both.

use mocomp_experiment::floor::{floor, RobotLimits};
use mocomp_experiment::{run, ExperimentConfig, Phase};

fn seated_on_a_slow_robot(identify: bool) -> ExperimentConfig {
    let toml = format!(
        "extends = [\"physio-seated\", \"paper-calibrated\"]\nduration_s = 20.0\n\
         [controller]\nkind = \"predictive\"\nidentify_robot = {identify}\n"
    );
    ExperimentConfig::from_toml(&toml).unwrap()
}

#[test]
fn identifying_a_slow_robot_beats_planning_with_the_configured_one() {
    let off = run(&seated_on_a_slow_robot(false), &mut |_| {}).unwrap();
    let on = run(&seated_on_a_slow_robot(true), &mut |_| {}).unwrap();
    let (m_off, m_on) = (&off.metrics, &on.metrics);
    // Measured: RMS 70.1 um without identification, 13.5 with it
    // (max 169.6 and 46.7; seed 1, 20 s).
    assert!(
        m_on.rms_error_um < 0.5 * m_off.rms_error_um,
        "RMS with identification {} against {} without",
        m_on.rms_error_um,
        m_off.rms_error_um
    );
    let cfg = seated_on_a_slow_robot(true);
    let goal: Vec<f64> = on
        .samples
        .iter()
        .filter(|s| s.phase == Phase::Hold)
        .map(|s| s.retina_z_um)
        .collect();
    let f = floor(
        &goal,
        cfg.output.sample_period_s,
        RobotLimits {
            speed_max_um_per_s: cfg.twin.robot.speed_max_mm_per_s * 1000.0,
            accel_max_um_per_s2: cfg.twin.robot.accel_max_mm_per_s2 * 1000.0,
        },
    )
    .unwrap();
    assert!(
        f.max_error_um <= m_on.max_abs_error_um && f.max_error_um < f.still_max_error_um,
        "floor {f:?}, achieved {}",
        m_on.max_abs_error_um
    );
}

/// A wrongly segmented scan that the model in use rejects must not steer
/// the bank because the widest, worst-scored model would accept it
/// (`gate_credible_ratio`). A sampled consistent twin (the first set of
/// docs/calibration/region-sets.txt), fig4a seed 1: under the any-model
/// rule a leak at 44.4 s drove the tip 52 um off; measured with the
/// credible-model rule: 14.0 um.
#[test]
fn a_wrong_scan_does_not_leak_through_the_widest_model() {
    let cfg = |ratio: f64| {
        ExperimentConfig::from_toml(&format!(
            "extends = \"paper-fig4a\"\nduration_s = 47.0\n\
             [controller]\nkind = \"predictive\"\n\
             [controller.estimator]\ngate_credible_ratio = {ratio}\n\
             [twin.robot]\nlatency_s = 0.08487\ntau_s = 0.05352\n\
             accel_max_mm_per_s2 = 2.638\nlow_speed_deficit_um_per_s = 2.1\n\
             deficit_asymmetry_um_per_s = 4.477\n\
             [twin.timing]\nprocessing_s = 0.02006\n\
             [faults]\nwrong_scan_rate = 0.01091\nsegmentation_jitter_rows = 0.1409\n\
             lost_command_rate = 0.08323\n"
        ))
        .unwrap()
    };
    let any = run(&cfg(0.0), &mut |_| {})
        .unwrap()
        .metrics
        .max_abs_error_um;
    let credible = run(&cfg(30.0), &mut |_| {})
        .unwrap()
        .metrics
        .max_abs_error_um;
    assert!(
        credible < 0.5 * any,
        "max {credible} um with credible models only, {any} with any model"
    );
}
