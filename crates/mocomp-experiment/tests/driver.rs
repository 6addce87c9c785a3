//! The twin runner is an adapter of the loop's `Driver`: a driver fed by
//! hand with the runner's scripted inputs (each recorded B5-scan, measured
//! by a fresh perception — B-scan by B-scan where the run streamed — each
//! measurement handed over when the runner delivered it, the recorded
//! robot readings) makes the same loop calls and sends the same commands,
//! bit for bit.

use mocomp_core::{B5Scan, TipPosition, TipVelocity};
use mocomp_experiment::runner::trial_controller;
use mocomp_experiment::{
    presets, run_observed, BuiltinSegmenters, ControllerConfig, ExperimentConfig, LoopEvent,
    LoopObserver, SegmenterFactory,
};
use mocomp_loop::{
    BscanArrival, CommandLoop, Driver, LoopError, MeasuredScan, Perception, Plant, RetinaSample,
    ScanArrival,
};
use mocomp_perception::ScanMeasurement;
use std::collections::{BTreeMap, VecDeque};

/// What the runner's loop saw and said.
#[derive(Default)]
struct Tape {
    scans: Vec<B5Scan>,
    events: Vec<LoopEvent>,
}

impl LoopObserver for Tape {
    fn scan(&mut self, _: usize, scan: &B5Scan) -> Result<(), LoopError> {
        self.scans.push(scan.clone());
        Ok(())
    }
    fn event(&mut self, e: &LoopEvent) -> Result<(), LoopError> {
        self.events.push(e.clone());
        Ok(())
    }
}

/// The robot readings in the order the runner's loop asked for them, and
/// the commands the scripted driver sends.
struct ScriptedPlant {
    readings: VecDeque<Option<TipPosition>>,
    sent: Vec<(f64, TipVelocity)>,
}

impl Plant for ScriptedPlant {
    fn robot(&mut self, _t_s: f64) -> Option<TipPosition> {
        self.readings
            .pop_front()
            .expect("asked for more readings than the runner")
    }
    fn send(&mut self, t_s: f64, v: TipVelocity) -> Result<(), LoopError> {
        self.sent.push((t_s, v));
        Ok(())
    }
}

/// An arrival of the runner's tape, with the step it was delivered at.
enum Arrival {
    Bscan(BscanArrival),
    Scan(Box<ScanArrival>),
}

fn drive_like_the_runner(cfg: &ExperimentConfig) {
    let mut tape = Tape::default();
    run_observed(cfg, &BuiltinSegmenters, &mut tape, &mut |_| {}).unwrap();
    let recorded: Vec<(f64, TipVelocity)> = tape
        .events
        .iter()
        .filter_map(|e| e.command().map(|v| (e.t_s(), v)))
        .collect();
    assert!(recorded.len() > 50, "{} commands", recorded.len());
    let readings: VecDeque<Option<TipPosition>> = tape
        .events
        .iter()
        .filter_map(|e| match e {
            LoopEvent::Engage { robot, .. }
            | LoopEvent::Scan { robot, .. }
            | LoopEvent::Tick { robot, .. } => Some(*robot),
            _ => None,
        })
        .collect();

    // The scripted inputs: each recorded scan measured afresh, its
    // B-scans' samples and its measurement due when the runner delivered
    // them (in the runner's order within a step).
    let g = cfg.twin.geometry;
    let seg = BuiltinSegmenters.make(&cfg.segmenter, cfg.seed).unwrap();
    let mut perception = Perception::new(seg, &g, cfg.seed);
    let streamed = tape
        .events
        .iter()
        .any(|e| matches!(e, LoopEvent::Bscan { .. }));
    // Each recorded scan measured in acquisition order, as the runner's
    // pipeline did: its B-scans' samples by slot, then the whole.
    let mut measured: BTreeMap<u64, (Vec<Option<RetinaSample>>, ScanMeasurement, &B5Scan)> =
        BTreeMap::new();
    for scan in &tape.scans {
        let (samples, m) = if streamed {
            let samples: Vec<Option<RetinaSample>> = (0..g.n_bscans)
                .map(|b| perception.measure_bscan(scan, b, None).unwrap())
                .collect();
            (samples, perception.finish(scan).unwrap())
        } else {
            let m = perception.measure(scan, &mut |_| false).unwrap();
            (Vec::new(), m.measurement)
        };
        measured.insert(scan.seq, (samples, m, scan));
    }
    // The run may end while a scan streams in: its B-scans were never
    // recorded whole, so the comparison ends before the first of them.
    let cutoff_s = tape
        .events
        .iter()
        .find_map(|e| match e {
            LoopEvent::Bscan { t_s, seq, .. } if !measured.contains_key(seq) => Some(*t_s),
            _ => None,
        })
        .unwrap_or(f64::INFINITY);
    tape.events.retain(|e| e.t_s() < cutoff_s);
    let recorded: Vec<(f64, TipVelocity)> =
        recorded.into_iter().filter(|c| c.0 < cutoff_s).collect();
    let mut arrivals: Vec<(f64, Arrival)> = Vec::new();
    for e in &tape.events {
        match e {
            LoopEvent::Bscan { t_s, seq, b, .. } => {
                let sample = measured[seq].0[*b].expect("a sample");
                arrivals.push((
                    *t_s,
                    Arrival::Bscan(BscanArrival {
                        at_s: *t_s,
                        seq: *seq,
                        b: *b,
                        sample,
                    }),
                ));
            }
            LoopEvent::Scan { t_s, seq, .. } => {
                let (_, m, scan) = &measured[seq];
                arrivals.push((
                    *t_s,
                    Arrival::Scan(Box::new(ScanArrival {
                        at_s: *t_s,
                        measured: MeasuredScan {
                            measurement: *m,
                            tampered: false,
                        },
                        t_start_s: scan.t_start_s,
                        t_end_s: scan.t_end_s,
                        received_s: *t_s,
                    })),
                ));
            }
            _ => {}
        }
    }
    // Within one step, arrivals keep the runner's order.
    let n = arrivals.len();
    for i in 0..n {
        let same_step_after = arrivals[i + 1..]
            .iter()
            .take_while(|a| a.0 == arrivals[i].0)
            .count();
        let at = arrivals[i].0 - 1e-9 * (same_step_after + 1) as f64;
        match &mut arrivals[i].1 {
            Arrival::Bscan(a) => a.at_s = at,
            Arrival::Scan(a) => a.at_s = at,
        }
    }

    let controller = trial_controller(cfg, cfg.seed).unwrap();
    let lp = CommandLoop::new(&cfg.loop_config(), controller, None).unwrap();
    let mut driver = Driver::new(0, lp);
    let mut plant = ScriptedPlant {
        readings,
        sent: Vec::new(),
    };
    let mut seen = Tape::default();
    let dt = mocomp_twin::DT_S;
    let last_t = tape.events.last().map_or(0.0, |e| e.t_s());
    let mut next = arrivals.into_iter().peekable();
    let mut k = 0usize;
    loop {
        let t = k as f64 * dt;
        if t > last_t + 1e-9 {
            break;
        }
        while let Some((_, a)) = next.next_if(|(t_s, _)| *t_s <= t + 1e-12) {
            match a {
                Arrival::Bscan(a) => driver.push_bscan(a),
                Arrival::Scan(a) => driver.push_scan(*a),
            }
        }
        driver.step(t, &mut plant, &mut seen).unwrap();
        driver.end_step(t, &mut seen).unwrap();
        k += 1;
    }
    assert_eq!(plant.sent.len(), recorded.len(), "number of commands");
    for (i, (a, b)) in plant.sent.iter().zip(&recorded).enumerate() {
        assert!(
            a.0 == b.0 && a.1 == b.1,
            "command {i}: driver {a:?}, runner {b:?}"
        );
    }
    // The same calls, in the same order (Debug text: unused slots are NaN).
    assert_eq!(
        format!("{:?}", seen.events),
        format!("{:?}", tape.events),
        "loop events"
    );
}

fn short(preset: &str, predictive: bool) -> ExperimentConfig {
    let mut cfg = presets::preset(preset).unwrap();
    cfg.duration_s = 6.0;
    if predictive {
        cfg.controller = ControllerConfig::Predictive(Box::default());
    }
    cfg
}

#[test]
fn the_paper_controller_runs_the_same_through_a_scripted_driver() {
    drive_like_the_runner(&short("paper-fig4a", false));
}

#[test]
fn the_predictive_controller_streams_the_same_through_a_scripted_driver() {
    drive_like_the_runner(&short("physio-seated", true));
}
