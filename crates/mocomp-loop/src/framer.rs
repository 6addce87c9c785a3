//! B5 grouping of a stamped B-scan stream (an OCT over ROS sends one
//! B-scan per message). Five B-scans in a row form a B5-scan, but only
//! from a frame's first: the node may start, or lose a B-scan, in the
//! middle of a frame, and five grouped from there would mix two frames,
//! while a B-scan's place in its frame is its slice of the retina (the
//! tracker's templates and the estimator's per-B-scan offsets are kept per
//! place). A node that once started at the third B-scan of a frame grouped
//! wrongly until a slow frame realigned it, and the loop's max error was
//! 12.6 um against ~2 in process.
//!
//! Frames are told apart by their stamps: B-scans follow each other every
//! B-scan time, frames after a fly-back. Stale data (older than
//! `stale_after_s` when it could be used) is dropped, never queued. Every
//! B5-scan begun gets the next sequence number, so a dropped one leaves a
//! gap in the numbers a recording shows.

use crate::LoopError;

/// How B-scans are grouped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FramerParams {
    /// B-scans per B5-scan.
    pub n_bscans: usize,
    /// A partial B5-scan is dropped when consecutive stamps are further
    /// apart than this (s): a B-scan was lost.
    pub max_bscan_gap_s: f64,
    /// A stamp gap at least this long marks a frame start (s).
    pub min_frame_gap_s: f64,
    /// Data older than this when it could be used is stale (s).
    pub stale_after_s: f64,
    /// Each B-scan is measured on arrival (stale per B-scan); otherwise
    /// the B5-scan when complete (stale then).
    pub stream: bool,
}

impl FramerParams {
    /// Checks every value; the message names the field.
    pub fn validate(&self) -> Result<(), LoopError> {
        if self.n_bscans == 0 || self.n_bscans > 64 {
            return Err(LoopError::Config(format!(
                "n_bscans must be in 1..=64 (got {})",
                self.n_bscans
            )));
        }
        for (name, v) in [
            ("max_bscan_gap_s", self.max_bscan_gap_s),
            ("min_frame_gap_s", self.min_frame_gap_s),
            ("stale_after_s", self.stale_after_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(LoopError::Config(format!(
                    "{name} must be a positive number of seconds (got {v})"
                )));
            }
        }
        Ok(())
    }
}

/// Why B-scans were dropped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameProblem {
    /// The partial B5-scan (`have` of `n_bscans`) was followed by a stamp
    /// `gap_s` later: a B-scan is missing.
    MissingBscan {
        have: usize,
        n_bscans: usize,
        gap_s: f64,
    },
    /// A streamed B-scan was this old on arrival; its B5-scan is dropped.
    StaleBscan { age_s: f64 },
    /// A whole B5-scan was this old when complete.
    StaleScan { age_s: f64 },
}

impl FrameProblem {
    /// Short name (for counts and logs).
    pub fn reason(&self) -> &'static str {
        match self {
            FrameProblem::MissingBscan { .. } => "B5-scan with a missing B-scan",
            FrameProblem::StaleBscan { .. } => "stale B-scan",
            FrameProblem::StaleScan { .. } => "stale B5-scan",
        }
    }
}

impl std::fmt::Display for FrameProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameProblem::MissingBscan {
                have,
                n_bscans,
                gap_s,
            } => write!(
                f,
                "{have} of {n_bscans} B-scans, then a stamp {gap_s:+.3} s later; dropped"
            ),
            FrameProblem::StaleBscan { age_s } => {
                write!(f, "{age_s:.3} s old; its B5-scan is dropped")
            }
            FrameProblem::StaleScan { age_s } => {
                write!(f, "{age_s:.3} s old when complete; ignored")
            }
        }
    }
}

/// Where a B-scan goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Slot {
    /// Not at a frame start yet (or after a loss): ignored.
    Waiting,
    /// Slot `b` of B5-scan `seq`; `complete` for its last B-scan.
    Take { seq: u64, b: usize, complete: bool },
    /// Dropped with its B5-scan.
    Dropped(FrameProblem),
}

/// What [`Framer::admit`] decided for one B-scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Admit {
    /// The partial B5-scan before it was dropped (a B-scan is missing).
    pub dropped_before: Option<FrameProblem>,
    pub slot: Slot,
}

/// Groups a stamped B-scan stream into B5-scans.
#[derive(Debug, Clone, PartialEq)]
pub struct Framer {
    p: FramerParams,
    /// Stamp of the last B-scan seen (frame boundaries; while a B5-scan
    /// is collected, its last B-scan's).
    last_s: Option<f64>,
    aligned: bool,
    /// B-scans of the B5-scan being collected.
    have: usize,
    seq: u64,
    next_seq: u64,
}

impl Framer {
    pub fn new(p: FramerParams) -> Self {
        Framer {
            p,
            last_s: None,
            aligned: false,
            have: 0,
            seq: 0,
            next_seq: 0,
        }
    }

    /// A B-scan stamped `stamp_s` (acquisition time) arrived at
    /// `arrived_s` (same clock).
    pub fn admit(&mut self, stamp_s: f64, arrived_s: f64) -> Admit {
        let mut dropped_before = None;
        if let Some(last) = self.last_s.filter(|_| self.have > 0) {
            if !(stamp_s > last && stamp_s - last <= self.p.max_bscan_gap_s) {
                dropped_before = Some(FrameProblem::MissingBscan {
                    have: self.have,
                    n_bscans: self.p.n_bscans,
                    gap_s: stamp_s - last,
                });
                self.lost(Some(last));
            }
        }
        let slot = self.place(stamp_s, arrived_s);
        Admit {
            dropped_before,
            slot,
        }
    }

    fn place(&mut self, stamp_s: f64, arrived_s: f64) -> Slot {
        if !self.align(stamp_s) {
            return Slot::Waiting;
        }
        if self.p.stream && arrived_s - stamp_s > self.p.stale_after_s {
            self.lost(Some(stamp_s));
            return Slot::Dropped(FrameProblem::StaleBscan {
                age_s: arrived_s - stamp_s,
            });
        }
        let b = self.have;
        if b == 0 {
            self.seq = self.next_seq;
            self.next_seq += 1;
        }
        self.have += 1;
        let complete = self.have == self.p.n_bscans;
        if complete {
            self.have = 0;
            if !self.p.stream && arrived_s - stamp_s > self.p.stale_after_s {
                return Slot::Dropped(FrameProblem::StaleScan {
                    age_s: arrived_s - stamp_s,
                });
            }
        }
        Slot::Take {
            seq: self.seq,
            b,
            complete,
        }
    }

    /// Whether the B-scan stamped `stamp_s` may join a B5-scan: until
    /// aligned, only one after a frame gap (or a jump of the stamps back in
    /// time) starts one.
    fn align(&mut self, stamp_s: f64) -> bool {
        let boundary = self
            .last_s
            .is_some_and(|l| (stamp_s - l).abs() >= self.p.min_frame_gap_s);
        self.last_s = Some(stamp_s);
        if self.have == 0 && !self.aligned {
            self.aligned = boundary;
        }
        self.aligned
    }

    /// A B-scan was lost or unusable: the partial B5-scan is dropped and
    /// grouping waits for the next frame. `last_s`: the stamp of the last
    /// B-scan before the next one, if known (else the next B-scan's gap
    /// says nothing: it may span the lost one).
    pub fn lost(&mut self, last_s: Option<f64>) {
        self.have = 0;
        self.aligned = false;
        self.last_s = last_s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn framer(stream: bool) -> Framer {
        Framer::new(FramerParams {
            n_bscans: 5,
            max_bscan_gap_s: 0.06,
            min_frame_gap_s: 0.025,
            stale_after_s: 1.0,
            stream,
        })
    }

    /// Frames of 5 B-scans 20 ms apart, 14 ms fly-back between frames.
    fn stamp(frame: usize, b: usize) -> f64 {
        frame as f64 * 0.114 + b as f64 * 0.02
    }

    /// Grouping starts at a frame boundary, also when the node starts in
    /// the middle of a frame or loses a B-scan.
    #[test]
    fn b5_scans_start_at_a_frame_boundary() {
        let mut fr = framer(true);
        let mut firsts = Vec::new();
        for (f, b) in (2..5)
            .map(|b| (0, b))
            .chain((1..3).flat_map(|f| (0..5).map(move |b| (f, b))))
        {
            if let Slot::Take { b: 0, .. } = fr.admit(stamp(f, b), stamp(f, b)).slot {
                firsts.push((f, b));
            }
        }
        assert_eq!(firsts, [(1, 0), (2, 0)], "joined mid-frame");
        // B-scan 2 of frame 3 lost: the rest of the frame is skipped.
        fr.lost(None);
        let admitted: Vec<bool> = [(3, 3), (3, 4), (4, 0), (4, 1)]
            .iter()
            .map(|&(f, b)| matches!(fr.admit(stamp(f, b), 0.0).slot, Slot::Take { .. }))
            .collect();
        assert_eq!(admitted, [false, false, true, true]);
    }

    /// A gap inside a frame drops the partial B5-scan and says so; whole
    /// B5-scans are numbered in order and the last B-scan completes one.
    #[test]
    fn a_missing_bscan_drops_the_partial_scan() {
        let mut fr = framer(false);
        fr.admit(stamp(0, 4), 0.0);
        let mut slots = Vec::new();
        for b in 0..5 {
            slots.push(fr.admit(stamp(1, b), stamp(1, b)).slot);
        }
        assert_eq!(
            slots[4],
            Slot::Take {
                seq: 0,
                b: 4,
                complete: true
            }
        );
        fr.admit(stamp(2, 0), stamp(2, 0));
        // B-scans 1-4 of frame 2 lost: the partial B5-scan is dropped when
        // frame 3 begins, and frame 3 is grouped.
        let a = fr.admit(stamp(3, 0), stamp(3, 0));
        assert!(matches!(
            a.dropped_before,
            Some(FrameProblem::MissingBscan { have: 1, .. })
        ));
        assert_eq!(
            a.slot,
            Slot::Take {
                seq: 2,
                b: 0,
                complete: false
            }
        );
        // A B-scan lost mid-frame (told by the adapter): the rest of the
        // frame waits for the next.
        fr.lost(None);
        assert_eq!(fr.admit(stamp(3, 2), stamp(3, 2)).slot, Slot::Waiting);
        assert_eq!(fr.admit(stamp(3, 3), stamp(3, 3)).slot, Slot::Waiting);
        assert!(matches!(
            fr.admit(stamp(4, 0), stamp(4, 0)).slot,
            Slot::Take { seq: 3, b: 0, .. }
        ));
    }

    /// Stale data is dropped, never queued: a streamed B-scan on arrival,
    /// a whole B5-scan when complete.
    #[test]
    fn stale_data_is_dropped() {
        let mut fr = framer(true);
        fr.admit(stamp(0, 4), 0.0);
        let a = fr.admit(stamp(1, 0), stamp(1, 0) + 1.5);
        assert!(matches!(
            a.slot,
            Slot::Dropped(FrameProblem::StaleBscan { .. })
        ));
        let mut fr = framer(false);
        fr.admit(stamp(0, 4), 0.0);
        let mut last = Slot::Waiting;
        for b in 0..5 {
            last = fr.admit(stamp(1, b), stamp(1, b) + 1.5).slot;
        }
        assert!(matches!(
            last,
            Slot::Dropped(FrameProblem::StaleScan { .. })
        ));
        assert!(FramerParams {
            stale_after_s: f64::NAN,
            ..fr.p
        }
        .validate()
        .is_err());
    }
}
