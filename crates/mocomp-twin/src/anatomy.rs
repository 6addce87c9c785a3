//! Eye anatomy randomised per scene.
//!
//! Ranges come from `../shared/reference/anatomy.md` (61 annotated B-scans of
//! the authors' dataset, 3.30 um/row, 4 um/column):
//! - ILM row p10..p90 = 113..389 (median 243);
//! - per-image median ILM->RPE thickness p10..p90 = 400..506 um (median 470);
//! - ILM slope mostly within -0.65..0.22 rows/column, nearly flat locally;
//! - sessions differ a lot, so depth, tilt and thickness are drawn per scene.
//!
//! Curvature: a porcine eye has an axial length of ~24 mm (radius ~12 mm), so
//! an open-sky eye cup is a shallow bowl: over the 4 mm scan the ILM rises by
//! x^2 / 2R towards the edges (tens of um). Layer reflectivities follow the
//! standard OCT appearance of the retina (bright NFL and plexiform layers,
//! dark nuclear layers, bright ellipsoid zone, brightest RPE, choroid below).

use crate::TwinError;
use mocomp_core::{Rng, ScanGeometry};
use serde::{Deserialize, Serialize};

/// Ranges from which each scene's anatomy is drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnatomySpec {
    /// ILM row at the image centre (anatomy.md: p10..p90 = 113..389).
    pub ilm_center_row: [f64; 2],
    /// SD of the lateral ILM tilt, rows per column (anatomy.md slope spread).
    pub tilt_sd_rows_per_col: f64,
    /// Maximum absolute lateral tilt, rows per column.
    pub tilt_max_rows_per_col: f64,
    /// Maximum slow-axis tilt, um per um (the B5 band is only 0.1 mm wide).
    pub tilt_y_max: f64,
    /// Eye (bowl) radius range, mm (porcine axial length ~24 mm).
    pub eye_radius_mm: [f64; 2],
    /// Retina thickness ILM->RPE mean and SD, um (anatomy.md: median 470,
    /// p10..p90 400..506).
    pub thickness_mean_um: f64,
    pub thickness_sd_um: f64,
    /// Thickness clamp, um (anatomy.md per-image medians 341..576).
    pub thickness_range_um: [f64; 2],
    /// Amplitude of smooth lateral undulations of the surfaces, um.
    pub undulation_um: f64,
    /// Number of retinal vessels (each casts a shadow), range.
    pub vessels: [usize; 2],
    /// Vessel width range, um (retinal arterioles/venules near the disc:
    /// tens of um).
    pub vessel_width_um: [f64; 2],
    /// Grey levels a vessel removes beneath it, range.
    pub vessel_shadow_grey: [f64; 2],
    /// Noise-floor (vitreous) mean grey level, range (calibrated against
    /// the authors' 8-bit JPEG B-scans: dark but not black vitreous).
    pub floor_grey: [f64; 2],
    /// Multiplier of all layer contrasts, range (session-to-session gain).
    pub contrast: [f64; 2],
    /// Display gain of the log-speckle, grey levels per dB, range
    /// (fully developed speckle has ~5.6 dB SD in log display).
    pub speckle_gain_grey_per_db: [f64; 2],
    /// Signal attenuation with depth in tissue, grey levels per um, range.
    pub attenuation_grey_per_um: [f64; 2],
    /// Spectral-domain sensitivity roll-off over the full depth, grey
    /// levels, range.
    pub rolloff_grey: [f64; 2],
}

impl Default for AnatomySpec {
    fn default() -> Self {
        Self {
            ilm_center_row: [130.0, 380.0],
            tilt_sd_rows_per_col: 0.12,
            tilt_max_rows_per_col: 0.3,
            tilt_y_max: 0.05,
            eye_radius_mm: [10.0, 16.0],
            thickness_mean_um: 465.0,
            thickness_sd_um: 50.0,
            thickness_range_um: [350.0, 580.0],
            undulation_um: 6.0,
            vessels: [0, 3],
            vessel_width_um: [30.0, 90.0],
            vessel_shadow_grey: [15.0, 45.0],
            floor_grey: [18.0, 34.0],
            contrast: [0.75, 1.15],
            speckle_gain_grey_per_db: [4.0, 5.5],
            attenuation_grey_per_um: [0.03, 0.08],
            rolloff_grey: [5.0, 25.0],
        }
    }
}

impl AnatomySpec {
    /// Checks ranges; names the offending field.
    pub fn validate(&self) -> Result<(), TwinError> {
        let pair = |f: &str, p: [f64; 2], lo: f64| {
            if p.iter().all(|v| v.is_finite()) && p[0] <= p[1] && p[0] >= lo {
                Ok(())
            } else {
                Err(TwinError::Config(format!(
                    "anatomy.{f} must be an ordered finite pair >= {lo} (got {p:?})"
                )))
            }
        };
        pair("ilm_center_row", self.ilm_center_row, 0.0)?;
        pair("eye_radius_mm", self.eye_radius_mm, 1.0)?;
        pair("thickness_range_um", self.thickness_range_um, 50.0)?;
        pair("vessel_width_um", self.vessel_width_um, 0.0)?;
        pair("vessel_shadow_grey", self.vessel_shadow_grey, 0.0)?;
        pair("floor_grey", self.floor_grey, 0.0)?;
        pair("contrast", self.contrast, 0.0)?;
        pair(
            "speckle_gain_grey_per_db",
            self.speckle_gain_grey_per_db,
            0.0,
        )?;
        pair("attenuation_grey_per_um", self.attenuation_grey_per_um, 0.0)?;
        pair("rolloff_grey", self.rolloff_grey, 0.0)?;
        if self.floor_grey[1] > 200.0 || self.contrast[1] > 4.0 {
            return Err(TwinError::Config(
                "anatomy.floor_grey must stay <= 200 and anatomy.contrast <= 4 (8-bit display)"
                    .into(),
            ));
        }
        for (f, v) in [
            ("tilt_sd_rows_per_col", self.tilt_sd_rows_per_col),
            ("tilt_max_rows_per_col", self.tilt_max_rows_per_col),
            ("tilt_y_max", self.tilt_y_max),
            ("thickness_mean_um", self.thickness_mean_um),
            ("thickness_sd_um", self.thickness_sd_um),
            ("undulation_um", self.undulation_um),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(TwinError::Config(format!(
                    "anatomy.{f} must be finite and >= 0 (got {v})"
                )));
            }
        }
        if self.vessels[0] > self.vessels[1] {
            return Err(TwinError::Config(
                "anatomy.vessels must be [min, max]".into(),
            ));
        }
        Ok(())
    }
}

/// Per-scene imaging appearance (randomised: domain randomisation for
/// learned segmenters, and realism across sessions for the classical one).
#[derive(Debug, Clone, PartialEq)]
pub struct Appearance {
    /// Mean grey level of the noise floor (vitreous).
    pub floor: f32,
    /// Multiplier of all layer contrasts.
    pub contrast: f32,
    /// Display gain of the log-speckle, grey levels per dB.
    pub speckle_gain: f32,
    /// Signal attenuation with depth in tissue, grey levels per um.
    pub attenuation_per_um: f32,
    /// Sensitivity roll-off over the full depth, grey levels.
    pub rolloff: f32,
}

/// A retinal vessel: bright in the NFL, shadowing the tissue beneath.
#[derive(Debug, Clone, PartialEq)]
pub struct Vessel {
    pub x_um: f64,
    pub width_um: f64,
    /// Grey levels removed below the vessel.
    pub shadow: f32,
}

/// One drawn eye.
#[derive(Debug, Clone)]
pub struct Eye {
    /// Rest depth of the ILM at B-scan b, A-scan c (um, downward).
    ilm_rest_um: Vec<Vec<f64>>,
    /// Retina thickness ILM->RPE per A-scan (um).
    thickness_um: Vec<f64>,
    /// Imaging appearance.
    pub appearance: Appearance,
    /// Vessels.
    pub vessels: Vec<Vessel>,
    /// Per-A-scan grey levels removed by vessel shadows.
    pub shadow_per_col: Vec<f32>,
}

impl Eye {
    /// Draws an eye whose whole retina stays inside the imaging window with
    /// `margin_um` of motion room.
    pub fn draw(
        spec: &AnatomySpec,
        g: &ScanGeometry,
        rng: &mut Rng,
        margin_um: f64,
    ) -> Result<Self, TwinError> {
        spec.validate()?;
        for _attempt in 0..200 {
            let eye = Self::draw_once(spec, g, rng);
            let (lo, hi) = eye.extent_um();
            if lo > margin_um + 30.0 && hi + 400.0 + margin_um < g.depth_um() {
                return Ok(eye);
            }
        }
        Err(TwinError::Config(
            "anatomy ranges leave no room for the retina inside the imaging window".into(),
        ))
    }

    fn draw_once(spec: &AnatomySpec, g: &ScanGeometry, rng: &mut Rng) -> Self {
        let n = g.a_scans;
        let xc = 0.5 * g.width_um();
        let yc = g.y_um(g.n_bscans - 1) * 0.5;
        let z0 = g.z_um(rng.range(spec.ilm_center_row[0], spec.ilm_center_row[1]));
        let tilt_rpc = (rng.normal() * spec.tilt_sd_rows_per_col)
            .clamp(-spec.tilt_max_rows_per_col, spec.tilt_max_rows_per_col);
        let tilt = tilt_rpc * g.um_per_row / g.um_per_col; // um per um
        let tilt_y = rng.range(-spec.tilt_y_max, spec.tilt_y_max);
        let radius_um = 1000.0 * rng.range(spec.eye_radius_mm[0], spec.eye_radius_mm[1]);
        let thick0 = rng
            .gauss(spec.thickness_mean_um, spec.thickness_sd_um)
            .clamp(spec.thickness_range_um[0], spec.thickness_range_um[1]);
        // Smooth undulations: three random low-frequency sinusoids.
        let und: Vec<(f64, f64, f64)> = (0..3)
            .map(|_| {
                (
                    spec.undulation_um * rng.range(0.3, 1.0) / 1.7,
                    std::f64::consts::TAU / rng.range(800.0, 4000.0),
                    rng.range(0.0, std::f64::consts::TAU),
                )
            })
            .collect();
        let thick_var = (
            rng.range(0.0, 0.08),
            rng.range(1500.0, 6000.0),
            rng.range(0.0, 6.3),
        );
        let ilm_rest_um = (0..g.n_bscans)
            .map(|b| {
                let y = g.y_um(b) - yc;
                (0..n)
                    .map(|c| {
                        let x = g.x_um(c as f64) - xc;
                        let bumps: f64 = und.iter().map(|(a, k, p)| a * (k * x + p).sin()).sum();
                        z0 + tilt * x + tilt_y * y - x * x / (2.0 * radius_um) + bumps
                    })
                    .collect()
            })
            .collect();
        let thickness_um = (0..n)
            .map(|c| {
                let x = g.x_um(c as f64) - xc;
                thick0
                    * (1.0
                        + thick_var.0
                            * (std::f64::consts::TAU * x / thick_var.1 + thick_var.2).sin())
            })
            .collect();
        let appearance = Appearance {
            floor: rng.range(spec.floor_grey[0], spec.floor_grey[1]) as f32,
            contrast: rng.range(spec.contrast[0], spec.contrast[1]) as f32,
            speckle_gain: rng.range(
                spec.speckle_gain_grey_per_db[0],
                spec.speckle_gain_grey_per_db[1],
            ) as f32,
            attenuation_per_um: rng.range(
                spec.attenuation_grey_per_um[0],
                spec.attenuation_grey_per_um[1],
            ) as f32,
            rolloff: rng.range(spec.rolloff_grey[0], spec.rolloff_grey[1]) as f32,
        };
        let nv = spec.vessels[0] + rng.below(spec.vessels[1] - spec.vessels[0] + 1);
        let vessels: Vec<Vessel> = (0..nv)
            .map(|_| Vessel {
                x_um: rng.range(0.0, g.width_um()),
                width_um: rng.range(spec.vessel_width_um[0], spec.vessel_width_um[1]),
                shadow: rng.range(spec.vessel_shadow_grey[0], spec.vessel_shadow_grey[1]) as f32,
            })
            .collect();
        let shadow_per_col = (0..n)
            .map(|c| {
                let x = g.x_um(c as f64);
                vessels
                    .iter()
                    .map(|v| {
                        let d = (x - v.x_um) / (0.5 * v.width_um);
                        if d.abs() < 1.0 {
                            v.shadow * (1.0 - (d * d) as f32)
                        } else {
                            0.0
                        }
                    })
                    .sum()
            })
            .collect();
        Self {
            ilm_rest_um,
            thickness_um,
            appearance,
            vessels,
            shadow_per_col,
        }
    }

    /// Rest ILM depth (um) at B-scan `b`, A-scan `c`.
    #[inline]
    pub fn ilm_rest_um(&self, b: usize, c: usize) -> f64 {
        self.ilm_rest_um[b][c]
    }
    /// Retina thickness (um) at A-scan `c`.
    #[inline]
    pub fn thickness_um(&self, c: usize) -> f64 {
        self.thickness_um[c]
    }
    /// Shallowest ILM and deepest RPE at rest (um).
    pub fn extent_um(&self) -> (f64, f64) {
        let mut lo = f64::MAX;
        let mut hi = f64::MIN;
        for row in &self.ilm_rest_um {
            for (c, &z) in row.iter().enumerate() {
                lo = lo.min(z);
                hi = hi.max(z + self.thickness_um[c]);
            }
        }
        (lo, hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn eyes_fit_the_window_and_follow_the_ranges() {
        let g = ScanGeometry::default();
        let spec = AnatomySpec::default();
        let mut rng = Rng::new(11);
        for _ in 0..50 {
            let e = Eye::draw(&spec, &g, &mut rng, 150.0).unwrap();
            let (lo, hi) = e.extent_um();
            assert!(lo > 150.0 && hi < g.depth_um());
            let t = e.thickness_um(500);
            assert!((300.0..=640.0).contains(&t), "thickness {t}");
            let row = g.row_of(e.ilm_rest_um(2, 500));
            assert!((60.0..=460.0).contains(&row), "ILM row {row}");
        }
    }
    #[test]
    fn bad_ranges_are_rejected() {
        let spec = AnatomySpec {
            ilm_center_row: [300.0, 100.0],
            ..Default::default()
        };
        assert!(spec
            .validate()
            .unwrap_err()
            .to_string()
            .contains("ilm_center_row"));
    }
}
