//! Open-loop probe of the retina tracker and estimator on a preset's motion
//! (oracle labels, robot still): prediction error against the twin's truth,
//! and the estimator's cost per scan.
//! `cargo run --release -p mocomp-experiment --example estimator_probe -- physio-seated`
//! (`CLASSICAL=1`: the classical segmenter on rendered B-scans instead of
//! oracle labels; `SEED`, and the estimator's PSDs, override the defaults;
//! `DUMP=1` prints each scan's predicted path against the truth;
//! `STAMP=<B-scan duration, s>` stamps each sample at the mean time of the
//! A-scans it used).
use mocomp_control::{
    Controller, EstimatorParams, PredictiveController, PredictiveParams, RetinaEstimator,
};
use mocomp_core::TipPosition;
use mocomp_core::{B5Scan, LabelMap, ScanSource};
use mocomp_perception::{OracleSegmenter, Segmenter, SurfaceAnalyzer, Surfaces};
use mocomp_twin::{Motion, Twin};
use std::time::Instant;

fn main() {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "paper-fig4a".into());
    let q: Option<f64> = std::env::args().nth(2).and_then(|s| s.parse().ok());
    let cfg = if name.ends_with(".toml") {
        let text = std::fs::read_to_string(&name).expect("config file");
        mocomp_experiment::ExperimentConfig::from_toml(&text).expect("config")
    } else {
        mocomp_experiment::presets::preset(&name).expect("preset")
    };
    let g = cfg.twin.geometry;
    let seed: u64 = std::env::var("SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let motion = Motion::new(&cfg.motion, seed, 40.0).unwrap();
    let classical = std::env::var("CLASSICAL").is_ok();
    let mut twin = Twin::new(&cfg.twin, motion, seed, classical).unwrap();
    twin.place_tip_above_ilm(300.0);
    let mut scan = B5Scan::allocate(&g, true);
    let mut labels: Vec<LabelMap> = (0..g.n_bscans)
        .map(|_| LabelMap::zeros(g.a_scans, g.rows))
        .collect();
    let mut seg: Box<dyn Segmenter> = if classical {
        Box::new(mocomp_perception::ClassicalSegmenter::default())
    } else {
        Box::new(OracleSegmenter::new(0.0, 1))
    };
    let mut surf = Surfaces::new(g.n_bscans, g.a_scans);
    // `STAMP=0.02`: samples stamped at the mean time of the A-scans they
    // used (B-scans of 0.02 s), not at the B-scans' mid-times as in the
    // pipeline.
    let bscan_s = std::env::var("STAMP")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .unwrap_or(0.0);
    let mut an = SurfaceAnalyzer::with_tracker(
        &g,
        1,
        mocomp_perception::TrackerParams {
            bscan_s,
            ..Default::default()
        },
    );
    let p = params_from_args(q);
    let mut est = RetinaEstimator::new(p).unwrap();
    // The whole predictive controller (its own estimator + the planner),
    // fed the same scans and ticked every 10 ms with a still robot: its
    // cost per B5-scan, scan update and ticks together.
    let mut ctrl = PredictiveController::new(PredictiveParams {
        estimator: p,
        ..Default::default()
    })
    .unwrap();
    let (mut ctrl_cost, mut next_tick, mut scans) = (0.0, 0.0, 0.0);
    let mut errs = Errors::default();
    let (mut z0, mut t) = (None, 0.0);
    let (mut rej, mut cost) = (0, 0.0);
    // A still robot at the origin.
    let still = |t_s: f64| TipPosition {
        t_s,
        x_um: 0.0,
        z_um: 0.0,
    };
    while t < 40.0 {
        t += 0.001;
        if t >= next_tick {
            next_tick += 0.01;
            let robot = still(t);
            let c = Instant::now();
            std::hint::black_box(ctrl.on_tick(t, Some(robot)));
            ctrl_cost += c.elapsed().as_secs_f64();
        }
        twin.advance_to(t);
        if twin.poll_scan(t, &mut scan).unwrap() {
            seg.segment(&scan, &mut labels).unwrap();
            surf.extract(&labels);
            let m = an.analyze_timed(&surf, scan.seq, scan.t_mid_s(), &scan.t_bscan_s);
            let c = Instant::now();
            let u = est.update(&m.retina);
            cost += c.elapsed().as_secs_f64();
            scans += 1.0;
            let robot = still(t);
            let c = Instant::now();
            // As the streaming pipeline feeds it: each B-scan's sample
            // first, then the whole scan (whose samples are then skipped).
            for (b, tb, z, _) in m.retina.samples() {
                ctrl.observe_bscan(t, b, tb, z);
            }
            std::hint::black_box(ctrl.on_scan(t, &m, Some(robot)));
            ctrl_cost += c.elapsed().as_secs_f64();
            rej += u.rejected;
            let truth = twin.truth().ilm_under_tip_um;
            let zb = *z0.get_or_insert(truth - est.predict(t).unwrap().0);
            let e = est.predict(t).unwrap().0 + zb - truth;
            if std::env::var("TRACE").is_ok() && (scan.seq.is_multiple_of(10) || t < 3.0) {
                println!(
                    "{t:.2} truth {truth:.1} est {:.1} model {}",
                    est.predict(t).unwrap().0 + zb,
                    est.model_in_use()
                );
            }
            if std::env::var("DUMP").is_ok() {
                dump(t, &est, &twin);
            }
            if t > 5.0 {
                errs.add(t, e, &est, &twin);
            }
        }
    }
    errs.print(&name, &est, rej, cost, scans, ctrl_cost);
}

/// The estimator's parameters: the defaults, with the command line's and
/// the environment's overrides.
fn params_from_args(q: Option<f64>) -> EstimatorParams {
    let mut p = EstimatorParams::default();
    if let Some(q) = q {
        p.jerk_psd = [q; mocomp_control::KINEMATIC_MODELS];
    }
    if let Some(h) = std::env::args().nth(3).and_then(|s| s.parse().ok()) {
        p.series_harmonic_psd = h;
    }
    if let Some(o) = std::env::args().nth(4).and_then(|s| s.parse().ok()) {
        p.series_offset_psd = o;
    }
    if let Ok(v) = std::env::var("SERIES_PERIODS") {
        for (i, x) in v.split(',').enumerate().take(mocomp_control::SERIES_MODELS) {
            p.series_period_s[i] = x.parse().expect("SERIES_PERIODS: numbers");
        }
    }
    if let Some(f) = std::env::var("SCORE_FORGETTING")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        p.score_forgetting = f;
    }
    if let Some(h) = std::env::var("SCORE_HORIZON")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        p.score_horizon_s = h;
    }
    for (var, field) in [
        ("MEAS_SD", &mut p.meas_sd_um),
        ("PULSE_RATE", &mut p.pulse_rate_psd),
        ("SERIES_OFFSET", &mut p.series_offset_psd),
        ("PULSE_PHASE", &mut p.pulse_phase_psd),
        ("PULSE_AMPLITUDE", &mut p.pulse_amplitude_psd),
        ("PULSE_SHAPE", &mut p.pulse_shape_psd_per_s),
    ] {
        if let Some(v) = std::env::var(var).ok().and_then(|s| s.parse().ok()) {
            *field = v;
        }
    }
    p
}

/// Prints the predicted and true change over the next 0.05..0.3 s.
fn dump(t: f64, est: &RetinaEstimator, twin: &Twin) {
    // Predicted and true change over the next 0.05..0.3 s.
    let now_est = est.predict(t).unwrap().0;
    let now_truth = twin.motion().z_um(t);
    let path: Vec<(f64, f64)> = (1..=6)
        .map(|i| {
            let h = 0.05 * i as f64;
            (
                est.predict(t + h).unwrap().0 - now_est,
                twin.motion().z_um(t + h) - now_truth,
            )
        })
        .collect();
    let shown: Vec<String> = path.iter().map(|(p, q)| format!("{p:.1}/{q:.1}")).collect();
    println!(
        "dump {t:.3} truth {now_truth:.1} model {} err+0.1 {:.1} err+0.2 {:.1} path {}",
        est.model_in_use(),
        path[1].0 - path[1].1,
        path[3].0 - path[3].1,
        shown.join(" ")
    );
}

/// Position prediction error at these horizons after each scan, and the
/// error of holding the current estimate instead (no prediction).
const HORIZONS: [f64; 4] = [0.05, 0.1, 0.15, 0.2];

/// The probe's error figures, from 5 s on.
struct Errors {
    p2: [f64; 4],
    pw: [f64; 4],
    h2: [f64; 4],
    v2: f64,
    vworst: f64,
    worst: f64,
    s2: f64,
    n: f64,
    models: [usize; mocomp_control::MODELS],
}

impl Default for Errors {
    fn default() -> Self {
        Errors {
            p2: [0.0; 4],
            pw: [0.0; 4],
            h2: [0.0; 4],
            v2: 0.0,
            vworst: 0.0,
            worst: 0.0,
            s2: 0.0,
            n: 0.0,
            models: [0; mocomp_control::MODELS],
        }
    }
}

impl Errors {
    /// One scan at `t` whose estimate-now error is `e`.
    fn add(&mut self, t: f64, e: f64, est: &RetinaEstimator, twin: &Twin) {
        let now_est = est.predict(t).unwrap().0;
        let now_truth = twin.motion().z_um(t);
        for (k, h) in HORIZONS.iter().enumerate() {
            let dp = est.predict(t + h).unwrap().0 - now_est;
            let dt = twin.motion().z_um(t + h) - now_truth;
            self.p2[k] += (dp - dt).powi(2);
            self.pw[k] = self.pw[k].max((dp - dt).abs());
            self.h2[k] += dt * dt;
        }
        let vt = twin.motion().v_um_per_s(t + 0.05);
        let ve = est.predict(t + 0.05).unwrap().1 - vt;
        self.v2 += ve * ve;
        self.vworst = self.vworst.max(ve.abs());
        self.worst = self.worst.max(e.abs());
        self.s2 += e * e;
        self.n += 1.0;
        self.models[est.model_in_use()] += 1;
    }

    fn print(
        &self,
        name: &str,
        est: &RetinaEstimator,
        rej: u32,
        cost: f64,
        scans: f64,
        ctrl_cost: f64,
    ) {
        let n = self.n;
        println!(
            "scores: {:?}",
            est.scores().map(|x| (x * 10.0).round() / 10.0)
        );
        for (k, h) in HORIZONS.iter().enumerate() {
            println!(
                "change over +{h:.2} s: predicted with RMS error {:.2} um (worst {:.1}); holding instead: {:.2} um",
                (self.p2[k] / n).sqrt(),
                self.pw[k],
                (self.h2[k] / n).sqrt()
            );
        }
        println!(
            "velocity at +0.05 s: RMS error {:.1} um/s, worst {:.1} um/s",
            (self.v2 / n).sqrt(),
            self.vworst
        );
        println!(
            "{name}: estimate-now error RMS {:.2} um, worst {:.2} um; rejected samples {rej}; model use {:?}; estimator {:.3} ms/scan",
            (self.s2 / n).sqrt(),
            self.worst,
            self.models,
            1e3 * cost / scans
        );
        println!(
            "predictive controller (estimator + planner, scan update + 10 ms ticks): {:.3} ms per B5-scan",
            1e3 * ctrl_cost / scans
        );
    }
}
