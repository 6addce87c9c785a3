//! Where a segmentation net's input window sits in a B-scan: the real-time
//! band that follows the retina, its decimated A-scans, and the mapping
//! between input columns and A-scans.

use mocomp_core::BScan;

/// Where the net's input window sits in the B-scan. In real-time mode the
/// band follows the retina column by column ("flattening", as OCT layer
/// analysis does), so a tilted or curved retina still fits in few rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    /// First B-scan row of each input column.
    pub row0: Vec<usize>,
    pub rows: usize,
    /// Net input width (padded) and the A-scan of each input column.
    pub cols: usize,
    pub col_offset: usize,
    pub decimate: usize,
    /// First source A-scan (input column `col_offset` reads A-scan
    /// `col0 + decimate / 2`).
    pub col0: usize,
}

/// The A-scan an input column reads, if any (padding columns read none).
/// It is the middle A-scan of the `decimate` ones the column stands for.
pub fn source_col(w: &Window, j: usize, a_scans: usize) -> Option<usize> {
    let jj = j.checked_sub(w.col_offset)?;
    let start = w.col0 + jj * w.decimate;
    if start >= a_scans {
        return None;
    }
    Some((start + w.decimate / 2).min(a_scans - 1))
}

/// Copies the window of `img` into `plane` (`w.rows x w.cols`, row-major,
/// zeros outside the image): the net's input, raw 8-bit intensities.
pub fn fill_window(img: &BScan, w: &Window, plane: &mut [f32]) {
    let (a_scans, rows) = (img.a_scans(), img.rows());
    plane.fill(0.0);
    for j in 0..w.cols {
        let Some(col) = source_col(w, j, a_scans) else {
            continue;
        };
        let a = img.a_scan(col);
        let r0 = w.row0[j];
        let r_end = (r0 + w.rows).min(rows);
        for (r, &v) in a[r0.min(r_end)..r_end].iter().enumerate() {
            plane[r * w.cols + j] = v as f32;
        }
    }
}

/// The real-time window for these B-scans: per input column, `band_rows`
/// rows starting `rows_above` above the retina's top surface there (a
/// robust quadratic fit of each column's first bright row, see
/// [`surface_tops`], so the needle above the retina does not pull it up);
/// every `decimate`-th A-scan; width padded to a multiple of `multiple`.
pub fn realtime_window(
    bscans: &[BScan],
    band_rows: usize,
    rows_above: usize,
    decimate: usize,
    multiple: usize,
) -> Window {
    let (a_scans, rows) = (bscans[0].a_scans(), bscans[0].rows());
    let used = a_scans.div_ceil(decimate);
    let cols = used.div_ceil(multiple) * multiple;
    let col_offset = (cols - used) / 2;
    let band = band_rows.min(rows.div_ceil(multiple) * multiple);
    let max0 = rows.saturating_sub(band);
    let tops = surface_tops(bscans, decimate, used);
    let fit = retina_fit(&tops, rows);
    let mut row0 = vec![0usize; cols];
    for jj in 0..used {
        let top = fit(jj as f64).round().clamp(0.0, rows as f64) as usize;
        row0[col_offset + jj] = top.saturating_sub(rows_above).min(max0);
    }
    // Padding columns take their neighbour's band.
    for j in 0..col_offset {
        row0[j] = row0[col_offset];
    }
    for j in col_offset + used..cols {
        row0[j] = row0[col_offset + used - 1];
    }
    Window {
        row0,
        rows: band,
        cols,
        col_offset,
        decimate,
        col0: 0,
    }
}

/// For each group of `decimate` A-scans, the first row where the mean
/// over 6 rows, over the group's A-scans (every other one) and over the
/// B5-scan's B-scans exceeds the halfway level between the image median
/// (mostly vitreous) and its 97th percentile (tissue); `None` where it never
/// does (shadowed or empty A-scans). Averaging laterally and across
/// B-scans removes the speckle that a single A-scan's 6-row mean lets
/// through when the retina covers little of the image.
pub fn surface_tops(bscans: &[BScan], decimate: usize, used: usize) -> Vec<Option<usize>> {
    const RUN: usize = 6;
    let (a_scans, rows) = (bscans[0].a_scans(), bscans[0].rows());
    let d = decimate.max(1);
    let thr = tissue_threshold(bscans, d);
    let mut prof = vec![0u32; rows];
    (0..used)
        .map(|jj| {
            prof.fill(0);
            let c0 = jj * d;
            let c1 = (c0 + d).min(a_scans);
            let mut n = 0u32;
            for b in bscans {
                for c in (c0..c1).step_by(2) {
                    n += 1;
                    for (p, &v) in prof.iter_mut().zip(b.a_scan(c)) {
                        *p += v as u32;
                    }
                }
            }
            let lim = thr * (n as usize * RUN) as f32;
            let mut sum: u32 = prof.iter().take(RUN).sum();
            for r in 0..rows.saturating_sub(RUN) {
                if sum as f32 > lim {
                    return Some(r);
                }
                sum = sum + prof[r + RUN] - prof[r];
            }
            None
        })
        .collect()
}

/// The level halfway between the median (mostly vitreous) and the 97th
/// percentile (tissue) of every 4th row of every `d`-th A-scan.
fn tissue_threshold(bscans: &[BScan], d: usize) -> f32 {
    let a_scans = bscans[0].a_scans();
    let mut hist = [0u32; 256];
    for b in bscans {
        for c in (0..a_scans).step_by(d) {
            for &v in b.a_scan(c).iter().step_by(4) {
                hist[v as usize] += 1;
            }
        }
    }
    let total: u32 = hist.iter().sum();
    let pct = |p: f64| {
        let want = (total as f64 * p) as u32;
        let mut acc = 0;
        for (v, &n) in hist.iter().enumerate() {
            acc += n;
            if acc > want {
                return v as u32;
            }
        }
        255
    };
    let (lo, hi) = (pct(0.5), pct(0.97));
    (lo + hi.saturating_sub(lo) / 2) as f32
}

/// One sampled top of the retina: input column (unpadded) and row.
#[derive(Debug, Clone, Copy)]
struct TopSample {
    j: f64,
    row: f64,
}

/// A robust quadratic fit of the retina's top surface over the sampled
/// A-scans: start level at the 70th percentile of the tops (the needle,
/// always above the retina, pulls a mean up), then four rounds of
/// least squares keeping points from 25 rows above to 60 rows below the
/// current fit. The eye's curvature (~50 rows over 4 mm) and tilt fit a
/// quadratic; the needle's points fall out as too high.
fn retina_fit(tops: &[Option<usize>], rows: usize) -> impl Fn(f64) -> f64 {
    let pts: Vec<TopSample> = tops
        .iter()
        .enumerate()
        .filter_map(|(j, t)| {
            t.map(|t| TopSample {
                j: j as f64,
                row: t as f64,
            })
        })
        .collect();
    let mut coef = [rows as f64 / 3.0, 0.0, 0.0];
    if !pts.is_empty() {
        let mut ys: Vec<f64> = pts.iter().map(|p| p.row).collect();
        ys.sort_by(|a, b| a.total_cmp(b));
        coef = [ys[(ys.len() * 7) / 10], 0.0, 0.0];
    }
    let n = tops.len().max(1) as f64;
    let eval = move |c: &[f64; 3], j: f64| {
        let x = j / n - 0.5;
        c[0] + c[1] * x + c[2] * x * x
    };
    for _ in 0..4 {
        // Normal equations of y = a + b x + c x^2 on the kept points.
        let mut m = [[0f64; 4]; 3];
        let mut kept = 0;
        for &TopSample { j, row: y } in &pts {
            let r = y - eval(&coef, j);
            if !(-25.0..=60.0).contains(&r) {
                continue;
            }
            kept += 1;
            let x = j / n - 0.5;
            let f = [1.0, x, x * x];
            for a in 0..3 {
                for b in 0..3 {
                    m[a][b] += f[a] * f[b];
                }
                m[a][3] += f[a] * y;
            }
        }
        if kept < 8 {
            break;
        }
        if let Some(c) = solve3(m) {
            coef = c;
        }
    }
    move |j: f64| eval(&coef, j)
}

/// Solves a 3x3 system given as an augmented matrix (Gauss-Jordan with
/// partial pivoting); `None` if singular.
fn solve3(mut m: [[f64; 4]; 3]) -> Option<[f64; 3]> {
    for col in 0..3 {
        let p = (col..3).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))?;
        if m[p][col].abs() < 1e-12 {
            return None;
        }
        m.swap(col, p);
        let pivot = m[col];
        for (r, row) in m.iter_mut().enumerate() {
            if r != col {
                let f = row[col] / pivot[col];
                for (x, pv) in row.iter_mut().zip(pivot.iter()).skip(col) {
                    *x -= f * pv;
                }
            }
        }
    }
    Some([m[0][3] / m[0][0], m[1][3] / m[1][1], m[2][3] / m[2][2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(cols: usize, col_offset: usize, decimate: usize) -> Window {
        Window {
            row0: vec![0; cols],
            rows: 32,
            cols,
            col_offset,
            decimate,
            col0: 0,
        }
    }

    #[test]
    fn each_input_column_reads_the_middle_of_its_a_scans() {
        // 100 A-scans, every 16th: 7 used columns, padded to 8 with one
        // padding column in front.
        let w = window(8, 1, 16);
        let cols: Vec<Option<usize>> = (0..8).map(|j| source_col(&w, j, 100)).collect();
        assert_eq!(
            cols,
            [
                None,
                Some(8),
                Some(24),
                Some(40),
                Some(56),
                Some(72),
                Some(88),
                // The last group (96..100) is short: its middle is clamped.
                Some(99),
            ]
        );
    }

    #[test]
    fn the_window_copies_its_band_of_each_sampled_a_scan() {
        let mut img = BScan::zeros(4, 10);
        for c in 0..4 {
            for (r, v) in img.a_scan_mut(c).iter_mut().enumerate() {
                *v = (10 * c + r) as u8;
            }
        }
        let w = Window {
            row0: vec![0, 2, 8, 8],
            rows: 3,
            cols: 4,
            col_offset: 1,
            decimate: 2,
            col0: 0,
        };
        let mut plane = vec![-1.0f32; 12];
        fill_window(&img, &w, &mut plane);
        // Column 0 is padding; column 1 reads A-scan 1 from row 2,
        // column 2 A-scan 3 from row 8 (the image ends after row 9);
        // column 3 is past the image.
        #[rustfmt::skip]
        let want = [
            0.0, 12.0, 38.0, 0.0,
            0.0, 13.0, 39.0, 0.0,
            0.0, 14.0, 0.0, 0.0,
        ];
        assert_eq!(plane, want);
    }

    #[test]
    fn the_retina_fit_recovers_a_quadratic_and_ignores_the_needle_above() {
        let n = 64;
        let truth = |j: f64| {
            let x = j / n as f64 - 0.5;
            300.0 + 20.0 * x + 40.0 * x * x
        };
        let mut tops: Vec<Option<usize>> = (0..n)
            .map(|j| Some(truth(j as f64).round() as usize))
            .collect();
        // The needle's top, 100+ rows above the retina, over 8 columns;
        // two shadowed columns have no top.
        for t in &mut tops[20..28] {
            *t = Some(150);
        }
        tops[40] = None;
        tops[41] = None;
        let fit = retina_fit(&tops, 1024);
        for j in 0..n {
            let e = fit(j as f64) - truth(j as f64);
            assert!(e.abs() < 0.6, "column {j}: off by {e} rows");
        }
        // No tops at all: a third of the image down.
        let fit = retina_fit(&[None; 8], 900);
        assert_eq!(fit(3.0), 300.0);
    }

    #[test]
    fn solve3_solves_and_rejects_singular_systems() {
        let x = solve3([
            [2.0, 1.0, 0.0, 4.0],
            [0.0, 0.0, 3.0, 9.0],
            [1.0, 3.0, 1.0, 10.0],
        ])
        .unwrap();
        for (got, want) in x.iter().zip([1.0, 2.0, 3.0]) {
            assert!((got - want).abs() < 1e-12, "{x:?}");
        }
        assert_eq!(
            solve3([
                [1.0, 2.0, 3.0, 1.0],
                [2.0, 4.0, 6.0, 2.0],
                [0.0, 1.0, 1.0, 0.0],
            ]),
            None
        );
    }

    #[test]
    fn the_band_follows_a_tilted_retina() {
        // 256 A-scans of 512 rows, the retina's top from row 200 at the
        // left to row 263 at the right, bright below.
        let (a_scans, rows) = (256, 512);
        let top = |c: usize| 200 + c / 4;
        let mut img = BScan::zeros(a_scans, rows);
        for c in 0..a_scans {
            let a = img.a_scan_mut(c);
            a.fill(10);
            a[top(c)..(top(c) + 120).min(rows)].fill(200);
        }
        let w = realtime_window(&[img.clone(), img], 64, 16, 16, 8);
        assert_eq!((w.rows, w.cols, w.col_offset, w.decimate), (64, 16, 0, 16));
        // The 6-row mean crosses the halfway level once half its rows are
        // tissue, 3 rows above the edge; the band starts 16 rows above that.
        for (j, &r0) in w.row0.iter().enumerate() {
            let want = top(16 * j + 8) - 3 - 16;
            assert!(
                r0.abs_diff(want) <= 1,
                "column {j}: band at {r0}, want {want}"
            );
        }
    }
}
