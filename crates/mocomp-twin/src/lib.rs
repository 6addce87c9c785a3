//! The digital twin: a porcine eye on a moving stage (or with physiological
//! motion), a needle held by a SHER-like robot, and an iOCT that acquires
//! B5-scans of the true geometry at the instants they are acquired.
//!
//! Every parameter has a source or a documented calibration (`docs/twin.md`).
//! The twin implements the same device traits ([`mocomp_core::ScanSource`],
//! [`mocomp_core::TipRobot`]) as the real hardware adapters.

pub mod anatomy;
pub mod motion;
pub mod render;
pub mod robot;
pub mod timing;
mod twin;

pub use anatomy::{AnatomySpec, Eye};
pub use motion::{parse_trajectory_csv, HeartModel, Motion, MotionSpec};
pub use render::{NeedlePose, Renderer, NEEDLE_BAND_ROWS, RPE_BAND_ROWS};
pub use robot::RobotSpec;
pub use timing::TimingSpec;
pub use twin::{NeedleSpec, TissueSpec, Twin, TwinSpec, TwinTruth, DT_S};

use thiserror::Error;

/// Errors of the digital twin.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TwinError {
    /// A configuration value is out of range (the message names it).
    #[error("invalid twin configuration: {0}")]
    Config(String),
    /// The caller's B5-scan buffer does not match the twin's geometry.
    #[error("scan buffer does not match the twin geometry: {0}")]
    Buffer(String),
}
