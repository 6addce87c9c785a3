//! Per-B5-scan time of the UNet segmenter in the loop's real-time mode (the
//! issue's <= 50 ms target), on twin scans, against the network forward
//! alone and the classical segmenter, all in this process.
//!
//! `cargo run --release -p mocomp-unet --example seg_bench [WEIGHTS] [REPS]`
//! (default: the shipped model).

use std::time::Instant;

use burn::tensor::{Tensor, TensorData};
use mocomp_core::{B5Scan, LabelMap, ScanSource};
use mocomp_perception::{ClassicalSegmenter, Segmenter};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec};
use mocomp_unet::{read_state_dict, InferenceMode, Unet, UnetConfig, UnetSegmenter};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let weights = std::env::args().nth(1).unwrap_or_else(|| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../models/unet-table1.safetensors"
        )
        .into()
    });
    let reps: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let cfg = UnetConfig::table1();
    let device = mocomp_unet::cpu();
    let sd = read_state_dict(std::path::Path::new(&weights)).expect("weights");
    let net = Unet::from_state_dict(&cfg, &sd, &device).expect("net");
    let spec = TwinSpec::default();
    let g = spec.geometry;
    let motion = Motion::new(
        &MotionSpec::Sinusoid {
            amplitude_um: 50.0,
            period_s: 5.0,
            phase_rad: 0.0,
            random_phase: false,
        },
        1,
        2.0,
    )
    .expect("motion");
    let mut twin = Twin::new(&spec, motion, 77, true).expect("twin");
    twin.place_tip_above_ilm(200.0);
    let mut scan = B5Scan::allocate(&g, true);
    twin.advance_to(0.2);
    assert!(twin.poll_scan(0.2, &mut scan).expect("scan"));
    let mut out: Vec<LabelMap> = (0..g.n_bscans)
        .map(|_| LabelMap::zeros(g.a_scans, g.rows))
        .collect();
    let mut time = |seg: &mut dyn Segmenter| {
        seg.segment(&scan, &mut out).expect("segment");
        median(
            (0..reps)
                .map(|_| {
                    let t0 = Instant::now();
                    seg.segment(&scan, &mut out).expect("segment");
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        )
    };
    let classical = time(&mut ClassicalSegmenter::default());
    let mut rt =
        UnetSegmenter::new(net.clone(), cfg.clone(), InferenceMode::REALTIME).expect("seg");
    let realtime = time(&mut rt);
    let mut norefine = UnetSegmenter::new(
        net.clone(),
        cfg.clone(),
        match InferenceMode::REALTIME {
            InferenceMode::Realtime {
                band_rows,
                rows_above,
                decimate,
                ..
            } => InferenceMode::Realtime {
                band_rows,
                rows_above,
                decimate,
                refine_tip: false,
                refine_ilm: false,
            },
            m => m,
        },
    )
    .expect("seg");
    let no_refine = time(&mut norefine);
    let (h, w) = match rt.last_window.as_ref() {
        Some(win) => (win.rows, win.cols),
        None => (352, 96),
    };
    let data: Vec<f32> = vec![30.0; 5 * h * w];
    let fwd = median(
        (0..reps)
            .map(|_| {
                let x =
                    Tensor::<4>::from_data(TensorData::new(data.clone(), [5, 1, h, w]), &device);
                let t0 = Instant::now();
                let v = net
                    .forward(x)
                    .into_data()
                    .try_into_vec::<f32>()
                    .expect("logits");
                std::hint::black_box(v);
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    println!("per B5-scan, median of {reps} (this process, same scan):");
    println!("  unet real-time mode (band {h} x {w}, tip redrawn):  {realtime:.1} ms");
    println!("  unet real-time mode without the tip redraw:       {no_refine:.1} ms");
    println!("  network forward 5x1x{h}x{w} alone:                 {fwd:.1} ms");
    println!("  classical segmenter:                              {classical:.1} ms ({:.1}x faster than the unet)", realtime / classical);
}
