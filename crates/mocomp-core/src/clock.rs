use std::cell::Cell;

/// Source of time for algorithm code. Algorithm crates never read the wall
/// clock; the simulator injects simulated time, a real-device adapter the
/// device's timestamps.
pub trait Clock {
    /// Current time in seconds since an arbitrary epoch.
    fn now_s(&self) -> f64;
}

/// A clock that only moves when told to (simulation and tests).
#[derive(Debug, Default)]
pub struct ManualClock {
    t_s: Cell<f64>,
}

impl ManualClock {
    /// A clock starting at `t_s`.
    pub fn new(t_s: f64) -> Self {
        Self {
            t_s: Cell::new(t_s),
        }
    }
    /// Sets the current time.
    pub fn set(&self, t_s: f64) {
        self.t_s.set(t_s);
    }
    /// Advances the current time by `dt_s`.
    pub fn advance(&self, dt_s: f64) {
        self.t_s.set(self.t_s.get() + dt_s);
    }
}

impl Clock for ManualClock {
    fn now_s(&self) -> f64 {
        self.t_s.get()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(1.5);
        assert_eq!(c.now_s(), 1.5);
        c.advance(0.25);
        assert_eq!(c.now_s(), 1.75);
        c.set(3.0);
        assert_eq!(c.now_s(), 3.0);
    }
}
