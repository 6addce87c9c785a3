//! Why the supervisor intervened, and the bit set of rules that fired.

/// Why the supervisor intervened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// No valid scan for too long: ramping to zero.
    Stale,
    /// Still no valid scan: retracting.
    Retract,
    /// Too many low-quality scans in a row: holding.
    LowQuality,
    /// The no-go depth capped a downward command.
    NoGoDepth,
    /// Speed limit.
    SpeedLimit,
    /// Acceleration limit.
    AccelLimit,
    /// A non-finite command was replaced by zero.
    NonFinite,
    /// No robot position for too long: holding.
    PoseLost,
}

impl Reason {
    /// All reasons, in report order.
    pub const ALL: [Reason; 8] = [
        Reason::Stale,
        Reason::Retract,
        Reason::LowQuality,
        Reason::NoGoDepth,
        Reason::SpeedLimit,
        Reason::AccelLimit,
        Reason::NonFinite,
        Reason::PoseLost,
    ];
    /// Snake-case name for logs and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Reason::Stale => "stale_data",
            Reason::Retract => "retract",
            Reason::LowQuality => "low_quality",
            Reason::NoGoDepth => "no_go_depth",
            Reason::SpeedLimit => "speed_limit",
            Reason::AccelLimit => "accel_limit",
            Reason::NonFinite => "non_finite",
            Reason::PoseLost => "pose_lost",
        }
    }
    pub(super) fn bit(self) -> u8 {
        1 << (self as u8)
    }
    /// This reason's bit in the `fired` set returned by
    /// [`Supervisor::filter`](super::Supervisor::filter).
    pub fn bit_mask(self) -> u8 {
        self.bit()
    }
}
