//! Golden outputs: short runs of each controller on each kind of task
//! (hold, injection, fault campaign) must keep the exact bytes of their
//! `metrics.json` and `timeseries.csv`. The hashes were taken with the
//! `mocomp` binary (`mocomp run ... --out DIR`, FNV-1a 64 of each file);
//! any change of behaviour, however small, shows here. A deliberate
//! change of behaviour updates them, and says so in its commit.

use mocomp_experiment::{output, presets, run, ControllerConfig, ExperimentConfig};

/// FNV-1a, 64 bit: small, stable, dependency-free.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// `name` (a preset, or a variant of one), as `mocomp run` loads it.
fn config(
    name: &str,
    predictive: Option<bool>,
    seed: u64,
    duration_s: Option<f64>,
) -> ExperimentConfig {
    let mut cfg = match name {
        "faults-2" => ExperimentConfig::from_toml(
            "name = \"golden-faults\"\nextends = \"faults-campaign\"\n[task]\ntrials = 2\n",
        )
        .unwrap(),
        "injection-2" => ExperimentConfig::from_toml(
            "name = \"golden-injection\"\nextends = \"paper-injection\"\n[task]\ntrials = 2\n",
        )
        .unwrap(),
        p => presets::preset(p).unwrap(),
    };
    cfg.seed = seed;
    if let Some(d) = duration_s {
        cfg.duration_s = d;
    }
    match predictive {
        Some(true) if !matches!(cfg.controller, ControllerConfig::Predictive(_)) => {
            cfg.controller = ControllerConfig::Predictive(Box::default());
        }
        Some(false) if !matches!(cfg.controller, ControllerConfig::Paper { .. }) => {
            cfg.controller = ControllerConfig::default();
        }
        _ => {}
    }
    cfg
}

fn check(cfg: &ExperimentConfig, metrics: u64, timeseries: u64) {
    let res = run(cfg, &mut |_| {}).unwrap();
    let m = output::metrics_json(&res);
    let ts = output::timeseries_csv(&res);
    assert_eq!(
        (fnv1a(m.as_bytes()), fnv1a(ts.as_bytes())),
        (metrics, timeseries),
        "{} seed {} ({}): metrics.json or timeseries.csv changed\n{m}",
        cfg.name,
        cfg.seed,
        cfg.controller.kind_name()
    );
}

#[test]
fn the_paper_controller_holds_as_before() {
    let cfg = config("paper-fig4a", Some(false), 1, Some(6.0));
    check(&cfg, 0x3453_0577_5ee5_315c, 0xbe18_59ba_b56c_95c4);
}

#[test]
fn the_predictive_controller_holds_as_before() {
    let cfg = config("paper-fig4a", Some(true), 1, Some(6.0));
    check(&cfg, 0x9d91_72b5_1927_e3c0, 0x33cc_92a0_56ec_1fbe);
    let cfg = config("physio-seated", Some(true), 2, Some(6.0));
    check(&cfg, 0xc0f8_89ac_228f_1647, 0xb862_b59d_f619_6912);
}

#[test]
fn injections_with_faults_run_as_before() {
    let cfg = config("faults-2", None, 1, None);
    check(&cfg, 0x0273_8887_4fc6_1234, 0x3d6e_855c_bdd5_eb2f);
    let cfg = config("injection-2", Some(false), 3, None);
    check(&cfg, 0x97cd_1c6f_4e16_6247, 0xb531_a297_7e18_a566);
}
