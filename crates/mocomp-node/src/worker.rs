//! The perception thread. The node's B5-scans are measured off the command
//! thread, so the controller keeps its 10 ms command period while a scan
//! is segmented (tens of ms with the classical segmenter, more with the
//! UNet). In process the twin models the same: commands go on during
//! `processing_s`. Blocking the command loop instead held each command
//! 40-70 ms once per scan, and the planner, which plans 10 ms steps, rang
//! at engagement (over ROS 11 um against 2.4 in process).

use crate::NodeError;
use mocomp_core::{B5Scan, BScan, ScanGeometry};
use mocomp_loop::{LoopError, Perception, RetinaSample};
use mocomp_perception::ScanMeasurement;

/// Measures B5-scans (whole or B-scan by B-scan) on its own thread.
pub struct PerceptionWorker {
    jobs: Option<std::sync::mpsc::SyncSender<Job>>,
    done: std::sync::mpsc::Receiver<Done>,
    /// Scan buffers not in the worker (reused: no allocation per scan).
    free: Vec<B5Scan>,
    handle: Option<std::thread::JoinHandle<()>>,
}

pub enum Job {
    /// A whole B5-scan.
    Whole(MeasureJob),
    /// One B-scan of the B5-scan under way (`pipeline.stream_bscans`).
    Bscan(BscanJob),
}

pub struct MeasureJob {
    pub scan: B5Scan,
    /// When the B5-scan's last B-scan arrived (node time, s).
    pub arrived_s: f64,
}

pub struct BscanJob {
    /// The B5-scan it belongs to and its slot there.
    pub seq: u64,
    pub b: usize,
    pub stamp_s: f64,
    pub image: BScan,
    /// With B-scan 0: the buffer its B5-scan is collected in.
    pub buffer: Option<B5Scan>,
    /// When it arrived (node time, s).
    pub arrived_s: f64,
}

// Moved through a channel once per B-scan: boxing the scan would allocate
// once per scan, which the per-scan path does not.
#[allow(clippy::large_enum_variant)]
pub enum Done {
    Scan(MeasuredScan),
    /// One B-scan's retinal sample (`None`: none measurable).
    Bscan {
        seq: u64,
        b: usize,
        sample: Result<Option<RetinaSample>, LoopError>,
    },
    /// A B5-scan left incomplete (a B-scan was lost): its buffer back.
    Abandoned(B5Scan),
}

pub struct MeasuredScan {
    pub scan: B5Scan,
    pub arrived_s: f64,
    pub result: Result<ScanMeasurement, LoopError>,
}

/// B5-scans the pipeline may hold at once (one measured, the rest queued:
/// ~0.3 s of backlog at 10 B5-scans/s before a scan is dropped).
pub const PIPELINE_DEPTH: usize = 3;

impl PerceptionWorker {
    /// `fifo`: the perception thread's SCHED_FIFO priority (`None`: as its
    /// creator).
    pub fn new(
        mut perception: Perception,
        g: &ScanGeometry,
        fifo: Option<i32>,
    ) -> Result<Self, NodeError> {
        // Room for every job and result of PIPELINE_DEPTH B5-scans, B-scan
        // by B-scan: the command thread never blocks on a full queue.
        let n = g.n_bscans + 2;
        let (jobs, jobs_rx) = std::sync::mpsc::sync_channel::<Job>(PIPELINE_DEPTH * n);
        let (done_tx, done) = std::sync::mpsc::sync_channel::<Done>(PIPELINE_DEPTH * n);
        let handle = std::thread::Builder::new()
            .name("perception".into())
            .spawn(move || {
                if let Some(p) = fifo {
                    if let Err(e) = crate::realtime::set_fifo(p) {
                        log::warn!("perception thread: {e}");
                    }
                }
                // The B5-scan being streamed in.
                let mut frame: Option<B5Scan> = None;
                for job in jobs_rx {
                    let out = match job {
                        Job::Whole(job) => {
                            let result = perception
                                .measure(&job.scan, &mut |_| false)
                                .map(|m| m.measurement);
                            Done::Scan(MeasuredScan {
                                scan: job.scan,
                                arrived_s: job.arrived_s,
                                result,
                            })
                        }
                        Job::Bscan(j) => {
                            if let Some(buf) = j.buffer {
                                if let Some(old) = frame.replace(buf) {
                                    if done_tx.send(Done::Abandoned(old)).is_err() {
                                        return;
                                    }
                                }
                            }
                            // A B-scan of a B5-scan never begun: nothing
                            // to measure it with (the node does not send
                            // one).
                            let Some(f) = frame.as_mut().filter(|f| j.b < f.bscans.len()) else {
                                continue;
                            };
                            f.seq = j.seq;
                            f.t_bscan_s[j.b] = j.stamp_s;
                            f.bscans[j.b] = j.image;
                            let sample = perception.measure_bscan(f, j.b, None);
                            let last = j.b + 1 == f.bscans.len();
                            let bscan = Done::Bscan {
                                seq: j.seq,
                                b: j.b,
                                sample,
                            };
                            if done_tx.send(bscan).is_err() {
                                return;
                            }
                            if !last {
                                continue;
                            }
                            f.t_start_s = f.t_bscan_s[0];
                            f.t_end_s = f.t_bscan_s[j.b];
                            let result = perception.finish(f);
                            let Some(scan) = frame.take() else {
                                continue;
                            };
                            Done::Scan(MeasuredScan {
                                scan,
                                arrived_s: j.arrived_s,
                                result,
                            })
                        }
                    };
                    if done_tx.send(out).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| NodeError::Worker(format!("cannot start: {e}")))?;
        Ok(Self {
            jobs: Some(jobs),
            done,
            free: (0..PIPELINE_DEPTH)
                .map(|_| B5Scan::allocate(g, false))
                .collect(),
            handle: Some(handle),
        })
    }

    /// A buffer for the next B5-scan, if the pipeline is not full.
    pub fn take_buffer(&mut self) -> Option<B5Scan> {
        self.free.pop()
    }

    fn send(&mut self, job: Job) -> Result<(), NodeError> {
        let stopped = || NodeError::Worker("stopped".into());
        let jobs = self.jobs.as_ref().ok_or_else(stopped)?;
        jobs.send(job).map_err(|_| stopped())
    }

    pub fn submit(&mut self, scan: B5Scan, arrived_s: f64) -> Result<(), NodeError> {
        self.send(Job::Whole(MeasureJob { scan, arrived_s }))
    }

    pub fn submit_bscan(&mut self, job: BscanJob) -> Result<(), NodeError> {
        self.send(Job::Bscan(job))
    }

    /// A result, if one is ready (a measured scan's buffer goes back with
    /// [`Self::recycle`]; an abandoned one's is recycled here).
    pub fn try_done(&mut self) -> Result<Option<Done>, NodeError> {
        loop {
            match self.done.try_recv() {
                Ok(Done::Abandoned(scan)) => self.recycle(scan),
                Ok(d) => return Ok(Some(d)),
                Err(std::sync::mpsc::TryRecvError::Empty) => return Ok(None),
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    return Err(NodeError::Worker("stopped".into()))
                }
            }
        }
    }

    pub fn recycle(&mut self, scan: B5Scan) {
        self.free.push(scan);
    }
}

impl Drop for PerceptionWorker {
    fn drop(&mut self) {
        self.jobs = None;
        // Drain so a worker blocked on a full result queue can finish.
        while self.done.recv().is_ok() {}
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_core::ScanSource;
    use mocomp_experiment::{BuiltinSegmenters, SegmenterConfig, SegmenterFactory};
    use mocomp_twin::{Motion, Twin};
    use std::time::Duration;
    fn segmenters() -> &'static BuiltinSegmenters {
        &BuiltinSegmenters
    }
    /// pipeline holds at most `PIPELINE_DEPTH`, and buffers are reused.
    #[test]
    fn the_perception_thread_keeps_order_and_bounds_the_pipeline() {
        let g = mocomp_core::ScanGeometry::default();
        let seg = segmenters().make(&SegmenterConfig::Classical, 1).unwrap();
        let mut w = PerceptionWorker::new(Perception::new(seg, &g, 1), &g, None).unwrap();
        for k in 0..PIPELINE_DEPTH {
            let mut scan = w.take_buffer().expect("a free buffer");
            scan.seq = k as u64;
            w.submit(scan, k as f64).unwrap();
        }
        assert!(w.take_buffer().is_none(), "the pipeline is full");
        let mut back = Vec::new();
        while back.len() < PIPELINE_DEPTH {
            if let Some(Done::Scan(done)) = w.try_done().unwrap() {
                assert!(done.result.is_ok(), "{:?}", done.result.err());
                back.push((done.scan.seq, done.arrived_s));
                w.recycle(done.scan);
            } else {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        let expected: Vec<(u64, f64)> = (0..PIPELINE_DEPTH).map(|k| (k as u64, k as f64)).collect();
        assert_eq!(back, expected);
        assert!(w.take_buffer().is_some(), "buffers are recycled");
    }

    /// Streamed B-scan by B-scan, the perception thread hands back each
    /// B-scan's sample, then the B5-scan's measurement, equal to that of
    /// the same scan sent whole; a B5-scan left incomplete gives its buffer
    /// back when the next one begins.
    #[test]
    fn the_perception_thread_streams_b_scans() {
        let spec = mocomp_twin::TwinSpec::default();
        let motion = Motion::new(
            &mocomp_twin::MotionSpec::Sinusoid {
                amplitude_um: 100.0,
                period_s: 5.0,
                phase_rad: 0.0,
                random_phase: false,
            },
            5,
            20.0,
        )
        .unwrap();
        let mut twin = Twin::new(&spec, motion, 5, true).unwrap();
        twin.place_tip_above_ilm(250.0);
        let g = *twin.geometry();
        let worker = |g: &mocomp_core::ScanGeometry| {
            let seg = segmenters().make(&SegmenterConfig::Classical, 1).unwrap();
            PerceptionWorker::new(Perception::new(seg, g, 1), g, None).unwrap()
        };
        let (mut ws, mut ww) = (worker(&g), worker(&g));
        let wait = |w: &mut PerceptionWorker| loop {
            if let Some(d) = w.try_done().unwrap() {
                return d;
            }
            std::thread::sleep(Duration::from_millis(1));
        };
        let mut scan = B5Scan::allocate(&g, true);
        let mut frames = 0u64;
        while frames < 6 {
            let now = twin.now_s() + mocomp_twin::DT_S;
            twin.advance_to(now);
            if !twin.poll_scan(now, &mut scan).unwrap() {
                continue;
            }
            // Frame 2 loses its last two B-scans.
            let sent = if frames == 2 { 3 } else { g.n_bscans };
            for b in 0..sent {
                let buffer = if b == 0 { ws.take_buffer() } else { None };
                assert!(b > 0 || buffer.is_some(), "a free buffer");
                ws.submit_bscan(BscanJob {
                    seq: scan.seq,
                    b,
                    stamp_s: scan.t_bscan_s[b],
                    image: scan.bscans[b].clone(),
                    buffer,
                    arrived_s: now,
                })
                .unwrap();
                match wait(&mut ws) {
                    Done::Bscan {
                        seq,
                        b: got,
                        sample,
                    } => {
                        assert_eq!((seq, got), (scan.seq, b));
                        assert!(sample.unwrap().is_some_and(|s| s.dz_um.is_finite()));
                    }
                    _ => panic!("expected B-scan {b}'s sample"),
                }
            }
            if sent == g.n_bscans {
                let Done::Scan(a) = wait(&mut ws) else {
                    panic!("expected the B5-scan");
                };
                let mut whole = ww.take_buffer().unwrap();
                whole.clone_from(&scan);
                // Its start and end as the node stamps a B5-scan.
                whole.t_start_s = scan.t_bscan_s[0];
                whole.t_end_s = scan.t_bscan_s[g.n_bscans - 1];
                ww.submit(whole, now).unwrap();
                let Done::Scan(b) = wait(&mut ww) else {
                    panic!("expected the B5-scan");
                };
                let (ma, mb) = (a.result.unwrap(), b.result.unwrap());
                assert_eq!(format!("{ma:?}"), format!("{mb:?}"), "scan {}", scan.seq);
                ws.recycle(a.scan);
                ww.recycle(b.scan);
            }
            frames += 1;
        }
        // The incomplete B5-scan's buffer came back: all are free again.
        let free: Vec<B5Scan> = std::iter::from_fn(|| ws.take_buffer()).collect();
        assert_eq!(free.len(), PIPELINE_DEPTH);
    }
}
