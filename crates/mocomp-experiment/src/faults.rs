//! Injected faults of one trial, on their own RNG stream: lost scans,
//! latency spikes, wrong segmentations, a blackout, lost commands and
//! encoder dropouts. The twin runner applies them; the loop sees only
//! their effects, as it would on real hardware.

use crate::config::FaultConfig;
use mocomp_core::{LabelMap, Rng, TipPosition};
use mocomp_perception::{corrupt_scan, Corruption};

/// The faults of one trial.
pub struct Faults {
    cfg: FaultConfig,
    rng: Rng,
    scratch: Vec<u8>,
    dropout_until_s: f64,
    next_dropout_draw_s: f64,
}

impl Faults {
    pub fn new(cfg: &FaultConfig, seed: u64) -> Self {
        Self {
            cfg: cfg.clone(),
            rng: Rng::derive(seed, "faults"),
            scratch: Vec::new(),
            dropout_until_s: f64::NEG_INFINITY,
            next_dropout_draw_s: 0.0,
        }
    }
    fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.rng.chance(p)
    }
    /// Whether a scan acquired at `t_s` is lost.
    pub fn drop_scan(&mut self, t_s: f64) -> bool {
        if let Some(b) = self.cfg.blackout {
            if t_s >= b.start_s && t_s < b.start_s + b.duration_s {
                return true;
            }
        }
        let p = self.cfg.dropped_scan_rate;
        self.chance(p)
    }
    pub fn latency_spike_s(&mut self) -> f64 {
        let p = self.cfg.latency_spike_rate;
        if self.chance(p) {
            let [lo, hi] = self.cfg.latency_spike_s;
            self.rng.range(lo, hi)
        } else {
            0.0
        }
    }
    /// Corrupts a whole B5-scan's labels: a wrong segmentation, or else
    /// its jitter; whether anything changed.
    pub fn wrong_scan(&mut self, labels: &mut [LabelMap]) -> bool {
        let p = self.cfg.wrong_scan_rate;
        if self.chance(p) {
            corrupt_scan(labels, &mut self.rng, &mut self.scratch);
            return true;
        }
        let a_scans = labels.first().map_or(0, |l| l.a_scans());
        match self.jitter(a_scans) {
            Some(c) => {
                for lab in labels.iter_mut() {
                    c.apply(lab, &mut self.scratch);
                }
                true
            }
            None => false,
        }
    }
    /// The corruption of a B5-scan streaming in (drawn at its first
    /// B-scan, as [`Faults::wrong_scan`] draws it for a whole scan).
    pub fn wrong_draw(&mut self, a_scans: usize) -> Option<Corruption> {
        let p = self.cfg.wrong_scan_rate;
        if self.chance(p) {
            Corruption::draw(a_scans, &mut self.rng)
        } else {
            self.jitter(a_scans)
        }
    }
    /// The frame's segmentation jitter (whole rows; none when it rounds
    /// to zero or is off).
    fn jitter(&mut self, a_scans: usize) -> Option<Corruption> {
        let sd = self.cfg.segmentation_jitter_rows;
        if sd <= 0.0 {
            return None;
        }
        let shift = (sd * self.rng.normal()).round() as isize;
        Corruption::shift_all(a_scans, shift)
    }
    pub fn lose_command(&mut self) -> bool {
        let p = self.cfg.lost_command_rate;
        self.chance(p)
    }
    /// The encoder reading, or `None` during a dropout (drawn every 10 ms).
    pub fn robot(&mut self, t_s: f64, reading: Option<TipPosition>) -> Option<TipPosition> {
        if self.cfg.robot_dropout_rate > 0.0 && t_s >= self.next_dropout_draw_s {
            self.next_dropout_draw_s = t_s + 0.01;
            if t_s >= self.dropout_until_s {
                let p = self.cfg.robot_dropout_rate;
                if self.chance(p) {
                    let [lo, hi] = self.cfg.robot_dropout_s;
                    self.dropout_until_s = t_s + self.rng.range(lo, hi);
                }
            }
        }
        if t_s < self.dropout_until_s {
            None
        } else {
            reading
        }
    }
}
