//! A classical, training-free B-scan segmenter.
//!
//! Per A-scan, on a speckle-reduced copy (5 A-scans x 5 rows box mean):
//! - needle: the first very bright axial run (3-row mean >= `needle_level`)
//!   followed by a dark shadow (metal is opaque) — found on the raw A-scan so
//!   the steep needle edge is not smeared laterally;
//! - ILM: the first strong, persistent rise above the noise floor (vitreous
//!   is dark), searched above the needle if there is one;
//! - RPE: the brightest band 85..215 rows below the ILM (the RPE is the most
//!   hyper-reflective retinal layer).
//!
//! Each edge is placed at the half-maximum crossing between the level above
//! and the peak below, interpolated to sub-row precision; a surface at
//! fractional row `f` labels rows `>= ceil(f)` (the twin's convention). A
//! lateral median filter then removes isolated outliers. Thresholds adapt to
//! the image (noise floor and tissue level from percentiles), so the same
//! code runs on real 8-bit B-scans.

use crate::{check_bscan, check_buffers, PerceptionError, Segmenter};
use mocomp_core::{parallel_for_each, B5Scan, BScan, Label, LabelMap};

/// Tunable parameters of the classical segmenter.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassicalParams {
    /// Minimum rise of the ILM above the floor, grey levels.
    pub ilm_min_rise: f32,
    /// RPE search window below the ILM, rows.
    pub rpe_window_rows: [usize; 2],
    /// 3-row mean that marks the needle's specular surface, grey levels.
    pub needle_level: f32,
    /// Shadow test: mean below the needle at most floor + this.
    pub shadow_margin: f32,
    /// Lateral median window for outlier removal, A-scans (odd).
    pub median_window: usize,
    /// Points farther than this from the lateral median are dropped, rows.
    pub outlier_rows: f32,
    /// Label band thickness written for the needle and the RPE, rows.
    pub band_rows: usize,
}

impl Default for ClassicalParams {
    fn default() -> Self {
        Self {
            ilm_min_rise: 35.0,
            rpe_window_rows: [85, 215],
            needle_level: 200.0,
            shadow_margin: 22.0,
            median_window: 31,
            outlier_rows: 8.0,
            band_rows: 5,
        }
    }
}

/// Per-B-scan scratch space (allocated once).
#[derive(Debug, Clone, Default)]
struct Scratch {
    lat: Vec<u16>,
    s: Vec<u16>,
    pre: Vec<u32>,
    ilm: Vec<f32>,
    rpe: Vec<f32>,
    needle: Vec<f32>,
    med: Vec<f32>,
    hist: Vec<u32>,
}

/// The classical segmenter (see the module docs).
pub struct ClassicalSegmenter {
    p: ClassicalParams,
    scratch: Vec<Scratch>,
    threads: usize,
}

impl ClassicalSegmenter {
    /// A segmenter with the given parameters.
    pub fn new(p: ClassicalParams) -> Self {
        Self {
            p,
            scratch: Vec::new(),
            threads: 2,
        }
    }

    /// Segments one B-scan into `out` (also used for single images).
    pub fn segment_bscan(
        &mut self,
        img: &BScan,
        out: &mut LabelMap,
    ) -> Result<(), PerceptionError> {
        if img.a_scans() != out.a_scans() || img.rows() != out.rows() {
            return Err(PerceptionError::Buffers(
                "image and label sizes differ".into(),
            ));
        }
        if self.scratch.is_empty() {
            self.scratch.push(Scratch::default());
        }
        segment_one(&self.p, img, &mut self.scratch[0], out);
        Ok(())
    }
}

impl Default for ClassicalSegmenter {
    fn default() -> Self {
        Self::new(ClassicalParams::default())
    }
}

impl Segmenter for ClassicalSegmenter {
    fn name(&self) -> &'static str {
        "classical"
    }
    fn segment(&mut self, scan: &B5Scan, out: &mut [LabelMap]) -> Result<(), PerceptionError> {
        check_buffers(scan, out)?;
        for b in &scan.bscans {
            check_size(b)?;
        }
        self.scratch
            .resize_with(scan.bscans.len(), Scratch::default);
        let p = &self.p;
        let jobs: Vec<_> = scan
            .bscans
            .iter()
            .zip(self.scratch.iter_mut())
            .zip(out.iter_mut())
            .collect();
        parallel_for_each(jobs, self.threads, |((img, sc), lab)| {
            segment_one(p, img, sc, lab)
        });
        Ok(())
    }
    fn streams(&self) -> bool {
        true
    }
    fn segment_bscan(
        &mut self,
        scan: &B5Scan,
        b: usize,
        out: &mut LabelMap,
    ) -> Result<(), PerceptionError> {
        let img = &scan.bscans[check_bscan(scan, b, out)?];
        check_size(img)?;
        if self.scratch.is_empty() {
            self.scratch.push(Scratch::default());
        }
        segment_one(&self.p, img, &mut self.scratch[0], out);
        Ok(())
    }
}

/// The smallest B-scan the filters below work on.
fn check_size(b: &BScan) -> Result<(), PerceptionError> {
    if b.rows() < 64 || b.a_scans() < 8 {
        return Err(PerceptionError::BadScan(format!(
            "B-scan of {} A-scans x {} rows is too small",
            b.a_scans(),
            b.rows()
        )));
    }
    Ok(())
}

/// The image's noise floor and the ILM's least rise above it.
struct Levels {
    floor: f32,
    rise: f32,
}

/// Noise floor and tissue level from a sparse histogram of the image.
fn levels(p: &ClassicalParams, img: &BScan, hist: &mut Vec<u32>) -> Levels {
    hist.clear();
    hist.resize(256, 0);
    let mut n = 0u32;
    for c in (0..img.a_scans()).step_by(3) {
        for &v in img.a_scan(c).iter().step_by(2) {
            hist[v as usize] += 1;
            n += 1;
        }
    }
    let pct = |h: &[u32], q: f64| {
        let target = (q * n as f64) as u32;
        let mut acc = 0;
        for (i, &k) in h.iter().enumerate() {
            acc += k;
            if acc > target {
                return i as f32;
            }
        }
        255.0
    };
    // Mean of the darkest 40%: the vitreous / shadow level of the box mean.
    let p40 = pct(hist, 0.4) as usize;
    let (mut sum, mut cnt) = (0.0f64, 0.0f64);
    for (i, &k) in hist.iter().enumerate().take(p40 + 1) {
        sum += i as f64 * k as f64;
        cnt += k as f64;
    }
    let floor = (sum / cnt.max(1.0)) as f32 + 4.0;
    let tissue = pct(hist, 0.97);
    Levels {
        floor,
        rise: p.ilm_min_rise.max(0.22 * (tissue - floor)),
    }
}

/// Axial 5-row box on the lateral sums: S = sum of 25 pixels (u16),
/// written as shifted adds so that it vectorises.
fn axial_box(lat: &[u16], s: &mut [u16]) {
    let n = lat.len();
    let taps = lat[0..n - 4]
        .iter()
        .zip(&lat[1..n - 3])
        .zip(&lat[2..n - 2])
        .zip(&lat[3..n - 1])
        .zip(&lat[4..n]);
    for (o, ((((a, b), c), d), e)) in s[2..n - 2].iter_mut().zip(taps) {
        *o = a + b + c + d + e;
    }
    s[0] = 3 * lat[0] + lat[1] + lat[2];
    s[1] = 2 * lat[0] + lat[1] + lat[2] + lat[3];
    s[n - 2] = lat[n - 4] + lat[n - 3] + 2 * lat[n - 2] + lat[n - 1];
    s[n - 1] = lat[n - 3] + lat[n - 2] + 3 * lat[n - 1];
}

/// The needle in one A-scan: a bright 3-row run followed by shadow. Its
/// sub-row top, and the row above which the ILM is sought.
struct NeedleHit {
    top: f32,
    above_r: usize,
}

fn find_needle(p: &ClassicalParams, raw: &[u8], pre: &[u32], floor: f32) -> Option<NeedleHit> {
    let rows = raw.len();
    let wsum = |a: usize, b: usize| pre[b] - pre[a];
    let lvl3 = (3.0 * p.needle_level) as u32;
    let lvl1 = p.needle_level.clamp(0.0, 255.0) as u8;
    let dark = ((floor + p.shadow_margin) * 32.0) as u32;
    let mut r = 1;
    while r + 45 < rows {
        // Fast skip to the next pixel bright enough to start a run.
        match first_at_least_u8(&raw[r..rows - 45], lvl1) {
            Some(k) => r += k,
            None => break,
        }
        let a3 = wsum(r.saturating_sub(1), r + 2);
        if a3 >= lvl3 && wsum(r + 8, r + 40) < dark {
            let lo = wsum(r.saturating_sub(8), r.saturating_sub(3).max(1)) as f32 / 5.0;
            let pk = raw[r..r + 3].iter().copied().max().unwrap_or(255) as f32;
            let half = 0.5 * (lo + pk);
            let mut k = r.saturating_sub(4).max(1);
            while k < r + 2 && (raw[k] as f32) < half {
                k += 1;
            }
            let (a, b) = (raw[k - 1] as f32, raw[k] as f32);
            let f = k as f32 - 1.0 + ((half - a) / (b - a).max(1.0)).clamp(0.0, 1.0);
            return Some(NeedleHit {
                top: f,
                above_r: k.saturating_sub(1),
            });
        }
        r += 1;
    }
    None
}

/// ILM: the first persistent rise of the box sums `s` above `limit`.
fn find_ilm(s: &[u16], thr: u16, limit: usize) -> f32 {
    let mut r = 2;
    while r < limit {
        match first_at_least_u16(&s[r..limit], thr.saturating_add(1)) {
            Some(k) => r += k,
            None => break,
        }
        let m: u32 = s[r..r + 8].iter().map(|&v| v as u32).sum();
        if m > 8 * thr as u32 {
            return half_max_up(s, r, 10, 8);
        }
        r += 1;
    }
    f32::NAN
}

/// RPE: the brightest 5-row band in the window below the ILM (at row
/// `il`), its top edge half-way between the dark band above and the peak.
fn find_rpe(p: &ClassicalParams, s: &[u16], il: usize, needle_r: usize, rise: f32) -> f32 {
    let rows = s.len();
    let w0 = il + p.rpe_window_rows[0];
    let w1 = (il + p.rpe_window_rows[1])
        .min(needle_r)
        .min(rows.saturating_sub(6));
    if w0 + 8 >= w1 {
        return f32::NAN;
    }
    let mut best = (0u32, w0);
    let mut band: u32 = s[w0..w0 + 5].iter().map(|&v| v as u32).sum();
    for r in w0..w1 {
        if band > best.0 {
            best = (band, r);
        }
        band = band + s[r + 5] as u32 - s[r] as u32;
    }
    let pk_r = best.1 + 2;
    let lo_start = pk_r.saturating_sub(22).max(w0.saturating_sub(10));
    let lo = s[lo_start..pk_r].iter().copied().min().unwrap_or(0) as f32;
    let pk = s[pk_r.saturating_sub(2)..(pk_r + 4).min(rows)]
        .iter()
        .copied()
        .max()
        .unwrap_or(0) as f32;
    if pk - lo < 0.5 * rise * 25.0 {
        return f32::NAN;
    }
    let half = 0.5 * (lo + pk);
    let mut k = pk_r;
    while k > lo_start && s[k - 1] as f32 >= half {
        k -= 1;
    }
    if k == 0 {
        return f32::NAN;
    }
    let (a, b) = (s[k - 1] as f32, s[k] as f32);
    k as f32 - 1.0 + ((half - a) / (b - a).max(1e-3)).clamp(0.0, 1.0)
}

fn segment_one(p: &ClassicalParams, img: &BScan, sc: &mut Scratch, out: &mut LabelMap) {
    let (cols, rows) = (img.a_scans(), img.rows());
    sc.lat.resize(rows, 0);
    sc.s.resize(rows, 0);
    sc.pre.resize(rows + 1, 0);
    for v in [&mut sc.ilm, &mut sc.rpe, &mut sc.needle] {
        v.clear();
        v.resize(cols, f32::NAN);
    }
    let Levels { floor, rise } = levels(p, img, &mut sc.hist);

    // Lateral running sum over 5 A-scans (edges replicated).
    let colv = |c: isize| img.a_scan(c.clamp(0, cols as isize - 1) as usize);
    sc.lat.iter_mut().for_each(|v| *v = 0);
    for k in -2..=2 {
        for (l, &v) in sc.lat.iter_mut().zip(colv(k)) {
            *l += v as u16;
        }
    }
    for c in 0..cols {
        if c > 0 {
            let (add, sub) = (colv(c as isize + 2), colv(c as isize - 3));
            for ((l, &a), &s) in sc.lat.iter_mut().zip(add).zip(sub) {
                *l = *l + a as u16 - s as u16;
            }
        }
        axial_box(&sc.lat, &mut sc.s);
        let raw = img.a_scan(c);
        // Prefix sums of the raw A-scan for O(1) window means.
        let mut acc = 0u32;
        sc.pre[0] = 0;
        for (k, &v) in raw.iter().enumerate() {
            acc += v as u32;
            sc.pre[k + 1] = acc;
        }
        let mut needle_r = rows;
        if let Some(hit) = find_needle(p, raw, &sc.pre, floor) {
            sc.needle[c] = hit.top;
            needle_r = hit.above_r;
        }
        // ILM: first persistent rise, above the needle.
        let thr = ((floor + rise) * 25.0) as u16;
        let ilm_f = find_ilm(&sc.s, thr, needle_r.min(rows - 12));
        if ilm_f.is_nan() {
            continue;
        }
        sc.ilm[c] = ilm_f;
        sc.rpe[c] = find_rpe(p, &sc.s, ilm_f.max(0.0) as usize, needle_r, rise);
    }
    lateral_outliers(&mut sc.ilm, &mut sc.med, p.median_window, p.outlier_rows);
    lateral_outliers(&mut sc.rpe, &mut sc.med, p.median_window, p.outlier_rows);
    write_labels(p, sc, out);
}

/// Sub-row position of the rising edge near `r`: the half-maximum crossing
/// between the level `above` rows up and the peak within `below` rows down.
fn half_max_up(s: &[u16], r: usize, above: usize, below: usize) -> f32 {
    let rows = s.len();
    let b0 = r.saturating_sub(above);
    let b1 = r.saturating_sub(3).max(b0 + 1);
    let bg = s[b0..b1].iter().map(|&v| v as f32).sum::<f32>() / (b1 - b0) as f32;
    let pk = s[r..(r + below).min(rows)]
        .iter()
        .copied()
        .max()
        .unwrap_or(0) as f32;
    let half = 0.5 * (bg + pk);
    let mut k = r.saturating_sub(5).max(1);
    while k < rows - 1 && (s[k] as f32) < half {
        k += 1;
    }
    let (a, b) = (s[k - 1] as f32, s[k] as f32);
    k as f32 - 1.0 + ((half - a) / (b - a).max(1e-3)).clamp(0.0, 1.0)
}

/// Drops points farther than `tol` rows from the median of their lateral
/// neighbourhood (valid points only).
fn lateral_outliers(v: &mut [f32], scratch: &mut Vec<f32>, window: usize, tol: f32) {
    let n = v.len();
    let h = window / 2;
    let orig: &[f32] = v;
    let mut drop = Vec::new();
    for c in 0..n {
        if orig[c].is_nan() {
            continue;
        }
        scratch.clear();
        scratch.extend(
            orig[c.saturating_sub(h)..(c + h + 1).min(n)]
                .iter()
                .copied()
                .filter(|x| !x.is_nan()),
        );
        if scratch.len() < 3 {
            drop.push(c);
            continue;
        }
        let m = scratch.len() / 2;
        let (_, med, _) = scratch.select_nth_unstable_by(m, |a, b| a.total_cmp(b));
        if (orig[c] - *med).abs() > tol {
            drop.push(c);
        }
    }
    for c in drop {
        v[c] = f32::NAN;
    }
}

fn write_labels(p: &ClassicalParams, sc: &Scratch, out: &mut LabelMap) {
    let rows = out.rows();
    let idx = |f: f32| (f.ceil().max(0.0) as usize).min(rows);
    for c in 0..out.a_scans() {
        let col = out.a_scan_mut(c);
        col.fill(Label::Background as u8);
        let nr = if sc.needle[c].is_nan() {
            rows
        } else {
            idx(sc.needle[c])
        };
        if !sc.ilm[c].is_nan() {
            let i = idx(sc.ilm[c]).min(nr);
            let r = if sc.rpe[c].is_nan() {
                (i + p.band_rows).min(nr)
            } else {
                idx(sc.rpe[c]).min(nr)
            };
            col[i..r.max(i)].fill(Label::Ilm as u8);
            if !sc.rpe[c].is_nan() {
                let e = (r + 8).min(nr);
                col[r..e.max(r)].fill(Label::Rpe as u8);
            }
        }
        if nr < rows {
            col[nr..(nr + p.band_rows).min(rows)].fill(Label::Needle as u8);
        }
    }
}

/// Index of the first value `>= t`, scanning 32 at a time (vectorises).
fn first_at_least_u8(v: &[u8], t: u8) -> Option<usize> {
    let mut base = 0;
    for ch in v.chunks(32) {
        if ch.iter().fold(false, |acc, &x| acc | (x >= t)) {
            return ch.iter().position(|&x| x >= t).map(|p| base + p);
        }
        base += ch.len();
    }
    None
}

/// Index of the first value `>= t`, scanning 16 at a time (vectorises).
fn first_at_least_u16(v: &[u16], t: u16) -> Option<usize> {
    let mut base = 0;
    for ch in v.chunks(16) {
        if ch.iter().fold(false, |acc, &x| acc | (x >= t)) {
            return ch.iter().position(|&x| x >= t).map(|p| base + p);
        }
        base += ch.len();
    }
    None
}
