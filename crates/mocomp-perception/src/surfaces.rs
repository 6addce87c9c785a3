//! Label maps -> top-surface point cloud -> measurements.
//!
//! As in the authors' pipeline (`../shared/reference/authors-setup.md`): the
//! first occurrence of each class along each A-scan gives one point (b-scan,
//! row, column); the ILM depth of a B5-scan is the median z of all its ILM
//! points; the needle tip comes from a RANSAC line fit of the needle points
//! (residual 7 px, 250 trials) and the deepest inlier; ILM/RPE depth maps are
//! gap-filled (here: linear interpolation along each B-scan) to read the
//! layers under the tip, which the needle's shadow hides.

use crate::tracker::{RetinaObservation, RetinaTracker, ScanInProgress, TrackerParams};
use mocomp_core::{median_in_place, Label, LabelMap, Rng, ScanGeometry};

/// Top-surface rows per B-scan and A-scan (`-1` where the class is absent).
#[derive(Debug, Clone, PartialEq)]
pub struct Surfaces {
    pub n_bscans: usize,
    pub a_scans: usize,
    pub needle: Vec<i16>,
    pub ilm: Vec<i16>,
    pub rpe: Vec<i16>,
}

impl Surfaces {
    /// Empty surfaces for a geometry.
    pub fn new(n_bscans: usize, a_scans: usize) -> Self {
        let n = n_bscans * a_scans;
        Self {
            n_bscans,
            a_scans,
            needle: vec![-1; n],
            ilm: vec![-1; n],
            rpe: vec![-1; n],
        }
    }
    /// Extracts the first occurrence of each class along each A-scan.
    pub fn extract(&mut self, labels: &[LabelMap]) {
        let a = labels.first().map_or(0, |l| l.a_scans());
        if self.n_bscans != labels.len() || self.a_scans != a {
            *self = Surfaces::new(labels.len(), a);
        }
        for (b, lab) in labels.iter().enumerate() {
            self.extract_bscan(b, lab);
        }
    }
    /// Extracts B-scan `b`'s surfaces from its label map (the other
    /// B-scans' rows are kept); a map of another width is ignored.
    pub fn extract_bscan(&mut self, b: usize, lab: &LabelMap) {
        if b >= self.n_bscans || lab.a_scans() != self.a_scans {
            return;
        }
        for c in 0..lab.a_scans() {
            let col = lab.a_scan(c);
            // One vectorisable search per class; most A-scans hold each
            // class once, as a run.
            let first = |v: u8| memchr::memchr(v, col).map_or(-1, |p| p as i16);
            let k = b * self.a_scans + c;
            self.needle[k] = first(1);
            self.ilm[k] = first(2);
            self.rpe[k] = first(3);
        }
    }
    /// The surface rows of one class.
    pub fn of(&self, label: Label) -> &[i16] {
        match label {
            Label::Needle => &self.needle,
            Label::Ilm => &self.ilm,
            Label::Rpe | Label::Background => &self.rpe,
        }
    }
}

/// A needle tip estimate (um, lab/OCT frame, depth downward).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TipEstimate {
    pub x_um: f64,
    pub z_um: f64,
    /// RANSAC inliers supporting the line.
    pub inliers: usize,
    /// Lateral-over-axial slope of the fitted needle line.
    pub slope_dx_dz: f64,
}

/// What one B5-scan tells about the scene.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScanMeasurement {
    pub seq: u64,
    pub t_mid_s: f64,
    /// Median depth of all ILM points (um) — the paper's tracking signal.
    pub ilm_median_um: Option<f64>,
    pub ilm_points: usize,
    /// Fraction of A-scans with an ILM point.
    pub ilm_coverage: f64,
    /// Fraction of A-scans with an RPE point.
    pub rpe_coverage: f64,
    pub needle_points: usize,
    pub tip: Option<TipEstimate>,
    /// Gap-filled ILM and RPE depth under the tip (um).
    pub ilm_under_tip_um: Option<f64>,
    pub rpe_under_tip_um: Option<f64>,
    /// (z_tip - z_ILM) / (z_RPE - z_ILM) under the tip: 0 ILM, 1 RPE.
    pub relative_depth: Option<f64>,
    /// Per-B-scan retinal displacement by template registration, at each
    /// B-scan's own acquisition time (what the predictive controller uses).
    pub retina: RetinaObservation,
}

impl ScanMeasurement {
    /// A scan acquired around `t_mid_s` in which nothing was found (no
    /// surface, no tip): the starting point for scripted measurements.
    pub fn empty(seq: u64, t_mid_s: f64) -> Self {
        Self {
            seq,
            t_mid_s,
            ilm_median_um: None,
            ilm_points: 0,
            ilm_coverage: 0.0,
            rpe_coverage: 0.0,
            needle_points: 0,
            tip: None,
            ilm_under_tip_um: None,
            rpe_under_tip_um: None,
            relative_depth: None,
            retina: RetinaObservation::EMPTY,
        }
    }

    /// Tip-to-ILM distance (positive: tip above the ILM), if measurable.
    pub fn tip_distance_um(&self) -> Option<f64> {
        Some(self.ilm_under_tip_um? - self.tip?.z_um)
    }
}

/// RANSAC parameters (authors: residual 7 px, 250 trials).
const RANSAC_TRIALS: usize = 250;
const RANSAC_RESIDUAL_PX: f64 = 7.0;

/// Computes [`ScanMeasurement`]s; owns its scratch buffers so the per-scan
/// path does not allocate once warmed up.
pub struct SurfaceAnalyzer {
    g: ScanGeometry,
    rng: Rng,
    zs: Vec<f64>,
    pts: Vec<(f64, f64, usize)>,
    inl: Vec<bool>,
    tracker: RetinaTracker,
    /// The B5-scan being registered B-scan by B-scan.
    stream: Option<(ScanInProgress, RetinaObservation)>,
}

impl SurfaceAnalyzer {
    /// An analyzer for a geometry; `seed` drives RANSAC sampling.
    pub fn new(g: &ScanGeometry, seed: u64) -> Self {
        Self {
            g: *g,
            rng: Rng::derive(seed, "ransac"),
            zs: Vec::with_capacity(g.n_bscans * g.a_scans),
            pts: Vec::with_capacity(g.n_bscans * g.a_scans),
            inl: Vec::with_capacity(g.n_bscans * g.a_scans),
            tracker: RetinaTracker::new(g, TrackerParams::default()),
            stream: None,
        }
    }

    /// An analyzer whose retina tracker uses `p`.
    pub fn with_tracker(g: &ScanGeometry, seed: u64, p: TrackerParams) -> Self {
        Self {
            tracker: RetinaTracker::new(g, p),
            ..Self::new(g, seed)
        }
    }

    /// Measures one B5-scan's surfaces, all B-scans taken as acquired at
    /// `t_mid_s` (use [`SurfaceAnalyzer::analyze_timed`] when the B-scan
    /// times are known).
    pub fn analyze(&mut self, s: &Surfaces, seq: u64, t_mid_s: f64) -> ScanMeasurement {
        let t = [t_mid_s; crate::MAX_BSCANS];
        self.analyze_timed(s, seq, t_mid_s, &t[..s.n_bscans.min(crate::MAX_BSCANS)])
    }

    /// Measures one B5-scan's surfaces; `t_bscan_s[b]` is the mid-acquisition
    /// time of B-scan `b`.
    pub fn analyze_timed(
        &mut self,
        s: &Surfaces,
        seq: u64,
        t_mid_s: f64,
        t_bscan_s: &[f64],
    ) -> ScanMeasurement {
        let retina = self.tracker.observe(&s.ilm, t_bscan_s);
        self.measure_with(s, seq, t_mid_s, retina)
    }

    /// Starts a B5-scan whose B-scans arrive one at a time
    /// ([`SurfaceAnalyzer::observe_bscan`] for each, then
    /// [`SurfaceAnalyzer::finish_scan`]): gives what
    /// [`SurfaceAnalyzer::analyze_timed`] gives for the whole scan.
    pub fn begin_scan(&mut self) {
        self.stream = Some((self.tracker.begin_scan(), RetinaObservation::EMPTY));
    }

    /// Registers B-scan `b` of `s` (its surfaces already extracted),
    /// acquired at `t_s`; returns its retinal sample `(t_s, dz_um)` (the
    /// tracker may move the stamp), if it gave one.
    pub fn observe_bscan(&mut self, s: &Surfaces, b: usize, t_s: f64) -> Option<(f64, f64)> {
        let (scan, obs) = self.stream.as_mut()?;
        let n = s.a_scans;
        let line = s.ilm.get(b * n..(b + 1) * n)?;
        self.tracker
            .observe_bscan(scan, b, line, t_s, obs)
            .then(|| (obs.t_s[b], obs.dz_um[b]))
    }

    /// Measures the B5-scan begun with [`SurfaceAnalyzer::begin_scan`], its
    /// retinal samples those its B-scans gave; `None` if none was begun.
    pub fn finish_scan(&mut self, s: &Surfaces, seq: u64, t_mid_s: f64) -> Option<ScanMeasurement> {
        let (scan, obs) = self.stream.take()?;
        self.tracker.end_scan(&scan, &obs);
        Some(self.measure_with(s, seq, t_mid_s, obs))
    }

    fn measure_with(
        &mut self,
        s: &Surfaces,
        seq: u64,
        t_mid_s: f64,
        retina: RetinaObservation,
    ) -> ScanMeasurement {
        let g = self.g;
        let total = (s.n_bscans * s.a_scans).max(1) as f64;
        self.zs.clear();
        self.zs
            .extend(s.ilm.iter().filter(|&&r| r >= 0).map(|&r| g.z_um(r as f64)));
        let ilm_points = self.zs.len();
        let ilm_median_um = median_in_place(&mut self.zs);
        let rpe_points = s.rpe.iter().filter(|&&r| r >= 0).count();
        let tip = self.fit_tip(s);
        let (mut ilm_t, mut rpe_t, mut rel) = (None, None, None);
        if let Some(t) = tip {
            let c = g.col_of(t.x_um);
            ilm_t = self.under(s, &s.ilm, c, Some(&t));
            rpe_t = self.under(s, &s.rpe, c, Some(&t));
            if let (Some(i), Some(r)) = (ilm_t, rpe_t) {
                if r - i > 1.0 {
                    rel = Some((t.z_um - i) / (r - i));
                }
            }
        }
        ScanMeasurement {
            seq,
            t_mid_s,
            ilm_median_um,
            ilm_points,
            ilm_coverage: ilm_points as f64 / total,
            rpe_coverage: rpe_points as f64 / total,
            needle_points: self.pts.len(),
            tip,
            ilm_under_tip_um: ilm_t,
            rpe_under_tip_um: rpe_t,
            relative_depth: rel,
            retina,
        }
    }

    /// Gap-filled depth of a surface at fractional column `c`: per B-scan,
    /// linear interpolation between the nearest valid A-scans on each side
    /// (nearest value at the ends); the median over B-scans.
    ///
    /// Points on the needle itself (within the RANSAC residual of the fitted
    /// needle line, up the shaft from the tip) are not retina: a segmenter
    /// may take the needle's bright surface for the first rise of the ILM
    /// where the needle detection fades at the thin tip.
    fn under(
        &mut self,
        s: &Surfaces,
        rows: &[i16],
        c: f64,
        needle: Option<&TipEstimate>,
    ) -> Option<f64> {
        let n = s.a_scans;
        let g = self.g;
        let ci = (c.round().max(0.0) as usize).min(n - 1);
        let on_needle = |k: usize, r: i16| -> bool {
            let Some(t) = needle else { return false };
            let (x, z) = (g.x_um(k as f64), g.z_um(r as f64));
            if z > t.z_um + RANSAC_RESIDUAL_PX * g.um_per_row {
                return false;
            }
            // The shaft runs up and back from the tip: x - x_tip = slope (z - z_tip).
            let slope = t.slope_dx_dz;
            if !slope.is_finite() {
                return false;
            }
            let off_um = ((x - t.x_um) - slope * (z - t.z_um)).abs() / (1.0 + slope * slope).sqrt();
            off_um <= RANSAC_RESIDUAL_PX * g.um_per_row
        };
        self.zs.clear();
        for b in 0..s.n_bscans {
            let line = &rows[b * n..(b + 1) * n];
            let ok = |k: usize| line[k] >= 0 && !on_needle(k, line[k]);
            let left = (0..=ci).rev().find(|&k| ok(k));
            let right = (ci..n).find(|&k| ok(k));
            let v = match (left, right) {
                (Some(l), Some(r)) if l == r => line[l] as f64,
                (Some(l), Some(r)) => {
                    let f = (c - l as f64) / (r - l) as f64;
                    line[l] as f64 * (1.0 - f) + line[r] as f64 * f
                }
                (Some(k), None) | (None, Some(k)) => line[k] as f64,
                (None, None) => continue,
            };
            self.zs.push(self.g.z_um(v));
        }
        median_in_place(&mut self.zs)
    }

    /// RANSAC line fit in the B-scan plane (the needle lies along the fast
    /// axis), pooled over the B-scans; the tip is the median over B-scans of
    /// each B-scan's deepest inlier.
    fn fit_tip(&mut self, s: &Surfaces) -> Option<TipEstimate> {
        let g = self.g;
        self.pts.clear();
        for b in 0..s.n_bscans {
            for c in 0..s.a_scans {
                let r = s.needle[b * s.a_scans + c];
                if r >= 0 {
                    self.pts.push((g.x_um(c as f64), g.z_um(r as f64), b));
                }
            }
        }
        let n = self.pts.len();
        if n < 10 {
            return None;
        }
        // Residual in pixels: measure in row units, x scaled to rows.
        let sx = g.um_per_col / g.um_per_row;
        let to_px = |p: &(f64, f64, usize)| (p.0 / g.um_per_col * sx, p.1 / g.um_per_row);
        let mut best = (0usize, 0.0, 0.0, 0.0); // (count, nx, ny, d)
        for _ in 0..RANSAC_TRIALS {
            let i = self.rng.below(n);
            let j = self.rng.below(n);
            let (a, b) = (to_px(&self.pts[i]), to_px(&self.pts[j]));
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let len = (dx * dx + dy * dy).sqrt();
            if len < 5.0 {
                continue;
            }
            let (nx, ny) = (-dy / len, dx / len);
            let d = nx * a.0 + ny * a.1;
            let count = self
                .pts
                .iter()
                .filter(|p| {
                    let q = to_px(p);
                    (nx * q.0 + ny * q.1 - d).abs() <= RANSAC_RESIDUAL_PX
                })
                .count();
            if count > best.0 {
                best = (count, nx, ny, d);
            }
        }
        let (count, nx, ny, d) = best;
        if count < 10 {
            return None;
        }
        self.inl.clear();
        self.inl.extend(self.pts.iter().map(|p| {
            let q = to_px(p);
            (nx * q.0 + ny * q.1 - d).abs() <= RANSAC_RESIDUAL_PX
        }));
        // Deepest inlier of each B-scan.
        let mut tips_z = [f64::NAN; 16];
        let mut tips_x = [f64::NAN; 16];
        for (p, &ok) in self.pts.iter().zip(&self.inl) {
            if ok && p.2 < 16 && (tips_z[p.2].is_nan() || p.1 > tips_z[p.2]) {
                tips_z[p.2] = p.1;
                tips_x[p.2] = p.0;
            }
        }
        self.zs.clear();
        self.zs
            .extend(tips_z.iter().copied().filter(|v| !v.is_nan()));
        let z = median_in_place(&mut self.zs)?;
        self.zs.clear();
        self.zs
            .extend(tips_x.iter().copied().filter(|v| !v.is_nan()));
        let x = median_in_place(&mut self.zs)?;
        // Line direction (dx, dz) in um: the normal (nx, ny) in px space.
        let (dxp, dzp) = (ny, -nx);
        let slope = if dzp.abs() > 1e-9 {
            (dxp / sx * g.um_per_col) / (dzp * g.um_per_row)
        } else {
            f64::INFINITY
        };
        Some(TipEstimate {
            x_um: x,
            z_um: z,
            inliers: count,
            slope_dx_dz: slope.abs(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn synthetic(g: &ScanGeometry) -> Vec<LabelMap> {
        (0..g.n_bscans)
            .map(|b| {
                let mut m = LabelMap::zeros(g.a_scans, g.rows);
                for c in 0..g.a_scans {
                    let col = m.a_scan_mut(c);
                    if c <= 400 {
                        // Needle line: row = 300 - (400 - c) * 1.7, shadow below.
                        let r = 300.0 - (400 - c) as f64 * 1.7;
                        if r >= 0.0 {
                            col[r as usize..r as usize + 5].fill(1);
                        }
                    } else {
                        col[250 + b..390].fill(2);
                        col[390..398].fill(3);
                    }
                }
                m
            })
            .collect()
    }

    #[test]
    fn median_ilm_tip_and_relative_depth() {
        let g = ScanGeometry::default();
        let labels = synthetic(&g);
        let mut s = Surfaces::new(0, 0);
        s.extract(&labels);
        assert_eq!(s.ilm[500], 250);
        assert_eq!(s.needle[400], 300);
        let mut a = SurfaceAnalyzer::new(&g, 1);
        let m = a.analyze(&s, 0, 0.0);
        assert!((m.ilm_median_um.unwrap() - g.z_um(252.0)).abs() < 1e-9);
        let tip = m.tip.unwrap();
        assert!((tip.z_um - g.z_um(300.0)).abs() < 1e-9);
        assert!((g.col_of(tip.x_um) - 400.0).abs() < 1e-9);
        // Tip at row 300; ILM at 252 (median over b), RPE at 390.
        let rel = m.relative_depth.unwrap();
        assert!(
            (rel - (300.0 - 252.0) / (390.0 - 252.0)).abs() < 0.02,
            "{rel}"
        );
        assert!((m.ilm_coverage - 0.6).abs() < 0.01);
        // Slope: 1/1.7 columns per row -> um: (4/1.7)/3.3.
        assert!((tip.slope_dx_dz - (4.0 / 1.7) / g.um_per_row).abs() < 0.05);
    }

    #[test]
    fn empty_labels_measure_nothing() {
        let g = ScanGeometry::default();
        let labels: Vec<LabelMap> = (0..5).map(|_| LabelMap::zeros(g.a_scans, g.rows)).collect();
        let mut s = Surfaces::new(5, g.a_scans);
        s.extract(&labels);
        let m = SurfaceAnalyzer::new(&g, 1).analyze(&s, 3, 1.0);
        assert_eq!(m.ilm_median_um, None);
        assert_eq!(m.tip, None);
        assert_eq!(m.ilm_points, 0);
    }
}
