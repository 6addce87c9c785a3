//! `mocomp node`: the loop on the authors' topics. B-scans arrive one per
//! message and are grouped into B5-scans ([`Framer`]), measured on the
//! perception thread, and handed to the loop's [`Driver`] as they come
//! back; the robot pose and the velocity commands go over ROS.

use crate::config::NodeConfig;
use crate::config::StartTask;
use crate::io::{self, PoseIn, Problems, VelocityOut};
use crate::realtime;
use tasks::{Mode, Pending, TaskPubs};

mod tasks;
use crate::worker::{BscanJob, Done, PerceptionWorker, PIPELINE_DEPTH};
use crate::NodeError;
use mocomp_control::ReasonSet;
use mocomp_core::{BScan, TipPosition, TipVelocity};
use mocomp_experiment::runner::trial_controller;
use mocomp_experiment::{ExperimentConfig, TaskConfig};
use mocomp_loop::{
    BscanArrival, Driver, LoopError, LoopObserver, MeasuredScan, NoObserver, Perception, Plant,
    ScanArrival, Slot,
};
use mocomp_perception::Segmenter;
use mocomp_record::{BackgroundRecorder, RecordOptions, Recorder, RunInfo};
use mocomp_ros::msg::{Float64, Image, RosString};
use mocomp_ros::{Node, Publisher, Subscriber};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// The node's own state topics.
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

impl StatePubs {
    fn new(rn: &Node, prefix: &str) -> Result<Self, NodeError> {
        let p = |s: &str| format!("{}/{s}", prefix.trim_end_matches('/'));
        Ok(StatePubs {
            ilm: rn.advertise(&p("ilm_depth_um"), false)?,
            predicted: rn.advertise(&p("retina_predicted_um"), false)?,
            distance: rn.advertise(&p("tip_distance_um"), false)?,
            depth: rn.advertise(&p("relative_depth"), false)?,
            supervisor: rn.advertise(&p("supervisor"), true)?,
            engaged: rn.advertise(&p("engaged_stamp_s"), true)?,
        })
    }
}

/// The robot as the loop sees it over ROS: the last fresh pose, and the
/// velocity topic.
struct RosPlant<'a> {
    robot: Option<TipPosition>,
    pose_timeout_s: f64,
    vel: &'a mut VelocityOut,
    z_sign: f64,
    commands: u64,
    /// Wall-clock times of the commands sent since the node last took them
    /// (the latency figures: last B-scan to command).
    sent_at_s: Vec<f64>,
    /// The loop's last command (wall clock, s) and the intervals between
    /// its commands (ms): the command period as the robot sees it.
    last_sent_s: Option<f64>,
    intervals_ms: Vec<f64>,
}

impl Plant for RosPlant<'_> {
    fn robot(&mut self, t_s: f64) -> Option<TipPosition> {
        self.robot.filter(|r| t_s - r.t_s <= self.pose_timeout_s)
    }
    fn send(&mut self, _t_s: f64, v: TipVelocity) -> Result<(), LoopError> {
        let now_s = io::wall_s();
        self.vel.send(v, self.z_sign, now_s);
        self.commands += 1;
        self.sent_at_s.push(now_s);
        if let Some(last) = self.last_sent_s.replace(now_s) {
            self.intervals_ms.push((now_s - last) * 1000.0);
        }
        Ok(())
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

/// What the node counted.
#[derive(Default)]
struct Counts {
    /// The tasks' states, in order.
    tasks: Vec<String>,
    /// Intervals between the loop's commands (ms).
    intervals_ms: Vec<f64>,
    scans_used: u64,
    latencies_ms: Vec<f64>,
    problems: Problems,
    /// Bad input at the protocol level (HTTP, XML-RPC, TCPROS), by kind.
    network: BTreeMap<String, u64>,
}

/// Checks `cfg` for the node: one task at a time and a segmenter that
/// reads real scans.
pub fn check_loop_config(cfg: &ExperimentConfig) -> Result<(), NodeError> {
    if let TaskConfig::Injection { trials, .. } = &cfg.task {
        if *trials != 1 {
            return Err(NodeError::Config(format!(
                "over ROS the node runs one injection at a time: task.trials must be 1, not {trials} (request the next one on the task topic)"
            )));
        }
    }
    if matches!(
        cfg.segmenter,
        mocomp_experiment::SegmenterConfig::Oracle { .. }
    ) {
        return Err(NodeError::Config(
            "the oracle segmenter needs the twin's ground truth; over ROS use classical or unet"
                .into(),
        ));
    }
    Ok(())
}

/// `cfg` as the node runs it, and as its recording keeps it (replay
/// rebuilds the loop from it): the hardware's geometry and scan period,
/// and, since over ROS the pose can stop arriving, its pose time-out.
fn as_run(cfg: &ExperimentConfig, hw: &NodeConfig) -> ExperimentConfig {
    let g = hw.oct.geometry;
    if cfg.twin.geometry != g && cfg.twin.geometry != mocomp_core::ScanGeometry::default() {
        log::warn!(
            "the config's [twin.geometry] is not the node's: the node uses [oct.geometry] of --hardware ({} A-scans x {} rows)",
            g.a_scans, g.rows
        );
    }
    let mut cfg = cfg.clone();
    cfg.twin.geometry = g;
    cfg.twin.timing.frame_period_s = hw.oct.scan_period_s;
    cfg.supervisor.rules.pose_timeout_s = hw.robot.pose_timeout_s;
    cfg
}

/// Runs the node until SIGINT/SIGTERM, `rosnode kill` or
/// `hw.node.duration_s`: the loop of `cfg` (its task, controller,
/// supervisor, pipeline; never its twin) on the hardware of `hw`, and the
/// tasks an operator requests. Records to `record`, writes statistics to
/// `stats`.
pub fn run_node(
    hw: &NodeConfig,
    cfg: &ExperimentConfig,
    segmenter: Box<dyn Segmenter>,
    record: Option<&Path>,
    record_bscans: mocomp_record::BscanPolicy,
    stats: Option<&Path>,
) -> Result<(), NodeError> {
    hw.validate()?;
    check_loop_config(cfg)?;
    io::install_signal_handlers();
    let g = hw.oct.geometry;
    let cfg = &as_run(cfg, hw);
    let perception = Perception::new(segmenter, &g, cfg.seed);
    // As the twin runner: B-scans stream only where the segmenter can take
    // them one at a time and the controller uses them.
    let uses_bscans = trial_controller(cfg, cfg.seed)?.uses_bscans();
    let stream = cfg.pipeline.stream_bscans && perception.streams() && uses_bscans;
    // Before any other thread starts: they inherit the command thread's
    // scheduling (the ROS I/O threads keep it, perception runs below it,
    // the recorder and the log mirror go back to normal).
    let sched = realtime::apply(hw.node.realtime, hw.node.rt_priority, &hw.node.cpus);
    let mut worker = PerceptionWorker::new(
        perception,
        &g,
        sched.fifo_priority.map(realtime::perception_priority),
    )?;

    let rn = io::connect(&hw.ros, &hw.node.name)?;
    let who = rn.name().to_string();
    // No image bigger than the configured B-scan (4 bytes a pixel at
    // most, plus the header) is read.
    let max_image_bytes = g.a_scans * g.rows * 4 + 4096;
    let images: Subscriber<Image> =
        rn.subscribe_capped(&hw.ros.image_topic, 64, max_image_bytes)?;
    let poses = if hw.ros.crtk {
        PoseIn::Crtk(rn.subscribe(&hw.ros.pose_topic(), 64)?)
    } else {
        PoseIn::Authors(rn.subscribe(&hw.ros.pose_topic(), 64)?)
    };
    let mut vel = VelocityOut::new(&rn, &hw.ros)?;
    io::install_panic_stop(vel.emergency());
    let mut state = StatePubs::new(&rn, &hw.node.state_prefix)?;
    let mut tasks = TaskPubs::new(&rn, hw, cfg)?;
    let _rosout = crate::logging::Rosout::start(
        &rn,
        vec![
            images.topic().to_string(),
            rn.resolve(&hw.ros.velocity_topic()),
        ],
    )?;
    // Node time is ROS time less this origin; the recording's message
    // times are ROS time (Foxglove lines them up with other bags).
    let t0 = io::wall_s();
    let recorder = match record {
        Some(path) => Some(Recorder::create_with(
            path,
            &RunInfo {
                source: "node".into(),
                config_toml: cfg.to_toml(),
            },
            &RecordOptions {
                time_origin_ns: (t0 * 1e9) as u64,
                bscans: record_bscans,
                ..RecordOptions::default()
            },
        )?),
        None => None,
    };
    // Off the command thread: compressing and flushing a B5-scan's chunk
    // takes ~20 ms, which held the loop's commands (latency p99 193 ms
    // against 45 ms unrecorded).
    let mut recorder = match recorder {
        Some(r) => Some(BackgroundRecorder::start(r)?),
        None => None,
    };
    let mut no = NoObserver;
    let obs: &mut dyn LoopObserver = match recorder.as_mut() {
        Some(r) => r,
        None => &mut no,
    };
    log::info!(
        "{who} at {}: B-scans on {}, pose on {}, velocities on {} ({} controller, {} segmenter, z_sign {}); requests on {}, pump on {}",
        rn.uri(),
        images.topic(),
        rn.resolve(&hw.ros.pose_topic()),
        rn.resolve(&hw.ros.velocity_topic()),
        cfg.controller.kind_name(),
        cfg.segmenter.name(),
        hw.robot.z_sign,
        tasks.requests.topic(),
        if hw.node.pump_topic.is_empty() { "(none)".to_string() } else { rn.resolve(&hw.node.pump_topic) },
    );
    if sched.fifo_priority.is_none() && hw.node.realtime == realtime::Realtime::Auto {
        log::warn!("{who}: scheduling: {sched}: commands can be late when the machine is busy");
    } else {
        log::info!("{who}: scheduling: {sched}");
    }
    if stream {
        log::info!("{who}: B-scans stream: each is measured as it arrives");
    } else if cfg.pipeline.stream_bscans {
        log::info!(
            "{who}: pipeline.stream_bscans: whole B5-scans are measured (the segmenter or the controller does not take single B-scans)"
        );
    }
    let mut plant = RosPlant {
        robot: None,
        pose_timeout_s: hw.robot.pose_timeout_s,
        vel: &mut vel,
        z_sign: hw.robot.z_sign,
        commands: 0,
        sent_at_s: Vec::with_capacity(8),
        last_sent_s: None,
        intervals_ms: Vec::with_capacity(1 << 16),
    };
    let mut counts = Counts::default();
    let mut run = NodeLoop {
        hw,
        base: cfg,
        node: &rn,
        who: &who,
        t0,
        stream,
        framer: mocomp_loop::Framer::new(hw.framer(stream)),
        images: &images,
        poses: &poses,
        group: (0..g.n_bscans).map(|_| BScan::zeros(0, 0)).collect(),
        stamps: vec![0.0; g.n_bscans],
        buffer_skip: false,
        started: false,
        next_idle_zero_s: 0.0,
        last_fired: None,
        mode: Mode::Idle,
        pending: match hw.node.start_task {
            StartTask::Config => Some(Pending::Config),
            StartTask::Idle => None,
        },
        waiting_said: false,
        tool_axis: None,
        tasks_started: 0,
        supervisor_counts: BTreeMap::new(),
    };
    let result = run.run(
        &mut worker,
        &mut plant,
        &mut state,
        &mut tasks,
        obs,
        &mut counts,
    );
    // Whatever happened: the safe state.
    plant.vel.stop(io::wall_s());
    if let Some(p) = tasks.pump.as_mut() {
        p.send(false);
    }
    let commands = plant.commands;
    counts.intervals_ms = std::mem::take(&mut plant.intervals_ms);
    run.close_task();
    let supervisor = (!run.supervisor_counts.is_empty()).then(|| run.supervisor_counts.clone());
    if let Some(r) = recorder.as_ref().filter(|r| r.waits() > 0) {
        log::warn!(
            "{who}: the recording fell behind {} times (the loop waited for it)",
            r.waits()
        );
    }
    let finished = recorder.map(|r| r.finish());
    counts.network = rn.stats().counts();
    summarise(&who, &counts, commands, supervisor, stats)?;
    drop(_rosout);
    rn.shutdown();
    if let Some(f) = finished {
        f?;
    }
    result
}

/// Says what the node did, and writes it as JSON to `stats`.
fn summarise(
    who: &str,
    counts: &Counts,
    commands: u64,
    supervisor: Option<BTreeMap<String, u64>>,
    stats: Option<&Path>,
) -> Result<(), NodeError> {
    let mut lat = counts.latencies_ms.clone();
    let (p50, p99) = (percentile(&mut lat, 0.5), percentile(&mut lat, 0.99));
    let mut iv = counts.intervals_ms.clone();
    let (i50, i99, imax) = (
        percentile(&mut iv, 0.5),
        percentile(&mut iv, 0.99),
        percentile(&mut iv, 1.0),
    );
    log::info!(
        "{who}: {} B5-scans, {commands} commands; latency last B-scan -> command p50 {p50:.2} ms, p99 {p99:.2} ms; command interval p50 {i50:.2} ms, p99 {i99:.2} ms, max {imax:.2} ms; problems {:?}; network {:?}",
        counts.scans_used, counts.problems.counts, counts.network
    );
    let Some(path) = stats else {
        return Ok(());
    };
    let s = serde_json::json!({
        "scans": counts.scans_used,
        "commands": commands,
        "latency_ms_p50": p50,
        "latency_ms_p99": p99,
        "latency_ms": counts.latencies_ms,
        "command_interval_ms_p50": i50,
        "command_interval_ms_p99": i99,
        "command_interval_ms_max": imax,
        "problems": counts.problems.counts,
        "network": counts.network,
        "supervisor": supervisor,
        "tasks": counts.tasks,
    });
    let text = serde_json::to_string_pretty(&s).unwrap_or_default() + "\n";
    std::fs::write(path, text).map_err(|source| NodeError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// The node's loop state: ROS inputs to the driver.
struct NodeLoop<'a> {
    hw: &'a NodeConfig,
    /// The experiment config as run (requests derive theirs from it).
    base: &'a ExperimentConfig,
    node: &'a Node,
    who: &'a str,
    /// Wall-clock time of the node's start (s): node time is relative.
    t0: f64,
    stream: bool,
    framer: mocomp_loop::Framer,
    images: &'a Subscriber<Image>,
    poses: &'a PoseIn,
    /// Whole B5-scans: the B-scans collected so far and their stamps, by
    /// slot.
    group: Vec<BScan>,
    stamps: Vec<f64>,
    /// Streaming: the B5-scan under way found no free buffer.
    buffer_skip: bool,
    /// Until the first complete B5-scan the loop does not run (nothing to
    /// act on, and the stale-data rule would retract a robot that never
    /// moved): the node only says "zero" at 10 Hz.
    started: bool,
    next_idle_zero_s: f64,
    /// The supervisor's active rules, as last published (`None`: never).
    last_fired: Option<ReasonSet>,
    mode: Mode,
    pending: Option<Pending>,
    /// "Waiting for the orientation" said for the pending task.
    waiting_said: bool,
    /// The needle's direction (OCT frame) from the last pose's orientation.
    tool_axis: Option<(f64, f64)>,
    tasks_started: usize,
    /// Supervisor interventions of the tasks so far, by rule.
    supervisor_counts: BTreeMap<String, u64>,
}

impl NodeLoop<'_> {
    fn now(&self) -> f64 {
        io::wall_s() - self.t0
    }

    fn driver(&mut self) -> Option<&mut Driver> {
        match &mut self.mode {
            Mode::Task(a) => Some(&mut a.driver),
            _ => None,
        }
    }

    fn run(
        &mut self,
        worker: &mut PerceptionWorker,
        plant: &mut RosPlant,
        state: &mut StatePubs,
        tasks: &mut TaskPubs,
        obs: &mut dyn LoopObserver,
        counts: &mut Counts,
    ) -> Result<(), NodeError> {
        loop {
            if io::shutdown_requested() {
                log::info!("{}: signal received, stopping the robot", self.who);
                return Ok(());
            }
            if let Some(why) = self.node.shutdown_requested() {
                log::info!(
                    "{}: shut down over ROS ({why}), stopping the robot",
                    self.who
                );
                return Ok(());
            }
            let t = self.now();
            if self.hw.node.duration_s.is_some_and(|d| t >= d) {
                return Ok(());
            }
            if let Some(p) = self.hw.node.panic_after_s.filter(|p| t >= *p) {
                panic!("fault injection: --panic-after {p} s");
            }
            self.read_poses(plant, counts);
            while let Some(m) = tasks.requests.try_recv() {
                match m {
                    Ok(m) => self.on_request(&m.data, self.now(), plant, tasks, counts),
                    Err(e) => {
                        counts
                            .problems
                            .report(self.who, "undecodable task request", &e.to_string())
                    }
                }
            }
            let t = self.now();
            self.start_pending(t, tasks, obs, counts)?;
            let running = self.started && matches!(self.mode, Mode::Task(_));
            if matches!(self.mode, Mode::Retract { .. }) {
                self.retract(t, plant, tasks, counts);
            } else if !running && t >= self.next_idle_zero_s {
                self.next_idle_zero_s = t + 0.1;
                plant
                    .vel
                    .send(TipVelocity::ZERO, plant.z_sign, io::wall_s());
            }
            if running {
                if let Some(d) = self.driver() {
                    if d.engage_if_due(t, plant, obs)? {
                        state.engaged.publish(&Float64 { data: self.t0 + t });
                    }
                }
            }
            if let Some(msg) = self.images.recv_timeout(Duration::from_millis(1)) {
                self.on_image(msg, worker, obs, counts)?;
            }
            // Measured B5-scans (and streamed B-scans) reach the loop in order.
            let t = self.now();
            while let Some(done) = worker.try_done()? {
                self.on_done(done, t, worker, obs)?;
            }
            let Mode::Task(a) = &mut self.mode else {
                continue;
            };
            let driver = &mut a.driver;
            plant.sent_at_s.clear();
            driver.deliver(t, plant, obs)?;
            // Each delivered scan sent one command, in order.
            for (d, sent_s) in driver.delivered().iter().zip(&plant.sent_at_s) {
                let m = &d.arrival.measured.measurement;
                counts
                    .latencies_ms
                    .push((sent_s - self.t0 - d.arrival.received_s) * 1000.0);
                counts.scans_used += 1;
                for (p, v) in [
                    (&mut state.ilm, m.ilm_median_um),
                    (&mut state.predicted, d.predicted_um),
                    (&mut state.distance, m.tip_distance_um()),
                    (&mut state.depth, m.relative_depth),
                ] {
                    p.publish(&Float64 {
                        data: v.unwrap_or(f64::NAN),
                    });
                }
            }
            let t = io::wall_s() - self.t0;
            // Between-scan commands once the task has had a measured scan:
            // before that the stale-data rule would count the data's age
            // from the task's start and retract a robot that never moved
            // (an OCT that starts publishing a second late, a machine busy
            // at start-up).
            a.fed |= !driver.delivered().is_empty();
            if self.started && a.fed {
                driver.tick(t, plant, obs)?;
            }
            for f in driver.take_interventions() {
                log::warn!(
                    "{}: supervisor: {} at t = {:.3} s",
                    self.who,
                    f.reason,
                    f.t_s
                );
            }
            let fired = driver.command_loop().fired();
            if self.last_fired != Some(fired) {
                self.last_fired = Some(fired);
                state.supervisor.publish(&RosString {
                    data: fired.to_string(),
                });
            }
            self.end_of_step(t, plant, tasks, obs, counts)?;
        }
    }

    fn read_poses(&mut self, plant: &mut RosPlant, counts: &mut Counts) {
        while let Some(p) = self.poses.try_recv() {
            match p {
                Ok((v, q)) if v.x.is_finite() && v.z.is_finite() => {
                    plant.robot = Some(TipPosition {
                        t_s: self.now(),
                        x_um: v.x * 1000.0,
                        z_um: self.hw.robot.z_sign * v.z * 1000.0,
                    });
                    if let Some(a) =
                        io::tool_axis(&q, self.hw.robot.needle_axis, self.hw.robot.z_sign)
                    {
                        self.tool_axis = Some(a);
                    }
                }
                Ok(_) => counts
                    .problems
                    .report(self.who, "non-finite pose", "ignored"),
                Err(e) => counts
                    .problems
                    .report(self.who, "undecodable pose", &e.to_string()),
            }
        }
        let t = self.now();
        if plant.robot.is_some() && plant.robot(t).is_none() {
            counts.problems.report(
                self.who,
                "pose stopped arriving",
                &format!(
                    "none for {:.2} s; the supervisor holds",
                    self.hw.robot.pose_timeout_s
                ),
            );
            plant.robot = None;
        }
    }

    /// One B-scan message: decoded, grouped, and sent to the perception
    /// thread (each B-scan when streaming, the B5-scan when complete).
    fn on_image(
        &mut self,
        msg: Result<Image, mocomp_ros::RosError>,
        worker: &mut PerceptionWorker,
        obs: &mut dyn LoopObserver,
        counts: &mut Counts,
    ) -> Result<(), NodeError> {
        let arrived = self.now();
        let g = self.hw.oct.geometry;
        let img = match msg {
            Ok(i) => i,
            Err(e) => {
                counts
                    .problems
                    .report(self.who, "undecodable image", &e.to_string());
                self.framer.lost(None);
                return Ok(());
            }
        };
        let stamp = img.header.stamp.as_s() - self.t0;
        let decoded = img
            .to_gray8(self.hw.oct.mono16_shift)
            .map_err(|e| e.to_string())
            .and_then(|px| {
                BScan::from_row_major(img.width as usize, img.height as usize, &px)
                    .map_err(|e| e.to_string())
            });
        let b = match decoded {
            Ok(b) if b.a_scans() == g.a_scans && b.rows() == g.rows => b,
            Ok(b) => {
                let detail = format!(
                    "{} x {} pixels; a B-scan is {} A-scans wide and {} rows high; B5-scan dropped",
                    b.a_scans(),
                    b.rows(),
                    g.a_scans,
                    g.rows
                );
                counts
                    .problems
                    .report(self.who, "wrong image size", &detail);
                self.framer.lost(Some(stamp));
                return Ok(());
            }
            Err(e) => {
                let detail = format!("{e}; B5-scan dropped");
                counts.problems.report(self.who, "bad image", &detail);
                self.framer.lost(Some(stamp));
                return Ok(());
            }
        };
        let admit = self.framer.admit(stamp, arrived);
        if let Some(p) = admit.dropped_before {
            counts.problems.report(self.who, p.reason(), &p.to_string());
        }
        let (seq, slot, complete) = match admit.slot {
            Slot::Waiting => return Ok(()),
            Slot::Dropped(p) => {
                counts.problems.report(self.who, p.reason(), &p.to_string());
                return Ok(());
            }
            Slot::Take { seq, b, complete } => (seq, b, complete),
        };
        if self.stream {
            let mut buffer = None;
            if slot == 0 {
                buffer = worker.take_buffer();
                self.buffer_skip = buffer.is_none();
                if self.buffer_skip {
                    counts.problems.report(self.who, "pipeline busy", &busy());
                }
            }
            if !self.buffer_skip {
                worker.submit_bscan(BscanJob {
                    seq,
                    b: slot,
                    stamp_s: stamp,
                    image: b,
                    buffer,
                    arrived_s: arrived,
                })?;
            }
            self.started |= complete && !self.buffer_skip;
            return Ok(());
        }
        self.group[slot] = b;
        self.stamps[slot] = stamp;
        if !complete {
            return Ok(());
        }
        let Some(mut scan) = worker.take_buffer() else {
            counts.problems.report(self.who, "pipeline busy", &busy());
            return Ok(());
        };
        for (i, b) in self.group.iter_mut().enumerate() {
            std::mem::swap(&mut scan.bscans[i], b);
        }
        scan.t_bscan_s.copy_from_slice(&self.stamps);
        scan.seq = seq;
        scan.t_start_s = self.stamps[0];
        scan.t_end_s = stamp;
        obs.scan(0, &scan)?;
        self.started = true;
        worker.submit(scan, arrived)?;
        Ok(())
    }

    /// A result of the perception thread: on its way to the loop.
    fn on_done(
        &mut self,
        done: Done,
        t: f64,
        worker: &mut PerceptionWorker,
        obs: &mut dyn LoopObserver,
    ) -> Result<(), NodeError> {
        match done {
            Done::Bscan { seq, b, sample } => {
                if let (Some(sample), Some(driver)) = (sample?, self.driver()) {
                    driver.push_bscan(BscanArrival {
                        at_s: t,
                        seq,
                        b,
                        sample,
                    });
                }
            }
            Done::Abandoned(scan) => worker.recycle(scan),
            Done::Scan(d) => {
                if self.stream {
                    // Recorded once measured (whole B5-scans: when sent).
                    obs.scan(0, &d.scan)?;
                }
                let measurement = d.result?;
                if let Some(driver) = self.driver() {
                    driver.push_scan(ScanArrival {
                        at_s: t,
                        measured: MeasuredScan {
                            measurement,
                            tampered: false,
                        },
                        t_start_s: d.scan.t_start_s,
                        t_end_s: d.scan.t_end_s,
                        received_s: d.arrived_s,
                    });
                }
                worker.recycle(d.scan);
            }
        }
        Ok(())
    }
}

fn busy() -> String {
    format!("{PIPELINE_DEPTH} B5-scans still being measured; B5-scan dropped")
}
