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
//!   background. With the needle redraw on, the A-scans between samples are
//!   completed by `mocomp_perception::postprocess` (layers interpolated from
//!   the net's sub-row tops, needle redrawn, ILM put on the image's edge),
//!   which needs no network.

use burn::tensor::{Device, Tensor, TensorData};
use mocomp_core::{B5Scan, BScan, Label, LabelMap};
use mocomp_perception::postprocess::{refine_decimated_labels, subrow_top, LayerTops};
use mocomp_perception::{PerceptionError, Segmenter};

// The window geometry and the label post-processing need no network: they
// live in `mocomp_perception::postprocess`, re-exported here for the
// dataset builder and the tests that place bands.
pub use mocomp_perception::postprocess::{
    fill_window, realtime_window, source_col, surface_tops, Window, ILM_REFINE_ROWS,
};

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

/// The UNet segmenter.
pub struct UnetSegmenter {
    net: Unet,
    cfg: UnetConfig,
    device: Device,
    mode: InferenceMode,
    input: Vec<f32>,
    logits: Vec<f32>,
    argmax: Vec<u8>,
    /// Sub-row ILM and RPE tops (B-scan rows) of each input column of each
    /// B-scan of the last batch, `[b * cols + j]`.
    tops: Vec<LayerTops>,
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
        self.tops.resize(bscans.len() * w.cols, LayerTops::NONE);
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
                let tops = &self.tops[b * w.cols..(b + 1) * w.cols];
                refine_decimated_labels(img, &w, tops, refine_ilm, lab);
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
                let top =
                    |cls: Label| subrow_top(&self.argmax, lg, wc, j, cls as u8) + w.row0[j] as f64;
                self.tops[b * wc + j] = LayerTops {
                    ilm: top(Label::Ilm),
                    rpe: top(Label::Rpe),
                };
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
