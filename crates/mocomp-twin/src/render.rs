//! The OCT renderer: one B-scan (grey image and ground-truth labels) from the
//! true geometry at the instant it is acquired.
//!
//! Image model (log-compressed display, 8-bit, as the authors' dataset):
//! `grey = clamp(floor + layer(t) - attenuation * depth_in_tissue -
//! rolloff - vessel_shadow + speckle)`, with `t` the relative depth between ILM (0)
//! and RPE (1), and `speckle` the log of fully developed speckle intensity
//! (exponential intensity -> ~5.6 dB SD) with a grain of ~2 rows x ~2 A-scans,
//! scaled by the display gain (grey levels per dB). The metal needle is a
//! bright specular top surface with a full shadow beneath it (it is opaque).
//!
//! Labels follow the authors' convention: needle (its visible top band), ILM
//! (the retina from the ILM down to the RPE), RPE (a band from the RPE top);
//! structures inside the needle shadow are not labelled, as in the authors'
//! annotations (`../shared/reference/anatomy.md`: the retina is hidden on the
//! needle side). A surface at fractional row `f` labels rows `>= ceil(f)`.

use crate::anatomy::{Appearance, Eye};
use mocomp_core::{BScan, Label, LabelMap, Rng, ScanGeometry};

/// The needle as the OCT sees it in one B-scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NeedlePose {
    /// Tip (end of the top surface) lateral position, um.
    pub tip_x_um: f64,
    /// Tip depth, um (downward).
    pub tip_z_um: f64,
    /// Physical lateral-over-axial slope of the shaft (tan of the angle from
    /// vertical); the shaft rises towards smaller x (tip right of entry).
    pub tan_from_vertical: f64,
}

impl NeedlePose {
    /// Depth of the needle's top surface at lateral position `x_um`, or
    /// `None` right of the tip.
    #[inline]
    pub fn top_z_um(&self, x_um: f64) -> Option<f64> {
        (x_um <= self.tip_x_um)
            .then(|| self.tip_z_um - (self.tip_x_um - x_um) / self.tan_from_vertical)
    }
}

/// Surfaces of one B-scan, per A-scan, in um (downward).
#[derive(Debug, Clone, Copy)]
pub struct SurfacesUm<'a> {
    pub ilm_um: &'a [f64],
    pub rpe_um: &'a [f64],
    pub needle: Option<NeedlePose>,
}

const T0: f32 = -0.2;
const T1: f32 = 3.0;
const LUT_N: usize = 6400;
const TILE_COLS: usize = 1024;
/// Rows of the needle's visible specular band (and its label band).
pub const NEEDLE_BAND_ROWS: usize = 8;
/// Rows of the RPE label band.
pub const RPE_BAND_ROWS: usize = 8;

/// Per-scene renderer: layer look-up table and a speckle tile.
#[derive(Debug, Clone)]
pub struct Renderer {
    g: ScanGeometry,
    app: Appearance,
    lut: Vec<f32>,
    lut_scale: f32,
    tile: Vec<i8>,
    tile_rows: usize,
    /// Noise-floor level of each row (sensitivity roll-off included).
    floor_row: Vec<i16>,
}

/// Layer levels above the floor (grey levels), by relative depth: the
/// standard OCT appearance of the retina and choroid.
fn layer_level(t: f32) -> f32 {
    const L: &[(f32, f32)] = &[
        (-1.0, 0.0),
        (0.0, 0.0),
        (0.0, 170.0), // ILM / NFL: bright
        (0.03, 150.0),
        (0.10, 125.0),
        (0.10, 95.0), // GCL
        (0.18, 95.0),
        (0.18, 115.0), // IPL
        (0.32, 110.0),
        (0.32, 45.0), // INL: dark
        (0.43, 45.0),
        (0.43, 100.0), // OPL
        (0.49, 95.0),
        (0.49, 35.0), // ONL: dark
        (0.77, 35.0),
        (0.77, 80.0), // ELM
        (0.79, 80.0),
        (0.79, 40.0),
        (0.82, 40.0),
        (0.82, 150.0), // ellipsoid zone
        (0.86, 150.0),
        (0.86, 60.0), // outer segments
        (1.0, 60.0),
        (1.0, 205.0), // RPE: brightest
        (1.08, 195.0),
        (1.08, 150.0), // Bruch / choriocapillaris
        (1.14, 150.0),
        (1.14, 115.0), // choroid
        (1.6, 95.0),
        (1.6, 70.0), // sclera
        (3.0, 25.0),
    ];
    let mut v = 0.0;
    for w in L.windows(2) {
        let ((t0, a), (t1, b)) = (w[0], w[1]);
        if t >= t0 && t < t1 {
            v = if t1 > t0 {
                a + (b - a) * (t - t0) / (t1 - t0)
            } else {
                b
            };
        }
    }
    if t >= 3.0 {
        v = 25.0;
    }
    v
}

impl Renderer {
    /// Builds the renderer for one eye. `nominal_thickness_rows` sets the
    /// axial blur of the layer edges (axial PSF ~1.2 rows) in relative units.
    pub fn new(g: &ScanGeometry, eye: &Eye, nominal_thickness_rows: f64, rng: &mut Rng) -> Self {
        let app = eye.appearance.clone();
        let lut_scale = LUT_N as f32 / (T1 - T0);
        let raw: Vec<f32> = (0..LUT_N)
            .map(|i| layer_level(T0 + i as f32 / lut_scale) * app.contrast)
            .collect();
        // Gaussian blur: the axial point-spread function.
        let sigma = (1.2 / nominal_thickness_rows.max(20.0)) as f32 * lut_scale;
        let half = (3.0 * sigma).ceil() as isize;
        let kernel: Vec<f32> = (-half..=half)
            .map(|k| (-(k as f32).powi(2) / (2.0 * sigma * sigma)).exp())
            .collect();
        let ksum: f32 = kernel.iter().sum();
        let lut = (0..LUT_N as isize)
            .map(|i| {
                kernel
                    .iter()
                    .enumerate()
                    .map(|(k, w)| {
                        w * raw[(i + k as isize - half).clamp(0, LUT_N as isize - 1) as usize]
                    })
                    .sum::<f32>()
                    / ksum
                    + app.floor
            })
            .collect();
        let tile_rows = 2 * g.rows;
        let tile = speckle_tile(TILE_COLS, tile_rows, app.speckle_gain, rng);
        let floor_row = (0..g.rows)
            .map(|r| (app.floor - app.rolloff * r as f32 / g.rows as f32).round() as i16)
            .collect();
        Self {
            g: *g,
            floor_row,
            app,
            lut,
            lut_scale,
            tile,
            tile_rows,
        }
    }

    /// Renders one B-scan. `image` is skipped when `None` (label-only
    /// rendering for the oracle segmenter). `shadow_per_col` is the vessel
    /// shadow of each A-scan.
    pub fn render(
        &self,
        s: &SurfacesUm<'_>,
        shadow_per_col: &[f32],
        rng: &mut Rng,
        mut image: Option<&mut BScan>,
        labels: &mut LabelMap,
    ) {
        let g = &self.g;
        let rows = g.rows;
        let inv_row = 1.0 / g.um_per_row;
        let col_off = rng.below(TILE_COLS);
        let row_off = rng.below(self.tile_rows - rows);
        let floor = self.app.floor;
        let att_per_row = self.app.attenuation_per_um * g.um_per_row as f32;
        let roll_per_row = self.app.rolloff / rows as f32;
        // Several per-column arrays are read at `c`: an index loop is clearest.
        #[allow(clippy::needless_range_loop)]
        for c in 0..g.a_scans {
            let x = g.x_um(c as f64);
            let il = (s.ilm_um[c] * inv_row) as f32;
            let rp = (s.rpe_um[c] * inv_row) as f32;
            let ntop = s
                .needle
                .and_then(|n| n.top_z_um(x))
                .map(|z| (z * inv_row) as f32);
            // Rows at and below the needle top are shadowed (opaque metal).
            let shadow_from = ntop.map_or(rows, |n| n.max(0.0).ceil() as usize).min(rows);
            // Labels.
            let lab = labels.a_scan_mut(c);
            lab.fill(Label::Background as u8);
            let ilm_r = (il.ceil().max(0.0) as usize).min(rows);
            let rpe_r = (rp.ceil().max(0.0) as usize).min(rows);
            let rpe_end = (rpe_r + RPE_BAND_ROWS).min(rows);
            lab[ilm_r.min(shadow_from)..rpe_r.min(shadow_from)].fill(Label::Ilm as u8);
            lab[rpe_r.min(shadow_from)..rpe_end.min(shadow_from)].fill(Label::Rpe as u8);
            // The needle's visible top band (only where it is inside the window).
            let band = ntop.map(|n| {
                let top = n.ceil();
                let lo = top.max(0.0) as usize;
                let hi = ((top + NEEDLE_BAND_ROWS as f32).max(0.0) as usize).min(rows);
                (top, lo.min(rows), hi)
            });
            if let Some((_, lo, hi)) = band {
                lab[lo..hi.max(lo)].fill(Label::Needle as u8);
            }
            let Some(img) = image.as_deref_mut() else {
                continue;
            };
            let tcol = (c + col_off) % TILE_COLS;
            let sp =
                &self.tile[tcol * self.tile_rows + row_off..tcol * self.tile_rows + row_off + rows];
            let out = img.a_scan_mut(c);
            let inv_thick = 1.0 / (rp - il).max(1.0);
            let vshadow = shadow_per_col[c];
            let tissue_start = ((il + T0 / inv_thick).floor().max(0.0) as usize).min(shadow_from);
            let tissue_end = ((il + T1 / inv_thick).ceil().max(0.0) as usize).min(shadow_from);
            // Vitreous above the tissue: noise floor only (integer, vectorises).
            for ((o, &b), &n) in out[..tissue_start]
                .iter_mut()
                .zip(&self.floor_row[..tissue_start])
                .zip(&sp[..tissue_start])
            {
                *o = (b + n as i16).clamp(0, 255) as u8;
            }
            for r in tissue_start..tissue_end {
                let rf = r as f32;
                let t = (rf - il) * inv_thick;
                let idx = (((t - T0) * self.lut_scale) as usize).min(LUT_N - 1);
                let depth = (rf - il).max(0.0);
                let vs = if t > 0.08 { vshadow } else { 0.0 };
                let v = self.lut[idx] - att_per_row * depth - roll_per_row * rf - vs;
                out[r] = clamp_u8(v.max(floor * 0.6) + sp[r] as f32);
            }
            for ((o, &b), &n) in out[tissue_end..shadow_from]
                .iter_mut()
                .zip(&self.floor_row[tissue_end..shadow_from])
                .zip(&sp[tissue_end..shadow_from])
            {
                *o = (b + n as i16).clamp(0, 255) as u8;
            }
            if shadow_from < rows {
                let (top, lo, hi) = band.unwrap_or((0.0, rows, rows));
                for (r, o) in out.iter_mut().enumerate().take(hi).skip(lo) {
                    let k = r as f32 - top;
                    *o = clamp_u8(250.0 - 9.0 * k + 0.3 * sp[r] as f32);
                }
                for (r, o) in out.iter_mut().enumerate().skip(hi.max(shadow_from)) {
                    *o = clamp_u8(floor * 0.8 + sp[r] as f32);
                }
            }
        }
    }
}

#[inline]
fn clamp_u8(v: f32) -> u8 {
    v.clamp(0.0, 255.0) as u8
}

/// Log-compressed, spatially correlated speckle (zero-mean in log domain),
/// in grey levels, A-scan-major `cols x rows`.
fn speckle_tile(cols: usize, rows: usize, gain_per_db: f32, rng: &mut Rng) -> Vec<i8> {
    let n = cols * rows;
    let mut re: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    let mut im: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    // Correlate: [1 2 1] axially (grain ~2 rows) and laterally (~2 A-scans).
    for f in [&mut re, &mut im] {
        let src = f.clone();
        for c in 0..cols {
            for r in 0..rows {
                let i = c * rows + r;
                let up = if r > 0 { src[i - 1] } else { src[i] };
                let dn = if r + 1 < rows { src[i + 1] } else { src[i] };
                f[i] = up + 2.0 * src[i] + dn;
            }
        }
        let src = f.clone();
        for c in 0..cols {
            let l = if c > 0 { c - 1 } else { cols - 1 };
            let rr = (c + 1) % cols;
            for r in 0..rows {
                f[c * rows + r] = src[l * rows + r] + 2.0 * src[c * rows + r] + src[rr * rows + r];
            }
        }
    }
    let mut inten: Vec<f32> = re.iter().zip(&im).map(|(a, b)| a * a + b * b).collect();
    let mean = inten.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    // 10 log10 of exponential intensity has mean -2.51 dB: remove it.
    for v in &mut inten {
        *v = 10.0 * (*v / mean as f32).max(1e-6).log10() + 2.51;
    }
    inten
        .iter()
        .map(|&db| (db * gain_per_db).clamp(-127.0, 127.0) as i8)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anatomy::AnatomySpec;

    #[test]
    fn layers_show_and_labels_follow_surfaces() {
        let g = ScanGeometry::default();
        let mut rng = Rng::new(5);
        let eye = Eye::draw(&AnatomySpec::default(), &g, &mut rng, 100.0).unwrap();
        let r = Renderer::new(&g, &eye, 140.0, &mut rng);
        let ilm: Vec<f64> = (0..g.a_scans).map(|_| 800.0).collect();
        let rpe: Vec<f64> = (0..g.a_scans).map(|_| 1260.0).collect();
        let needle = NeedlePose {
            tip_x_um: 1600.0,
            tip_z_um: 600.0,
            tan_from_vertical: 0.7,
        };
        let s = SurfacesUm {
            ilm_um: &ilm,
            rpe_um: &rpe,
            needle: Some(needle),
        };
        let mut img = BScan::zeros(g.a_scans, g.rows);
        let mut lab = LabelMap::zeros(g.a_scans, g.rows);
        r.render(
            &s,
            &vec![0.0; g.a_scans],
            &mut rng,
            Some(&mut img),
            &mut lab,
        );
        let c = 800; // right of the tip
        assert_eq!(
            lab.top_row(c, Label::Ilm),
            Some((800.0 / g.um_per_row).ceil() as usize)
        );
        assert_eq!(
            lab.top_row(c, Label::Rpe),
            Some((1260.0 / g.um_per_row).ceil() as usize)
        );
        assert_eq!(lab.top_row(c, Label::Needle), None);
        // The tip column shows the needle and hides the retina below it.
        let tc = 399;
        let nt = lab.top_row(tc, Label::Needle).unwrap();
        assert!((nt as f64 - 600.0 / g.um_per_row).abs() < 3.0);
        assert_eq!(lab.top_row(tc, Label::Ilm), None);
        // Mean brightness: vitreous < retina; RPE band brightest; shadow dark.
        let mean = |c: usize, r0: usize, r1: usize| {
            img.a_scan(c)[r0..r1].iter().map(|&v| v as f64).sum::<f64>() / (r1 - r0) as f64
        };
        let il = (800.0 / g.um_per_row) as usize;
        let rp = (1260.0 / g.um_per_row) as usize;
        assert!(mean(c, 20, il - 20) + 40.0 < mean(c, il + 2, il + 10));
        assert!(mean(c, rp + 1, rp + 6) > mean(c, rp - 25, rp - 5) + 40.0);
        assert!(mean(tc, nt + 10, 1000) < mean(c, il, rp) - 30.0);
        assert!(mean(tc, nt, nt + 3) > 200.0);
    }
}
