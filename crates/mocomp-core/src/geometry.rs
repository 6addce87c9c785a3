use crate::CoreError;
use serde::{Deserialize, Serialize};

/// Geometry of a B5-scan and its pixels, in physical units.
///
/// Defaults are the authors' setup (`../shared/reference/authors-setup.md`):
/// 5 B-scans over 0.1 mm (slow axis) x 4 mm (fast axis), 1000 A-scans x 1024
/// rows per B-scan, 3.379 mm / 1024 rows = 3.30 um per row (depth, downward),
/// 4 mm / 1000 = 4 um per A-scan, 25 um between B-scans.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScanGeometry {
    /// B-scans per B5-scan.
    pub n_bscans: usize,
    /// A-scans (columns) per B-scan.
    pub a_scans: usize,
    /// Depth samples (rows) per A-scan.
    pub rows: usize,
    /// Axial pixel size (depth grows downward).
    pub um_per_row: f64,
    /// Lateral pixel size along the fast axis.
    pub um_per_col: f64,
    /// Spacing of the B-scans along the slow axis.
    pub bscan_spacing_um: f64,
}

impl Default for ScanGeometry {
    fn default() -> Self {
        Self {
            n_bscans: 5,
            a_scans: 1000,
            rows: 1024,
            // authors-setup.md: 3.379 mm per 1024 rows.
            um_per_row: 3379.0 / 1024.0,
            um_per_col: 4.0,
            bscan_spacing_um: 25.0,
        }
    }
}

impl ScanGeometry {
    /// Checks that every field is finite and positive.
    pub fn validate(&self) -> Result<(), CoreError> {
        if self.n_bscans == 0 || self.a_scans < 8 || self.rows < 64 {
            return Err(CoreError::InvalidGeometry(format!(
                "need n_bscans >= 1, a_scans >= 8, rows >= 64 (got {}, {}, {})",
                self.n_bscans, self.a_scans, self.rows
            )));
        }
        for (name, v) in [
            ("um_per_row", self.um_per_row),
            ("um_per_col", self.um_per_col),
            ("bscan_spacing_um", self.bscan_spacing_um),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(CoreError::InvalidGeometry(format!(
                    "{name} must be finite and > 0 (got {v})"
                )));
            }
        }
        Ok(())
    }
    /// Depth of a (fractional) row in um.
    #[inline]
    pub fn z_um(&self, row: f64) -> f64 {
        row * self.um_per_row
    }
    /// Fractional row of a depth in um.
    #[inline]
    pub fn row_of(&self, z_um: f64) -> f64 {
        z_um / self.um_per_row
    }
    /// Lateral position of an A-scan in um.
    #[inline]
    pub fn x_um(&self, col: f64) -> f64 {
        col * self.um_per_col
    }
    /// Fractional A-scan index of a lateral position in um.
    #[inline]
    pub fn col_of(&self, x_um: f64) -> f64 {
        x_um / self.um_per_col
    }
    /// Slow-axis position of B-scan `b` in um.
    #[inline]
    pub fn y_um(&self, b: usize) -> f64 {
        b as f64 * self.bscan_spacing_um
    }
    /// Pixels in one B-scan.
    #[inline]
    pub fn pixels(&self) -> usize {
        self.a_scans * self.rows
    }
    /// Fast-axis width in um.
    pub fn width_um(&self) -> f64 {
        self.a_scans as f64 * self.um_per_col
    }
    /// Depth range in um.
    pub fn depth_um(&self) -> f64 {
        self.rows as f64 * self.um_per_row
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn defaults_match_the_authors_setup() {
        let g = ScanGeometry::default();
        assert_eq!((g.n_bscans, g.a_scans, g.rows), (5, 1000, 1024));
        assert!((g.um_per_row - 3.2998).abs() < 1e-3);
        assert!((g.width_um() - 4000.0).abs() < 1e-9);
        assert!((g.y_um(4) - 100.0).abs() < 1e-9);
        g.validate().unwrap();
    }
    #[test]
    fn rejects_nan_and_zero() {
        let g = ScanGeometry {
            um_per_row: f64::NAN,
            ..Default::default()
        };
        assert!(g.validate().is_err());
        let g = ScanGeometry {
            a_scans: 0,
            ..Default::default()
        };
        assert!(g.validate().is_err());
    }
}
