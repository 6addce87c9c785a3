//! Why the supervisor intervened, and the set of rules that fired.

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
    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

/// A set of [`Reason`]s: the rules that fired in one call, or that are
/// active.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ReasonSet(u8);

impl ReasonSet {
    /// No rule.
    pub const EMPTY: ReasonSet = ReasonSet(0);

    /// The rules that hold the robot or take it away (stale data,
    /// retraction, low quality, the no-go depth, a lost pose): a stop or a
    /// retraction is never slowed by the acceleration limit.
    pub const SAFETY: ReasonSet = ReasonSet(
        (1 << Reason::Stale as u8)
            | (1 << Reason::Retract as u8)
            | (1 << Reason::LowQuality as u8)
            | (1 << Reason::NoGoDepth as u8)
            | (1 << Reason::PoseLost as u8),
    );

    pub fn insert(&mut self, r: Reason) {
        self.0 |= r.bit();
    }
    pub fn contains(self, r: Reason) -> bool {
        self.0 & r.bit() != 0
    }
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    /// Whether any rule is in both sets.
    pub fn intersects(self, other: ReasonSet) -> bool {
        self.0 & other.0 != 0
    }
    /// The rules in this set and not in `other` (those that just fired).
    pub fn without(self, other: ReasonSet) -> ReasonSet {
        ReasonSet(self.0 & !other.0)
    }
    /// The rules, in report order.
    pub fn iter(self) -> impl Iterator<Item = Reason> {
        Reason::ALL.into_iter().filter(move |r| self.contains(*r))
    }
}

impl FromIterator<Reason> for ReasonSet {
    fn from_iter<I: IntoIterator<Item = Reason>>(it: I) -> Self {
        let mut s = ReasonSet::EMPTY;
        for r in it {
            s.insert(r);
        }
        s
    }
}

impl std::fmt::Display for ReasonSet {
    /// `ok`, or the rules' names joined by commas.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_empty() {
            return f.write_str("ok");
        }
        for (i, r) in self.iter().enumerate() {
            if i > 0 {
                f.write_str(",")?;
            }
            f.write_str(r.name())?;
        }
        Ok(())
    }
}
