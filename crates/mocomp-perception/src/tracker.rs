//! Retinal displacement per B-scan by registration against a template.
//!
//! The paper tracks the median ILM row of a whole B5-scan. That signal is
//! quantised to rows (3.3 um), mixes the 5 acquisition instants of a B5-scan,
//! and jumps whenever the set of visible A-scans changes (the needle's
//! shadow moves with the needle, and a tilted ILM then shifts the median).
//! Here each B-scan is compared column by column with a template of the
//! same B-scan's ILM: the displacement is a trimmed mean of the per-column
//! differences around their median. Which columns are visible no longer
//! matters, the row quantisation dithers out over hundreds of columns (the
//! surface is tilted and curved), a minority of wrongly segmented columns is
//! rejected by the trim, and every B-scan gives its own sample at its own
//! acquisition time (5 samples per B5-scan instead of 1).
//!
//! The template is the mean of the first `template_scans` valid B-scans
//! (displacement removed), then frozen, so the displacement stays anchored to
//! the first scans: no drift. Columns first seen later (uncovered by the
//! needle's shadow) are added to the template at the current displacement.

use mocomp_core::{median_in_place, ScanGeometry};

/// Most B-scans per B5-scan that a measurement can carry.
pub const MAX_BSCANS: usize = 8;

/// Parameters of the tracker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerParams {
    /// Per-column differences farther than this from their median are
    /// dropped, rows.
    pub trim_rows: f64,
    /// Fewest A-scans for a B-scan's displacement to count.
    pub min_columns: usize,
    /// Valid scans averaged into the template before it is frozen.
    pub template_scans: u32,
    /// How long one B-scan takes to acquire, s, its A-scans in column
    /// order. A sample is then stamped at the mean acquisition time of the
    /// A-scans it used rather than at the B-scan's mid-time (the needle's
    /// shadow hides one side). 0: mid-time, what the pipeline uses
    /// (timed stamps predict better open loop, but did not help the
    /// closed loop and cost injections under faults: docs/control.md).
    pub bscan_s: f64,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            trim_rows: 3.0,
            min_columns: 60,
            template_scans: 8,
            bscan_s: 0.0,
        }
    }
}

/// The retina's displacement seen by one B5-scan: one sample per B-scan
/// (um, downward positive, relative to the template; NaN where a B-scan had
/// too few ILM columns).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RetinaObservation {
    /// Number of B-scans (entries used in the arrays).
    pub n: usize,
    /// Mid-acquisition time of each B-scan.
    #[serde(with = "nan_as_null")]
    pub t_s: [f64; MAX_BSCANS],
    /// Displacement of each B-scan's ILM.
    #[serde(with = "nan_as_null")]
    pub dz_um: [f64; MAX_BSCANS],
    /// A-scans that supported each sample.
    pub columns: [u16; MAX_BSCANS],
}

/// NaN entries travel as `null` (JSON has no NaN).
mod nan_as_null {
    use super::MAX_BSCANS;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64; MAX_BSCANS], s: S) -> Result<S::Ok, S::Error> {
        let o: Vec<Option<f64>> = v.iter().map(|x| x.is_finite().then_some(*x)).collect();
        o.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; MAX_BSCANS], D::Error> {
        let o: Vec<Option<f64>> = Vec::deserialize(d)?;
        if o.len() != MAX_BSCANS {
            return Err(serde::de::Error::invalid_length(
                o.len(),
                &"one entry per B-scan slot",
            ));
        }
        let mut out = [f64::NAN; MAX_BSCANS];
        for (x, v) in out.iter_mut().zip(o) {
            *x = v.unwrap_or(f64::NAN);
        }
        Ok(out)
    }
}

impl RetinaObservation {
    /// No samples.
    pub const EMPTY: RetinaObservation = RetinaObservation {
        n: 0,
        t_s: [f64::NAN; MAX_BSCANS],
        dz_um: [f64::NAN; MAX_BSCANS],
        columns: [0; MAX_BSCANS],
    };
    /// The valid samples `(b_scan, t_s, dz_um, columns)`, in acquisition
    /// order.
    pub fn samples(&self) -> impl Iterator<Item = (usize, f64, f64, u16)> + '_ {
        (0..self.n.min(MAX_BSCANS))
            .filter(|&b| self.dz_um[b].is_finite() && self.t_s[b].is_finite())
            .map(|b| (b, self.t_s[b], self.dz_um[b], self.columns[b]))
    }
}

/// A B5-scan being registered B-scan by B-scan: whether the template was
/// still being built, and whether no scan had been folded in yet, when it
/// began (fixed for all its B-scans, as in a whole-scan registration).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanInProgress {
    building: bool,
    first: bool,
}

/// Template-registration tracker (see the module docs). Owns its buffers;
/// no allocation per scan once built.
#[derive(Debug, Clone)]
pub struct RetinaTracker {
    p: TrackerParams,
    n_bscans: usize,
    a_scans: usize,
    um_per_row: f64,
    /// Template rows per B-scan and column (NaN: never seen).
    template: Vec<f64>,
    /// Samples accumulated per template cell while it is being built.
    counts: Vec<u32>,
    /// Valid scans folded into the template so far.
    scans_in: u32,
    diffs: Vec<f64>,
    /// The scan under way's ILM rows and displacement (rows; NaN: no
    /// sample) per B-scan, folded into the template when it ends: a B5-scan
    /// abandoned part-way (a B-scan lost over ROS) leaves the template as
    /// it was, as if never seen.
    pending_rows: Vec<i16>,
    pending_d: [f64; MAX_BSCANS],
}

impl RetinaTracker {
    /// A tracker for a geometry (at most [`MAX_BSCANS`] B-scans are used).
    pub fn new(g: &ScanGeometry, p: TrackerParams) -> Self {
        let n_bscans = g.n_bscans.min(MAX_BSCANS);
        Self {
            p,
            n_bscans,
            a_scans: g.a_scans,
            um_per_row: g.um_per_row,
            template: vec![f64::NAN; n_bscans * g.a_scans],
            counts: vec![0; n_bscans * g.a_scans],
            scans_in: 0,
            diffs: Vec::with_capacity(g.a_scans),
            pending_rows: vec![-1; n_bscans * g.a_scans],
            pending_d: [f64::NAN; MAX_BSCANS],
        }
    }

    /// Forgets the template (a new scene).
    pub fn reset(&mut self) {
        self.template.fill(f64::NAN);
        self.counts.fill(0);
        self.scans_in = 0;
        self.pending_d = [f64::NAN; MAX_BSCANS];
    }

    /// Registers the ILM rows of one B5-scan (`ilm[b * a_scans + c]`, `-1`
    /// where absent) acquired at `t_bscan_s[b]`.
    pub fn observe(&mut self, ilm: &[i16], t_bscan_s: &[f64]) -> RetinaObservation {
        let mut out = RetinaObservation::EMPTY;
        let n = self.a_scans;
        let nb = self.n_bscans.min(t_bscan_s.len());
        if ilm.len() < nb * n {
            return out;
        }
        let scan = self.begin_scan();
        for b in 0..nb {
            self.observe_bscan(&scan, b, &ilm[b * n..(b + 1) * n], t_bscan_s[b], &mut out);
        }
        self.end_scan(&scan, &out);
        out
    }

    /// Starts a B5-scan whose B-scans are then registered one at a time
    /// ([`RetinaTracker::observe_bscan`], then [`RetinaTracker::end_scan`]),
    /// as they are acquired: each B-scan's sample depends on its own ILM
    /// and template only, so this gives what [`RetinaTracker::observe`]
    /// gives for the whole scan.
    pub fn begin_scan(&self) -> ScanInProgress {
        ScanInProgress {
            building: self.scans_in < self.p.template_scans,
            first: self.scans_in == 0,
        }
    }

    /// Registers B-scan `b`'s ILM rows (`line`, `-1` where absent), acquired
    /// at `t_s`, into `out` (its slot `b`; `out.n` grows to cover it).
    /// Returns whether it gave a sample.
    pub fn observe_bscan(
        &mut self,
        scan: &ScanInProgress,
        b: usize,
        line: &[i16],
        t_s: f64,
        out: &mut RetinaObservation,
    ) -> bool {
        let n = self.a_scans;
        if let Some(d) = self.pending_d.get_mut(b) {
            *d = f64::NAN;
        }
        if b >= self.n_bscans.min(MAX_BSCANS) || line.len() != n {
            return false;
        }
        out.n = out.n.max(b + 1);
        out.t_s[b] = t_s;
        let tpl = &self.template[b * n..(b + 1) * n];
        self.diffs.clear();
        self.diffs.extend(
            line.iter()
                .zip(tpl)
                .filter(|(&r, t)| r >= 0 && t.is_finite())
                .map(|(&r, &t)| r as f64 - t),
        );
        let trimmed = if scan.first {
            // The first valid scan defines the zero displacement.
            (line.iter().filter(|&&r| r >= 0).count() >= self.p.min_columns).then_some((0.0, 0.0))
        } else {
            self.trimmed_mean()
        };
        let Some((d, med)) = trimmed else {
            return false;
        };
        if self.p.bscan_s > 0.0 && n > 1 {
            // Mean column of the A-scans the trimmed mean used.
            let (mut sc, mut k) = (0.0, 0usize);
            let tpl = &self.template[b * n..(b + 1) * n];
            for (c, (&r, &t)) in line.iter().zip(tpl).enumerate() {
                if r >= 0 && t.is_finite() && (r as f64 - t - med).abs() <= self.p.trim_rows {
                    sc += c as f64;
                    k += 1;
                }
            }
            if k > 0 {
                let frac = sc / k as f64 / (n - 1) as f64 - 0.5;
                out.t_s[b] += frac * self.p.bscan_s;
            }
        }
        out.dz_um[b] = d * self.um_per_row;
        out.columns[b] = line
            .iter()
            .filter(|&&r| r >= 0)
            .count()
            .min(u16::MAX as usize) as u16;
        self.pending_rows[b * n..(b + 1) * n].copy_from_slice(line);
        self.pending_d[b] = d;
        true
    }

    /// Ends the B5-scan `out` holds: it counts towards the template if any
    /// of its B-scans gave a sample.
    pub fn end_scan(&mut self, scan: &ScanInProgress, out: &RetinaObservation) {
        // Template upkeep: average while building, then only fill columns
        // never seen before (frozen, hence anchored). Each B-scan's template
        // is its own: folding them in here gives what folding each in
        // after its registration gave.
        let a = self.a_scans;
        for b in 0..self.n_bscans.min(MAX_BSCANS) {
            let d = std::mem::replace(&mut self.pending_d[b], f64::NAN);
            if !d.is_finite() {
                continue;
            }
            let line = &self.pending_rows[b * a..(b + 1) * a];
            let tpl = &mut self.template[b * a..(b + 1) * a];
            let cnt = &mut self.counts[b * a..(b + 1) * a];
            for c in 0..a {
                let r = line[c];
                if r < 0 {
                    continue;
                }
                let v = r as f64 - d;
                if !tpl[c].is_finite() {
                    tpl[c] = v;
                    cnt[c] = 1;
                } else if scan.building && (v - tpl[c]).abs() <= self.p.trim_rows {
                    cnt[c] += 1;
                    tpl[c] += (v - tpl[c]) / cnt[c] as f64;
                }
            }
        }
        let n = out.n.min(MAX_BSCANS);
        if scan.building && out.dz_um[..n].iter().any(|d| d.is_finite()) {
            self.scans_in += 1;
        }
    }

    /// Mean of the differences within `trim_rows` of their median, and
    /// that median.
    fn trimmed_mean(&mut self) -> Option<(f64, f64)> {
        if self.diffs.len() < self.p.min_columns {
            return None;
        }
        let med = median_in_place(&mut self.diffs)?;
        let (mut s, mut k) = (0.0, 0usize);
        for &d in &self.diffs {
            if (d - med).abs() <= self.p.trim_rows {
                s += d;
                k += 1;
            }
        }
        (k >= self.p.min_columns).then(|| (s / k as f64, med))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted, curved ILM shifted by `dz` rows (fractional), quantised by
    /// ceil as the twin's labels; columns `< hidden` are in the shadow.
    fn surface(g: &ScanGeometry, dz: f64, hidden: usize, out: &mut [i16]) {
        for b in 0..g.n_bscans {
            for c in 0..g.a_scans {
                let x = c as f64 - 500.0;
                let f = 300.0 + 0.13 * x + x * x / 9000.0 + b as f64 * 0.4 + dz;
                out[b * g.a_scans + c] = if c < hidden { -1 } else { f.ceil() as i16 };
            }
        }
    }

    #[test]
    fn sub_row_displacements_and_moving_shadow() {
        let g = ScanGeometry::default();
        let mut tr = RetinaTracker::new(&g, TrackerParams::default());
        let mut ilm = vec![-1i16; g.n_bscans * g.a_scans];
        let t = [0.0; 5];
        for k in 0..10 {
            surface(&g, 0.0, 300, &mut ilm);
            let o = tr.observe(&ilm, &t);
            assert!(o.samples().count() == 5, "scan {k}");
        }
        // Shifts of a fraction of a row, with the shadow edge moving: the
        // paper's median would stay put or jump by whole rows.
        for (i, dz) in [0.1, 0.37, 1.25, -2.6, 7.9].iter().enumerate() {
            surface(&g, *dz, 300 - 40 * i, &mut ilm);
            let o = tr.observe(&ilm, &t);
            for (_, _, d_um, _) in o.samples() {
                let err_rows = d_um / g.um_per_row - dz;
                assert!(err_rows.abs() < 0.05, "dz {dz}: error {err_rows} rows");
            }
        }
    }

    #[test]
    fn a_minority_of_wrong_columns_is_trimmed() {
        let g = ScanGeometry::default();
        let mut tr = RetinaTracker::new(&g, TrackerParams::default());
        let mut ilm = vec![-1i16; g.n_bscans * g.a_scans];
        let t = [0.0; 5];
        for _ in 0..10 {
            surface(&g, 0.0, 0, &mut ilm);
            tr.observe(&ilm, &t);
        }
        surface(&g, 2.0, 0, &mut ilm);
        for v in ilm.iter_mut().step_by(3) {
            *v += 40; // a third of the columns segmented 40 rows too deep
        }
        let o = tr.observe(&ilm, &t);
        for (_, _, d_um, _) in o.samples() {
            assert!((d_um / g.um_per_row - 2.0).abs() < 0.1, "{d_um}");
        }
    }

    /// A retina moving at `v` rows/s seen by A-scans acquired in column
    /// order over `bscan_s`: column `c` at `(c / (n - 1) - 0.5) bscan_s`
    /// from the B-scan's mid-time, as the twin renders them.
    fn moving_surface(
        g: &ScanGeometry,
        t_mid: f64,
        v: f64,
        bscan_s: f64,
        hidden: usize,
        out: &mut [i16],
    ) {
        let n = g.a_scans;
        for b in 0..g.n_bscans {
            for c in 0..n {
                let t = t_mid + (c as f64 / (n - 1) as f64 - 0.5) * bscan_s;
                let x = c as f64 - 500.0;
                let f = 300.0 + 0.13 * x + x * x / 9000.0 + b as f64 * 0.4 + v * t;
                out[b * n + c] = if c < hidden { -1 } else { f.ceil() as i16 };
            }
        }
    }

    #[test]
    fn samples_are_stamped_at_the_mean_time_of_the_a_scans_used() {
        let g = ScanGeometry::default();
        let bscan_s = 0.02;
        let p = TrackerParams {
            bscan_s,
            ..TrackerParams::default()
        };
        let (mut timed, mut mid) = (
            RetinaTracker::new(&g, p),
            RetinaTracker::new(&g, TrackerParams::default()),
        );
        let mut ilm = vec![-1i16; g.n_bscans * g.a_scans];
        for _ in 0..10 {
            moving_surface(&g, 0.0, 0.0, bscan_s, 0, &mut ilm);
            timed.observe(&ilm, &[0.0; 5]);
            mid.observe(&ilm, &[0.0; 5]);
        }
        // 100 rows/s (~270 um/s: a systolic stroke) with the left 400
        // columns in the needle's shadow: the columns used are the later
        // A-scans, on average 0.2 of a B-scan after its mid-time.
        let (v, t_mid) = (100.0, 1.0);
        moving_surface(&g, t_mid, v, bscan_s, 400, &mut ilm);
        let t = [t_mid; 5];
        let (a, b) = (timed.observe(&ilm, &t), mid.observe(&ilm, &t));
        for ((_, ta, da, _), (_, tb, db, _)) in a.samples().zip(b.samples()) {
            let (ea, eb) = (da / g.um_per_row - v * ta, db / g.um_per_row - v * tb);
            assert!((ta - t_mid - 0.2 * bscan_s).abs() < 2e-4, "stamp {ta}");
            assert!(
                ea.abs() < 0.05,
                "timed: {ea} rows off the motion at its stamp"
            );
            assert!(eb.abs() > 0.3, "mid-time: {eb} rows off (v x 4 ms = 0.4)");
        }
    }

    #[test]
    fn too_few_columns_give_no_sample() {
        let g = ScanGeometry::default();
        let mut tr = RetinaTracker::new(&g, TrackerParams::default());
        let mut ilm = vec![-1i16; g.n_bscans * g.a_scans];
        surface(&g, 0.0, g.a_scans - 10, &mut ilm);
        let o = tr.observe(&ilm, &[0.0; 5]);
        assert_eq!(o.samples().count(), 0);
    }
}
