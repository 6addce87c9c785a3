use crate::{check_bscan, check_buffers, PerceptionError, Segmenter};
use mocomp_core::{B5Scan, Label, LabelMap, Rng};

/// Returns the twin's ground truth, optionally with wrongly segmented scans
/// injected at `error_rate` (see [`corrupt_scan`]).
pub struct OracleSegmenter {
    error_rate: f64,
    rng: Rng,
    scratch: Vec<u8>,
    /// The wrong segmentation of the B5-scan streaming in, if any.
    frame: Option<Corruption>,
}

impl OracleSegmenter {
    /// An oracle with a wrong-scan rate in 0..=1 and its own RNG stream.
    pub fn new(error_rate: f64, seed: u64) -> Self {
        Self {
            error_rate: if error_rate.is_finite() {
                error_rate.clamp(0.0, 1.0)
            } else {
                0.0
            },
            rng: Rng::derive(seed, "oracle"),
            scratch: Vec::new(),
            frame: None,
        }
    }
}

/// Makes a B5-scan's label maps "wrongly segmented": a random 30..70% span
/// of A-scans has its ILM and RPE labels shifted by 10..60 rows up or down,
/// the kind of mistake that moves the median ILM depth (paper Sec. V).
/// `scratch` is reused between calls (no allocation once warm).
pub fn corrupt_scan(labels: &mut [LabelMap], rng: &mut Rng, scratch: &mut Vec<u8>) {
    let Some(n) = labels.first().map(|l| l.a_scans()) else {
        return;
    };
    let Some(c) = Corruption::draw(n, rng) else {
        return;
    };
    for lab in labels.iter_mut() {
        c.apply(lab, scratch);
    }
}

/// One wrong segmentation ([`corrupt_scan`]), drawn once per B5-scan and
/// applied to each of its label maps, also one at a time as B-scans stream
/// in (the same draws as `corrupt_scan`, so both give the same maps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Corruption {
    start: usize,
    span: usize,
    shift: isize,
}

impl Corruption {
    /// Draws the span and shift for label maps of `a_scans` columns
    /// (`None` for an empty map).
    pub fn draw(a_scans: usize, rng: &mut Rng) -> Option<Self> {
        let n = a_scans;
        if n == 0 {
            return None;
        }
        let span = ((rng.range(0.3, 0.7) * n as f64) as usize).min(n);
        let start = rng.below(n - span + 1);
        let shift = rng.range(10.0, 60.0) as isize * if rng.chance(0.5) { 1 } else { -1 };
        Some(Self { start, span, shift })
    }

    /// The retina labels of every A-scan moved by `shift_rows` (down for
    /// positive): a whole segmentation a few rows off (`None` for no shift
    /// or an empty map).
    pub fn shift_all(a_scans: usize, shift_rows: isize) -> Option<Self> {
        (a_scans > 0 && shift_rows != 0).then_some(Self {
            start: 0,
            span: a_scans,
            shift: shift_rows,
        })
    }

    /// Shifts the retina labels of one map (the needle stays).
    pub fn apply(&self, lab: &mut LabelMap, scratch: &mut Vec<u8>) {
        let rows = lab.rows() as isize;
        let end = (self.start + self.span).min(lab.a_scans());
        for c in self.start..end {
            let col = lab.a_scan_mut(c);
            scratch.clear();
            scratch.extend_from_slice(col);
            for (r, v) in col.iter_mut().enumerate() {
                let s = r as isize - self.shift;
                let moved = if (0..rows).contains(&s) {
                    scratch[s as usize]
                } else {
                    0
                };
                // Keep the needle where it is; move the retina labels.
                *v = if scratch[r] == Label::Needle as u8 {
                    scratch[r]
                } else if moved == Label::Needle as u8 {
                    0
                } else {
                    moved
                };
            }
        }
    }
}

impl Segmenter for OracleSegmenter {
    fn name(&self) -> &'static str {
        "oracle"
    }
    fn needs_pixels(&self) -> bool {
        false
    }
    fn segment(&mut self, scan: &B5Scan, out: &mut [LabelMap]) -> Result<(), PerceptionError> {
        let truth = scan.truth.as_ref().ok_or(PerceptionError::NoTruth)?;
        check_buffers(scan, out)?;
        for (o, t) in out.iter_mut().zip(truth) {
            o.clone_from(t);
        }
        if self.error_rate > 0.0 && self.rng.chance(self.error_rate) {
            corrupt_scan(out, &mut self.rng, &mut self.scratch);
        }
        Ok(())
    }
    fn streams(&self) -> bool {
        true
    }
    /// The wrong-scan draw is made at B-scan 0, as `segment` makes it once
    /// per B5-scan.
    fn segment_bscan(
        &mut self,
        scan: &B5Scan,
        b: usize,
        out: &mut LabelMap,
    ) -> Result<(), PerceptionError> {
        let truth = scan.truth.as_ref().ok_or(PerceptionError::NoTruth)?;
        let t = check_bscan(scan, b, out)?;
        let t = truth.get(t).ok_or(PerceptionError::NoTruth)?;
        out.clone_from(t);
        if b == 0 {
            self.frame = None;
            if self.error_rate > 0.0 && self.rng.chance(self.error_rate) {
                self.frame = Corruption::draw(out.a_scans(), &mut self.rng);
            }
        }
        if let Some(c) = self.frame {
            c.apply(out, &mut self.scratch);
        }
        Ok(())
    }
}
