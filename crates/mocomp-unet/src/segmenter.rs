//! The UNet as a `Segmenter` in the loop: the 5 B-scans of a B5-scan go
//! through as one batch of raw 8-bit intensities (as the authors feed
//! them: no normalisation).
//!
//! Two modes:
//! - `Full`: the whole B-scan, width zero-padded to a multiple of the stride
//!   product (1000 -> 1024, 12 columns each side, as the authors pad).
//! - `Realtime`: a band of `band_rows` full-resolution rows (3.3 um/row kept,
//!   so the depth estimate does not degrade) placed around the retina and
//!   the needle above it, and every `decimate`-th A-scan. Each label column
//!   is written back to the A-scans it stands for; rows outside the band are
//!   background.

use burn::tensor::{Device, Tensor, TensorData};
use mocomp_core::{B5Scan, BScan, Label, LabelMap};
use mocomp_perception::{PerceptionError, Segmenter};

use crate::net::{Unet, UnetConfig};
use crate::UnetError;

/// How a B5-scan is fed to the net.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InferenceMode {
    Full,
    Realtime {
        /// Rows of the band (a multiple of the stride product).
        band_rows: usize,
        /// Rows of the band above the detected retina top (room for the
        /// needle above the ILM).
        rows_above: usize,
        /// Keep every `decimate`-th A-scan.
        decimate: usize,
        /// Redraw the needle at every A-scan, following its line to where
        /// the image says it ends (decimation blurs where the tip is).
        refine_tip: bool,
        /// Place the ILM of every A-scan on the image's own edge, at most
        /// `ILM_REFINE_ROWS` from where the net (and the interpolation
        /// between sampled A-scans) put it.
        refine_ilm: bool,
    },
}

impl InferenceMode {
    /// The default real-time mode: 352 rows (1.16 mm) starting 160 rows
    /// (528 um) above the retina (the tasks start the tip up to 400 um
    /// above the ILM, and RANSAC needs some shaft above the tip), every
    /// 16th A-scan (64 um apart, 64 input columns; the 42 G needle is
    /// ~110 um wide, so it spans 1-2 columns, and it is redrawn at every
    /// A-scan). 5 x 352 x 64 is what fits the 50 ms budget on 2 cores.
    pub const REALTIME: InferenceMode = InferenceMode::Realtime {
        band_rows: 352,
        rows_above: 160,
        decimate: 16,
        refine_tip: true,
        refine_ilm: true,
    };
}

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

/// The UNet segmenter.
pub struct UnetSegmenter {
    net: Unet,
    cfg: UnetConfig,
    device: Device,
    mode: InferenceMode,
    input: Vec<f32>,
    logits: Vec<f32>,
    argmax: Vec<u8>,
    /// Sub-row ILM and RPE tops (B-scan rows; NaN: none) of each input
    /// column of each B-scan of the last batch, `[b * cols + j]`.
    tops: Vec<[f64; 2]>,
    /// The last window used (for tests and overlays).
    pub last_window: Option<Window>,
}

impl UnetSegmenter {
    pub fn new(net: Unet, cfg: UnetConfig, mode: InferenceMode) -> Result<Self, UnetError> {
        cfg.validate()?;
        if let InferenceMode::Realtime {
            band_rows,
            decimate,
            rows_above,
            ..
        } = mode
        {
            let m = cfg.size_multiple();
            if band_rows == 0 || band_rows % m != 0 || decimate == 0 || rows_above >= band_rows {
                return Err(UnetError::Config(format!(
                    "real-time mode needs band_rows a positive multiple of {m} (got {band_rows}), \
                     rows_above < band_rows (got {rows_above}) and decimate >= 1 (got {decimate})"
                )));
            }
        }
        Ok(Self {
            net,
            cfg,
            device: crate::cpu(),
            mode,
            input: Vec::new(),
            logits: Vec::new(),
            argmax: Vec::new(),
            tops: Vec::new(),
            last_window: None,
        })
    }

    pub fn mode(&self) -> InferenceMode {
        self.mode
    }

    /// The input window for a scan of this size (band placed from `scan`).
    pub fn window(&self, bscans: &[BScan]) -> Window {
        let (a_scans, rows) = (bscans[0].a_scans(), bscans[0].rows());
        let m = self.cfg.size_multiple();
        match self.mode {
            InferenceMode::Full => {
                let cols = a_scans.div_ceil(m) * m;
                Window {
                    row0: vec![0; cols],
                    rows: rows.div_ceil(m) * m,
                    cols,
                    col_offset: (cols - a_scans) / 2,
                    decimate: 1,
                    col0: 0,
                }
            }
            InferenceMode::Realtime {
                band_rows,
                rows_above,
                decimate,
                ..
            } => realtime_window(bscans, band_rows, rows_above, decimate, m),
        }
    }

    /// Whether the A-scans between sampled ones get interpolated layers
    /// (real-time mode with lateral decimation and the redraw).
    fn interpolates(&self) -> bool {
        matches!(self.mode, InferenceMode::Realtime { refine_tip: true, decimate, .. } if decimate > 1)
    }

    /// Runs the net on a batch of B-scans; writes one label map each.
    pub fn segment_bscans(
        &mut self,
        bscans: &[BScan],
        out: &mut [LabelMap],
    ) -> Result<Window, UnetError> {
        if bscans.is_empty() || bscans.len() != out.len() {
            return Err(UnetError::Input(format!(
                "{} B-scans for {} label maps",
                bscans.len(),
                out.len()
            )));
        }
        let (a_scans, rows) = (bscans[0].a_scans(), bscans[0].rows());
        for (i, (b, l)) in bscans.iter().zip(out.iter()).enumerate() {
            if b.a_scans() != a_scans || b.rows() != rows {
                return Err(UnetError::Input(format!(
                    "B-scan {i} is {}x{}, the first is {a_scans}x{rows}",
                    b.a_scans(),
                    b.rows()
                )));
            }
            if l.a_scans() != a_scans || l.rows() != rows {
                return Err(UnetError::Input(format!(
                    "label map {i} is {}x{}, its B-scan {a_scans}x{rows}",
                    l.a_scans(),
                    l.rows()
                )));
            }
        }
        let w = self.window(bscans);
        self.run_window(bscans, &w)?;
        self.tops.clear();
        self.tops.resize(bscans.len() * w.cols, [f64::NAN; 2]);
        for (b, lab) in out.iter_mut().enumerate() {
            for col in 0..a_scans {
                lab.a_scan_mut(col).fill(0);
            }
            self.write_labels(b, &w, lab);
        }
        if self.interpolates() {
            let refine_ilm = matches!(
                self.mode,
                InferenceMode::Realtime {
                    refine_ilm: true,
                    ..
                }
            );
            for (b, (img, lab)) in bscans.iter().zip(out.iter_mut()).enumerate() {
                interpolate_layers(&w, &self.tops[b * w.cols..(b + 1) * w.cols], lab);
                Self::refine_needle(img, &w, lab);
                if refine_ilm {
                    refine_ilm_edge(img, lab);
                }
            }
        }
        self.input = Vec::new();
        self.last_window = Some(w.clone());
        Ok(w)
    }

    /// Runs the net on `w` of every B-scan; logits land in `self.logits`.
    fn run_window(&mut self, bscans: &[BScan], w: &Window) -> Result<(), UnetError> {
        let n = bscans.len();
        let (h, wc) = (w.rows, w.cols);
        self.input.clear();
        self.input.resize(n * h * wc, 0.0);
        for (b, img) in bscans.iter().enumerate() {
            fill_window(img, w, &mut self.input[b * h * wc..(b + 1) * h * wc]);
        }
        let x = Tensor::<4>::from_data(
            TensorData::new(std::mem::take(&mut self.input), [n, 1, h, wc]),
            &self.device,
        );
        let y = self.net.forward(x);
        self.logits = y
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| UnetError::Input(format!("reading logits: {e:?}")))?;
        if self.logits.len() != n * self.cfg.out_channels * h * wc {
            return Err(UnetError::Input("logits have the wrong size".into()));
        }
        Ok(())
    }

    /// Writes the argmax of B-scan `b`'s logits for window `w` into `lab`
    /// (each input column to the A-scans it stands for; only the rows of
    /// the window are touched).
    fn write_labels(&mut self, b: usize, w: &Window, lab: &mut LabelMap) {
        let k = self.cfg.out_channels;
        let (h, wc) = (w.rows, w.cols);
        let plane = h * wc;
        let (a_scans, rows) = (lab.a_scans(), lab.rows());
        let lg = &self.logits[b * k * plane..(b + 1) * k * plane];
        // Argmax once per input column (row-major pass over the logits),
        // then copied to every A-scan the column stands for.
        self.argmax.clear();
        self.argmax.resize(plane, 0);
        for (p, a) in self.argmax.iter_mut().enumerate() {
            let mut best = 0u8;
            let mut bv = lg[p];
            for c in 1..k {
                let v = lg[c * plane + p];
                if v > bv {
                    bv = v;
                    best = c as u8;
                }
            }
            *a = best;
        }
        // Sub-row tops, for the A-scans interpolated between samples.
        if self.interpolates() {
            for j in 0..wc {
                let t = &mut self.tops[b * wc + j];
                for (i, cls) in [Label::Ilm, Label::Rpe].into_iter().enumerate() {
                    t[i] = subrow_top(&self.argmax, lg, wc, j, cls as u8) + w.row0[j] as f64;
                }
            }
        }
        let last = (w.col0 + (wc - w.col_offset) * w.decimate).min(a_scans);
        for col in w.col0..last {
            let j = w.col_offset + (col - w.col0) / w.decimate;
            if j >= wc {
                break;
            }
            let dst = lab.a_scan_mut(col);
            let r0 = w.row0[j];
            let r_end = (r0 + h).min(rows);
            for (r, d) in dst.iter_mut().enumerate().take(r_end).skip(r0) {
                *d = self.argmax[(r - r0) * wc + j];
            }
        }
    }

    /// Redraws the needle at every A-scan from the decimated labels: the
    /// top surface is interpolated linearly between sampled A-scans, and at
    /// the tip end it is followed along the needle's line, A-scan by A-scan,
    /// while the image shows the needle (as bright as its labelled top,
    /// and the metal's shadow below; at most 1.5 sampling steps):
    /// decimation alone leaves the tip up to one step (8 A-scans, ~13 rows
    /// along a 31 degree needle) short. Before that, only the samples one
    /// straight needle explains are kept (`keep_needle_run`), and none
    /// unless the needle comes into view from above or a side
    /// (`comes_from_above`).
    fn refine_needle(img: &BScan, w: &Window, lab: &mut LabelMap) {
        const BAND: usize = 8;
        let needle = Label::Needle as u8;
        let (a_scans, rows) = (lab.a_scans(), lab.rows());
        let d = w.decimate;
        let mut pts: Vec<(usize, usize)> = Vec::with_capacity(w.cols);
        for j in 0..w.cols {
            if let Some(c) = source_col(w, j, a_scans) {
                if let Some(r) = lab.top_row(c, Label::Needle) {
                    pts.push((c, r));
                }
            }
        }
        if pts.is_empty() {
            return;
        }
        // The needle's brightness: its labelled tops' median, times 0.6.
        let mut lvl: Vec<u8> = pts
            .iter()
            .map(|&(c, r)| img.a_scan(c)[r.min(rows - 1)])
            .collect();
        lvl.sort_unstable();
        let thr = (lvl[lvl.len() / 2] as f64 * 0.6) as u8;
        let bright = |c: usize, r: usize| -> bool {
            let a = img.a_scan(c);
            let r = r.min(rows - 1);
            a[r.saturating_sub(1)..(r + 3).min(rows)]
                .iter()
                .any(|&v| v >= thr)
        };
        // The metal is opaque: below its bright band an A-scan through the
        // needle is dark, in the vitreous and in tissue alike. Past the tip
        // inside the retina the line runs through tissue as bright as the
        // needle's threshold, but not shadowed.
        let shadowed = |c: usize, r: usize| -> bool {
            let lo = r + BAND + 2;
            let hi = (lo + 8).min(rows);
            if lo >= hi {
                return true;
            }
            let a = &img.a_scan(c)[lo..hi];
            let mean = a.iter().map(|&v| v as u32).sum::<u32>() / a.len() as u32;
            mean < thr as u32 / 2
        };
        // On the needle: bright, and shadowed below.
        let on_needle = |c: usize, r: usize| bright(c, r) && shadowed(c, r);
        keep_needle_run(&mut pts, d, on_needle);
        for c in 0..a_scans {
            for v in lab.a_scan_mut(c).iter_mut().filter(|v| **v == needle) {
                *v = 0;
            }
        }
        if !comes_from_above(&pts, w, a_scans) {
            return;
        }
        let draw = |lab: &mut LabelMap, c: usize, r: usize| {
            let a = lab.a_scan_mut(c);
            let end = (r + BAND).min(rows);
            a[r.min(end)..end].fill(needle);
        };
        for (i, &(c, r)) in pts.iter().enumerate() {
            draw(lab, c, r);
            if let Some(&(c2, r2)) = pts.get(i + 1) {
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
        // Tip end: the deepest sampled point and its sampled neighbour.
        let (ti, &(ct, rt)) = pts
            .iter()
            .enumerate()
            .max_by_key(|(_, p)| p.1)
            .unwrap_or((0, &pts[0]));
        let nb = [ti.checked_sub(1), Some(ti + 1)]
            .into_iter()
            .flatten()
            .filter_map(|k| pts.get(k))
            .find(|p| p.0.abs_diff(ct) <= d && p.1 < rt);
        let Some(&(cn, rn)) = nb else {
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
            if !on_needle(c, r) {
                break;
            }
            draw(lab, c, r);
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
fn refine_ilm_edge(img: &BScan, lab: &mut LabelMap) {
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
fn keep_needle_run(
    pts: &mut Vec<(usize, usize)>,
    d: usize,
    on_needle: impl Fn(usize, usize) -> bool,
) {
    let linked = |a: (usize, usize), b: (usize, usize)| -> bool {
        if b.0 - a.0 > d || b.0 - a.0 < 2 {
            return true;
        }
        let inner = b.0 - a.0 - 1;
        let lit = (a.0 + 1..b.0)
            .filter(|&cc| {
                let t = (cc - a.0) as f64 / (b.0 - a.0) as f64;
                let r = (a.1 as f64 + t * (b.1 as f64 - a.1 as f64)).round() as usize;
                on_needle(cc, r)
            })
            .count();
        2 * lit >= inner
    };
    // Best run so far: (start, end, top row); runs are split at dark links.
    let (mut best, mut start) = ((0usize, 0usize, usize::MAX), 0usize);
    for i in 0..pts.len() {
        let ends = i + 1 == pts.len() || !linked(pts[i], pts[i + 1]);
        if !ends {
            continue;
        }
        let top = pts[start..=i]
            .iter()
            .map(|p| p.1)
            .min()
            .unwrap_or(usize::MAX);
        let (n, bn) = (i + 1 - start, best.1 - best.0);
        if n > bn || (n == bn && top < best.2) {
            best = (start, i + 1, top);
        }
        start = i + 1;
    }
    if best.1 - best.0 < pts.len() {
        pts.truncate(best.1);
        pts.drain(..best.0);
    }
}

/// Whether the needle's kept samples (ascending columns) come into view
/// from above, as a needle held from outside the eye does: the shallowest
/// sample lies within one sampling step along the needle's own slope (plus
/// 8 rows) of the window's top at its column, or the needle reaches a side
/// of the image. A run that starts in mid-image (a lone sample on the ILM
/// at the shadow's edge, while the real tip is at or above the image's
/// top) is not a needle.
fn comes_from_above(pts: &[(usize, usize)], w: &Window, a_scans: usize) -> bool {
    let d = w.decimate.max(1);
    let slope = pts
        .windows(2)
        .map(|p| p[1].1.abs_diff(p[0].1) as f64 / (p[1].0 - p[0].0).max(1) as f64)
        .fold(0.0, f64::max);
    let reach = (slope * d as f64).ceil() as usize + 8;
    pts.iter().any(|&(c, r)| {
        let j = (w.col_offset + c.saturating_sub(w.col0) / d).min(w.row0.len() - 1);
        r <= w.row0[j] + reach || c < d || c + d >= a_scans
    })
}

/// Sub-row top of class `cls` in window column `j` (window rows; NaN if
/// absent): the zero crossing of (logit of `cls` - logit of the class
/// labelled just above) between the first row labelled `cls` and the row
/// above, + 0.5, so that a crossing halfway between the rows gives the
/// integer top row back. The net's output is smooth across columns: its
/// integer tops move in whole-row steps over hundreds of A-scans at once,
/// a quantisation that averaging over columns cannot remove.
fn subrow_top(argmax: &[u8], lg: &[f32], wc: usize, j: usize, cls: u8) -> f64 {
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

/// Between two sampled A-scans that both have an ILM, the A-scans in
/// between get the ILM and RPE top rows interpolated linearly
/// from the samples' sub-row tops (`tops`, per input column) and quantised
/// with [`dither`] (instead of the nearest sample's integer row, a
/// staircase that costs the per-B-scan template registration its sub-row
/// accuracy). Labels follow the twin's convention: ILM from the ILM row to
/// the RPE row, an 8-row RPE band.
fn interpolate_layers(w: &Window, tops: &[[f64; 2]], lab: &mut LabelMap) {
    const RPE_BAND: usize = 8;
    if w.decimate < 2 {
        return;
    }
    let (a_scans, rows) = (lab.a_scans(), lab.rows());
    let top = |v: f64| v.is_finite().then_some(v);
    let samples: Vec<(usize, Option<f64>, Option<f64>)> = (0..w.cols)
        .filter_map(|j| source_col(w, j, a_scans).map(|c| (c, top(tops[j][0]), top(tops[j][1]))))
        .collect();
    for pair in samples.windows(2) {
        let ((c0, Some(i0), r0), (c1, Some(i1), r1)) = (pair[0], pair[1]) else {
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

/// The real-time window for these B-scans: per input column, `band_rows`
/// rows starting `rows_above` above the retina's top surface there (the
/// 70th percentile over +-15 sampled A-scans of each column's first bright
/// row, so the needle above the retina does not pull it up); every `decimate`-th A-scan; width padded to a multiple of `multiple`.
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

/// A robust quadratic fit of the retina's top surface over the sampled
/// A-scans: start level at the 70th percentile of the tops (the needle,
/// always above the retina, pulls a mean up), then four rounds of
/// least squares keeping points from 25 rows above to 60 rows below the
/// current fit. The eye's curvature (~50 rows over 4 mm) and tilt fit a
/// quadratic; the needle's points fall out as too high.
fn retina_fit(tops: &[Option<usize>], rows: usize) -> impl Fn(f64) -> f64 {
    let pts: Vec<(f64, f64)> = tops
        .iter()
        .enumerate()
        .filter_map(|(j, t)| t.map(|t| (j as f64, t as f64)))
        .collect();
    let mut coef = [rows as f64 / 3.0, 0.0, 0.0];
    if !pts.is_empty() {
        let mut ys: Vec<f64> = pts.iter().map(|p| p.1).collect();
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
        for &(j, y) in &pts {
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
    let thr = (lo + hi.saturating_sub(lo) / 2) as f32;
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

/// Copies the window of `img` into `plane` (`w.rows x w.cols`, row-major,
/// zeros outside the image).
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

/// The A-scan an input column reads, if any (padding columns read none).
pub fn source_col(w: &Window, j: usize, a_scans: usize) -> Option<usize> {
    let jj = j.checked_sub(w.col_offset)?;
    let start = w.col0 + jj * w.decimate;
    if start >= a_scans {
        return None;
    }
    Some((start + w.decimate / 2).min(a_scans - 1))
}

impl Segmenter for UnetSegmenter {
    fn name(&self) -> &'static str {
        match self.mode {
            InferenceMode::Full => "unet-full",
            InferenceMode::Realtime { decimate: 1, .. } => "unet-band",
            InferenceMode::Realtime { .. } => "unet",
        }
    }
    fn segment(&mut self, scan: &B5Scan, out: &mut [LabelMap]) -> Result<(), PerceptionError> {
        self.segment_bscans(&scan.bscans, out)
            .map(|_| ())
            .map_err(|e| PerceptionError::BadScan(e.to_string()))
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

    /// A B-scan with a bright needle from the top (row 0 at A-scan 200,
    /// 1.5 rows per A-scan) to its tip at A-scan `tip_col`, and a bright
    /// retina from row 300 right of A-scan 340; the decimated labels mark
    /// the needle's top at the sampled A-scans it crosses and, spuriously,
    /// at the sampled A-scan `lone` on the ILM.
    fn needle_scene(tip_col: usize, lone: usize) -> (BScan, Window, LabelMap) {
        let (a_scans, rows, d) = (1000, 1024, 16);
        let mut img = BScan::zeros(a_scans, rows);
        let mut lab = LabelMap::zeros(a_scans, rows);
        let needle_row = |c: usize| ((c as f64 - 200.0) * 1.5).round() as usize;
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
        UnetSegmenter::refine_needle(&img, &w, &mut lab);
        let (c, r) = deepest_needle(&lab).unwrap();
        assert!(
            c.abs_diff(330) <= 2 && r.abs_diff(195) <= 3,
            "tip at ({c}, {r})"
        );
        assert!(lab.top_row(344, Label::Needle).is_none());
    }

    #[test]
    fn a_needle_that_does_not_come_from_above_is_no_needle() {
        // The needle is above the image (no sample on it); only the
        // spurious sample on the ILM is labelled.
        let (img, w, mut lab) = needle_scene(0, 344);
        UnetSegmenter::refine_needle(&img, &w, &mut lab);
        assert_eq!(deepest_needle(&lab), None);
        // The same lone sample at the image's side is kept: a needle may
        // come in from a side.
        let (img, w, mut lab) = needle_scene(0, 8);
        UnetSegmenter::refine_needle(&img, &w, &mut lab);
        assert!(deepest_needle(&lab).is_some());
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

    #[test]
    fn interpolated_a_scans_keep_a_flat_sub_row_surface_on_average() {
        // Samples every 16th A-scan, all with their ILM top at 100.3 rows
        // and the RPE at 180.7: an integer label map of a flat surface.
        let (a_scans, rows, d) = (1000, 256, 16);
        let w = Window {
            row0: vec![0; 64],
            rows,
            cols: 64,
            col_offset: 0,
            decimate: d,
            col0: 0,
        };
        let tops = vec![[100.3, 180.7]; 64];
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
}
