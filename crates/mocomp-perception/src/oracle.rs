use crate::{check_buffers, PerceptionError, Segmenter};
use mocomp_core::{B5Scan, Label, LabelMap, Rng};

/// Returns the twin's ground truth, optionally with wrongly segmented scans
/// injected at `error_rate` (see [`corrupt_scan`]).
pub struct OracleSegmenter {
    error_rate: f64,
    rng: Rng,
    scratch: Vec<u8>,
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
    if n == 0 {
        return;
    }
    let span = ((rng.range(0.3, 0.7) * n as f64) as usize).min(n);
    let start = rng.below(n - span + 1);
    let shift = rng.range(10.0, 60.0) as isize * if rng.chance(0.5) { 1 } else { -1 };
    for lab in labels.iter_mut() {
        let rows = lab.rows() as isize;
        for c in start..start + span {
            let col = lab.a_scan_mut(c);
            scratch.clear();
            scratch.extend_from_slice(col);
            for (r, v) in col.iter_mut().enumerate() {
                let s = r as isize - shift;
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
}
