//! The classical segmenter against the twin's ground truth across
//! randomised scenes (issue acceptance: ILM and RPE median absolute error
//! <= 1 row, needle tip <= 3 rows).

use mocomp_core::{B5Scan, Label, LabelMap, ScanSource};
use mocomp_perception::{ClassicalSegmenter, Segmenter, SurfaceAnalyzer, Surfaces};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec};

struct Errors {
    ilm: Vec<f64>,
    rpe: Vec<f64>,
    tip: Vec<f64>,
    ilm_missing: usize,
    ilm_total: usize,
}

fn evaluate(scenes: u64, dump: Option<&str>) -> Errors {
    let mut e = Errors {
        ilm: vec![],
        rpe: vec![],
        tip: vec![],
        ilm_missing: 0,
        ilm_total: 0,
    };
    let spec = TwinSpec::default();
    let g = spec.geometry;
    let mut seg = ClassicalSegmenter::default();
    let mut labels: Vec<LabelMap> = (0..g.n_bscans)
        .map(|_| LabelMap::zeros(g.a_scans, g.rows))
        .collect();
    let mut s_pred = Surfaces::new(g.n_bscans, g.a_scans);
    let mut s_true = Surfaces::new(g.n_bscans, g.a_scans);
    for seed in 0..scenes {
        let motion = Motion::new(
            &MotionSpec::Sinusoid {
                amplitude_um: 50.0,
                period_s: 5.0,
                phase_rad: 0.0,
                random_phase: true,
            },
            seed,
            2.0,
        )
        .unwrap();
        let mut twin = Twin::new(&spec, motion, 1000 + seed, true).unwrap();
        // Half the scenes with the tip above the retina, half inside it.
        let h = if seed % 2 == 0 {
            150.0 + 20.0 * seed as f64
        } else {
            -120.0
        };
        twin.place_tip_above_ilm(h);
        let mut scan = B5Scan::allocate(&g, true);
        twin.advance_to(0.2);
        assert!(twin.poll_scan(0.2, &mut scan).unwrap());
        let truth = twin.truth();
        seg.segment(&scan, &mut labels).unwrap();
        if let (Some(path), 0) = (dump, seed) {
            let mut rm = Vec::new();
            scan.bscans[2].to_row_major(&mut rm);
            let mut f = format!("P5\n{} {}\n255\n", g.a_scans, g.rows).into_bytes();
            f.extend_from_slice(&rm);
            std::fs::write(path, f).unwrap();
        }
        s_pred.extract(&labels);
        s_true.extract(scan.truth.as_ref().unwrap());
        for (p, t, out) in [
            (&s_pred.ilm, &s_true.ilm, &mut e.ilm),
            (&s_pred.rpe, &s_true.rpe, &mut e.rpe),
        ] {
            for (a, b) in p.iter().zip(t.iter()) {
                if *a >= 0 && *b >= 0 {
                    out.push((*a as f64 - *b as f64).abs());
                }
            }
        }
        for (a, b) in s_pred.ilm.iter().zip(s_true.ilm.iter()) {
            if *b >= 0 {
                e.ilm_total += 1;
                if *a < 0 {
                    e.ilm_missing += 1;
                }
            }
        }
        let m = SurfaceAnalyzer::new(&g, seed).analyze(&s_pred, 0, 0.0);
        let tip = m.tip.expect("tip found");
        e.tip.push((tip.z_um - truth.tip_z_um).abs() / g.um_per_row);
        let _ = Label::Ilm;
    }
    e
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}
fn p95(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[(v.len() as f64 * 0.95) as usize]
}

#[test]
fn classical_segmenter_meets_the_surface_targets() {
    let dump = std::env::var("MOCOMP_DUMP_PGM").ok();
    let mut e = evaluate(12, dump.as_deref());
    let (mi, pi) = (median(&mut e.ilm), p95(&mut e.ilm));
    let (mr, pr) = (median(&mut e.rpe), p95(&mut e.rpe));
    let mt = median(&mut e.tip);
    let miss = e.ilm_missing as f64 / e.ilm_total as f64;
    println!(
        "ILM median {mi:.2} p95 {pi:.2} rows (missing {:.1}%); RPE median {mr:.2} p95 {pr:.2}; tip median {mt:.2} max {:.2} rows",
        100.0 * miss,
        e.tip.iter().copied().fold(0.0, f64::max)
    );
    assert!(mi <= 1.0, "ILM median abs error {mi} rows");
    assert!(mr <= 1.0, "RPE median abs error {mr} rows");
    assert!(mt <= 3.0, "tip median abs error {mt} rows");
    assert!(
        miss < 0.2,
        "ILM missed on {:.1}% of visible A-scans",
        100.0 * miss
    );
}
