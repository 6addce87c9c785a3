use thiserror::Error;

/// Errors raised by the core types.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CoreError {
    /// An image buffer does not match its declared size.
    #[error(
        "image size mismatch: expected {expected_cols} A-scans x {expected_rows} rows, got {got}"
    )]
    SizeMismatch {
        expected_cols: usize,
        expected_rows: usize,
        got: String,
    },
    /// A geometry parameter is out of range.
    #[error("invalid scan geometry: {0}")]
    InvalidGeometry(String),
    /// A B5-scan does not hold the expected number of B-scans.
    #[error("B5-scan holds {got} B-scans, expected {expected}")]
    WrongBScanCount { expected: usize, got: usize },
}
