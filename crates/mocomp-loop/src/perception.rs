//! Perception of B5-scans: segmenter -> surfaces -> measurement, whole or
//! B-scan by B-scan as they are acquired. Buffers are owned here (nothing
//! is allocated per scan).

use crate::LoopError;
use mocomp_core::{B5Scan, LabelMap, ScanGeometry};
use mocomp_perception::{Corruption, ScanMeasurement, Segmenter, SurfaceAnalyzer, Surfaces};

/// Where a B5-scan measured B-scan by B-scan has got to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct StreamPos {
    seq: u64,
    /// The next B-scan due.
    next: usize,
}

/// A B5-scan's measurement, and whether fault injection altered its labels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasuredScan {
    pub measurement: ScanMeasurement,
    pub tampered: bool,
}

/// A retinal sample of one B-scan: its acquisition time and the retina's
/// displacement from its template (um, downward).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetinaSample {
    pub t_s: f64,
    pub dz_um: f64,
}

/// Segmentation and surface analysis of B5-scans, with buffers owned here
/// (nothing is allocated per scan).
pub struct Perception {
    segmenter: Box<dyn Segmenter>,
    labels: Vec<LabelMap>,
    surfaces: Surfaces,
    analyzer: SurfaceAnalyzer,
    /// The B5-scan being measured B-scan by B-scan.
    stream: Option<StreamPos>,
    scratch: Vec<u8>,
}

impl Perception {
    /// Perception for scans of geometry `g`; `seed` seeds the RANSAC of the
    /// needle fit (a recording stores it so replay draws the same).
    pub fn new(segmenter: Box<dyn Segmenter>, g: &ScanGeometry, seed: u64) -> Self {
        Perception {
            segmenter,
            labels: (0..g.n_bscans)
                .map(|_| LabelMap::zeros(g.a_scans, g.rows))
                .collect(),
            surfaces: Surfaces::new(g.n_bscans, g.a_scans),
            analyzer: SurfaceAnalyzer::new(g, seed),
            stream: None,
            scratch: Vec::new(),
        }
    }

    /// Measures one B5-scan. `tamper` may alter the label maps before the
    /// surfaces are extracted (fault injection) and says whether it did.
    pub fn measure(
        &mut self,
        scan: &B5Scan,
        tamper: &mut dyn FnMut(&mut [LabelMap]) -> bool,
    ) -> Result<MeasuredScan, LoopError> {
        self.stream = None;
        self.segmenter.segment(scan, &mut self.labels)?;
        let tampered = tamper(&mut self.labels);
        self.surfaces.extract(&self.labels);
        let m =
            self.analyzer
                .analyze_timed(&self.surfaces, scan.seq, scan.t_mid_s(), &scan.t_bscan_s);
        Ok(MeasuredScan {
            measurement: m,
            tampered,
        })
    }

    /// Whether B-scans can be measured one at a time as they are acquired
    /// ([`Perception::measure_bscan`]): the segmenter must say so.
    pub fn streams(&self) -> bool {
        self.segmenter.streams()
    }

    /// Segments and registers B-scan `b` of the B5-scan `scan` under way
    /// (`b` = 0, 1, .. in order; only `scan.bscans[b]` and
    /// `scan.t_bscan_s[b]` need to be there yet), with `corrupt` applied to
    /// its labels (fault injection). Returns its retinal sample. [`Perception::finish`] then measures the whole scan
    /// from the labels made here; the result equals [`Perception::measure`].
    pub fn measure_bscan(
        &mut self,
        scan: &B5Scan,
        b: usize,
        corrupt: Option<&Corruption>,
    ) -> Result<Option<RetinaSample>, LoopError> {
        let expected = match self.stream {
            Some(p) if p.seq == scan.seq => p.next,
            _ => 0,
        };
        if b != expected || b >= self.labels.len() {
            return Err(LoopError::BscanOutOfOrder {
                seq: scan.seq,
                b,
                expected,
                n_bscans: self.labels.len(),
            });
        }
        let t_s = *scan
            .t_bscan_s
            .get(b)
            .ok_or(LoopError::BscanWithoutTime { seq: scan.seq, b })?;
        if b == 0 {
            self.analyzer.begin_scan();
        }
        let lab = &mut self.labels[b];
        self.segmenter.segment_bscan(scan, b, lab)?;
        if let Some(c) = corrupt {
            c.apply(lab, &mut self.scratch);
        }
        self.surfaces.extract_bscan(b, lab);
        self.stream = Some(StreamPos {
            seq: scan.seq,
            next: b + 1,
        });
        Ok(self
            .analyzer
            .observe_bscan(&self.surfaces, b, t_s)
            .map(|(t_s, dz_um)| RetinaSample { t_s, dz_um }))
    }

    /// Measures the B5-scan whose B-scans all went through
    /// [`Perception::measure_bscan`].
    pub fn finish(&mut self, scan: &B5Scan) -> Result<ScanMeasurement, LoopError> {
        match self.stream.take() {
            Some(p) if p.seq == scan.seq && p.next == self.labels.len() => {}
            _ => return Err(LoopError::ScanUnfinished { seq: scan.seq }),
        }
        self.surfaces.extract(&self.labels);
        self.analyzer
            .finish_scan(&self.surfaces, scan.seq, scan.t_mid_s())
            .ok_or(LoopError::ScanNotBegun { seq: scan.seq })
    }
}
