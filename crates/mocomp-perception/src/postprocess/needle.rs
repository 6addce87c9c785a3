//! The needle of a decimated segmentation: its sampled tops checked
//! against the image, then redrawn at every A-scan up to where the image
//! says its tip is.

use mocomp_core::{BScan, Label, LabelMap};

use super::window::{source_col, Window};

/// Rows of the needle's band as drawn (the twin's top band).
const BAND: usize = 8;

/// The needle's top at one A-scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct NeedlePoint {
    col: usize,
    row: usize,
}

/// Redraws the needle at every A-scan from the decimated labels: the
/// top surface is interpolated linearly between sampled A-scans, and at
/// the tip end it is followed along the needle's line, A-scan by A-scan,
/// while the image shows the needle (as bright as its labelled top,
/// and the metal's shadow below; at most 1.5 sampling steps). Why:
/// decimation alone leaves the tip up to one step (8 A-scans, ~13 rows
/// along a 31 degree needle) short. Before that, only the samples one
/// straight needle explains are kept (`keep_needle_run`), and none
/// unless the needle comes into view from above or a side
/// (`comes_from_above`).
pub fn refine_needle(img: &BScan, w: &Window, lab: &mut LabelMap) {
    let needle = Label::Needle as u8;
    let a_scans = lab.a_scans();
    let d = w.decimate;
    let mut pts = sampled_tops(w, lab);
    if pts.is_empty() {
        return;
    }
    let look = NeedleLook::new(img, lab.rows(), &pts);
    keep_needle_run(&mut pts, d, |c, r| look.on_needle(c, r));
    for c in 0..a_scans {
        for v in lab.a_scan_mut(c).iter_mut().filter(|v| **v == needle) {
            *v = 0;
        }
    }
    if !comes_from_above(&pts, w, a_scans) {
        return;
    }
    draw_between_samples(lab, &pts, d);
    extend_tip(lab, &pts, d, &look);
}

/// The needle's labelled top at each sampled A-scan (ascending columns).
fn sampled_tops(w: &Window, lab: &LabelMap) -> Vec<NeedlePoint> {
    let a_scans = lab.a_scans();
    let mut pts = Vec::with_capacity(w.cols);
    for j in 0..w.cols {
        if let Some(col) = source_col(w, j, a_scans) {
            if let Some(row) = lab.top_row(col, Label::Needle) {
                pts.push(NeedlePoint { col, row });
            }
        }
    }
    pts
}

/// What the needle looks like in this B-scan: a bright band with the
/// metal's shadow below it.
struct NeedleLook<'a> {
    img: &'a BScan,
    rows: usize,
    /// The needle's brightness: its labelled tops' median, times 0.6.
    thr: u8,
}

impl<'a> NeedleLook<'a> {
    fn new(img: &'a BScan, rows: usize, pts: &[NeedlePoint]) -> Self {
        let mut lvl: Vec<u8> = pts
            .iter()
            .map(|p| img.a_scan(p.col)[p.row.min(rows - 1)])
            .collect();
        lvl.sort_unstable();
        let thr = (lvl[lvl.len() / 2] as f64 * 0.6) as u8;
        Self { img, rows, thr }
    }

    /// Whether A-scan `c` is as bright as the needle near row `r`.
    fn bright(&self, c: usize, r: usize) -> bool {
        let rows = self.rows;
        let a = self.img.a_scan(c);
        let r = r.min(rows - 1);
        a[r.saturating_sub(1)..(r + 3).min(rows)]
            .iter()
            .any(|&v| v >= self.thr)
    }

    /// The metal is opaque: below its bright band an A-scan through the
    /// needle is dark, in the vitreous and in tissue alike. Past the tip
    /// inside the retina the line runs through tissue as bright as the
    /// needle's threshold, but not shadowed.
    fn shadowed(&self, c: usize, r: usize) -> bool {
        let lo = r + BAND + 2;
        let hi = (lo + 8).min(self.rows);
        if lo >= hi {
            return true;
        }
        let a = &self.img.a_scan(c)[lo..hi];
        let mean = a.iter().map(|&v| v as u32).sum::<u32>() / a.len() as u32;
        mean < self.thr as u32 / 2
    }

    /// On the needle: bright, and shadowed below.
    fn on_needle(&self, c: usize, r: usize) -> bool {
        self.bright(c, r) && self.shadowed(c, r)
    }
}

/// Labels the needle's band from row `r` down at A-scan `c`.
fn draw(lab: &mut LabelMap, c: usize, r: usize) {
    let rows = lab.rows();
    let a = lab.a_scan_mut(c);
    let end = (r + BAND).min(rows);
    a[r.min(end)..end].fill(Label::Needle as u8);
}

/// Draws the kept samples and, between neighbours at most `d` A-scans
/// apart, the straight line joining them.
fn draw_between_samples(lab: &mut LabelMap, pts: &[NeedlePoint], d: usize) {
    for (i, p) in pts.iter().enumerate() {
        let (c, r) = (p.col, p.row);
        draw(lab, c, r);
        if let Some(q) = pts.get(i + 1) {
            let (c2, r2) = (q.col, q.row);
            if c2 - c <= d {
                for cc in c + 1..c2 {
                    let t = (cc - c) as f64 / (c2 - c) as f64;
                    draw(
                        lab,
                        cc,
                        (r as f64 + t * (r2 as f64 - r as f64)).round() as usize,
                    );
                }
            }
        }
    }
}

/// Follows the needle past its deepest sample along the line from the
/// sampled neighbour above it, A-scan by A-scan, for at most 1.5 sampling
/// steps and while the image shows the needle there.
fn extend_tip(lab: &mut LabelMap, pts: &[NeedlePoint], d: usize, look: &NeedleLook) {
    let (a_scans, rows) = (lab.a_scans(), lab.rows());
    // Tip end: the deepest sampled point and its sampled neighbour.
    let (ti, tip) = pts
        .iter()
        .enumerate()
        .max_by_key(|(_, p)| p.row)
        .unwrap_or((0, &pts[0]));
    let (ct, rt) = (tip.col, tip.row);
    let nb = [ti.checked_sub(1), Some(ti + 1)]
        .into_iter()
        .flatten()
        .filter_map(|k| pts.get(k))
        .find(|p| p.col.abs_diff(ct) <= d && p.row < rt);
    let Some(&NeedlePoint { col: cn, row: rn }) = nb else {
        return;
    };
    let slope = (rt as f64 - rn as f64) / (ct as f64 - cn as f64);
    let step: isize = if ct > cn { 1 } else { -1 };
    for k in 1..=(d + d / 2) as isize {
        let c = ct as isize + step * k;
        if c < 0 || c >= a_scans as isize {
            break;
        }
        let r = (rt as f64 + slope * (step * k) as f64).round();
        if r < 0.0 || r >= rows as f64 {
            break;
        }
        let (c, r) = (c as usize, r as usize);
        if !look.on_needle(c, r) {
            break;
        }
        draw(lab, c, r);
    }
}

/// A run of consecutive samples, `pts[start..end]`, whose shallowest top
/// is at row `top`.
#[derive(Debug, Clone, Copy)]
struct Run {
    start: usize,
    end: usize,
    top: usize,
}

/// Keeps the needle's sampled tops (ascending columns) that one straight
/// needle explains: two neighbouring samples (at most `d` A-scans apart)
/// are one needle only if the image shows the needle (`on_needle(col,
/// row)`: bright, shadowed below) on the line between them in at least
/// half the A-scans in between.
/// Where a link is dark the samples split into runs; the run with the most
/// samples is kept (on a tie, the one reaching highest: the shaft comes
/// from above). Why: with the tip near the image's top the net may label a
/// lone needle sample on the bright ILM at the shadow's edge; joined to the
/// shaft it became a steep line through the dark vitreous and a tip 100+
/// rows too deep (paper-fig4a seed 13), which the no-go rule acted on.
fn keep_needle_run(pts: &mut Vec<NeedlePoint>, d: usize, on_needle: impl Fn(usize, usize) -> bool) {
    let linked = |a: NeedlePoint, b: NeedlePoint| -> bool {
        if b.col - a.col > d || b.col - a.col < 2 {
            return true;
        }
        let inner = b.col - a.col - 1;
        let lit = (a.col + 1..b.col)
            .filter(|&cc| {
                let t = (cc - a.col) as f64 / (b.col - a.col) as f64;
                let r = (a.row as f64 + t * (b.row as f64 - a.row as f64)).round() as usize;
                on_needle(cc, r)
            })
            .count();
        2 * lit >= inner
    };
    // Runs are split at dark links.
    let mut best = Run {
        start: 0,
        end: 0,
        top: usize::MAX,
    };
    let mut start = 0usize;
    for i in 0..pts.len() {
        let ends = i + 1 == pts.len() || !linked(pts[i], pts[i + 1]);
        if !ends {
            continue;
        }
        let top = pts[start..=i]
            .iter()
            .map(|p| p.row)
            .min()
            .unwrap_or(usize::MAX);
        let (n, bn) = (i + 1 - start, best.end - best.start);
        if n > bn || (n == bn && top < best.top) {
            best = Run {
                start,
                end: i + 1,
                top,
            };
        }
        start = i + 1;
    }
    if best.end - best.start < pts.len() {
        pts.truncate(best.end);
        pts.drain(..best.start);
    }
}

/// Whether the needle's kept samples (ascending columns) come into view
/// from above, as a needle held from outside the eye does: the shallowest
/// sample lies within one sampling step along the needle's own slope (plus
/// 8 rows) of the window's top at its column, or the needle reaches a side
/// of the image. Why: a run that starts in mid-image (a lone sample on the
/// ILM at the shadow's edge, while the real tip is at or above the image's
/// top) is not a needle.
fn comes_from_above(pts: &[NeedlePoint], w: &Window, a_scans: usize) -> bool {
    let d = w.decimate.max(1);
    let slope = pts
        .windows(2)
        .map(|p| p[1].row.abs_diff(p[0].row) as f64 / (p[1].col - p[0].col).max(1) as f64)
        .fold(0.0, f64::max);
    let reach = (slope * d as f64).ceil() as usize + 8;
    pts.iter().any(|&NeedlePoint { col: c, row: r }| {
        let j = (w.col_offset + c.saturating_sub(w.col0) / d).min(w.row0.len() - 1);
        r <= w.row0[j] + reach || c < d || c + d >= a_scans
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(col: usize, row: usize) -> NeedlePoint {
        NeedlePoint { col, row }
    }

    /// A B-scan with a bright needle from the top (row 0 at A-scan 200,
    /// 1.5 rows per A-scan) to its tip at A-scan `tip_col`, and a bright
    /// retina from row 300 right of A-scan 340; the decimated labels mark
    /// the needle's top at the sampled A-scans it crosses and, spuriously,
    /// at the sampled A-scan `lone` on the ILM.
    fn needle_scene(tip_col: usize, lone: usize) -> (BScan, Window, LabelMap) {
        let (a_scans, rows, d) = (1000, 1024, 16);
        let mut img = BScan::zeros(a_scans, rows);
        let mut lab = LabelMap::zeros(a_scans, rows);
        for c in 0..a_scans {
            let a = img.a_scan_mut(c);
            a.fill(20);
            if c > 340 {
                a[300..400].fill(150);
            }
            if (200..=tip_col).contains(&c) {
                let r = needle_row(c);
                a[r..r + 4].fill(220);
            }
        }
        let w = Window {
            row0: vec![0; 64],
            rows: 352,
            cols: 64,
            col_offset: 0,
            decimate: d,
            col0: 0,
        };
        for c in (0..64).filter_map(|j| source_col(&w, j, a_scans)) {
            if (200..=tip_col).contains(&c) {
                let r = needle_row(c);
                lab.a_scan_mut(c)[r..r + 4].fill(Label::Needle as u8);
            }
        }
        lab.a_scan_mut(lone)[300..304].fill(Label::Needle as u8);
        (img, w, lab)
    }

    fn needle_row(c: usize) -> usize {
        ((c as f64 - 200.0) * 1.5).round() as usize
    }

    fn deepest_needle(lab: &LabelMap) -> Option<(usize, usize)> {
        (0..lab.a_scans())
            .filter_map(|c| lab.top_row(c, Label::Needle).map(|r| (c, r)))
            .max_by_key(|p| p.1)
    }

    #[test]
    fn a_lone_needle_sample_off_the_shaft_is_dropped() {
        // Samples at A-scans 8, 24, ...: the needle crosses 200..=330, the
        // spurious sample sits at 344 on the retina, 90 rows below the tip.
        let (img, w, mut lab) = needle_scene(330, 344);
        refine_needle(&img, &w, &mut lab);
        let (c, r) = deepest_needle(&lab).unwrap();
        assert!(
            c.abs_diff(330) <= 2 && r.abs_diff(195) <= 3,
            "tip at ({c}, {r})"
        );
        assert!(lab.top_row(344, Label::Needle).is_none());
    }

    #[test]
    fn the_needle_is_drawn_at_every_a_scan_along_its_line() {
        // The last sample on the needle is A-scan 328; the image shows
        // the needle on to 330, and the redraw follows it there.
        let (img, w, mut lab) = needle_scene(330, 344);
        refine_needle(&img, &w, &mut lab);
        for c in 200..=330 {
            let r = lab.top_row(c, Label::Needle);
            assert!(
                r.is_some_and(|r| r.abs_diff(needle_row(c)) <= 1),
                "A-scan {c}: needle top {r:?}, drawn at {}",
                needle_row(c)
            );
            // An 8-row band.
            let n = lab.a_scan(c).iter().filter(|&&v| v == Label::Needle as u8);
            assert_eq!(n.count(), BAND, "A-scan {c}");
        }
        // Not past the tip, nor before the shaft enters the image.
        assert_eq!(lab.top_row(199, Label::Needle), None);
        assert!((331..1000).all(|c| lab.top_row(c, Label::Needle).is_none()));
    }

    #[test]
    fn a_needle_that_does_not_come_from_above_is_no_needle() {
        // The needle is above the image (no sample on it); only the
        // spurious sample on the ILM is labelled.
        let (img, w, mut lab) = needle_scene(0, 344);
        refine_needle(&img, &w, &mut lab);
        assert_eq!(deepest_needle(&lab), None);
        // The same lone sample at the image's side is kept: a needle may
        // come in from a side.
        let (img, w, mut lab) = needle_scene(0, 8);
        refine_needle(&img, &w, &mut lab);
        assert!(deepest_needle(&lab).is_some());
    }

    #[test]
    fn the_longest_lit_run_of_samples_is_kept() {
        // Three samples on a line the image shows, then a sample 170 rows
        // deeper: the line to it crosses the dark vitreous.
        let mut pts = vec![p(8, 14), p(24, 22), p(40, 30), p(56, 200)];
        keep_needle_run(&mut pts, 16, |_, r| r < 100);
        assert_eq!(pts, [p(8, 14), p(24, 22), p(40, 30)]);
        // All links lit: all kept.
        let mut pts = vec![p(8, 14), p(24, 22), p(40, 30)];
        keep_needle_run(&mut pts, 16, |_, _| true);
        assert_eq!(pts.len(), 3);
    }

    #[test]
    fn of_two_equal_runs_the_one_reaching_highest_is_kept() {
        // Two 2-sample runs split by a dark link: the shaft comes from
        // above, so the run at rows 20..28 wins over the one at 100..108.
        let lit = |_: usize, r: usize| !(50..100).contains(&r);
        let mut pts = vec![p(8, 100), p(24, 108), p(40, 20), p(56, 28)];
        keep_needle_run(&mut pts, 16, lit);
        assert_eq!(pts, [p(40, 20), p(56, 28)]);
        // Samples more than a step apart are not checked: one run.
        let mut pts = vec![p(8, 100), p(40, 20)];
        keep_needle_run(&mut pts, 16, |_, _| false);
        assert_eq!(pts.len(), 2);
    }

    #[test]
    fn a_needle_comes_from_the_window_top_or_a_side() {
        let mut w = Window {
            row0: vec![0; 64],
            rows: 352,
            cols: 64,
            col_offset: 0,
            decimate: 16,
            col0: 0,
        };
        // Slope 10 rows per 16 A-scans: reach ceil(10) + 8 = 18 rows.
        assert!(comes_from_above(&[p(200, 18), p(216, 28)], &w, 1000));
        assert!(!comes_from_above(&[p(200, 19), p(216, 29)], &w, 1000));
        // Starting in mid-image, but at a side of the image.
        assert!(comes_from_above(&[p(8, 300)], &w, 1000));
        assert!(comes_from_above(&[p(990, 300)], &w, 1000));
        // The window's top follows the retina: reach counts from there.
        w.row0[12] = 290;
        assert!(comes_from_above(&[p(200, 298)], &w, 1000));
        assert!(!comes_from_above(&[p(200, 299)], &w, 1000));
    }
}
