//! The streaming pipeline (`pipeline.stream_bscans`): B-scans measured one
//! at a time as the twin acquires them give the same B5-scan measurements
//! as whole scans; the paper's controller runs exactly as before; the
//! predictive one gets each B-scan's sample before its B5-scan.

use mocomp_core::{B5Scan, ScanSource};
use mocomp_experiment::{
    presets, run, run_observed, BuiltinSegmenters, ControllerConfig, LoopEvent, LoopObserver,
    Perception,
};
use mocomp_perception::{ClassicalSegmenter, OracleSegmenter, Segmenter};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec, DT_S};

/// Runs the twin for `frames` B5-scans; `make` builds two identical
/// segmenters. One perception measures each B-scan as the twin hands it
/// out, the other each whole scan: the measurements must be equal.
fn streamed_equals_whole(make: &dyn Fn() -> Box<dyn Segmenter>, pixels: bool, frames: u64) {
    let spec = TwinSpec::default();
    let spec_m = MotionSpec::Sinusoid {
        amplitude_um: 100.0,
        period_s: 5.0,
        phase_rad: 0.0,
        random_phase: false,
    };
    let motion = Motion::new(&spec_m, 5, 20.0).unwrap();
    let mut twin = Twin::new(&spec, motion, 5, pixels).unwrap();
    twin.place_tip_above_ilm(250.0);
    let g = *twin.geometry();
    let mut streamed = Perception::new(make(), &g, 5);
    let mut whole = Perception::new(make(), &g, 5);
    assert!(streamed.streams());
    let mut scan = B5Scan::allocate(&g, true);
    let (mut done, mut samples, mut handed) = (0u64, 0usize, 0usize);
    while done < frames {
        let now = twin.now_s() + DT_S;
        twin.advance_to(now);
        while let Some((b, f)) = twin.poll_bscan() {
            // Handed out once acquired, in order.
            assert_eq!(b, handed);
            assert!(f.t_bscan_s[b] + 0.5 * spec.timing.bscan_s <= now + 1e-9);
            if let Some(mocomp_loop::RetinaSample { dz_um: dz, .. }) =
                streamed.measure_bscan(f, b, None).unwrap()
            {
                assert!(dz.is_finite());
                samples += 1;
            }
            handed += 1;
        }
        if twin.poll_scan(now, &mut scan).unwrap() {
            // The last B-scan ends with the frame: measured from the scan.
            for b in handed..g.n_bscans {
                streamed.measure_bscan(&scan, b, None).unwrap();
            }
            handed = 0;
            let a = streamed.finish(&scan).unwrap();
            let b = whole.measure(&scan, &mut |_| false).unwrap().measurement;
            // Debug text: the observation's unused slots are NaN.
            assert_eq!(format!("{a:?}"), format!("{b:?}"), "scan {}", scan.seq);
            done += 1;
        }
    }
    assert!(
        samples as u64 >= 3 * frames,
        "{samples} samples handed out early"
    );
}

#[test]
fn streamed_bscans_give_the_whole_scans_measurements() {
    // Classical: each map depends on its own B-scan only.
    streamed_equals_whole(&|| Box::new(ClassicalSegmenter::default()), true, 14);
    // Oracle with wrong scans: the per-scan draw is made at B-scan 0.
    streamed_equals_whole(&|| Box::new(OracleSegmenter::new(0.3, 9)), false, 40);
}

#[test]
fn out_of_order_bscans_are_an_error() {
    let g = TwinSpec::default().geometry;
    let mut p = Perception::new(Box::new(ClassicalSegmenter::default()), &g, 1);
    let scan = B5Scan::allocate(&g, false);
    let e = p.measure_bscan(&scan, 2, None).unwrap_err().to_string();
    assert!(e.contains("out of order"), "{e}");
    let e = p.finish(&scan).unwrap_err().to_string();
    assert!(e.contains("before all its B-scans"), "{e}");
}

#[test]
fn the_paper_controller_runs_as_before_with_streaming_on() {
    let mut cfg = presets::preset("paper-fig4a").unwrap();
    cfg.duration_s = 8.0;
    cfg.pipeline.stream_bscans = true;
    let on = run(&cfg, &mut |_| {}).unwrap();
    cfg.pipeline.stream_bscans = false;
    let off = run(&cfg, &mut |_| {}).unwrap();
    assert_eq!(on.samples, off.samples);
    // Debug text: the observations' unused slots are NaN.
    assert_eq!(format!("{:?}", on.scans), format!("{:?}", off.scans));
}

/// Counts the B-scan samples and checks each reaches the controller no
/// later than its B5-scan.
#[derive(Default)]
struct Early {
    bscans: Vec<(u64, f64)>,
    scans: Vec<(u64, f64)>,
}
impl LoopObserver for Early {
    fn event(&mut self, e: &LoopEvent) -> Result<(), mocomp_loop::LoopError> {
        match e {
            LoopEvent::Bscan { seq, t_s, .. } => self.bscans.push((*seq, *t_s)),
            LoopEvent::Scan { seq, t_s, .. } => self.scans.push((*seq, *t_s)),
            _ => {}
        }
        Ok(())
    }
}

#[test]
fn the_predictive_controller_gets_bscans_early_and_deterministically() {
    let mut cfg = presets::preset("physio-seated").unwrap();
    cfg.duration_s = 6.0;
    cfg.controller = ControllerConfig::Predictive(Default::default());
    assert!(cfg.pipeline.stream_bscans, "on by default");
    let mut obs = Early::default();
    let a = run_observed(&cfg, &BuiltinSegmenters, &mut obs, &mut |_| {}).unwrap();
    let b = run(&cfg, &mut |_| {}).unwrap();
    assert_eq!(a.samples, b.samples, "same seed, same run");
    assert!(
        obs.bscans.len() >= 4 * obs.scans.len(),
        "{} B-scan samples",
        obs.bscans.len()
    );
    let (mut earlier, mut unfinished) = (0, 0);
    for (seq, t) in &obs.bscans {
        // The run may end between a scan's B-scans and the scan.
        let Some((_, t_scan)) = obs.scans.iter().find(|s| s.0 == *seq) else {
            unfinished += 1;
            continue;
        };
        assert!(t <= t_scan, "scan {seq}: B-scan at {t}, scan at {t_scan}");
        earlier += (t < t_scan) as usize;
    }
    assert!(unfinished < 5, "{unfinished} B-scans of unfinished scans");
    // All but the last B-scan of each scan are there before it.
    assert!(earlier >= 4 * obs.scans.len() - 5, "{earlier} earlier");
    cfg.pipeline.stream_bscans = false;
    let c = run(&cfg, &mut |_| {}).unwrap();
    assert_ne!(
        a.samples, c.samples,
        "streaming changes the predictive loop"
    );
}
