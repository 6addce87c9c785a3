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
use mocomp_core::{B5Scan, BScan, LabelMap};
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
    },
}

impl InferenceMode {
    /// The default real-time mode: 288 rows (950 um) starting 96 rows
    /// (317 um) above the retina, every 8th A-scan (32 um apart; the 42 G
    /// needle is ~110 um wide, so it still spans 3 or more columns).
    pub const REALTIME: InferenceMode = InferenceMode::Realtime {
        band_rows: 288,
        rows_above: 96,
        decimate: 8,
    };
}

/// Where the net's input window sits in the B-scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub row0: usize,
    pub rows: usize,
    /// Net input width (padded) and the A-scan of each input column.
    pub cols: usize,
    pub col_offset: usize,
    pub decimate: usize,
}

/// The UNet segmenter.
pub struct UnetSegmenter {
    net: Unet,
    cfg: UnetConfig,
    device: Device,
    mode: InferenceMode,
    input: Vec<f32>,
    logits: Vec<f32>,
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
                    row0: 0,
                    rows: rows.div_ceil(m) * m,
                    cols,
                    col_offset: (cols - a_scans) / 2,
                    decimate: 1,
                }
            }
            InferenceMode::Realtime {
                band_rows,
                rows_above,
                decimate,
            } => realtime_window(bscans, band_rows, rows_above, decimate, m),
        }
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
        let n = bscans.len();
        let (h, wc) = (w.rows, w.cols);
        self.input.clear();
        self.input.resize(n * h * wc, 0.0);
        for (b, img) in bscans.iter().enumerate() {
            fill_window(img, &w, &mut self.input[b * h * wc..(b + 1) * h * wc]);
        }
        let x = Tensor::<4>::from_data(
            TensorData::new(std::mem::take(&mut self.input), [n, 1, h, wc]),
            &self.device,
        );
        let y = self.net.forward(x);
        let k = self.cfg.out_channels;
        self.logits = y
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| UnetError::Input(format!("reading logits: {e:?}")))?;
        if self.logits.len() != n * k * h * wc {
            return Err(UnetError::Input("logits have the wrong size".into()));
        }
        let plane = h * wc;
        for (b, lab) in out.iter_mut().enumerate() {
            let lg = &self.logits[b * k * plane..(b + 1) * k * plane];
            for col in 0..a_scans {
                let j = w.col_offset + col / w.decimate;
                let dst = lab.a_scan_mut(col);
                dst.fill(0);
                let r_end = (w.row0 + h).min(rows);
                for r in w.row0..r_end {
                    let p = (r - w.row0) * wc + j;
                    let mut best = 0usize;
                    let mut bv = lg[p];
                    for c in 1..k {
                        let v = lg[c * plane + p];
                        if v > bv {
                            bv = v;
                            best = c;
                        }
                    }
                    dst[r] = best.min(255) as u8;
                }
            }
        }
        self.input = Vec::new();
        self.last_window = Some(w);
        Ok(w)
    }
}

/// The real-time window for these B-scans: `band_rows` rows starting
/// `rows_above` above the detected retina top, every `decimate`-th A-scan,
/// the width padded to a multiple of `multiple`.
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
    let top = retina_top_row(bscans, decimate);
    let band = band_rows.min(rows.div_ceil(multiple) * multiple);
    let row0 = top
        .saturating_sub(rows_above)
        .min(rows.saturating_sub(band));
    Window {
        row0,
        rows: band,
        cols,
        col_offset: (cols - used) / 2,
        decimate,
    }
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
        let r_end = (w.row0 + w.rows).min(rows);
        for (r, &v) in a[w.row0.min(r_end)..r_end].iter().enumerate() {
            plane[r * w.cols + j] = v as f32;
        }
    }
}

/// The A-scan an input column reads, if any (padding columns read none).
pub fn source_col(w: &Window, j: usize, a_scans: usize) -> Option<usize> {
    let jj = j.checked_sub(w.col_offset)?;
    let col = jj * w.decimate + w.decimate / 2;
    if jj * w.decimate >= a_scans {
        return None;
    }
    Some(col.min(a_scans - 1))
}

/// The first row where most sampled A-scans are brighter than the image's
/// mean + 0.5 sd: the top of the retina. Bright needle rows cover few
/// A-scans, so they do not trigger it.
fn retina_top_row(bscans: &[BScan], decimate: usize) -> usize {
    let rows = bscans[0].rows();
    let a_scans = bscans[0].a_scans();
    let step = decimate.max(1);
    let (mut s, mut s2, mut n) = (0f64, 0f64, 0f64);
    for b in bscans {
        for c in (0..a_scans).step_by(step) {
            for &v in b.a_scan(c).iter().step_by(4) {
                let v = v as f64;
                s += v;
                s2 += v * v;
                n += 1.0;
            }
        }
    }
    if n == 0.0 {
        return 0;
    }
    let mean = s / n;
    let sd = (s2 / n - mean * mean).max(0.0).sqrt();
    let thr = (mean + 0.5 * sd) as u8;
    let mut count = vec![0u32; rows];
    let mut cols = 0u32;
    for b in bscans {
        for c in (0..a_scans).step_by(step) {
            cols += 1;
            for (r, &v) in b.a_scan(c).iter().enumerate() {
                if v > thr {
                    count[r] += 1;
                }
            }
        }
    }
    // Smooth over 5 rows; the first row above half the A-scans.
    let half = cols as f32 * 0.5;
    let mut best = (0usize, 0f32);
    for r in 0..rows {
        let lo = r.saturating_sub(2);
        let hi = (r + 3).min(rows);
        let m = count[lo..hi].iter().sum::<u32>() as f32 / (hi - lo) as f32;
        if m > half {
            return r;
        }
        if m > best.1 {
            best = (r, m);
        }
    }
    best.0
}

impl Segmenter for UnetSegmenter {
    fn name(&self) -> &'static str {
        match self.mode {
            InferenceMode::Full => "unet-full",
            InferenceMode::Realtime { .. } => "unet",
        }
    }
    fn segment(&mut self, scan: &B5Scan, out: &mut [LabelMap]) -> Result<(), PerceptionError> {
        self.segment_bscans(&scan.bscans, out)
            .map(|_| ())
            .map_err(|e| PerceptionError::BadScan(e.to_string()))
    }
}
