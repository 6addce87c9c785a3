//! Narrow hardware traits. The digital twin implements them, and so will the
//! real OCT and robot adapters; the loop code only sees these.

use crate::B5Scan;

/// A commanded tip velocity in the OCT/lab frame: `x` along the fast scan
/// axis, `z` along depth (**downward positive**, as OCT rows).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct TipVelocity {
    pub vx_mm_per_s: f64,
    pub vz_mm_per_s: f64,
}

impl TipVelocity {
    /// Zero velocity: the safe state.
    pub const ZERO: TipVelocity = TipVelocity {
        vx_mm_per_s: 0.0,
        vz_mm_per_s: 0.0,
    };
    /// True when both components are finite.
    pub fn is_finite(&self) -> bool {
        self.vx_mm_per_s.is_finite() && self.vz_mm_per_s.is_finite()
    }
}

/// A measured tip position (robot encoders), um, lab frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TipPosition {
    pub t_s: f64,
    pub x_um: f64,
    pub z_um: f64,
}

/// Something that delivers B5-scans.
pub trait ScanSource {
    type Error: std::error::Error;
    /// Fills `out` with the next complete B5-scan if one is ready at
    /// `now_s`; returns whether it did.
    fn poll_scan(&mut self, now_s: f64, out: &mut B5Scan) -> Result<bool, Self::Error>;
}

/// Something that moves the needle tip.
pub trait TipRobot {
    type Error: std::error::Error;
    /// Sends a velocity command at `now_s`. Non-finite commands must be
    /// treated as zero by implementations.
    fn command(&mut self, now_s: f64, v: TipVelocity) -> Result<(), Self::Error>;
    /// The latest measured tip position, if any.
    fn measured(&mut self, now_s: f64) -> Option<TipPosition>;
}
