//! Core types shared by every mocomp crate: scan geometry with physical
//! units, B-scans and B5-scans, label maps, the injected clock, a small
//! deterministic PRNG, and the core error type.
//!
//! Conventions (see `../shared/reference/authors-setup.md`):
//! - depth `z` grows **downward**, as OCT rows do (row 0 is the vitreous side);
//! - images are stored **A-scan-major** (`data[col * rows + row]`), the order
//!   in which an OCT acquires them, so per-A-scan work reads contiguous memory;
//! - lengths carry their unit in the name (`_um`, `_mm`), times `_s`,
//!   velocities `_um_per_s` / `_mm_per_s`.

mod clock;
mod device;
mod error;
mod geometry;
mod image;
mod par;
mod rng;
mod stats;

pub use clock::{Clock, ManualClock};
pub use device::{ScanSource, TipPosition, TipRobot, TipVelocity};
pub use error::CoreError;
pub use geometry::ScanGeometry;
pub use image::{B5Scan, BScan, Label, LabelMap};
pub use par::parallel_for_each;
pub use rng::Rng;
pub use stats::{median_in_place, percentile_sorted};

/// Micrometres per millimetre.
pub const UM_PER_MM: f64 = 1000.0;

/// Converts a velocity from mm/s to um/s.
#[inline]
pub fn um_per_s_from_mm_per_s(v_mm_per_s: f64) -> f64 {
    v_mm_per_s * UM_PER_MM
}

/// Converts a velocity from um/s to mm/s.
#[inline]
pub fn mm_per_s_from_um_per_s(v_um_per_s: f64) -> f64 {
    v_um_per_s / UM_PER_MM
}
