//! Per-B5-scan cost of the hot path: rendering, segmentation, surfaces.
//! `cargo run --release -p mocomp-experiment --example bench_pipeline`
use mocomp_core::{B5Scan, LabelMap, ScanSource};
use mocomp_perception::{ClassicalSegmenter, Segmenter, SurfaceAnalyzer, Surfaces};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec};
use std::time::Instant;

fn main() {
    let spec = TwinSpec::default();
    let g = spec.geometry;
    let motion = Motion::new(
        &MotionSpec::Sinusoid {
            amplitude_um: 100.0,
            period_s: 5.0,
            phase_rad: 0.0,
            random_phase: false,
        },
        1,
        30.0,
    )
    .unwrap();
    let mut twin = Twin::new(&spec, motion, 1, true).unwrap();
    twin.place_tip_above_ilm(200.0);
    let mut scan = B5Scan::allocate(&g, true);
    let mut labels: Vec<LabelMap> = (0..g.n_bscans)
        .map(|_| LabelMap::zeros(g.a_scans, g.rows))
        .collect();
    let mut seg = ClassicalSegmenter::default();
    let mut surf = Surfaces::new(g.n_bscans, g.a_scans);
    let mut an = SurfaceAnalyzer::new(&g, 1);
    let (mut t_twin, mut t_seg, mut t_surf, mut n) = (0.0, 0.0, 0.0, 0);
    let mut t = 0.0;
    while n < 100 {
        t += 0.001;
        let a = Instant::now();
        twin.advance_to(t);
        let ready = twin.poll_scan(t, &mut scan).unwrap();
        t_twin += a.elapsed().as_secs_f64();
        if ready {
            let b = Instant::now();
            seg.segment(&scan, &mut labels).unwrap();
            let c = Instant::now();
            surf.extract(&labels);
            let _m = an.analyze(&surf, scan.seq, scan.t_mid_s());
            t_seg += (c - b).as_secs_f64();
            t_surf += c.elapsed().as_secs_f64();
            n += 1;
        }
    }
    println!(
        "per B5-scan: twin (physics + render) {:.2} ms, classical segmentation {:.2} ms, surfaces + measurement {:.2} ms",
        1e3 * t_twin / n as f64,
        1e3 * t_seg / n as f64,
        1e3 * t_surf / n as f64
    );
}
