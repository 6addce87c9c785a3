//! `mocomp node`: the loop on the authors' topics. B-scans arrive one per
//! message and are grouped into B5-scans ([`Framer`]), measured on the
//! perception thread, and handed to the loop's [`Driver`] as they come
//! back; the robot pose and the velocity commands go over ROS.

use crate::config::NodeConfig;
use crate::io::{self, PoseIn, Problems, VelocityOut};
use crate::worker::{BscanJob, Done, PerceptionWorker, PIPELINE_DEPTH};
use crate::NodeError;
use mocomp_control::ReasonSet;
use mocomp_core::{BScan, TipPosition, TipVelocity};
use mocomp_experiment::runner::trial_controller;
use mocomp_experiment::{ExperimentConfig, TaskConfig};
use mocomp_loop::{
    BscanArrival, CommandLoop, Driver, LoopError, LoopObserver, MeasuredScan, NoObserver,
    Perception, Plant, ScanArrival, Slot, TrialStart,
};
use mocomp_perception::Segmenter;
use mocomp_record::{Recorder, RunInfo};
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
    scans_used: u64,
    latencies_ms: Vec<f64>,
    problems: Problems,
    /// Bad input at the protocol level (HTTP, XML-RPC, TCPROS), by kind.
    network: BTreeMap<String, u64>,
}

/// Checks `cfg` for the node: a hold-distance task and a segmenter that
/// reads real scans.
pub fn check_loop_config(cfg: &ExperimentConfig) -> Result<(), NodeError> {
    if !matches!(cfg.task, TaskConfig::HoldDistance { .. }) {
        return Err(NodeError::Config(
            "the node runs hold-distance tasks (compensation); insertion and injection over ROS are not supported yet".into(),
        ));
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

/// Runs the node until SIGINT/SIGTERM or `hw.node.duration_s`: the loop of
/// `cfg` (its task, controller, supervisor, pipeline; never its twin) on
/// the hardware of `hw`. Records to `record`, writes statistics to `stats`.
pub fn run_node(
    hw: &NodeConfig,
    cfg: &ExperimentConfig,
    segmenter: Box<dyn Segmenter>,
    record: Option<&Path>,
    stats: Option<&Path>,
) -> Result<(), NodeError> {
    hw.validate()?;
    check_loop_config(cfg)?;
    io::install_signal_handlers();
    let g = hw.oct.geometry;
    let cfg = &as_run(cfg, hw);
    let loop_cfg = cfg.loop_config();
    let perception = Perception::new(segmenter, &g, cfg.seed);
    let controller = trial_controller(cfg, cfg.seed)?;
    let lp = CommandLoop::new(&loop_cfg, controller, None)?;
    // As the twin runner: B-scans stream only where the segmenter can take
    // them one at a time and the controller uses them.
    let stream =
        loop_cfg.pipeline.stream_bscans && perception.streams() && lp.controller().uses_bscans();
    let mut driver = Driver::new(0, lp).with_predictions();
    let mut worker = PerceptionWorker::new(perception, &g)?;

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
    let _rosout = crate::logging::Rosout::start(
        &rn,
        vec![
            images.topic().to_string(),
            rn.resolve(&hw.ros.velocity_topic()),
        ],
    )?;
    let mut recorder = match record {
        Some(path) => Some(Recorder::create(
            path,
            &RunInfo {
                source: "node".into(),
                config_toml: cfg.to_toml(),
            },
        )?),
        None => None,
    };
    let mut no = NoObserver;
    let obs: &mut dyn LoopObserver = match recorder.as_mut() {
        Some(r) => r,
        None => &mut no,
    };
    obs.trial_start(&TrialStart {
        trial: 0,
        seed: cfg.seed,
        tool_axis: [0.0, 1.0],
    })?;
    log::info!(
        "{who} at {}: B-scans on {}, pose on {}, velocities on {} ({} controller, {} segmenter, z_sign {})",
        rn.uri(),
        images.topic(),
        rn.resolve(&hw.ros.pose_topic()),
        rn.resolve(&hw.ros.velocity_topic()),
        cfg.controller.kind_name(),
        cfg.segmenter.name(),
        hw.robot.z_sign
    );
    if stream {
        log::info!("{who}: B-scans stream: each is measured as it arrives");
    } else if loop_cfg.pipeline.stream_bscans {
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
    };
    let mut counts = Counts::default();
    let mut run = NodeLoop {
        hw,
        node: &rn,
        who: &who,
        t0: io::wall_s(),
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
    };
    let result = run.run(
        &mut driver,
        &mut worker,
        &mut plant,
        &mut state,
        obs,
        &mut counts,
    );
    // Whatever happened: the safe state.
    plant.vel.stop(io::wall_s());
    let commands = plant.commands;
    let finished = recorder.map(|r| r.finish());
    let supervisor = driver.command_loop().supervisor().map(|s| {
        s.counts()
            .map(|(r, n)| (r.name().to_string(), n))
            .collect::<BTreeMap<_, _>>()
    });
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
    log::info!(
        "{who}: {} B5-scans, {commands} commands; latency last B-scan -> command p50 {p50:.2} ms, p99 {p99:.2} ms; problems {:?}; network {:?}",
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
        "problems": counts.problems.counts,
        "network": counts.network,
        "supervisor": supervisor,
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
}

impl NodeLoop<'_> {
    fn now(&self) -> f64 {
        io::wall_s() - self.t0
    }

    fn run(
        &mut self,
        driver: &mut Driver,
        worker: &mut PerceptionWorker,
        plant: &mut RosPlant,
        state: &mut StatePubs,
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
            self.read_poses(plant, counts);
            let t = self.now();
            if !self.started && t >= self.next_idle_zero_s {
                self.next_idle_zero_s = t + 0.1;
                plant
                    .vel
                    .send(TipVelocity::ZERO, plant.z_sign, io::wall_s());
            }
            if self.started && driver.engage_if_due(t, plant, obs)? {
                state.engaged.publish(&Float64 { data: self.t0 + t });
            }
            if let Some(msg) = self.images.recv_timeout(Duration::from_millis(1)) {
                self.on_image(msg, worker, obs, counts)?;
            }
            // Measured B5-scans (and streamed B-scans) reach the loop in order.
            let t = self.now();
            while let Some(done) = worker.try_done()? {
                self.on_done(done, t, driver, worker, obs)?;
            }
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
            let t = self.now();
            if self.started {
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
        }
    }

    fn read_poses(&mut self, plant: &mut RosPlant, counts: &mut Counts) {
        while let Some(p) = self.poses.try_recv() {
            match p {
                Ok(v) if v.x.is_finite() && v.z.is_finite() => {
                    plant.robot = Some(TipPosition {
                        t_s: self.now(),
                        x_um: v.x * 1000.0,
                        z_um: self.hw.robot.z_sign * v.z * 1000.0,
                    })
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
        driver: &mut Driver,
        worker: &mut PerceptionWorker,
        obs: &mut dyn LoopObserver,
    ) -> Result<(), NodeError> {
        match done {
            Done::Bscan { seq, b, sample } => {
                if let Some(sample) = sample? {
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
                worker.recycle(d.scan);
            }
        }
        Ok(())
    }
}

fn busy() -> String {
    format!("{PIPELINE_DEPTH} B5-scans still being measured; B5-scan dropped")
}
