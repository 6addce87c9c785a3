//! The real-time band holds the retina (and the needle tip above it) on
//! randomised twin scenes, so the crop loses nothing the loop measures.

use mocomp_core::{B5Scan, Label, ScanSource};
use mocomp_twin::{Motion, MotionSpec, Twin, TwinSpec};
use mocomp_unet::segmenter::realtime_window;
use mocomp_unet::InferenceMode;

#[test]
fn the_band_covers_ilm_rpe_and_tip() {
    let spec = TwinSpec::default();
    let g = spec.geometry;
    for seed in 0..30u64 {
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
        let mut twin = Twin::new(&spec, motion, 4242 + seed, true).unwrap();
        // The tasks start the tip up to 400 um above the ILM.
        twin.place_tip_above_ilm(if seed % 2 == 0 {
            100.0 + 10.0 * seed as f64
        } else {
            -150.0
        });
        let mut scan = B5Scan::allocate(&g, true);
        twin.advance_to(0.2);
        assert!(twin.poll_scan(0.2, &mut scan).unwrap());
        let InferenceMode::Realtime {
            band_rows,
            rows_above,
            decimate,
            ..
        } = InferenceMode::REALTIME
        else {
            unreachable!()
        };
        let w = realtime_window(&scan.bscans, band_rows, rows_above, decimate, 32);
        assert_eq!((w.rows, w.cols, w.decimate), (352, 64, 16));
        let truth = scan.truth.as_ref().unwrap();
        let (mut inside, mut total) = (0, 0);
        for lab in truth {
            for c in 0..g.a_scans {
                for l in [Label::Ilm, Label::Rpe] {
                    if let Some(r) = lab.top_row(c, l) {
                        let r0 = w.row0[w.col_offset + c / w.decimate];
                        total += 1;
                        inside += (r >= r0 && r < r0 + w.rows) as usize;
                    }
                }
            }
        }
        let rows_of = |l: Label| {
            let v: Vec<usize> = (0..g.a_scans)
                .filter_map(|c| truth[2].top_row(c, l))
                .collect();
            (v.iter().min().copied(), v.iter().max().copied())
        };
        println!(
            "seed {seed}: ILM rows {:?}, RPE rows {:?}, band start rows {:?}",
            rows_of(Label::Ilm),
            rows_of(Label::Rpe),
            (w.row0.iter().min(), w.row0.iter().max())
        );
        assert!(
            inside as f64 >= 0.99 * total as f64,
            "seed {seed}: {inside}/{total} in {w:?}"
        );
        let t = twin.truth();
        let tip_row = t.tip_z_um / g.um_per_row;
        let tip_col = (g.col_of(t.tip_x_um).round().max(0.0) as usize).min(g.a_scans - 1);
        let r0 = w.row0[w.col_offset + tip_col / w.decimate] as f64;
        assert!(
            tip_row >= r0 && tip_row < r0 + w.rows as f64,
            "seed {seed}: tip row {tip_row:.0} outside {w:?}"
        );
    }
}
