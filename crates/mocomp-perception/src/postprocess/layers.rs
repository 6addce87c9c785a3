//! The retinal layers (ILM, RPE) of a decimated segmentation: sub-row tops
//! from the net's logits, layers interpolated between the sampled A-scans,
//! and the ILM moved onto the image's own edge.

use mocomp_core::{BScan, Label, LabelMap};

use super::window::{source_col, Window};

/// Sub-row tops of the ILM and the RPE in one input column (B-scan rows;
/// NaN: the column has none).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerTops {
    pub ilm: f64,
    pub rpe: f64,
}

impl LayerTops {
    /// Neither layer found.
    pub const NONE: LayerTops = LayerTops {
        ilm: f64::NAN,
        rpe: f64::NAN,
    };
}

/// Sub-row top of class `cls` in window column `j` of a `wc`-column
/// argmax plane and its per-class logit planes `lg` (window rows; NaN if
/// absent): the zero crossing of (logit of `cls` - logit of the class
/// labelled just above) between the first row labelled `cls` and the row
/// above, + 0.5, so that a crossing halfway between the rows gives the
/// integer top row back. Why: the net's output is smooth across columns:
/// its integer tops move in whole-row steps over hundreds of A-scans at
/// once, a quantisation that averaging over columns cannot remove.
pub fn subrow_top(argmax: &[u8], lg: &[f32], wc: usize, j: usize, cls: u8) -> f64 {
    let plane = argmax.len();
    let h = plane / wc;
    let Some(r) = (0..h).find(|&r| argmax[r * wc + j] == cls) else {
        return f64::NAN;
    };
    if r == 0 {
        return 0.0;
    }
    let (p0, p1) = ((r - 1) * wc + j, r * wc + j);
    let above = argmax[p0] as usize;
    let c = cls as usize;
    let d0 = f64::from(lg[c * plane + p0] - lg[above * plane + p0]);
    let d1 = f64::from(lg[c * plane + p1] - lg[above * plane + p1]);
    // A non-rising (or NaN) difference has no crossing to interpolate.
    if d1.partial_cmp(&d0) != Some(std::cmp::Ordering::Greater) {
        return r as f64;
    }
    ((r - 1) as f64 + (-d0 / (d1 - d0)).clamp(0.0, 1.0)) + 0.5
}

/// A low-discrepancy offset in [0, 1) per A-scan: `floor(v + dither(c))`
/// over neighbouring A-scans averages to `v`, so a sub-row surface survives
/// in an integer label map for a consumer that averages over columns (the
/// template registration) while each A-scan moves by less than a row.
fn dither(c: usize) -> f64 {
    (c as f64 * 0.618_033_988_749_895).fract()
}

/// A sampled A-scan and its layer tops (`None`: not found).
#[derive(Debug, Clone, Copy)]
struct Sample {
    col: usize,
    ilm: Option<f64>,
    rpe: Option<f64>,
}

/// Between two sampled A-scans that both have an ILM, the A-scans in
/// between get the ILM and RPE top rows interpolated linearly
/// from the samples' sub-row tops (`tops`, per input column) and quantised
/// with [`dither`]. Why: the nearest sample's integer row instead is a
/// staircase that costs the per-B-scan template registration its sub-row
/// accuracy. Labels follow the twin's convention: ILM from the ILM row to
/// the RPE row, an 8-row RPE band. Without decimation nothing is missing
/// and nothing changes.
pub fn interpolate_layers(w: &Window, tops: &[LayerTops], lab: &mut LabelMap) {
    const RPE_BAND: usize = 8;
    if w.decimate < 2 {
        return;
    }
    let (a_scans, rows) = (lab.a_scans(), lab.rows());
    let top = |v: f64| v.is_finite().then_some(v);
    let samples: Vec<Sample> = (0..w.cols)
        .filter_map(|j| {
            source_col(w, j, a_scans).map(|col| Sample {
                col,
                ilm: top(tops[j].ilm),
                rpe: top(tops[j].rpe),
            })
        })
        .collect();
    for pair in samples.windows(2) {
        let (
            Sample {
                col: c0,
                ilm: Some(i0),
                rpe: r0,
            },
            Sample {
                col: c1,
                ilm: Some(i1),
                rpe: r1,
            },
        ) = (pair[0], pair[1])
        else {
            continue;
        };
        for c in c0 + 1..c1 {
            let t = (c - c0) as f64 / (c1 - c0) as f64;
            let lerp = |a: f64, b: f64| (a + t * (b - a) + dither(c)).floor().max(0.0) as usize;
            let ilm = lerp(i0, i1).min(rows);
            let rpe = match (r0, r1) {
                (Some(a), Some(b)) => Some(lerp(a, b).min(rows)),
                _ => None,
            };
            let a = lab.a_scan_mut(c);
            for v in a.iter_mut() {
                if *v == Label::Ilm as u8 || *v == Label::Rpe as u8 {
                    *v = 0;
                }
            }
            let ilm_end = rpe
                .filter(|&r| r > ilm)
                .unwrap_or((ilm + RPE_BAND).min(rows));
            a[ilm..ilm_end].fill(Label::Ilm as u8);
            if let Some(r) = rpe {
                a[r..(r + RPE_BAND).min(rows)].fill(Label::Rpe as u8);
            }
        }
    }
}

/// Farthest the image's edge may move the net's ILM, rows.
pub const ILM_REFINE_ROWS: usize = 3;

/// Puts each A-scan's ILM top on the image's edge near the net's: on a
/// 5 A-scan x 5 row box mean, the half-maximum crossing between the
/// vitreous level above (rows -15..-3) and the peak below (rows 0..8), as
/// the classical segmenter places its edges; the surface then labels rows
/// `>= ceil(edge)`, the twin's and the classical segmenter's convention.
/// Why: the net sees every 16th A-scan, and its logits locate the edge to
/// a fraction of a row only roughly, so the per-B-scan registration (a
/// mean over all columns) was noisier than with the classical segmenter
/// (paper-fig4c RMS 0.39 vs 0.23 um). The net still decides where the ILM
/// is; the image only says where within `ILM_REFINE_ROWS`. A-scans with
/// the needle in the window above the edge are left as the net put them.
pub fn refine_ilm_edge(img: &BScan, lab: &mut LabelMap) {
    const ABOVE: usize = 12;
    const BELOW: usize = 8;
    const HALF: usize = 2;
    const WIN: usize = ABOVE + BELOW + 2 * ILM_REFINE_ROWS;
    let (a_scans, rows) = (lab.a_scans(), lab.rows());
    let ilm = Label::Ilm as u8;
    let needle = Label::Needle as u8;
    // Box sums of A-scan c over the rows r0..r0 + WIN.
    let mut s = [0u32; WIN];
    for c in 0..a_scans {
        let Some(r) = lab.top_row(c, Label::Ilm) else {
            continue;
        };
        if r < ABOVE + ILM_REFINE_ROWS + HALF || r + BELOW + ILM_REFINE_ROWS + HALF >= rows {
            continue;
        }
        let r0 = r - ABOVE - ILM_REFINE_ROWS;
        if lab.a_scan(c)[r0..r].contains(&needle) {
            continue;
        }
        let (c0, c1) = (c.saturating_sub(HALF), (c + HALF).min(a_scans - 1));
        for (k, v) in s.iter_mut().enumerate() {
            let row = r0 + k;
            *v = (c0..=c1)
                .map(|cc| {
                    img.a_scan(cc)[row - HALF..=row + HALF]
                        .iter()
                        .map(|&x| x as u32)
                        .sum::<u32>()
                })
                .sum();
        }
        let at = |row: usize| s[row - r0] as f64;
        let bg = (r0..r - 3).map(at).sum::<f64>() / (r - 3 - r0) as f64;
        let pk = (r..r + BELOW).map(at).fold(0.0, f64::max);
        if pk <= bg {
            continue;
        }
        let half = 0.5 * (bg + pk);
        // The edge lies between rows k and k + 1, so the surface's first
        // row, ceil(edge), is k + 1: within ILM_REFINE_ROWS of r.
        let Some(k) =
            (r - ILM_REFINE_ROWS..r + ILM_REFINE_ROWS).find(|&k| at(k + 1) >= half && at(k) < half)
        else {
            continue;
        };
        let new = k + 1;
        let a = lab.a_scan_mut(c);
        if new > r {
            a[r..new].fill(0);
        } else {
            a[new..r].fill(ilm);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One input column of 4-class logits whose ILM-minus-background logit
    /// crosses zero at `x0` (window rows): background above, ILM below.
    fn column(h: usize, x0: f64) -> (Vec<u8>, Vec<f32>) {
        let mut lg = vec![0.0f32; 4 * h];
        let mut am = vec![0u8; h];
        for r in 0..h {
            let d = 2.0 * (r as f64 - x0);
            lg[Label::Ilm as usize * h + r] = d as f32;
            if d > 0.0 {
                am[r] = Label::Ilm as u8;
            }
        }
        (am, lg)
    }

    #[test]
    fn the_sub_row_top_is_the_logit_crossing() {
        for x0 in [9.5, 9.8, 10.2, 10.45] {
            let (am, lg) = column(32, x0);
            let top = subrow_top(&am, &lg, 1, 0, Label::Ilm as u8);
            assert!((top - (x0 + 0.5)).abs() < 1e-5, "{x0}: {top}");
            // Rounded, it is the argmax's first ILM row.
            let first = am.iter().position(|&a| a == Label::Ilm as u8).unwrap();
            assert_eq!(top.round() as usize, first, "{x0}");
        }
        let (am, lg) = column(32, 40.0);
        assert!(subrow_top(&am, &lg, 1, 0, Label::Ilm as u8).is_nan());
    }

    fn sampled_window(cols: usize, rows: usize, decimate: usize) -> Window {
        Window {
            row0: vec![0; cols],
            rows,
            cols,
            col_offset: 0,
            decimate,
            col0: 0,
        }
    }

    #[test]
    fn layers_are_interpolated_between_sampled_columns_that_have_an_ilm() {
        // Samples at A-scans 8, 24, 40, 56, 72.
        let (a_scans, rows) = (80, 64);
        let w = sampled_window(5, rows, 16);
        let t = |ilm: f64, rpe: f64| LayerTops { ilm, rpe };
        let nan = f64::NAN;
        let tops = [
            t(10.0, 30.0),
            t(20.0, 40.0),
            t(20.0, nan),
            t(nan, nan),
            t(10.0, 30.0),
        ];
        let mut lab = LabelMap::zeros(a_scans, rows);
        // Stale layers where the interpolation writes are cleared, the
        // needle is kept; outside the interpolated spans nothing changes.
        lab.a_scan_mut(12)[0..2].fill(Label::Needle as u8);
        lab.a_scan_mut(12)[60..63].fill(Label::Rpe as u8);
        lab.a_scan_mut(60)[50..52].fill(Label::Rpe as u8);
        interpolate_layers(&w, &tops, &mut lab);
        for c in 9..24 {
            let f = (c - 8) as f64 / 16.0;
            let ilm = lab.top_row(c, Label::Ilm).unwrap() as f64;
            let rpe = lab.top_row(c, Label::Rpe).unwrap() as f64;
            // Within a row of the line, dithered.
            let (vi, vr) = (10.0 + 10.0 * f, 30.0 + 10.0 * f);
            assert!((ilm - vi).abs() < 1.0, "{c}: ILM {ilm}");
            assert!((rpe - vr).abs() < 1.0, "{c}: RPE {rpe}");
            assert_eq!(ilm, (vi + dither(c)).floor(), "{c}");
            assert_eq!(rpe, (vr + dither(c)).floor(), "{c}");
            let a = lab.a_scan(c);
            // ILM down to the RPE, an 8-row RPE band, background below.
            assert!(a[ilm as usize..rpe as usize]
                .iter()
                .all(|&v| v == Label::Ilm as u8));
            assert!(a[rpe as usize..rpe as usize + 8]
                .iter()
                .all(|&v| v == Label::Rpe as u8));
            assert!(a[rpe as usize + 8..].iter().all(|&v| v == 0));
        }
        assert_eq!(lab.top_row(12, Label::Needle), Some(0));
        // One end without an RPE: the ILM alone, 8 rows.
        for c in 25..40 {
            assert_eq!(lab.top_row(c, Label::Ilm), Some(20), "{c}");
            assert_eq!(lab.top_row(c, Label::Rpe), None, "{c}");
            assert_eq!(lab.a_scan(c).iter().filter(|&&v| v != 0).count(), 8);
        }
        // Next to a sample without an ILM: untouched.
        for c in 41..72 {
            let want = if c == 60 { Some(50) } else { None };
            assert_eq!(lab.top_row(c, Label::Rpe), want, "{c}");
            assert_eq!(lab.top_row(c, Label::Ilm), None, "{c}");
        }
        // Without decimation there is nothing to interpolate.
        let before = lab.clone();
        interpolate_layers(&sampled_window(80, rows, 1), &[t(5.0, 9.0); 80], &mut lab);
        assert_eq!(lab, before);
    }

    #[test]
    fn interpolated_a_scans_keep_a_flat_sub_row_surface_on_average() {
        // Samples every 16th A-scan, all with their ILM top at 100.3 rows
        // and the RPE at 180.7: an integer label map of a flat surface.
        let (a_scans, rows, d) = (1000, 256, 16);
        let w = sampled_window(64, rows, d);
        let tops = vec![
            LayerTops {
                ilm: 100.3,
                rpe: 180.7
            };
            64
        ];
        let mut lab = LabelMap::zeros(a_scans, rows);
        interpolate_layers(&w, &tops, &mut lab);
        let mut ilm = Vec::new();
        let mut rpe = Vec::new();
        let samples: Vec<usize> = (0..64).filter_map(|j| source_col(&w, j, a_scans)).collect();
        for pair in samples.windows(2) {
            for cc in pair[0] + 1..pair[1] {
                ilm.push(lab.top_row(cc, Label::Ilm).unwrap() as f64);
                rpe.push(lab.top_row(cc, Label::Rpe).unwrap() as f64);
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        // Rounding would give 100 and 181 everywhere (0.3 rows = 1 um off).
        assert!((mean(&ilm) - 100.3).abs() < 0.02, "{}", mean(&ilm));
        assert!((mean(&rpe) - 180.7).abs() < 0.02, "{}", mean(&rpe));
        // Each A-scan moves by less than a row.
        assert!(ilm.iter().all(|&r| r == 100.0 || r == 101.0));
        assert!(rpe.iter().all(|&r| r == 180.0 || r == 181.0));
    }

    /// 8 A-scans of 64 rows: vitreous (10) above row 30, tissue (200)
    /// from row 30; the ILM labelled from `ilm[c]` down (none if `None`).
    fn step_edge(ilm: [Option<usize>; 8]) -> (BScan, LabelMap) {
        let mut img = BScan::zeros(8, 64);
        let mut lab = LabelMap::zeros(8, 64);
        for (c, top) in ilm.iter().enumerate() {
            let a = img.a_scan_mut(c);
            a[..30].fill(10);
            a[30..].fill(200);
            if let Some(t) = top {
                lab.a_scan_mut(c)[*t..].fill(Label::Ilm as u8);
            }
        }
        (img, lab)
    }

    #[test]
    fn the_ilm_moves_onto_a_sharp_edge_within_reach_only() {
        let (img, mut lab) = step_edge([
            Some(32),
            Some(28),
            Some(30),
            Some(31),
            Some(27),
            Some(36),
            Some(32),
            None,
        ]);
        // A-scan 6 has the needle in the window above its ILM.
        lab.a_scan_mut(6)[20..24].fill(Label::Needle as u8);
        refine_ilm_edge(&img, &mut lab);
        let tops: Vec<Option<usize>> = (0..8).map(|c| lab.top_row(c, Label::Ilm)).collect();
        assert_eq!(
            tops,
            [
                // 2 down, 2 up, on it, 1 down, 3 up: on the edge, the
                // first tissue row.
                Some(30),
                Some(30),
                Some(30),
                Some(30),
                Some(30),
                // 6 rows off: beyond reach, as the net put it.
                Some(36),
                // The needle's A-scan, and the one without an ILM.
                Some(32),
                None,
            ]
        );
        // The ILM stays a solid band down from its new top.
        assert!(lab.a_scan(4)[30..].iter().all(|&v| v == Label::Ilm as u8));
        assert!(lab.a_scan(0)[..30].iter().all(|&v| v == 0));
    }

    #[test]
    fn the_ilm_moves_to_the_image_edge_within_its_reach() {
        use mocomp_core::{Rng, ScanGeometry};
        use mocomp_twin::render::SurfacesUm;
        use mocomp_twin::{AnatomySpec, Eye, Renderer};
        let g = ScanGeometry::default();
        let mut rng = Rng::new(3);
        let eye = Eye::draw(&AnatomySpec::default(), &g, &mut rng, 100.0).unwrap();
        let r = Renderer::new(&g, &eye, 140.0, &mut rng);
        // A tilted ILM: every sub-row phase occurs along the B-scan.
        let ilm: Vec<f64> = (0..g.a_scans).map(|c| 800.0 + 0.07 * c as f64).collect();
        let rpe: Vec<f64> = ilm.iter().map(|z| z + 460.0).collect();
        let s = SurfacesUm {
            ilm_um: &ilm,
            rpe_um: &rpe,
            needle: None,
        };
        let mut img = BScan::zeros(g.a_scans, g.rows);
        let mut truth = LabelMap::zeros(g.a_scans, g.rows);
        r.render(
            &s,
            &vec![0.0; g.a_scans],
            &mut rng,
            Some(&mut img),
            &mut truth,
        );
        // The "net": the truth's ILM 2 rows off, alternately up and down;
        // one A-scan 6 rows off, beyond the refinement's reach.
        let mut lab = truth.clone();
        let shift = |c: usize| -> isize {
            match c {
                500 => 6,
                c if c % 2 == 0 => 2,
                _ => -2,
            }
        };
        for c in 0..g.a_scans {
            let t = truth.top_row(c, Label::Ilm).unwrap();
            let n = (t as isize + shift(c)) as usize;
            let a = lab.a_scan_mut(c);
            if n > t {
                a[t..n].fill(0);
            } else {
                a[n..t].fill(Label::Ilm as u8);
            }
        }
        refine_ilm_edge(&img, &mut lab);
        let err: Vec<f64> = (0..g.a_scans)
            .filter(|&c| c != 500)
            .map(|c| {
                lab.top_row(c, Label::Ilm).unwrap() as f64
                    - truth.top_row(c, Label::Ilm).unwrap() as f64
            })
            .collect();
        let mean = err.iter().sum::<f64>() / err.len() as f64;
        let mean_abs = err.iter().map(|e| e.abs()).sum::<f64>() / err.len() as f64;
        // Off by 2 rows everywhere before; now on the edge up to speckle.
        assert!(mean.abs() < 0.15, "bias {mean} rows");
        assert!(mean_abs < 0.6, "mean |error| {mean_abs} rows");
        let t500 = truth.top_row(500, Label::Ilm).unwrap();
        assert_eq!(lab.top_row(500, Label::Ilm), Some(t500 + 6));
    }
}
