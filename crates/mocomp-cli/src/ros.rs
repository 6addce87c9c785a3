//! `mocomp node` and `mocomp twin-node`: the pipeline and the digital twin
//! as ROS 1 nodes (a thin adapter around `mocomp-ros`; the pipeline is the
//! same `Perception` + `CommandLoop` the twin runner drives).
//!
//! Frames: the robot's Cartesian frame (mm) has x along the OCT fast axis
//! and z = `z_sign` x OCT depth. The default `z_sign = -1` assumes the
//! robot's +Z points up, away from the eye (SHER's base frame as we read
//! it; not verified on the robot: check it before closing the loop).
//!
//! Time: everything runs on ROS (wall-clock) time, shifted so that the
//! node starts at t = 0; B-scan stamps are acquisition times.

use crate::{load_experiment, segmenters, set_controller, user, CtrlArg, SegOpts};
use anyhow::{anyhow, Context, Result};
use clap::Args;
use mocomp_core::{B5Scan, BScan, ScanSource, TipPosition, TipRobot, TipVelocity};
use mocomp_experiment::pipeline::{CommandLoop, Fired, LoopEvent, Perception, TrialStart};
use mocomp_experiment::runner::trial_controller;
use mocomp_experiment::{ExperimentConfig, Phase, Sample, TaskConfig};
use mocomp_record::{Recorder, RunInfo};
use mocomp_ros::msg::{
    Float64, Header, Image, PoseStamped, Quaternion, RosString, Time, Transform, TwistStamped,
    Vector3,
};
use mocomp_ros::{Node, NodeOptions, Publisher, RosError, Subscriber};
use mocomp_twin::{Motion, Twin};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

static SHUTDOWN: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    SHUTDOWN.store(true, Ordering::SeqCst);
}

/// SIGINT and SIGTERM ask the loop to stop (it then stops the robot).
fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// Wall-clock seconds since the epoch (ROS time). The adapter's clock; the
/// pipeline only sees differences from the node's start.
fn wall_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// How to reach ROS and which topics to use (both nodes).
#[derive(Args, Debug, Clone)]
pub struct RosOpts {
    /// ROS master (default: $ROS_MASTER_URI, else http://localhost:11311/).
    #[arg(long)]
    master_uri: Option<String>,
    /// Address other nodes reach us at (default: $ROS_IP, $ROS_HOSTNAME, 127.0.0.1).
    #[arg(long)]
    ros_ip: Option<String>,
    /// B-scan topic (`sensor_msgs/Image`, one B-scan per message).
    #[arg(long, default_value = "oct_b_scan")]
    image_topic: String,
    /// Use the CRTK names and types: `servo_cv` (TwistStamped) for commands,
    /// `measured_cp` (PoseStamped) for the pose.
    #[arg(long)]
    crtk: bool,
    /// Robot pose topic (default: /eye_robot/FrameEE, `geometry_msgs/Transform`
    /// in mm; with --crtk: measured_cp).
    #[arg(long)]
    pose_topic: Option<String>,
    /// Tip velocity topic (default: /eyerobot2/desiredTipVelocities,
    /// `geometry_msgs/Vector3` in mm/s; with --crtk: servo_cv).
    #[arg(long)]
    velocity_topic: Option<String>,
    /// Robot z = z_sign x OCT depth (-1: the robot's +Z points away from the eye).
    #[arg(long, default_value_t = -1.0, allow_hyphen_values = true)]
    z_sign: f64,
    /// Keep trying to reach the master this long (s).
    #[arg(long, default_value_t = 30.0)]
    connect_timeout: f64,
}

impl RosOpts {
    fn master(&self) -> String {
        self.master_uri
            .clone()
            .or_else(|| std::env::var("ROS_MASTER_URI").ok())
            .unwrap_or_else(|| "http://localhost:11311/".into())
    }
    fn host(&self) -> String {
        self.ros_ip
            .clone()
            .or_else(|| std::env::var("ROS_IP").ok())
            .or_else(|| std::env::var("ROS_HOSTNAME").ok())
            .unwrap_or_else(|| "127.0.0.1".into())
    }
    fn pose_topic(&self) -> String {
        self.pose_topic.clone().unwrap_or_else(|| {
            if self.crtk {
                "measured_cp".into()
            } else {
                "/eye_robot/FrameEE".into()
            }
        })
    }
    fn velocity_topic(&self) -> String {
        self.velocity_topic.clone().unwrap_or_else(|| {
            if self.crtk {
                "servo_cv".into()
            } else {
                "/eyerobot2/desiredTipVelocities".into()
            }
        })
    }
    fn check(&self) -> Result<()> {
        if self.z_sign != 1.0 && self.z_sign != -1.0 {
            return Err(user(format!(
                "--z-sign must be 1 or -1, got {}",
                self.z_sign
            )));
        }
        if !(self.connect_timeout.is_finite() && self.connect_timeout >= 0.0) {
            return Err(user(
                "--connect-timeout must be a non-negative number of seconds",
            ));
        }
        Ok(())
    }
    /// Connects, retrying while the master is not up.
    fn connect(&self, name: &str) -> Result<Node> {
        let mut o = NodeOptions::new(&self.master(), name);
        o.host = self.host();
        let t0 = Instant::now();
        let mut said = false;
        loop {
            match Node::new(o.clone()) {
                Ok(n) => return Ok(n),
                Err(e @ RosError::MasterUnreachable { .. })
                    if t0.elapsed().as_secs_f64() < self.connect_timeout
                        && !SHUTDOWN.load(Ordering::SeqCst) =>
                {
                    if !said {
                        eprintln!(
                            "{name}: {e}; retrying for up to {:.0} s",
                            self.connect_timeout
                        );
                        said = true;
                    }
                    std::thread::sleep(Duration::from_millis(500));
                }
                Err(e) => return Err(user(e)),
            }
        }
    }
}

/// Publishes tip velocities in the authors' or the CRTK form.
enum VelocityOut {
    Authors(Publisher<Vector3>),
    Crtk(Publisher<TwistStamped>, u32),
}

impl VelocityOut {
    fn new(node: &Node, o: &RosOpts) -> Result<Self> {
        let topic = o.velocity_topic();
        Ok(if o.crtk {
            VelocityOut::Crtk(node.advertise(&topic, false).map_err(user)?, 0)
        } else {
            VelocityOut::Authors(node.advertise(&topic, false).map_err(user)?)
        })
    }
    /// Sends `v` (OCT frame) in the robot frame.
    fn send(&mut self, v: TipVelocity, z_sign: f64, stamp_s: f64) {
        let v = if v.is_finite() { v } else { TipVelocity::ZERO };
        let lin = Vector3 {
            x: v.vx_mm_per_s,
            y: 0.0,
            z: z_sign * v.vz_mm_per_s,
        };
        match self {
            VelocityOut::Authors(p) => p.publish(&lin),
            VelocityOut::Crtk(p, seq) => {
                *seq = seq.wrapping_add(1);
                p.publish(&TwistStamped {
                    header: Header {
                        seq: *seq,
                        stamp: Time::from_s(stamp_s),
                        frame_id: String::new(),
                    },
                    linear: lin,
                    angular: Vector3::default(),
                })
            }
        }
    }
    /// Zero velocity, several times: a single stop can be lost (authors).
    fn stop(&mut self, stamp_s: f64) {
        for _ in 0..5 {
            self.send(TipVelocity::ZERO, 1.0, stamp_s);
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Receives tip velocities in either form (the twin's robot side).
enum VelocityIn {
    Authors(Subscriber<Vector3>),
    Crtk(Subscriber<TwistStamped>),
}

impl VelocityIn {
    fn try_recv(&self) -> Option<Result<Vector3, RosError>> {
        match self {
            VelocityIn::Authors(s) => s.try_recv(),
            VelocityIn::Crtk(s) => s.try_recv().map(|r| r.map(|m| m.linear)),
        }
    }
}

/// Receives the robot pose in either form: (x, y, z) in mm.
enum PoseIn {
    Authors(Subscriber<Transform>),
    Crtk(Subscriber<PoseStamped>),
}

impl PoseIn {
    fn try_recv(&self) -> Option<Result<Vector3, RosError>> {
        match self {
            PoseIn::Authors(s) => s.try_recv().map(|r| r.map(|m| m.translation)),
            PoseIn::Crtk(s) => s.try_recv().map(|r| r.map(|m| m.position)),
        }
    }
}

/// Publishes the robot pose in either form.
enum PoseOut {
    Authors(Publisher<Transform>),
    Crtk(Publisher<PoseStamped>, u32),
}

impl PoseOut {
    fn send(&mut self, p_mm: Vector3, stamp_s: f64) {
        match self {
            PoseOut::Authors(p) => p.publish(&Transform {
                translation: p_mm,
                rotation: Quaternion::default(),
            }),
            PoseOut::Crtk(p, seq) => {
                *seq = seq.wrapping_add(1);
                p.publish(&PoseStamped {
                    header: Header {
                        seq: *seq,
                        stamp: Time::from_s(stamp_s),
                        frame_id: String::new(),
                    },
                    position: p_mm,
                    orientation: Quaternion::default(),
                })
            }
        }
    }
}

/// Counts problems by reason and prints each reason the first few times.
#[derive(Default)]
struct Problems {
    counts: BTreeMap<String, u64>,
}

impl Problems {
    fn report(&mut self, who: &str, reason: &str, detail: &str) {
        let n = self.counts.entry(reason.to_string()).or_insert(0);
        *n += 1;
        if *n <= 3 {
            eprintln!("{who}: {reason}: {detail}");
        } else if *n == 4 {
            eprintln!("{who}: {reason}: (further ones counted, not printed)");
        }
    }
}

/// `mocomp node` arguments.
#[derive(Args, Debug)]
pub struct NodeArgs {
    /// Experiment whose controller, supervisor, segmenter and task settings
    /// the node uses (a preset or a TOML file; hold-distance tasks only).
    #[arg(long, default_value = "paper-fig4a")]
    config: String,
    /// Controller (overrides the config).
    #[arg(long, value_enum)]
    controller: Option<CtrlArg>,
    #[command(flatten)]
    seg: SegOpts,
    #[command(flatten)]
    ros: RosOpts,
    /// Node name.
    #[arg(long, default_value = "/mocomp")]
    name: String,
    /// Prefix of the node's own state topics.
    #[arg(long, default_value = "/mocomp")]
    state_prefix: String,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Drop a partial B5-scan when consecutive B-scan stamps are further apart (s).
    #[arg(long, default_value_t = 0.06)]
    max_bscan_gap: f64,
    /// A stamp gap at least this long marks the start of a B5-scan frame
    /// (s): B-scans follow each other every B-scan time (0.02 s in the
    /// twin), frames after a fly-back. Grouping starts, and restarts after
    /// a lost B-scan, only there.
    #[arg(long, default_value_t = 0.025)]
    min_frame_gap: f64,
    /// A B5-scan older than this when complete is stale and ignored (s).
    #[arg(long, default_value_t = 1.0)]
    stale_after: f64,
    /// mono16 B-scans: shift right by this many bits to get 8-bit intensities
    /// (8: full-range 16-bit data; 4: 12-bit data in 16-bit words).
    #[arg(long, default_value_t = 8)]
    mono16_shift: u32,
    /// A robot pose older than this is no pose (the supervisor holds) (s).
    #[arg(long, default_value_t = 0.3)]
    pose_timeout: f64,
    /// Record everything to this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Write the node's statistics (latency, counts) as JSON here on exit.
    #[arg(long)]
    stats: Option<PathBuf>,
}

struct StatePubs {
    ilm: Publisher<Float64>,
    predicted: Publisher<Float64>,
    distance: Publisher<Float64>,
    depth: Publisher<Float64>,
    supervisor: Publisher<RosString>,
    /// The engagement instant (ROS time, s): the reference of the hold
    /// distance, so an observer measures errors from the same instant.
    engaged: Publisher<Float64>,
}

fn fired_names(mask: u8) -> String {
    let names: Vec<&str> = mocomp_control::Supervisor::reasons(mask)
        .map(|r| r.name())
        .collect();
    if names.is_empty() {
        "ok".into()
    } else {
        names.join(",")
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i.min(v.len() - 1)]
}

/// `mocomp node`.
pub fn node(a: &NodeArgs) -> Result<()> {
    a.ros.check()?;
    if a.mono16_shift > 15 {
        return Err(user("--mono16-shift must be 0..=15"));
    }
    for (name, v) in [
        ("--max-bscan-gap", a.max_bscan_gap),
        ("--min-frame-gap", a.min_frame_gap),
        ("--stale-after", a.stale_after),
        ("--pose-timeout", a.pose_timeout),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(user(format!("{name} must be a positive number of seconds")));
        }
    }
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0) {
            return Err(user("--duration must be a positive number of seconds"));
        }
    }
    let mut cfg: ExperimentConfig = load_experiment(&a.config)?;
    cfg.segmenter = crate::segmenter_config(&a.seg, cfg.segmenter.clone())?;
    if let Some(c) = a.controller {
        set_controller(&mut cfg, c);
    }
    // Over ROS the pose can stop arriving: the supervisor then holds.
    cfg.supervisor.rules.pose_timeout_s = a.pose_timeout;
    cfg.validate().map_err(user)?;
    if !matches!(cfg.task, TaskConfig::HoldDistance { .. }) {
        return Err(user(
            "the node runs hold-distance tasks (compensation); insertion and injection over ROS are not supported yet",
        ));
    }
    if matches!(
        cfg.segmenter,
        mocomp_experiment::SegmenterConfig::Oracle { .. }
    ) {
        return Err(user(
            "the oracle segmenter needs the twin's ground truth; over ROS use classical or unet",
        ));
    }
    install_signal_handlers();
    let g = cfg.twin.geometry;
    let segmenter = segmenters().make(&cfg.segmenter, cfg.seed).map_err(user)?;
    let perception = Perception::new(segmenter, &g, cfg.seed);
    let controller = trial_controller(&cfg, cfg.seed).map_err(user)?;
    let mut lp = CommandLoop::new(&cfg, controller, None).map_err(user)?;
    // As the twin runner: B-scans stream only where the segmenter can take
    // them one at a time and the controller uses them.
    let stream =
        cfg.pipeline.stream_bscans && perception.streams() && lp.controller().uses_bscans();
    let mut worker = PerceptionWorker::new(perception, &g)?;

    let rn = a.ros.connect(&a.name)?;
    let who = rn.name().to_string();
    let images: Subscriber<Image> = rn.subscribe(&a.ros.image_topic, 64).map_err(user)?;
    let poses = if a.ros.crtk {
        PoseIn::Crtk(rn.subscribe(&a.ros.pose_topic(), 64).map_err(user)?)
    } else {
        PoseIn::Authors(rn.subscribe(&a.ros.pose_topic(), 64).map_err(user)?)
    };
    let mut vel = VelocityOut::new(&rn, &a.ros)?;
    let p = |s: &str| format!("{}/{s}", a.state_prefix.trim_end_matches('/'));
    let mut state = StatePubs {
        ilm: rn.advertise(&p("ilm_depth_um"), false).map_err(user)?,
        predicted: rn
            .advertise(&p("retina_predicted_um"), false)
            .map_err(user)?,
        distance: rn.advertise(&p("tip_distance_um"), false).map_err(user)?,
        depth: rn.advertise(&p("relative_depth"), false).map_err(user)?,
        supervisor: rn.advertise(&p("supervisor"), true).map_err(user)?,
        engaged: rn.advertise(&p("engaged_stamp_s"), true).map_err(user)?,
    };
    let mut recorder = match &a.record {
        Some(path) => Some(
            Recorder::create(
                path,
                &RunInfo {
                    source: "node".into(),
                    config_toml: cfg.to_toml(),
                },
            )
            .map_err(user)?,
        ),
        None => None,
    };
    if let Some(r) = recorder.as_mut() {
        r.record_trial(&TrialStart {
            trial: 0,
            seed: cfg.seed,
            tool_axis: [0.0, 1.0],
        })?;
    }
    eprintln!(
        "{who}: B-scans on {}, pose on {}, velocities on {} ({} controller, {} segmenter)",
        images.topic(),
        a.ros.pose_topic(),
        a.ros.velocity_topic(),
        cfg.controller.kind_name(),
        mocomp_experiment::runner::segmenter_name(&cfg.segmenter)
    );

    if stream {
        eprintln!("{who}: B-scans stream: each is measured as it arrives");
    } else if cfg.pipeline.stream_bscans {
        eprintln!(
            "{who}: pipeline.stream_bscans: whole B5-scans are measured (the segmenter or the controller does not take single B-scans)"
        );
    }
    let t0 = wall_s();
    let now = || wall_s() - t0;
    let mut problems = Problems::default();
    let mut robot: Option<TipPosition> = None;
    let mut group: Vec<(f64, BScan)> = Vec::with_capacity(g.n_bscans);
    let mut align = FrameAlign::new(a.min_frame_gap);
    let mut seq = 0u64;
    // Streaming: the B5-scan the B-scans now arriving belong to, and
    // whether it is skipped (no buffer free when it began).
    let mut stream_seq = 0u64;
    let mut stream_skip = false;
    let mut latencies_ms: Vec<f64> = Vec::new();
    let mut scans_used = 0u64;
    let mut commands = 0u64;
    let mut fired: Vec<Fired> = Vec::new();
    let mut last_mask = u8::MAX;
    // Until the first complete B5-scan the loop does not run (nothing to
    // act on, and the stale-data rule would retract a robot that never
    // moved): the node only says "zero" at 10 Hz.
    let mut started = false;
    let mut next_idle_zero_s = 0.0;
    let result: Result<()> = (|| {
        loop {
            if SHUTDOWN.load(Ordering::SeqCst) {
                eprintln!("{who}: signal received, stopping the robot");
                return Ok(());
            }
            let t = now();
            if a.duration.is_some_and(|d| t >= d) {
                return Ok(());
            }
            while let Some(p) = poses.try_recv() {
                match p {
                    Ok(v) if v.x.is_finite() && v.z.is_finite() => {
                        robot = Some(TipPosition {
                            t_s: now(),
                            x_um: v.x * 1000.0,
                            z_um: a.ros.z_sign * v.z * 1000.0,
                        })
                    }
                    Ok(_) => problems.report(&who, "non-finite pose", "ignored"),
                    Err(e) => problems.report(&who, "undecodable pose", &e.to_string()),
                }
            }
            let t = now();
            let robot_now = robot.filter(|r| t - r.t_s <= a.pose_timeout);
            if robot.is_some() && robot_now.is_none() {
                problems.report(
                    &who,
                    "pose stopped arriving",
                    &format!("none for {:.2} s; the supervisor holds", a.pose_timeout),
                );
                robot = None;
            }
            if !started && t >= next_idle_zero_s {
                next_idle_zero_s = t + 0.1;
                vel.send(TipVelocity::ZERO, a.ros.z_sign, wall_s());
            }
            if started && lp.engage_due(t) {
                lp.engage(t, robot_now);
                state.engaged.publish(&Float64 { data: t0 + t });
                if let Some(r) = recorder.as_mut() {
                    r.record_event(&LoopEvent::Engage {
                        trial: 0,
                        t_s: t,
                        robot: robot_now,
                    })?;
                }
            }
            // B-scans: five in a row form a B5-scan.
            if let Some(msg) = images.recv_timeout(Duration::from_millis(1)) {
                let arrived = now();
                let img = match msg {
                    Ok(i) => i,
                    Err(e) => {
                        problems.report(&who, "undecodable image", &e.to_string());
                        align.lost(&mut group, None);
                        continue;
                    }
                };
                let stamp = img.header.stamp.as_s() - t0;
                let b = match mocomp_record::image_to_bscan_with(&img, a.mono16_shift) {
                    Ok(b) if b.a_scans() == g.a_scans && b.rows() == g.rows => b,
                    Ok(b) => {
                        problems.report(
                            &who,
                            "wrong image size",
                            &format!(
                                "{} x {} pixels; a B-scan is {} A-scans wide and {} rows high; B5-scan dropped",
                                b.a_scans(),
                                b.rows(),
                                g.a_scans,
                                g.rows
                            ),
                        );
                        align.lost(&mut group, Some(stamp));
                        continue;
                    }
                    Err(e) => {
                        problems.report(&who, "bad image", &format!("{e}; B5-scan dropped"));
                        align.lost(&mut group, Some(stamp));
                        continue;
                    }
                };
                if let Some(&(last, _)) = group.last() {
                    if !(stamp > last && stamp - last <= a.max_bscan_gap) {
                        problems.report(
                            &who,
                            "B5-scan with a missing B-scan",
                            &format!(
                                "{} of {} B-scans, then a stamp {:+.3} s later; dropped",
                                group.len(),
                                g.n_bscans,
                                stamp - last
                            ),
                        );
                        align.lost(&mut group, Some(last));
                    }
                }
                if !align.admit(stamp, group.is_empty()) {
                    continue;
                }
                if stream {
                    // Each B-scan goes to the worker as it arrives; the
                    // group only keeps the stamps (frame bookkeeping).
                    if arrived - stamp > a.stale_after {
                        problems.report(
                            &who,
                            "stale B-scan",
                            &format!("{:.3} s old; its B5-scan is dropped", arrived - stamp),
                        );
                        align.lost(&mut group, Some(stamp));
                        continue;
                    }
                    let slot = group.len();
                    let mut buffer = None;
                    if slot == 0 {
                        buffer = worker.take_buffer();
                        stream_skip = buffer.is_none();
                        if stream_skip {
                            problems.report(
                                &who,
                                "pipeline busy",
                                &format!("{PIPELINE_DEPTH} B5-scans still being measured; B5-scan dropped"),
                            );
                        }
                        stream_seq = seq;
                        seq += 1;
                    }
                    group.push((stamp, BScan::zeros(0, 0)));
                    if !stream_skip {
                        worker.submit_bscan(BscanJob {
                            seq: stream_seq,
                            b: slot,
                            stamp_s: stamp,
                            image: b,
                            buffer,
                            arrived_s: arrived,
                        })?;
                    }
                    if group.len() == g.n_bscans {
                        group.clear();
                        started |= !stream_skip;
                    }
                    continue;
                }
                group.push((stamp, b));
                if group.len() < g.n_bscans {
                    continue;
                }
                let t_end = group[g.n_bscans - 1].0;
                if arrived - t_end > a.stale_after {
                    problems.report(
                        &who,
                        "stale B5-scan",
                        &format!("{:.3} s old when complete; ignored", arrived - t_end),
                    );
                    group.clear();
                    continue;
                }
                let Some(mut scan) = worker.take_buffer() else {
                    problems.report(
                        &who,
                        "pipeline busy",
                        &format!("{PIPELINE_DEPTH} B5-scans still being measured; B5-scan dropped"),
                    );
                    group.clear();
                    continue;
                };
                for (i, (s, b)) in group.drain(..).enumerate() {
                    scan.t_bscan_s[i] = s;
                    scan.bscans[i] = b;
                }
                scan.seq = seq;
                seq += 1;
                scan.t_start_s = scan.t_bscan_s[0];
                scan.t_end_s = scan.t_bscan_s[g.n_bscans - 1];
                if let Some(r) = recorder.as_mut() {
                    r.record_scan(0, &scan)?;
                }
                started = true;
                worker.submit(scan, arrived)?;
            }
            // Measured B5-scans (and streamed B-scans) reach the controller
            // in order.
            while let Some(done) = worker.try_done()? {
                let done = match done {
                    Done::Scan(d) => d,
                    Done::Bscan { seq, b, sample } => {
                        let sample = sample.map_err(|e| anyhow!(e))?;
                        if let Some((sample_t_s, dz_um)) = sample {
                            let t = now();
                            lp.on_bscan(t, b, sample_t_s, dz_um);
                            if let Some(r) = recorder.as_mut() {
                                r.record_event(&LoopEvent::Bscan {
                                    trial: 0,
                                    t_s: t,
                                    seq,
                                    b,
                                    sample_t_s,
                                    dz_um,
                                })?;
                            }
                        }
                        continue;
                    }
                    Done::Abandoned(scan) => {
                        worker.recycle(scan);
                        continue;
                    }
                };
                if stream {
                    // Recorded once measured (whole B5-scans: when sent).
                    if let Some(r) = recorder.as_mut() {
                        r.record_scan(0, &done.scan)?;
                    }
                }
                let arrived = done.arrived_s;
                let m = done.result.map_err(|e| anyhow!(e))?;
                worker.recycle(done.scan);
                let t = now();
                let robot_now = robot.filter(|r| t - r.t_s <= a.pose_timeout);
                let step = lp.on_scan(t, &m, robot_now, &mut |f| fired.push(f))?;
                vel.send(step.command, a.ros.z_sign, wall_s());
                latencies_ms.push((now() - arrived) * 1000.0);
                scans_used += 1;
                commands += 1;
                let predicted = lp.controller().retina_prediction_um(t);
                for (p, v) in [
                    (&mut state.ilm, m.ilm_median_um),
                    (&mut state.predicted, predicted),
                    (&mut state.distance, m.tip_distance_um()),
                    (&mut state.depth, m.relative_depth),
                ] {
                    p.publish(&Float64 {
                        data: v.unwrap_or(f64::NAN),
                    });
                }
                if let Some(r) = recorder.as_mut() {
                    r.record_event(&LoopEvent::Scan {
                        trial: 0,
                        t_s: t,
                        seq: m.seq,
                        robot: robot_now,
                        tampered: false,
                        measurement: Box::new(m),
                        command: step.command,
                        predicted_um: predicted,
                    })?;
                }
            }
            let t = now();
            if started && lp.tick_due(t) {
                let robot_now = robot.filter(|r| t - r.t_s <= a.pose_timeout);
                let v = lp.on_tick(t, robot_now, &mut |f| fired.push(f));
                if let Some(v) = v {
                    vel.send(v, a.ros.z_sign, wall_s());
                    commands += 1;
                }
                if let Some(r) = recorder.as_mut() {
                    r.record_event(&LoopEvent::Tick {
                        trial: 0,
                        t_s: t,
                        robot: robot_now,
                        command: v,
                        predicted_um: lp.controller().retina_prediction_um(t),
                    })?;
                }
            }
            for f in fired.drain(..) {
                eprintln!("{who}: supervisor: {} at t = {:.3} s", f.reason, f.t_s);
                if let Some(r) = recorder.as_mut() {
                    r.record_event(&LoopEvent::Supervisor {
                        trial: 0,
                        t_s: f.t_s,
                        reason: f.reason.into(),
                    })?;
                }
            }
            if lp.fired() != last_mask {
                last_mask = lp.fired();
                state.supervisor.publish(&RosString {
                    data: fired_names(last_mask),
                });
            }
        }
    })();
    // Whatever happened: the safe state.
    vel.stop(wall_s());
    let finished = recorder.map(|r| r.finish());
    let mut lat = latencies_ms.clone();
    let (p50, p99) = (percentile(&mut lat, 0.5), percentile(&mut lat, 0.99));
    eprintln!(
        "{who}: {scans_used} B5-scans, {commands} commands; latency last B-scan -> command p50 {p50:.2} ms, p99 {p99:.2} ms; problems {:?}",
        problems.counts
    );
    if let Some(path) = &a.stats {
        let s = serde_json::json!({
            "scans": scans_used,
            "commands": commands,
            "latency_ms_p50": p50,
            "latency_ms_p99": p99,
            "latency_ms": latencies_ms,
            "problems": problems.counts,
            "supervisor": lp.supervisor().map(|s| s.counts().map(|(r, n)| (r.name().to_string(), n)).collect::<BTreeMap<_, _>>()),
        });
        std::fs::write(path, serde_json::to_string_pretty(&s)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    rn.shutdown();
    if let Some(f) = finished {
        f?;
    }
    result
}

/// Where B5-scans start in the stream of B-scans. The node may start, or
/// lose a B-scan, in the middle of a frame; five grouped from there would
/// mix two frames, and a B-scan's place in its frame is its slice of the
/// retina (the tracker's templates and the estimator's per-B-scan offsets
/// are kept per place). In CI the node once started at the third B-scan of
/// a frame, grouped wrongly until a slow frame realigned it, and the
/// loop's max error was 12.6 um against ~2 in process.
struct FrameAlign {
    min_gap_s: f64,
    last_s: Option<f64>,
    aligned: bool,
}

impl FrameAlign {
    fn new(min_gap_s: f64) -> Self {
        Self {
            min_gap_s,
            last_s: None,
            aligned: false,
        }
    }

    /// Whether the B-scan stamped `stamp_s` joins a B5-scan (`starting`:
    /// none is being collected). Until aligned, only a B-scan after a
    /// frame gap (or a jump of the stamps back in time) starts one.
    fn admit(&mut self, stamp_s: f64, starting: bool) -> bool {
        let boundary = self
            .last_s
            .is_some_and(|l| (stamp_s - l).abs() >= self.min_gap_s);
        self.last_s = Some(stamp_s);
        if starting && !self.aligned {
            self.aligned = boundary;
        }
        self.aligned
    }

    /// A B-scan was lost or dropped: the partial B5-scan in `group` is
    /// dropped and grouping waits for the next frame. `last_s`: the stamp
    /// of the last B-scan before the next one, if known (else the next
    /// B-scan's gap says nothing: it may span the lost one).
    fn lost<T>(&mut self, group: &mut Vec<T>, last_s: Option<f64>) {
        group.clear();
        self.aligned = false;
        self.last_s = last_s;
    }
}

/// The node's B5-scans are measured off the command thread, so the
/// controller keeps its 10 ms command period while a scan is segmented
/// (tens of ms with the classical segmenter, more with the UNet). In
/// process the twin models the same: commands go on during `processing_s`.
/// Blocking the command loop instead held each command 40-70 ms once per
/// scan, and the planner, which plans 10 ms steps, rang at engagement
/// (over ROS 11 um against 2.4 in process, `tests/ros_loop.rs`).
struct PerceptionWorker {
    jobs: Option<std::sync::mpsc::SyncSender<Job>>,
    done: std::sync::mpsc::Receiver<Done>,
    /// Scan buffers not in the worker (reused: no allocation per scan).
    free: Vec<B5Scan>,
    handle: Option<std::thread::JoinHandle<()>>,
}

enum Job {
    /// A whole B5-scan.
    Whole(MeasureJob),
    /// One B-scan of the B5-scan under way (`pipeline.stream_bscans`).
    Bscan(BscanJob),
}

struct MeasureJob {
    scan: B5Scan,
    /// When the B5-scan's last B-scan arrived (node time, s).
    arrived_s: f64,
}

struct BscanJob {
    /// The B5-scan it belongs to and its slot there.
    seq: u64,
    b: usize,
    stamp_s: f64,
    image: BScan,
    /// With B-scan 0: the buffer its B5-scan is collected in.
    buffer: Option<B5Scan>,
    /// When it arrived (node time, s).
    arrived_s: f64,
}

// Moved through a channel once per B-scan: boxing the scan would allocate
// once per scan, which the per-scan path does not.
#[allow(clippy::large_enum_variant)]
enum Done {
    Scan(MeasuredScan),
    /// One B-scan's retinal sample `(t_s, dz_um)` (`None`: none measurable).
    Bscan {
        seq: u64,
        b: usize,
        sample: Result<Option<(f64, f64)>, mocomp_experiment::ExperimentError>,
    },
    /// A B5-scan left incomplete (a B-scan was lost): its buffer back.
    Abandoned(B5Scan),
}

struct MeasuredScan {
    scan: B5Scan,
    arrived_s: f64,
    result: Result<mocomp_perception::ScanMeasurement, mocomp_experiment::ExperimentError>,
}

/// B5-scans the pipeline may hold at once (one measured, the rest queued:
/// ~0.3 s of backlog at 10 B5-scans/s before a scan is dropped).
const PIPELINE_DEPTH: usize = 3;

impl PerceptionWorker {
    fn new(mut perception: Perception, g: &mocomp_core::ScanGeometry) -> Result<Self> {
        // Room for every job and result of PIPELINE_DEPTH B5-scans, B-scan
        // by B-scan: the command thread never blocks on a full queue.
        let n = g.n_bscans + 2;
        let (jobs, jobs_rx) = std::sync::mpsc::sync_channel::<Job>(PIPELINE_DEPTH * n);
        let (done_tx, done) = std::sync::mpsc::sync_channel::<Done>(PIPELINE_DEPTH * n);
        let handle = std::thread::Builder::new()
            .name("perception".into())
            .spawn(move || {
                // The B5-scan being streamed in.
                let mut frame: Option<B5Scan> = None;
                for job in jobs_rx {
                    let out = match job {
                        Job::Whole(job) => {
                            let result = perception
                                .measure(&job.scan, &mut |_| false)
                                .map(|(m, _)| m);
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
            .context("cannot start the perception thread")?;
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
    fn take_buffer(&mut self) -> Option<B5Scan> {
        self.free.pop()
    }

    fn send(&mut self, job: Job) -> Result<()> {
        let jobs = self
            .jobs
            .as_ref()
            .context("the perception thread is stopped")?;
        jobs.send(job)
            .map_err(|_| anyhow!("the perception thread stopped"))
    }

    fn submit(&mut self, scan: B5Scan, arrived_s: f64) -> Result<()> {
        self.send(Job::Whole(MeasureJob { scan, arrived_s }))
    }

    fn submit_bscan(&mut self, job: BscanJob) -> Result<()> {
        self.send(Job::Bscan(job))
    }

    /// A result, if one is ready (a measured scan's buffer goes back with
    /// [`Self::recycle`]; an abandoned one's is recycled here).
    fn try_done(&mut self) -> Result<Option<Done>> {
        loop {
            match self.done.try_recv() {
                Ok(Done::Abandoned(scan)) => self.recycle(scan),
                Ok(d) => return Ok(Some(d)),
                Err(std::sync::mpsc::TryRecvError::Empty) => return Ok(None),
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    return Err(anyhow!("the perception thread stopped"))
                }
            }
        }
    }

    fn recycle(&mut self, scan: B5Scan) {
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

/// `mocomp twin-node` arguments.
#[derive(Args, Debug)]
pub struct TwinNodeArgs {
    /// Experiment whose eye, motion and twin settings to simulate (a preset
    /// or a TOML file).
    #[arg(default_value = "paper-fig4a")]
    experiment: String,
    #[arg(long)]
    seed: Option<u64>,
    #[command(flatten)]
    ros: RosOpts,
    /// Node name.
    #[arg(long, default_value = "/mocomp_twin")]
    name: String,
    /// Stop after this many seconds of twin time (default: until SIGINT/SIGTERM).
    /// Up to the config's duration the eye moves exactly as in an in-process
    /// run of the same seed.
    #[arg(long)]
    duration: Option<f64>,
    /// The robot publishes its pose at this rate (Hz).
    #[arg(long, default_value_t = 100.0)]
    pose_rate: f64,
    /// Fault injection: stop publishing the robot pose after this many
    /// seconds (tests the node's pose-loss rule).
    #[arg(long)]
    pose_stop_after: Option<f64>,
    /// The robot stops if no command arrives for this long (s); 0: never.
    #[arg(long, default_value_t = 0.5)]
    command_timeout: f64,
    /// Record the published scans, the commands received and the truth.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Write the twin's ground-truth figures as JSON here on exit.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Where the node announces its engagement instant (ROS time, s): the
    /// reference of the ground-truth errors, as in an in-process run. Not
    /// heard (another node): the arrival of the first non-zero command.
    #[arg(long, default_value = "/mocomp/engaged_stamp_s")]
    engaged_topic: String,
}

/// The distance at `t` from the (time-ordered) recent samples, linearly
/// interpolated; the nearest end outside them.
fn distance_at(recent: &std::collections::VecDeque<(f64, f64)>, t: f64) -> f64 {
    let mut prev: Option<(f64, f64)> = None;
    for &(ti, di) in recent {
        if ti >= t {
            return match prev {
                Some((tp, dp)) if ti > tp => dp + (di - dp) * (t - tp) / (ti - tp),
                _ => di,
            };
        }
        prev = Some((ti, di));
    }
    prev.map_or(f64::NAN, |p| p.1)
}

/// `mocomp twin-node`.
pub fn twin_node(a: &TwinNodeArgs) -> Result<()> {
    a.ros.check()?;
    if !(a.pose_rate.is_finite() && a.pose_rate > 0.0 && a.pose_rate <= 1000.0) {
        return Err(user("--pose-rate must be in (0, 1000] Hz"));
    }
    if !(a.command_timeout.is_finite() && a.command_timeout >= 0.0) {
        return Err(user(
            "--command-timeout must be a non-negative number of seconds",
        ));
    }
    let mut cfg = load_experiment(&a.experiment)?;
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    cfg.validate().map_err(user)?;
    let duration = a.duration.unwrap_or(f64::INFINITY);
    if duration.is_nan() || duration <= 0.0 {
        return Err(user("--duration must be a positive number of seconds"));
    }
    install_signal_handlers();
    let seed = cfg.seed;
    // The motion table of an in-process run of this config and seed (a
    // physiological motion's draws depend on its length); longer runs get
    // a longer, different table.
    let (_, run_len_s) = mocomp_experiment::runner::trials_and_length(&cfg);
    let horizon = if duration <= run_len_s {
        run_len_s
    } else if duration.is_finite() {
        duration
    } else {
        3600.0
    };
    let motion = Motion::new(&cfg.motion, seed, horizon + 1.0).map_err(user)?;
    let mut twin = Twin::new(&cfg.twin, motion, seed, true).map_err(user)?;
    let g = *twin.geometry();
    // The same start as an in-process run of this seed.
    mocomp_experiment::runner::place_tip(&cfg, &mut twin, seed);

    let rn = a.ros.connect(&a.name)?;
    let who = rn.name().to_string();
    let mut images: Publisher<Image> = rn.advertise(&a.ros.image_topic, false).map_err(user)?;
    let mut pose = if a.ros.crtk {
        PoseOut::Crtk(rn.advertise(&a.ros.pose_topic(), false).map_err(user)?, 0)
    } else {
        PoseOut::Authors(rn.advertise(&a.ros.pose_topic(), false).map_err(user)?)
    };
    let vel = if a.ros.crtk {
        VelocityIn::Crtk(rn.subscribe(&a.ros.velocity_topic(), 256).map_err(user)?)
    } else {
        VelocityIn::Authors(rn.subscribe(&a.ros.velocity_topic(), 256).map_err(user)?)
    };
    let engaged_in: Subscriber<Float64> = rn.subscribe(&a.engaged_topic, 4).map_err(user)?;
    let mut recorder = match &a.record {
        Some(path) => Some(
            Recorder::create(
                path,
                &RunInfo {
                    source: "twin-node".into(),
                    config_toml: cfg.to_toml(),
                },
            )
            .map_err(user)?,
        ),
        None => None,
    };
    if let Some(r) = recorder.as_mut() {
        let ax = twin.tool_axis();
        r.record_trial(&TrialStart {
            trial: 0,
            seed,
            tool_axis: [ax.0, ax.1],
        })?;
    }
    eprintln!(
        "{who}: OCT on {}, robot pose on {}, commands from {} (seed {seed})",
        images.topic(),
        a.ros.pose_topic(),
        a.ros.velocity_topic()
    );
    let t0 = wall_s();
    let mut scan = B5Scan::allocate(&g, true);
    let mut row_major = Vec::new();
    let mut next_pose_s = 0.0;
    let mut last_cmd_s = f64::NEG_INFINITY;
    let mut last_cmd = TipVelocity::ZERO;
    let mut stopped_by_watchdog = false;
    let mut received = 0u64;
    let mut problems = Problems::default();
    // (twin time, reference distance): the node's announced engagement
    // instant, else the first non-zero command's arrival.
    let mut engaged_at: Option<(f64, f64)> = None;
    let mut announced = false;
    // (t, true distance) of the last second, to look up the distance at an
    // announced instant that arrives a transport latency later.
    let mut recent: std::collections::VecDeque<(f64, f64)> = std::collections::VecDeque::new();
    // (t, true distance) from the reference instant on.
    let mut distances: Vec<(f64, f64)> = Vec::new();
    let mut last_nonzero_s = f64::NEG_INFINITY;
    let mut scans = 0u64;
    let mut next_sample_s = 0.0;
    let result: Result<()> = (|| loop {
        let t = wall_s() - t0;
        if SHUTDOWN.load(Ordering::SeqCst) || t >= duration {
            return Ok(());
        }
        twin.advance_to(t);
        // Only needed until the node's engagement instant is heard.
        if !announced {
            recent.push_back((t, twin.truth().distance_um()));
            while recent.front().is_some_and(|r| t - r.0 > 1.0) {
                recent.pop_front();
            }
        }
        while let Some(m) = engaged_in.try_recv() {
            match m {
                Ok(v) if v.data.is_finite() && !announced => {
                    let te = v.data - t0;
                    engaged_at = Some((te, distance_at(&recent, te)));
                    announced = true;
                }
                Ok(_) => {}
                Err(e) => problems.report(&who, "undecodable engagement", &e.to_string()),
            }
        }
        while let Some(m) = vel.try_recv() {
            match m {
                Ok(v) if v.x.is_finite() && v.z.is_finite() => {
                    let cmd = TipVelocity {
                        vx_mm_per_s: v.x,
                        vz_mm_per_s: a.ros.z_sign * v.z,
                    };
                    twin.command(t, cmd).map_err(|e| anyhow!(e.to_string()))?;
                    if let Some(r) = recorder.as_mut() {
                        r.record_command(t, cmd)?;
                    }
                    received += 1;
                    last_cmd_s = t;
                    last_cmd = cmd;
                    stopped_by_watchdog = false;
                    if cmd != TipVelocity::ZERO {
                        last_nonzero_s = t;
                        if engaged_at.is_none() {
                            engaged_at = Some((t, twin.truth().distance_um()));
                        }
                    }
                }
                Ok(_) => problems.report(&who, "non-finite command", "robot stopped"),
                Err(e) => problems.report(&who, "undecodable command", &e.to_string()),
            }
        }
        if a.command_timeout > 0.0
            && !stopped_by_watchdog
            && last_cmd != TipVelocity::ZERO
            && t - last_cmd_s > a.command_timeout
        {
            problems.report(
                &who,
                "command timeout",
                "no command for too long; robot stopped",
            );
            twin.command(t, TipVelocity::ZERO)
                .map_err(|e| anyhow!(e.to_string()))?;
            stopped_by_watchdog = true;
            last_cmd = TipVelocity::ZERO;
        }
        if twin
            .poll_scan(t, &mut scan)
            .map_err(|e| anyhow!(e.to_string()))?
        {
            scans += 1;
            for (b, img) in scan.bscans.iter().enumerate() {
                img.to_row_major(&mut row_major);
                images.publish(&Image {
                    header: Header {
                        seq: (scan.seq * g.n_bscans as u64 + b as u64) as u32,
                        stamp: Time::from_s(t0 + scan.t_bscan_s[b]),
                        frame_id: "oct".into(),
                    },
                    height: g.rows as u32,
                    width: g.a_scans as u32,
                    encoding: "mono8".into(),
                    is_bigendian: 0,
                    step: g.a_scans as u32,
                    data: std::mem::take(&mut row_major),
                });
            }
            if let Some(r) = recorder.as_mut() {
                r.record_scan(0, &scan)?;
            }
        }
        let pose_on = a.pose_stop_after.is_none_or(|s| t < s);
        if pose_on && t >= next_pose_s {
            next_pose_s = t + 1.0 / a.pose_rate;
            if let Some(p) = twin.measured(t) {
                if let Some(r) = recorder.as_mut() {
                    r.record_robot(p)?;
                }
                pose.send(
                    Vector3 {
                        x: p.x_um / 1000.0,
                        y: 0.0,
                        z: a.ros.z_sign * p.z_um / 1000.0,
                    },
                    t0 + p.t_s,
                );
            }
        }
        if t >= next_sample_s {
            next_sample_s = t + 0.01;
            let truth = twin.truth();
            let d0 = engaged_at.map(|e| e.1);
            if d0.is_some() {
                distances.push((t, truth.distance_um()));
            }
            if let Some(r) = recorder.as_mut() {
                r.record_truth(&Sample {
                    trial: 0,
                    t_s: t,
                    phase: if d0.is_some() {
                        Phase::Hold
                    } else {
                        Phase::Warmup
                    },
                    stage_z_um: truth.stage_z_um,
                    retina_z_um: truth.ilm_under_tip_um,
                    needle_tip_z_um: truth.tip_z_um,
                    distance_um: truth.distance_um(),
                    distance_error_um: d0.map_or(0.0, |d0| truth.distance_um() - d0),
                    relative_depth: truth.relative_depth(),
                    command_mm_per_s: last_cmd.vz_mm_per_s,
                    scan_seq: None,
                    ilm_measured_um: None,
                })?;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    })();
    let finished = recorder.map(|r| r.finish());
    // Errors while the robot was being driven: from the first to the last
    // non-zero command (after that the node has stopped the robot, and the
    // retina moving away from a still needle is not a tracking error).
    let d0 = engaged_at.map_or(f64::NAN, |e| e.1);
    let errors: Vec<(f64, f64)> = distances.iter().map(|&(t, d)| (t, d - d0)).collect();
    let (mut max_abs, mut sum_sq, mut n_err) = (0.0f64, 0.0f64, 0u64);
    for &(_, e) in errors.iter().filter(|(t, _)| *t <= last_nonzero_s) {
        max_abs = max_abs.max(e.abs());
        sum_sq += e * e;
        n_err += 1;
    }
    let rms = if n_err > 0 {
        (sum_sq / n_err as f64).sqrt()
    } else {
        f64::NAN
    };
    eprintln!(
        "{who}: {scans} B5-scans published, {received} commands received, last {:+.4} mm/s; distance error while driven: max {max_abs:.1} um, RMS {rms:.1} um; problems {:?}",
        last_cmd.vz_mm_per_s, problems.counts
    );
    if let Some(path) = &a.stats {
        let s = serde_json::json!({
            "scans": scans,
            "commands_received": received,
            "last_command_mm_per_s": [last_cmd.vx_mm_per_s, last_cmd.vz_mm_per_s],
            "engaged_at_s": engaged_at.map(|e| e.0),
            "reference": if announced { "announced engagement" } else { "first non-zero command" },
            "driven_s": engaged_at.map(|e| last_nonzero_s - e.0),
            // (twin time s, distance error um) every 50 ms while driven.
            "error_series": errors
                .iter()
                .filter(|(t, _)| *t <= last_nonzero_s)
                .step_by(5)
                .map(|(t, e)| [(t * 1000.0).round() / 1000.0, (e * 100.0).round() / 100.0])
                .collect::<Vec<_>>(),
            "max_abs_error_um": max_abs,
            "rms_error_um": rms,
            "stopped_by_watchdog": stopped_by_watchdog,
            "problems": problems.counts,
        });
        std::fs::write(path, serde_json::to_string_pretty(&s)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    rn.shutdown();
    if let Some(f) = finished {
        f?;
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_experiment::SegmenterConfig;

    /// Grouping starts at a frame boundary, also when the node starts in
    /// the middle of a frame or loses a B-scan.
    #[test]
    fn b5_scans_start_at_a_frame_boundary() {
        // Frames of 5 B-scans 20 ms apart, 14 ms fly-back between frames.
        let stamp = |frame: usize, b: usize| frame as f64 * 0.114 + b as f64 * 0.02;
        let mut al = FrameAlign::new(0.025);
        let mut group = 0;
        let mut firsts = Vec::new();
        for (f, b) in (2..5)
            .map(|b| (0, b))
            .chain((1..3).flat_map(|f| (0..5).map(move |b| (f, b))))
        {
            if al.admit(stamp(f, b), group == 0) {
                if group == 0 {
                    firsts.push((f, b));
                }
                group = (group + 1) % 5;
            }
        }
        assert_eq!(firsts, [(1, 0), (2, 0)], "joined mid-frame");
        // B-scan 2 of frame 3 lost: the rest of the frame is skipped.
        al.lost(&mut Vec::<()>::new(), None);
        let admitted: Vec<bool> = [(3, 3), (3, 4), (4, 0), (4, 1)]
            .iter()
            .map(|&(f, b)| al.admit(stamp(f, b), true))
            .collect();
        assert_eq!(admitted, [false, false, true, true]);
    }

    /// The node's perception thread: scans come back in order, the
    /// pipeline holds at most `PIPELINE_DEPTH`, and buffers are reused.
    #[test]
    fn the_perception_thread_keeps_order_and_bounds_the_pipeline() {
        let g = mocomp_core::ScanGeometry::default();
        let seg = segmenters().make(&SegmenterConfig::Classical, 1).unwrap();
        let mut w = PerceptionWorker::new(Perception::new(seg, &g, 1), &g).unwrap();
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
            PerceptionWorker::new(Perception::new(seg, g, 1), g).unwrap()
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
                        assert!(sample.unwrap().is_some_and(|(_, dz)| dz.is_finite()));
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
