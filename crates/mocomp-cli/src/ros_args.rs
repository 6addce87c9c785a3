//! `mocomp node` and `mocomp twin-node`: their arguments. The nodes
//! themselves are `mocomp-node`'s. Settings, later ones winning: the
//! `--hardware` file's `[oct]`, `[robot]`, `[node]` and `[ros]` sections,
//! the node's private parameters on the parameter server and the command
//! line's `_name:=value`, then the flags. ROS arguments (`__name:=`,
//! `from:=to`, ...) are split off in `main` before the flags are parsed.

use crate::{load_experiment, segmenters, set_controller, user, BscansArg, CtrlArg, SegOpts};
use anyhow::Result;
use clap::Args;
use mocomp_node::{NodeConfig, NodeError, RosLink, TwinNodeSettings};
use mocomp_ros::RosArgs;
use std::path::PathBuf;

/// How to reach ROS and which topics to use (both nodes).
#[derive(Args, Debug, Clone)]
pub struct RosOpts {
    /// ROS master (default: $ROS_MASTER_URI, else http://localhost:11311/).
    #[arg(long)]
    master_uri: Option<String>,
    /// Address other nodes reach us at (default: $ROS_IP, $ROS_HOSTNAME, 127.0.0.1).
    #[arg(long)]
    ros_ip: Option<String>,
    /// B-scan topic (`sensor_msgs/Image`, one B-scan per message; default oct_b_scan).
    #[arg(long)]
    image_topic: Option<String>,
    /// Use the CRTK names and types: `servo_cv` (TwistStamped) for commands,
    /// `measured_cp` (PoseStamped) for the pose (`--crtk=false` undoes a
    /// hardware file's `crtk = true`).
    #[arg(long, num_args = 0..=1, default_missing_value = "true", require_equals = true)]
    crtk: Option<bool>,
    /// Robot pose topic (default: /eye_robot/FrameEE, `geometry_msgs/Transform`
    /// in mm; with --crtk: measured_cp).
    #[arg(long)]
    pose_topic: Option<String>,
    /// Tip velocity topic (default: /eyerobot2/desiredTipVelocities,
    /// `geometry_msgs/Vector3` in mm/s; with --crtk: servo_cv).
    #[arg(long)]
    velocity_topic: Option<String>,
    /// Robot z = z_sign x OCT depth (-1, the default: the robot's +Z points
    /// away from the eye).
    #[arg(long, allow_hyphen_values = true)]
    z_sign: Option<f64>,
    /// Keep trying to reach the master this long (s; default 30).
    #[arg(long)]
    connect_timeout: Option<f64>,
}

impl RosOpts {
    /// These flags over `link`.
    fn apply(&self, link: &mut RosLink) {
        if self.master_uri.is_some() {
            link.master_uri.clone_from(&self.master_uri);
        }
        if self.ros_ip.is_some() {
            link.ros_ip.clone_from(&self.ros_ip);
        }
        if let Some(t) = &self.image_topic {
            link.image_topic.clone_from(t);
        }
        if let Some(c) = self.crtk {
            link.crtk = c;
        }
        if self.pose_topic.is_some() {
            link.pose_topic.clone_from(&self.pose_topic);
        }
        if self.velocity_topic.is_some() {
            link.velocity_topic.clone_from(&self.velocity_topic);
        }
        if let Some(t) = self.connect_timeout {
            link.connect_timeout_s = t;
        }
    }
}

/// `mocomp node` arguments.
#[derive(Args, Debug)]
pub struct NodeArgs {
    /// Experiment whose controller, supervisor, segmenter, pipeline and
    /// task settings the node uses (a preset or a TOML file; hold-distance
    /// tasks only; its twin sections are not used).
    #[arg(long, default_value = "paper-fig4a")]
    config: String,
    /// The hardware: a TOML file with `[oct]`, `[robot]`, `[node]` and
    /// `[ros]` sections (each optional; defaults: the authors' setup).
    #[arg(long)]
    hardware: Option<PathBuf>,
    /// Controller (overrides the config).
    #[arg(long, value_enum)]
    controller: Option<CtrlArg>,
    #[command(flatten)]
    seg: SegOpts,
    #[command(flatten)]
    ros: RosOpts,
    /// Node name (default mocomp, in $ROS_NAMESPACE; roslaunch's
    /// `__name:=` replaces it).
    #[arg(long)]
    name: Option<String>,
    /// Prefix of the node's own state topics (default `~`, the node's
    /// private namespace: /mocomp/... for the default name).
    #[arg(long)]
    state_prefix: Option<String>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Drop a partial B5-scan when consecutive B-scan stamps are further
    /// apart (s; default 0.06).
    #[arg(long)]
    max_bscan_gap: Option<f64>,
    /// A stamp gap at least this long marks the start of a B5-scan frame
    /// (s; default 0.025): B-scans follow each other every B-scan time,
    /// frames after a fly-back. Grouping starts, and restarts after a lost
    /// B-scan, only there.
    #[arg(long)]
    min_frame_gap: Option<f64>,
    /// Data older than this when it could be used is stale and dropped (s;
    /// default 1): each B-scan on arrival when B-scans stream, a whole
    /// B5-scan when complete otherwise.
    #[arg(long)]
    stale_after: Option<f64>,
    /// mono16 B-scans: shift right by this many bits to get 8-bit intensities
    /// (default 8: full-range 16-bit data; 4: 12-bit data in 16-bit words).
    #[arg(long)]
    mono16_shift: Option<u32>,
    /// A robot pose older than this is no pose (the supervisor holds) (s; default 0.3).
    #[arg(long)]
    pose_timeout: Option<f64>,
    /// Record everything to this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Which B-scans the recording stores: one-per-scan (the default: the
    /// middle B-scan of each B5-scan, ~400 MB a minute), all (~2.2 GB a
    /// minute; needed to re-segment with another model) or none; replay
    /// reproduces the commands with each.
    #[arg(long, value_enum, default_value_t = BscansArg::OnePerScan, requires = "record")]
    record_bscans: BscansArg,
    /// Write the node's statistics (latency, counts) as JSON here on exit.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Fault injection: panic this many seconds after the start (tests
    /// that a panic stops the robot).
    #[arg(long, hide = true)]
    panic_after: Option<f64>,
    /// Real-time scheduling: auto (SCHED_FIFO where permitted, the default)
    /// or off.
    #[arg(long, value_enum)]
    realtime: Option<RealtimeArg>,
    /// The command thread's SCHED_FIFO priority (1-98, default 40).
    #[arg(long)]
    rt_priority: Option<i32>,
    /// Pin the node to these CPUs (comma-separated).
    #[arg(long, value_delimiter = ',')]
    cpus: Option<Vec<usize>>,
}

/// `--realtime`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum RealtimeArg {
    Auto,
    Off,
}

impl From<RealtimeArg> for mocomp_node::realtime::Realtime {
    fn from(a: RealtimeArg) -> Self {
        match a {
            RealtimeArg::Auto => mocomp_node::realtime::Realtime::Auto,
            RealtimeArg::Off => mocomp_node::realtime::Realtime::Off,
        }
    }
}

impl NodeArgs {
    /// The hardware file.
    fn hardware_file(&self) -> Result<NodeConfig> {
        Ok(match &self.hardware {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| user(format!("cannot read {}: {e}", p.display())))?;
                NodeConfig::from_toml(&text).map_err(|e| user(format!("{}: {e}", p.display())))?
            }
            None => NodeConfig::default(),
        })
    }

    /// These flags over `hw`, then checked.
    fn apply_flags(&self, mut hw: NodeConfig) -> Result<NodeConfig> {
        self.ros.apply(&mut hw.ros);
        let set = |v: Option<f64>, to: &mut f64| {
            if let Some(v) = v {
                *to = v;
            }
        };
        set(self.ros.z_sign, &mut hw.robot.z_sign);
        set(self.pose_timeout, &mut hw.robot.pose_timeout_s);
        set(self.max_bscan_gap, &mut hw.oct.max_bscan_gap_s);
        set(self.min_frame_gap, &mut hw.oct.min_frame_gap_s);
        set(self.stale_after, &mut hw.node.stale_after_s);
        if let Some(s) = self.mono16_shift {
            hw.oct.mono16_shift = s;
        }
        if let Some(n) = &self.name {
            hw.node.name.clone_from(n);
        }
        if let Some(p) = &self.state_prefix {
            hw.node.state_prefix.clone_from(p);
        }
        if self.duration.is_some() {
            hw.node.duration_s = self.duration;
        }
        hw.node.panic_after_s = self.panic_after;
        if let Some(r) = self.realtime {
            hw.node.realtime = r.into();
        }
        if let Some(p) = self.rt_priority {
            hw.node.rt_priority = p;
        }
        if let Some(c) = &self.cpus {
            hw.node.cpus.clone_from(c);
        }
        hw.validate().map_err(user)?;
        Ok(hw)
    }
}

/// A node error as the CLI reports it (exit code 2 for bad input).
fn node_err(e: NodeError) -> anyhow::Error {
    if e.is_bad_input() {
        user(e)
    } else {
        anyhow::Error::new(e)
    }
}

/// `mocomp node`.
pub fn node(a: &NodeArgs, ros: RosArgs) -> Result<()> {
    mocomp_node::logging::init(ros.log.as_deref().map(std::path::Path::new));
    let mut hw = a.hardware_file()?;
    hw.ros.args = ros;
    // The file and the flags are checked before the master is asked for
    // the parameters; the name and the master come from them (or the ROS
    // arguments), never from the parameters.
    let early = a.apply_flags(hw.clone())?;
    let params = mocomp_node::io::private_params(&early.ros, &early.node.name).map_err(node_err)?;
    let lp = mocomp_node::params::apply(&mut hw, &params).map_err(node_err)?;
    let hw = a.apply_flags(hw)?;
    let mut cfg = load_experiment(lp.config.as_deref().unwrap_or(&a.config))?;
    cfg.segmenter = crate::segmenter_config(&a.seg, cfg.segmenter.clone())?;
    let from_param = match lp.controller.as_deref().filter(|c| !c.is_empty()) {
        Some(c) => Some(
            <CtrlArg as clap::ValueEnum>::from_str(c, true).map_err(|_| {
                user(format!(
                    "parameter ~controller: unknown controller `{c}` (paper, predictive)"
                ))
            })?,
        ),
        None => None,
    };
    if let Some(c) = a.controller.or(from_param) {
        set_controller(&mut cfg, c);
    }
    cfg.validate().map_err(user)?;
    mocomp_node::node::check_loop_config(&cfg).map_err(node_err)?;
    let segmenter = segmenters().make(&cfg.segmenter, cfg.seed).map_err(user)?;
    mocomp_node::run_node(
        &hw,
        &cfg,
        segmenter,
        a.record.as_deref(),
        a.record_bscans.into(),
        a.stats.as_deref(),
    )
    .map_err(node_err)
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
    /// Which published B-scans the recording stores: all, one-per-scan (the
    /// middle B-scan of each B5-scan) or none.
    #[arg(long, value_enum, default_value_t = BscansArg::All, requires = "record")]
    record_bscans: BscansArg,
    /// Write the twin's ground-truth figures as JSON here on exit.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Where the node announces its engagement instant (ROS time, s): the
    /// reference of the ground-truth errors, as in an in-process run. Not
    /// heard (another node): the arrival of the first non-zero command.
    #[arg(long, default_value = "/mocomp/engaged_stamp_s")]
    engaged_topic: String,
    /// The pump trigger (`std_msgs/Bool`) the twin's syringe pump obeys;
    /// while it pumps the twin judges the injection as the in-process
    /// runner does (bleb, vitreous, RPE violation) and reports it.
    #[arg(long, default_value = "/mocomp/pump")]
    pump_topic: String,
    /// Real-time scheduling for the simulated OCT, robot and pump (priority
    /// 45, above the node's: real hardware does not wait for the node's
    /// machine): auto or off.
    #[arg(long, value_enum, default_value_t = RealtimeArg::Auto)]
    realtime: RealtimeArg,
}

/// `mocomp twin-node`.
pub fn twin_node(a: &TwinNodeArgs, args: RosArgs) -> Result<()> {
    mocomp_node::logging::init(args.log.as_deref().map(std::path::Path::new));
    let mut ros = RosLink {
        args,
        ..RosLink::default()
    };
    a.ros.apply(&mut ros);
    let settings = TwinNodeSettings {
        ros,
        z_sign: a.ros.z_sign.unwrap_or(-1.0),
        name: a.name.clone(),
        duration_s: a.duration.unwrap_or(f64::INFINITY),
        pose_rate_hz: a.pose_rate,
        pose_stop_after_s: a.pose_stop_after,
        command_timeout_s: a.command_timeout,
        record: a.record.clone(),
        record_bscans: a.record_bscans.into(),
        stats: a.stats.clone(),
        engaged_topic: a.engaged_topic.clone(),
        pump_topic: a.pump_topic.clone(),
        realtime: a.realtime.into(),
    };
    settings.validate().map_err(user)?;
    let mut cfg = load_experiment(&a.experiment)?;
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    cfg.validate().map_err(user)?;
    mocomp_node::run_twin_node(&cfg, &settings).map_err(node_err)
}
