//! Debug: segment one twin scene (TWIN seed, tip height) with the shipped model.
use mocomp_core::{B5Scan, Label, LabelMap, ScanSource};
use mocomp_perception::Segmenter;
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec};
use mocomp_unet::{read_state_dict, InferenceMode, Unet, UnetConfig, UnetSegmenter};

fn main() {
    let seed: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let h: f64 = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(250.0);
    let w = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/unet-table1.safetensors"
    );
    let cfg = UnetConfig::table1();
    let net = Unet::from_state_dict(
        &cfg,
        &read_state_dict(std::path::Path::new(w)).unwrap(),
        &mocomp_unet::cpu(),
    )
    .unwrap();
    let mut seg = UnetSegmenter::new(net, cfg, InferenceMode::REALTIME).unwrap();
    let spec = TwinSpec::default();
    let g = spec.geometry;
    let motion = Motion::new(
        &MotionSpec::Sinusoid {
            amplitude_um: 100.0,
            period_s: 5.0,
            phase_rad: 0.0,
            random_phase: true,
        },
        seed,
        5.0,
    )
    .unwrap();
    let mut twin = Twin::new(&spec, motion, seed, true).unwrap();
    twin.place_tip_above_ilm(h);
    let mut scan = B5Scan::allocate(&g, true);
    let mut out: Vec<LabelMap> = (0..g.n_bscans)
        .map(|_| LabelMap::zeros(g.a_scans, g.rows))
        .collect();
    let mut t = 0.05;
    let mut n = 0;
    while n < 6 {
        twin.advance_to(t);
        if twin.poll_scan(t, &mut scan).unwrap() {
            seg.segment(&scan, &mut out).unwrap();
            let w = seg.last_window.clone().unwrap();
            if n == 1 {
                dbg_tops(&scan);
            }
            let ilm: Vec<usize> = (0..g.a_scans)
                .filter_map(|c| out[2].top_row(c, Label::Ilm))
                .collect();
            let tru: Vec<usize> = (0..g.a_scans)
                .filter_map(|c| scan.truth.as_ref().unwrap()[2].top_row(c, Label::Ilm))
                .collect();
            let mut a = ilm.clone();
            a.sort();
            let mut b = tru.clone();
            b.sort();
            println!("scan {n}: ILM cols {} median {:?} | truth cols {} median {:?} | band row0 min {:?} max {:?}",
                a.len(), a.get(a.len()/2), b.len(), b.get(b.len()/2), w.row0.iter().min(), w.row0.iter().max());
            if n == 0 {
                let mut rm = Vec::new();
                scan.bscans[2].to_row_major(&mut rm);
                let mut f = format!("P5\n{} {}\n255\n", g.a_scans, g.rows).into_bytes();
                for (i, v) in rm.iter().enumerate() {
                    let (r, c) = (i / g.a_scans, i % g.a_scans);
                    let l = out[2].get(c, r);
                    f.push(if l == 2 {
                        255
                    } else if l == 3 {
                        128
                    } else if l == 1 {
                        200
                    } else {
                        *v / 2
                    });
                }
                std::fs::write("/tmp/debug_scene.pgm", f).unwrap();
            }
            n += 1;
        }
        t += 0.02;
    }
}
#[allow(dead_code)]
fn dbg_tops(scan: &B5Scan) {
    let t = mocomp_unet::segmenter::surface_tops(&scan.bscans, 11, 91);
    println!("{:?}", t);
}
