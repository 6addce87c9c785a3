//! Recording off the caller's thread: a [`LoopObserver`] that hands each
//! call's data to a writer thread owning the [`Recorder`], so a live loop
//! (the ROS node) does not wait while a B5-scan's chunk is compressed and
//! flushed. Nothing is dropped: when the writer falls behind by
//! [`QUEUE_LEN`] calls or [`MAX_QUEUED_SCANS`] B5-scans the caller waits
//! (and the wait is counted); a write error ends the recording and is
//! returned by the next call and by [`BackgroundRecorder::finish`].

use crate::{RecordError, Recorder};
use mocomp_core::B5Scan;
use mocomp_loop::{LoopError, LoopEvent, LoopObserver, Sample, TrialStart};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// Calls queued before the caller waits for the writer (~40 s of the
/// predictive controller's 100 Hz ticks).
pub const QUEUE_LEN: usize = 4096;

/// B5-scans queued before the caller waits (5 MB each at the authors'
/// geometry: a bound on the memory a slow disk can take).
pub const MAX_QUEUED_SCANS: usize = 32;

enum Call {
    Trial(TrialStart),
    Scan(usize, Box<B5Scan>),
    Event(LoopEvent),
    Sample(Sample),
}

/// A recorder on its own thread.
pub struct BackgroundRecorder {
    tx: Option<SyncSender<Call>>,
    thread: Option<JoinHandle<Result<u64, RecordError>>>,
    /// The writer's first error, as text (the error itself is returned by
    /// `finish`).
    failed: Arc<Mutex<Option<String>>>,
    waits: Arc<AtomicU64>,
    /// B5-scans sent and not written yet.
    scans_queued: Arc<AtomicUsize>,
}

fn write(r: &mut Recorder, c: Call) -> Result<(), RecordError> {
    match c {
        Call::Trial(t) => r.record_trial(&t),
        Call::Scan(trial, s) => r.record_scan(trial, &s),
        Call::Event(e) => r.record_event(&e),
        Call::Sample(s) => r.record_truth(&s),
    }
}

fn writer(
    mut r: Recorder,
    rx: Receiver<Call>,
    failed: Arc<Mutex<Option<String>>>,
    scans_queued: Arc<AtomicUsize>,
) -> Result<u64, RecordError> {
    for c in rx {
        let scan = matches!(c, Call::Scan(..));
        let res = write(&mut r, c);
        if scan {
            scans_queued.fetch_sub(1, Ordering::SeqCst);
        }
        if let Err(e) = res {
            *failed.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
            // Finish what was written; the error is the result.
            let _ = r.finish();
            return Err(e);
        }
    }
    r.finish()
}

impl BackgroundRecorder {
    /// Moves `r` to a writer thread.
    pub fn start(r: Recorder) -> Result<BackgroundRecorder, RecordError> {
        Self::start_with(r, || {})
    }

    /// [`Self::start`], the writer thread first running `on_start` (the
    /// node puts it back under normal scheduling: threads inherit their
    /// creator's real-time priority).
    pub fn start_with(r: Recorder, on_start: fn()) -> Result<BackgroundRecorder, RecordError> {
        let (tx, rx) = sync_channel(QUEUE_LEN);
        let failed = Arc::new(Mutex::new(None));
        let scans_queued = Arc::new(AtomicUsize::new(0));
        let (f, q) = (failed.clone(), scans_queued.clone());
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                on_start();
                writer(r, rx, f, q)
            })
            .map_err(|e| RecordError::Write {
                path: Default::default(),
                what: format!("cannot start the recording thread: {e}"),
            })?;
        Ok(BackgroundRecorder {
            tx: Some(tx),
            thread: Some(thread),
            failed,
            waits: Arc::new(AtomicU64::new(0)),
            scans_queued,
        })
    }

    /// Times a call found the queue full and waited for the writer.
    pub fn waits(&self) -> u64 {
        self.waits.load(Ordering::Relaxed)
    }

    fn send(&mut self, c: Call) -> Result<(), LoopError> {
        if let Some(e) = self
            .failed
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
        {
            return Err(LoopError::Observer(e.clone().into()));
        }
        let Some(tx) = self.tx.as_ref() else {
            return Err(LoopError::Observer("the recording is finished".into()));
        };
        if matches!(c, Call::Scan(..)) {
            if self.scans_queued.load(Ordering::SeqCst) >= MAX_QUEUED_SCANS {
                self.waits.fetch_add(1, Ordering::Relaxed);
                while self.scans_queued.load(Ordering::SeqCst) >= MAX_QUEUED_SCANS
                    && !self.thread.as_ref().is_none_or(|t| t.is_finished())
                {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
            }
            self.scans_queued.fetch_add(1, Ordering::SeqCst);
        }
        let c = match tx.try_send(c) {
            Ok(()) => return Ok(()),
            Err(TrySendError::Full(c)) => c,
            Err(TrySendError::Disconnected(_)) => {
                return Err(LoopError::Observer("the recording thread ended".into()))
            }
        };
        self.waits.fetch_add(1, Ordering::Relaxed);
        tx.send(c)
            .map_err(|_| LoopError::Observer("the recording thread ended".into()))
    }

    /// Waits for the writer to write everything and close the file; the
    /// message count, or the first write error.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        self.tx = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(RecordError::Write {
                path: Default::default(),
                what: "the recording thread panicked".into(),
            }),
            None => Ok(0),
        }
    }
}

impl Drop for BackgroundRecorder {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl LoopObserver for BackgroundRecorder {
    fn trial_start(&mut self, t: &TrialStart) -> Result<(), LoopError> {
        self.send(Call::Trial(*t))
    }
    fn scan(&mut self, trial: usize, scan: &B5Scan) -> Result<(), LoopError> {
        self.send(Call::Scan(trial, Box::new(scan.clone())))
    }
    fn event(&mut self, e: &LoopEvent) -> Result<(), LoopError> {
        self.send(Call::Event(e.clone()))
    }
    fn sample(&mut self, s: &Sample) -> Result<(), LoopError> {
        self.send(Call::Sample(s.clone()))
    }
}
