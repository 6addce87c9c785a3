//! Closed-loop probe: runs a preset with the predictive controller and
//! prints, every 10 ms, the truth next to what the controller predicted
//! (its prediction for now + its horizon, 0.05 s), for offline analysis.
//! `cargo run --release -p mocomp-experiment --example loop_probe -- physio-supine 16 > probe.txt`
use mocomp_experiment::{
    presets, run_observed, BuiltinSegmenters, LoopEvent, LoopObserver, Sample,
};

/// Prints every event of interest; `est` sees the same scans as the
/// controller's own estimator (same inputs, deterministic: same state).
struct Print {
    est: mocomp_control::RetinaEstimator,
}
impl LoopObserver for Print {
    fn event(&mut self, e: &LoopEvent) -> Result<(), mocomp_loop::LoopError> {
        if let LoopEvent::Scan {
            t_s, measurement, ..
        } = e
        {
            let u = self.est.update(&measurement.retina);
            let samples: Vec<String> = measurement
                .retina
                .samples()
                .map(|(b, t, z, c)| format!("{b}:{t:.3}:{z:.2}:{c}"))
                .collect();
            println!(
                "scan {t_s:.3} model {} acc {} rej {} {}",
                self.est.model_in_use(),
                u.accepted,
                u.rejected,
                samples.join(" ")
            );
        }
        if let LoopEvent::Bscan {
            t_s,
            b,
            sample_t_s,
            dz_um,
            ..
        } = e
        {
            self.est.fuse_early(*b, *sample_t_s, *dz_um);
            println!("bscan {t_s:.3} {b}:{sample_t_s:.3}:{dz_um:.2}");
        }
        match e {
            LoopEvent::Tick {
                t_s,
                predicted_um: Some(p),
                command: Some(c),
                ..
            }
            | LoopEvent::Scan {
                t_s,
                predicted_um: Some(p),
                command: c,
                ..
            } => println!("tick {t_s:.3} {p:.3} {:.4}", c.vz_mm_per_s),
            LoopEvent::Engage { t_s, .. } => println!("engage {t_s:.3}"),
            _ => {}
        }
        Ok(())
    }
    fn sample(&mut self, s: &Sample) -> Result<(), mocomp_loop::LoopError> {
        println!(
            "sample {:.3} {:.3} {:.3} {:.3}",
            s.t_s, s.retina_z_um, s.needle_tip_z_um, s.distance_error_um
        );
        Ok(())
    }
}

fn main() {
    let mut a = std::env::args().skip(1);
    let name = a.next().unwrap_or_else(|| "physio-supine".into());
    let seed: u64 = a.next().and_then(|s| s.parse().ok()).unwrap_or(1);
    // A preset, or a TOML config (its controller is replaced below).
    let mut cfg = if name.ends_with(".toml") {
        let text = std::fs::read_to_string(&name).expect("config file");
        mocomp_experiment::ExperimentConfig::from_toml(&text).expect("config")
    } else {
        presets::preset(&name).expect("preset")
    };
    cfg.seed = seed;
    let mut p = mocomp_control::PredictiveParams::default();
    if let Some(v) = std::env::var("QUIET").ok().and_then(|s| s.parse().ok()) {
        p.engage_quiet_s = v;
    }
    // The planner's scenario tree (`SCALE`, `RATE`: plan_scenario_scale,
    // plan_scenario_rate).
    if let Some(v) = std::env::var("SCALE").ok().and_then(|s| s.parse().ok()) {
        p.plan_scenario_scale = v;
    }
    if let Some(v) = std::env::var("RATE").ok().and_then(|s| s.parse().ok()) {
        p.plan_scenario_rate = v;
    }
    // `STREAM=0`: whole B5-scans only (B-scans stream by default).
    if std::env::var("STREAM").is_ok_and(|v| v == "0") {
        cfg.pipeline.stream_bscans = false;
    }
    cfg.controller = mocomp_experiment::ControllerConfig::Predictive(Box::new(p));
    let est = mocomp_control::RetinaEstimator::new(p.estimator).expect("estimator");
    run_observed(&cfg, &BuiltinSegmenters, &mut Print { est }, &mut |_| {}).expect("run");
}
