//! MCAP recordings of closed-loop runs, and their reading for replay.
//!
//! A recording holds, in the order things happened:
//! - `/oct_b_scan`: the B-scans that entered the pipeline (`sensor_msgs/Image`,
//!   mono8, 1024 rows x 1000 A-scans, stamp = the B-scan's acquisition time):
//!   all of them, the middle one of each B5-scan or none
//!   ([`BscanPolicy`]);
//! - `/mocomp/b5scan` (JSON): which five images form a B5-scan, its times,
//!   which of them were recorded (`images`);
//! - `/mocomp/loop` (JSON): every call of the command loop (trial starts,
//!   engagement, processed scans with their measurement, ticks, phase ends,
//!   supervisor interventions), with the robot reading it got and the
//!   command it answered — what replay re-issues;
//! - `/mocomp/measurement` (JSON): per scan the median ILM, tip distance,
//!   relative depth, coverage and the predicted retinal displacement;
//! - `/mocomp/command` (`geometry_msgs/Vector3`, mm/s) and `/mocomp/robot`
//!   (`geometry_msgs/PoseStamped`, mm): commands and robot readings in the
//!   OCT frame (x along the fast scan axis, z = depth, **downward positive**);
//! - `/mocomp/supervisor` (JSON): interventions with their reason;
//! - `/mocomp/truth` (JSON): the twin's ground truth, when a twin ran.
//!
//! The configuration that ran is a metadata record (`mocomp`). Schemas are
//! ROS 1 message definitions (`ros1msg`) or a JSON schema listing the fields
//! ([`schema`]), so Foxglove and the `mcap` CLI decode every channel by name.
//!
//! Times: every message's `log_time` and `publish_time` (and the ROS header
//! stamps) are nanoseconds of the run's own clock plus a time origin
//! ([`RecordOptions::time_origin_ns`], also in the metadata as
//! `time_origin_ns`). A twin run records simulated time from 0 (origin 0: the
//! timeline starts at 1970-01-01 in viewers that show dates, and plots start
//! at 0 s). A live node's clock is seconds since it started; passing the ROS
//! time of that start as origin makes its messages carry ROS time (with
//! [`Recorder::create`], origin 0, they carry time since the node started).
//! The `t_s`-style fields inside the JSON messages stay in the run's clock
//! without the origin (what replay reads).
//!
//! Storage: chunks are zstd-compressed (level 1 by default,
//! [`RecordOptions`]); the B-scans recorded stay raw mono8 inside them,
//! lossless, because replay segments them again. Speckle leaves ~6 bits per
//! pixel to a lossless coder (~2 GB a minute), so [`BscanPolicy`] chooses
//! which B-scans are stored: all (the default; replay re-measures every
//! scan), the middle one of each B5-scan (for viewing) or none. A B5-scan
//! recorded without all its images replays with its recorded measurement.
//! Crash safety: the chunk is closed, compressed and flushed to the OS after every B5-scan, so a killed process
//! loses at most the scan in flight; [`open`] reads a cut file up to its last
//! complete chunk and says so.

pub mod background;
mod read;
pub mod schema;

pub use background::BackgroundRecorder;
pub use read::{image_to_bscan, open, Item, ReadEnd, RecordedScan, Recording, MAX_CHUNK_BYTES};

use mcap::records::{MessageHeader, Metadata};
use mcap::WriteOptions;
use mocomp_core::{B5Scan, TipPosition, TipVelocity};
use mocomp_loop::{LoopError, LoopEvent, LoopObserver, Sample, TrialStart};
use mocomp_ros::msg::{Header, Image, PoseStamped, Quaternion, Time, Vector3};
use mocomp_ros::RosMessage;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Errors of recording and reading.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("cannot write recording {path}: {what}")]
    Write { path: PathBuf, what: String },
    #[error("cannot read recording {path}: {what}")]
    Read { path: PathBuf, what: String },
}

/// Topic names.
pub mod topics {
    pub const IMAGE: &str = "/oct_b_scan";
    pub const B5SCAN: &str = "/mocomp/b5scan";
    pub const LOOP: &str = "/mocomp/loop";
    pub const MEASUREMENT: &str = "/mocomp/measurement";
    pub const COMMAND: &str = "/mocomp/command";
    pub const ROBOT: &str = "/mocomp/robot";
    pub const SUPERVISOR: &str = "/mocomp/supervisor";
    pub const TRUTH: &str = "/mocomp/truth";
}

/// What the recording's metadata says about the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// `twin` (in-process run), `node` (live over ROS).
    pub source: String,
    /// The resolved experiment configuration (TOML).
    pub config_toml: String,
}

/// One record of `/mocomp/b5scan`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct B5Record {
    trial: usize,
    seq: u64,
    t_start_s: f64,
    t_end_s: f64,
    t_bscan_s: Vec<f64>,
    /// The B-scans recorded (indices into `t_bscan_s`); absent: all of them
    /// (recordings from before the B-scan policy).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    images: Option<Vec<usize>>,
}

/// A compact per-scan summary for viewers.
#[derive(Debug, Clone, PartialEq, Serialize)]
struct MeasurementRecord {
    trial: usize,
    seq: u64,
    t_s: f64,
    ilm_median_um: Option<f64>,
    ilm_coverage: f64,
    rpe_coverage: f64,
    needle_points: usize,
    tip_distance_um: Option<f64>,
    relative_depth: Option<f64>,
    command_mm_per_s: f64,
    predicted_retina_um: Option<f64>,
}

/// How chunks are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    /// zstd at this level (1 fastest; 3 zstd's default; up to 19).
    Zstd {
        level: u32,
    },
}

/// Which B-scans a recording stores (on `/oct_b_scan`). The B5-scan records
/// on `/mocomp/b5scan` list the ones kept (`images`); the metadata says the
/// policy (`bscans`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BscanPolicy {
    /// Every B-scan, lossless: replay measures every scan again (with the
    /// recorded or another segmenter). ~2 GB per minute of predictive run.
    #[default]
    All,
    /// Only the middle B-scan of each B5-scan, lossless, for viewing: replay
    /// reuses the recorded measurements (commands still bit-identical) and
    /// cannot re-segment.
    OnePerScan,
    /// No images: replay as for `OnePerScan`.
    None,
}

impl BscanPolicy {
    /// Every policy.
    pub const ALL: [BscanPolicy; 3] =
        [BscanPolicy::All, BscanPolicy::OnePerScan, BscanPolicy::None];

    /// Its name in the metadata and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            BscanPolicy::All => "all",
            BscanPolicy::OnePerScan => "one-per-scan",
            BscanPolicy::None => "none",
        }
    }

    /// The policy of a name ([`BscanPolicy::name`]).
    pub fn from_name(s: &str) -> Option<BscanPolicy> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }

    /// The indices of the B-scans kept of a B5-scan of `n`.
    pub fn kept(self, n: usize) -> std::ops::Range<usize> {
        match self {
            BscanPolicy::All => 0..n,
            BscanPolicy::OnePerScan if n > 0 => n / 2..n / 2 + 1,
            BscanPolicy::OnePerScan | BscanPolicy::None => 0..0,
        }
    }
}

impl std::fmt::Display for BscanPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a recording is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordOptions {
    pub compression: Compression,
    /// Which B-scans are stored.
    pub bscans: BscanPolicy,
    /// zstd worker threads (0: compress on the calling thread).
    pub threads: u32,
    /// Added to every message time (ns): 0 for a twin (simulated time from
    /// 0), the ROS time of the run's start for a live node.
    pub time_origin_ns: u64,
}

impl Default for RecordOptions {
    /// zstd level 1 on the calling thread, every B-scan, time origin 0.
    fn default() -> Self {
        RecordOptions {
            compression: Compression::Zstd { level: 1 },
            bscans: BscanPolicy::All,
            threads: 0,
            time_origin_ns: 0,
        }
    }
}

struct Channels {
    image: u16,
    b5: u16,
    lp: u16,
    meas: u16,
    command: u16,
    robot: u16,
    supervisor: u16,
    truth: u16,
}

/// Writes a recording; also a [`LoopObserver`], so a run records itself.
pub struct Recorder {
    path: PathBuf,
    w: Option<mcap::Writer<BufWriter<File>>>,
    ch: Channels,
    seq: u32,
    buf: Vec<u8>,
    row_major: Vec<u8>,
    bscans: BscanPolicy,
    /// Added to every message time (ns).
    origin_ns: u64,
    /// A trial start waiting for the next message's time (its own event has
    /// no time; a node's clock does not start at 0).
    pending_trial: Option<Vec<u8>>,
    last_ns: u64,
    messages: u64,
}

fn t_ns(t_s: f64) -> u64 {
    Time::from_s(t_s).as_ns()
}

fn ros_time(ns: u64) -> Time {
    Time {
        sec: (ns / 1_000_000_000) as u32,
        nsec: (ns % 1_000_000_000) as u32,
    }
}

impl Recorder {
    /// Creates `path` (replacing it) with the default [`RecordOptions`] and
    /// writes the run's metadata.
    pub fn create(path: &Path, info: &RunInfo) -> Result<Recorder, RecordError> {
        Self::create_with(path, info, &RecordOptions::default())
    }

    /// Creates `path` (replacing it) and writes the run's metadata.
    pub fn create_with(
        path: &Path,
        info: &RunInfo,
        opts: &RecordOptions,
    ) -> Result<Recorder, RecordError> {
        let err = |e: &dyn std::fmt::Display| RecordError::Write {
            path: path.to_path_buf(),
            what: e.to_string(),
        };
        let file = File::create(path).map_err(|e| err(&e))?;
        let (compression, level) = match opts.compression {
            Compression::None => (None, 0),
            Compression::Zstd { level } => (Some(mcap::Compression::Zstd), level.max(1)),
        };
        let mut w = WriteOptions::new()
            .compression(compression)
            .compression_level(level)
            .compression_threads(opts.threads)
            .profile("ros1")
            .library(concat!("mocomp ", env!("CARGO_PKG_VERSION")))
            // Chunks are cut after every B5-scan (see `scan`), not by size.
            .chunk_size(None)
            .create(BufWriter::new(file))
            .map_err(|e| err(&e))?;
        let mut md = BTreeMap::new();
        md.insert("source".to_string(), info.source.clone());
        md.insert("config_toml".to_string(), info.config_toml.clone());
        md.insert(
            "time_origin_ns".to_string(),
            opts.time_origin_ns.to_string(),
        );
        md.insert("bscans".to_string(), opts.bscans.name().to_string());
        w.write_metadata(&Metadata {
            name: "mocomp".into(),
            metadata: md,
        })
        .map_err(|e| err(&e))?;
        let ros = |w: &mut mcap::Writer<_>, name: &str, def: &str| {
            w.add_schema(name, "ros1msg", def.as_bytes())
        };
        let img_s = ros(&mut w, Image::TYPE, Image::DEFINITION).map_err(|e| err(&e))?;
        let v3_s = ros(&mut w, Vector3::TYPE, Vector3::DEFINITION).map_err(|e| err(&e))?;
        let pose_s =
            ros(&mut w, PoseStamped::TYPE, PoseStamped::DEFINITION).map_err(|e| err(&e))?;
        let none = BTreeMap::new();
        let json = |w: &mut mcap::Writer<_>, name: &str, topic: &str| {
            let def = schema::for_topic(topic).unwrap_or(r#"{"type":"object"}"#);
            let s = w.add_schema(name, "jsonschema", def.as_bytes())?;
            w.add_channel(s, topic, "json", &none)
        };
        let ch = Channels {
            image: w
                .add_channel(img_s, topics::IMAGE, "ros1", &none)
                .map_err(|e| err(&e))?,
            command: w
                .add_channel(v3_s, topics::COMMAND, "ros1", &none)
                .map_err(|e| err(&e))?,
            robot: w
                .add_channel(pose_s, topics::ROBOT, "ros1", &none)
                .map_err(|e| err(&e))?,
            b5: json(&mut w, "mocomp/B5Scan", topics::B5SCAN).map_err(|e| err(&e))?,
            lp: json(&mut w, "mocomp/LoopEvent", topics::LOOP).map_err(|e| err(&e))?,
            meas: json(&mut w, "mocomp/Measurement", topics::MEASUREMENT).map_err(|e| err(&e))?,
            supervisor: json(&mut w, "mocomp/Supervisor", topics::SUPERVISOR)
                .map_err(|e| err(&e))?,
            truth: json(&mut w, "mocomp/Truth", topics::TRUTH).map_err(|e| err(&e))?,
        };
        w.flush().map_err(|e| err(&e))?;
        Ok(Recorder {
            path: path.to_path_buf(),
            w: Some(w),
            ch,
            seq: 0,
            buf: Vec::new(),
            row_major: Vec::new(),
            bscans: opts.bscans,
            origin_ns: opts.time_origin_ns,
            pending_trial: None,
            last_ns: opts.time_origin_ns,
            messages: 0,
        })
    }

    fn err(&self, e: &dyn std::fmt::Display) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            what: e.to_string(),
        }
    }

    /// A run-clock time as recorded (ns, with the origin).
    fn stamp_ns(&self, t_s: f64) -> u64 {
        self.origin_ns.saturating_add(t_ns(t_s))
    }

    fn write(&mut self, channel: u16, t_s: f64, data: &[u8]) -> Result<(), RecordError> {
        let ns = self.stamp_ns(t_s);
        if let Some(p) = self.pending_trial.take() {
            self.write_at(self.ch.lp, ns, &p)?;
        }
        self.write_at(channel, ns, data)
    }

    fn write_at(&mut self, channel: u16, ns: u64, data: &[u8]) -> Result<(), RecordError> {
        self.seq = self.seq.wrapping_add(1);
        self.last_ns = ns;
        let h = MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: ns,
            publish_time: ns,
        };
        let r = match self.w.as_mut() {
            Some(w) => w
                .write_to_known_channel(&h, data)
                .map_err(|e| e.to_string()),
            None => Err("already finished".into()),
        };
        r.map_err(|e| self.err(&e))?;
        self.messages += 1;
        Ok(())
    }

    fn write_json<T: Serialize>(
        &mut self,
        channel: u16,
        t_s: f64,
        v: &T,
    ) -> Result<(), RecordError> {
        let data = serde_json::to_vec(v).map_err(|e| self.err(&e))?;
        self.write(channel, t_s, &data)
    }

    /// Records one B5-scan (its grouping and the images the
    /// [`BscanPolicy`] keeps), then closes the chunk so that everything so
    /// far survives a crash.
    pub fn record_scan(&mut self, trial: usize, scan: &B5Scan) -> Result<(), RecordError> {
        let kept = self.bscans.kept(scan.bscans.len());
        for b in kept.clone() {
            let img = &scan.bscans[b];
            let t = scan.t_bscan_s.get(b).copied().unwrap_or(scan.t_start_s);
            img.to_row_major(&mut self.row_major);
            let mut msg = Image::mono8(
                (scan.seq * scan.bscans.len() as u64 + b as u64) as u32,
                t,
                "oct",
                img.a_scans(),
                img.rows(),
                std::mem::take(&mut self.row_major),
            );
            msg.header.stamp = ros_time(self.stamp_ns(t));
            self.buf.clear();
            msg.encode(&mut self.buf);
            self.row_major = msg.data;
            let data = std::mem::take(&mut self.buf);
            let r = self.write(self.ch.image, t, &data);
            self.buf = data;
            r?;
        }
        let rec = B5Record {
            trial,
            seq: scan.seq,
            t_start_s: scan.t_start_s,
            t_end_s: scan.t_end_s,
            t_bscan_s: scan.t_bscan_s.clone(),
            images: Some(kept.collect()),
        };
        self.write_json(self.ch.b5, scan.t_end_s, &rec)?;
        self.flush()
    }

    /// Closes the current chunk and hands it to the OS.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        let r = match self.w.as_mut() {
            Some(w) => w.flush().map_err(|e| e.to_string()),
            None => Ok(()),
        };
        r.map_err(|e| self.err(&e))
    }

    /// Records a loop event (and its command, robot reading, measurement).
    pub fn record_event(&mut self, e: &LoopEvent) -> Result<(), RecordError> {
        let t = e.t_s();
        self.write_json(self.ch.lp, t, e)?;
        if let LoopEvent::Supervisor { .. } = e {
            self.write_json(self.ch.supervisor, t, e)?;
        }
        let robot = match e {
            LoopEvent::Engage { robot, .. }
            | LoopEvent::Scan { robot, .. }
            | LoopEvent::Tick { robot, .. } => *robot,
            _ => None,
        };
        if let Some(r) = robot {
            self.write_pose(r)?;
        }
        if let Some(v) = e.command() {
            self.write_command(t, v)?;
        }
        if let LoopEvent::Scan {
            trial,
            seq,
            measurement: m,
            command,
            predicted_um,
            ..
        } = e
        {
            let rec = MeasurementRecord {
                trial: *trial,
                seq: *seq,
                t_s: t,
                ilm_median_um: m.ilm_median_um,
                ilm_coverage: m.ilm_coverage,
                rpe_coverage: m.rpe_coverage,
                needle_points: m.needle_points,
                tip_distance_um: m.tip_distance_um(),
                relative_depth: m.relative_depth,
                command_mm_per_s: command.vz_mm_per_s,
                predicted_retina_um: *predicted_um,
            };
            self.write_json(self.ch.meas, t, &rec)?;
        }
        Ok(())
    }

    /// Records a robot reading (OCT frame).
    pub fn record_robot(&mut self, r: TipPosition) -> Result<(), RecordError> {
        self.write_pose(r)
    }

    /// Records a command (OCT frame) outside the loop (what a robot received).
    pub fn record_command(&mut self, t_s: f64, v: TipVelocity) -> Result<(), RecordError> {
        self.write_command(t_s, v)
    }

    fn write_pose(&mut self, r: TipPosition) -> Result<(), RecordError> {
        let p = PoseStamped {
            header: Header {
                seq: 0,
                stamp: ros_time(self.stamp_ns(r.t_s)),
                frame_id: "oct".into(),
            },
            position: Vector3 {
                x: r.x_um / 1000.0,
                y: 0.0,
                z: r.z_um / 1000.0,
            },
            orientation: Quaternion::default(),
        };
        let data = p.to_bytes();
        self.write(self.ch.robot, r.t_s, &data)
    }

    fn write_command(&mut self, t_s: f64, v: TipVelocity) -> Result<(), RecordError> {
        let data = Vector3 {
            x: v.vx_mm_per_s,
            y: 0.0,
            z: v.vz_mm_per_s,
        }
        .to_bytes();
        self.write(self.ch.command, t_s, &data)
    }

    /// Records the start of a trial. The event has no time of its own: it is
    /// written, in order, with the time of the next message (so a timeline
    /// does not reach back to the clock's zero).
    pub fn record_trial(&mut self, t: &TrialStart) -> Result<(), RecordError> {
        #[derive(Serialize)]
        struct Wrapped<'a> {
            event: &'static str,
            #[serde(flatten)]
            t: &'a TrialStart,
        }
        if let Some(p) = self.pending_trial.take() {
            self.write_at(self.ch.lp, self.last_ns, &p)?;
        }
        let data = serde_json::to_vec(&Wrapped {
            event: "trial_start",
            t,
        })
        .map_err(|e| self.err(&e))?;
        self.pending_trial = Some(data);
        Ok(())
    }

    /// Records a ground-truth sample of the twin.
    pub fn record_truth(&mut self, s: &Sample) -> Result<(), RecordError> {
        self.write_json(self.ch.truth, s.t_s, s)
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and footer: the file is complete.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        if let Some(p) = self.pending_trial.take() {
            self.write_at(self.ch.lp, self.last_ns, &p)?;
        }
        let r = match self.w.as_mut() {
            Some(w) => w.finish().map(|_| ()).map_err(|e| e.to_string()),
            None => Ok(()),
        };
        r.map_err(|e| self.err(&e))?;
        if let Some(w) = self.w.take() {
            let mut inner = w.into_inner();
            std::io::Write::flush(&mut inner).map_err(|e| self.err(&e))?;
        }
        Ok(self.messages)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // An unfinished recorder (an error path) still hands what it has to
        // the OS; the file then reads as cut short, never silently complete.
        if let Some(w) = self.w.as_mut() {
            let _ = w.flush();
        }
        if let Some(w) = self.w.take() {
            std::mem::forget(w);
        }
    }
}

fn observer(e: RecordError) -> LoopError {
    LoopError::Observer(Box::new(e))
}

impl LoopObserver for Recorder {
    fn trial_start(&mut self, t: &TrialStart) -> Result<(), LoopError> {
        self.record_trial(t).map_err(observer)
    }
    fn scan(&mut self, trial: usize, scan: &B5Scan) -> Result<(), LoopError> {
        self.record_scan(trial, scan).map_err(observer)
    }
    fn event(&mut self, e: &LoopEvent) -> Result<(), LoopError> {
        self.record_event(e).map_err(observer)
    }
    fn sample(&mut self, s: &Sample) -> Result<(), LoopError> {
        self.record_truth(s).map_err(observer)
    }
}
