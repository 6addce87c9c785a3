//! Perception: segmenters (B5-scan -> label maps) and surface analysis
//! (label maps -> top-surface point cloud -> ILM depth, needle tip, relative
//! depth, quality figures). Pure algorithms: no I/O, no clock.

mod classical;
mod oracle;
pub mod postprocess;
mod surfaces;
mod tracker;

pub use classical::{ClassicalParams, ClassicalSegmenter};
pub use oracle::{corrupt_scan, Corruption, OracleSegmenter};
pub use surfaces::{ScanMeasurement, SurfaceAnalyzer, Surfaces, TipEstimate};
pub use tracker::{RetinaObservation, RetinaTracker, TrackerParams, MAX_BSCANS};

use mocomp_core::{B5Scan, BScan, LabelMap};
use thiserror::Error;

/// Errors of the perception crate.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PerceptionError {
    /// The scan's size or B-scan count is wrong.
    #[error("bad scan: {0}")]
    BadScan(String),
    /// The oracle was given a scan without ground truth.
    #[error(
        "the oracle segmenter needs ground truth, and this scan has none (real scans never do)"
    )]
    NoTruth,
    /// Output buffers do not match the scan.
    #[error("label buffers do not match the scan: {0}")]
    Buffers(String),
    /// The segmenter cannot do what was asked.
    #[error("unsupported: {0}")]
    Unsupported(String),
}

/// Turns the B-scans of a B5-scan into label maps (authors' convention:
/// 0 background, 1 needle, 2 ILM, 3 RPE; only top surfaces matter). A
/// segmenter gets the whole B5-scan so that it can batch.
pub trait Segmenter: Send {
    /// Short name for logs and metrics.
    fn name(&self) -> &'static str;
    /// Whether it reads pixels (the oracle only reads ground truth).
    fn needs_pixels(&self) -> bool {
        true
    }
    /// Writes one label map per B-scan into `out` (caller-owned).
    fn segment(&mut self, scan: &B5Scan, out: &mut [LabelMap]) -> Result<(), PerceptionError>;
    /// Whether it can segment one B-scan at a time
    /// ([`Segmenter::segment_bscan`]): each map then depends on its own
    /// B-scan only, so a pipeline may segment a B-scan as soon as it is
    /// acquired. The UNet's band crop is placed from the whole B5-scan and
    /// does not.
    fn streams(&self) -> bool {
        false
    }
    /// Writes B-scan `b`'s label map (called for b = 0, 1, .. of a B5-scan,
    /// in order; the maps equal those [`Segmenter::segment`] writes).
    fn segment_bscan(
        &mut self,
        _scan: &B5Scan,
        _b: usize,
        _out: &mut LabelMap,
    ) -> Result<(), PerceptionError> {
        Err(PerceptionError::Unsupported(format!(
            "the {} segmenter needs whole B5-scans",
            self.name()
        )))
    }
}

/// Checks B-scan `b` of `scan` against its label map; returns `b`.
pub(crate) fn check_bscan(
    scan: &B5Scan,
    b: usize,
    out: &LabelMap,
) -> Result<usize, PerceptionError> {
    let img = scan.bscans.get(b).ok_or_else(|| {
        PerceptionError::BadScan(format!(
            "no B-scan {b} in a B5-scan of {}",
            scan.bscans.len()
        ))
    })?;
    check_pair(b, img, out)?;
    Ok(b)
}

/// B-scan `b`'s image and label map have the same size.
fn check_pair(b: usize, img: &BScan, lab: &LabelMap) -> Result<(), PerceptionError> {
    if img.a_scans() != lab.a_scans() || img.rows() != lab.rows() {
        return Err(PerceptionError::Buffers(format!(
            "B-scan {b}: image {}x{} vs labels {}x{}",
            img.a_scans(),
            img.rows(),
            lab.a_scans(),
            lab.rows()
        )));
    }
    Ok(())
}

pub(crate) fn check_buffers(scan: &B5Scan, out: &[LabelMap]) -> Result<(), PerceptionError> {
    if out.len() != scan.bscans.len() {
        return Err(PerceptionError::Buffers(format!(
            "{} label maps for {} B-scans",
            out.len(),
            scan.bscans.len()
        )));
    }
    for (b, (img, lab)) in scan.bscans.iter().zip(out).enumerate() {
        check_pair(b, img, lab)?;
    }
    Ok(())
}
