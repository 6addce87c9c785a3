//! The node's hardware settings: the OCT (`[oct]`), the robot (`[robot]`)
//! and the node itself (`[node]`), plus how to reach ROS. The loop's own
//! sections (task, controller, supervisor, segmenter, pipeline) come from
//! an experiment config; nothing here is the twin's.

use crate::NodeError;
use mocomp_core::ScanGeometry;
use mocomp_loop::FramerParams;
use serde::{Deserialize, Serialize};

/// The OCT as the node sees it on its image topic.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OctConfig {
    /// B-scan size and spacing (defaults: the authors' setup,
    /// `../shared/reference/scan-geometry.md`).
    pub geometry: ScanGeometry,
    /// Nominal B5-scan period (s; the paper: updates every ~0.11 s).
    /// Engagement's timing is derived from it.
    pub scan_period_s: f64,
    /// mono16 B-scans: shift right by this many bits to get 8-bit
    /// intensities (8: full-range 16-bit data; 4: 12-bit data).
    pub mono16_shift: u32,
    /// Drop a partial B5-scan when consecutive B-scan stamps are further
    /// apart than this (s).
    pub max_bscan_gap_s: f64,
    /// A stamp gap at least this long marks the start of a B5-scan frame
    /// (s): B-scans follow each other every B-scan time (0.02 s), frames
    /// after a fly-back.
    pub min_frame_gap_s: f64,
}

impl Default for OctConfig {
    fn default() -> Self {
        OctConfig {
            geometry: ScanGeometry::default(),
            scan_period_s: 0.11,
            mono16_shift: 8,
            max_bscan_gap_s: 0.06,
            min_frame_gap_s: 0.025,
        }
    }
}

/// The robot's frame and its pose stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Robot z = z_sign x OCT depth (-1: the robot's +Z points away from
    /// the eye; not verified on SHER 2.0).
    pub z_sign: f64,
    /// A pose older than this is no pose: the supervisor holds (s).
    pub pose_timeout_s: f64,
    /// The needle's direction in the end effector's frame: the pose's
    /// orientation turns it into the tool axis an insertion follows
    /// (assumed +Z; not verified on SHER 2.0).
    pub needle_axis: [f64; 3],
    /// A `retract` request withdraws the needle this far along Z (um).
    pub retract_um: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            z_sign: -1.0,
            pose_timeout_s: 0.3,
            needle_axis: [0.0, 0.0, 1.0],
            retract_um: 500.0,
        }
    }
}

/// What the node does when it starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartTask {
    /// The experiment config's task, at once.
    #[default]
    Config,
    /// Nothing until a request on the task topic.
    Idle,
}

/// How the pump is triggered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PumpType {
    /// `std_msgs/Bool`: true while pumping.
    #[default]
    Bool,
    /// `std_msgs/Float64`: the rate (ml/min) while pumping, 0 otherwise.
    Rate,
}

/// The node itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeSection {
    /// Node name (relative to the namespace; roslaunch's `__name:=`
    /// replaces it).
    pub name: String,
    /// Prefix of the node's own state topics (`~`: the node's private
    /// namespace, `/mocomp/...` for the default name).
    pub state_prefix: String,
    /// A B-scan (streamed) or B5-scan (whole) older than this when it
    /// could be used is stale and dropped (s).
    pub stale_after_s: f64,
    /// Stop after this long (s); `None`: until SIGINT/SIGTERM.
    pub duration_s: Option<f64>,
    /// At start: the config's task, or nothing until a request.
    pub start_task: StartTask,
    /// Operator requests (`std_msgs/String`: hold, insert D, inject S,
    /// inject D S, retract, stop).
    pub task_topic: String,
    /// The task's state (`std_msgs/String`, latched).
    pub task_state_topic: String,
    /// The pump trigger (empty: none published).
    pub pump_topic: String,
    pub pump_type: PumpType,
    /// Real-time scheduling: `auto` (SCHED_FIFO where permitted, else a
    /// warning) or `off`.
    pub realtime: crate::realtime::Realtime,
    /// The command thread's SCHED_FIFO priority (1-98; perception runs 10
    /// below).
    pub rt_priority: i32,
    /// Pin the node to these CPUs (empty: all).
    pub cpus: Vec<usize>,
    /// Fault injection (tests of the panic path): panic this long after
    /// the start (s). Not part of the file.
    #[serde(skip)]
    pub panic_after_s: Option<f64>,
}

impl Default for NodeSection {
    fn default() -> Self {
        NodeSection {
            name: "mocomp".into(),
            state_prefix: "~".into(),
            stale_after_s: 1.0,
            duration_s: None,
            start_task: StartTask::Config,
            task_topic: "~task".into(),
            task_state_topic: "~task_state".into(),
            pump_topic: "~pump".into(),
            pump_type: PumpType::Bool,
            realtime: crate::realtime::Realtime::Auto,
            rt_priority: 40,
            cpus: Vec::new(),
            panic_after_s: None,
        }
    }
}

/// How to reach ROS and which topics to use (both nodes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RosLink {
    /// ROS master (`None`: $ROS_MASTER_URI, else http://localhost:11311/).
    pub master_uri: Option<String>,
    /// Address other nodes reach us at (`None`: $ROS_IP, $ROS_HOSTNAME,
    /// 127.0.0.1).
    pub ros_ip: Option<String>,
    /// B-scan topic (`sensor_msgs/Image`, one B-scan per message).
    pub image_topic: String,
    /// The CRTK names and types: `servo_cv` (TwistStamped) for commands,
    /// `measured_cp` (PoseStamped) for the pose.
    pub crtk: bool,
    /// Robot pose topic (`None`: /eye_robot/FrameEE, or measured_cp).
    pub pose_topic: Option<String>,
    /// Tip velocity topic (`None`: /eyerobot2/desiredTipVelocities, or
    /// servo_cv).
    pub velocity_topic: Option<String>,
    /// Keep trying to reach the master this long (s).
    pub connect_timeout_s: f64,
    /// The command line's ROS arguments (`__name:=`, remappings,
    /// `_param:=`): not part of the file.
    #[serde(skip)]
    pub args: mocomp_ros::RosArgs,
}

impl Default for RosLink {
    fn default() -> Self {
        RosLink {
            master_uri: None,
            ros_ip: None,
            image_topic: "oct_b_scan".into(),
            crtk: false,
            pose_topic: None,
            velocity_topic: None,
            connect_timeout_s: 30.0,
            args: mocomp_ros::RosArgs::default(),
        }
    }
}

impl RosLink {
    /// The master: the file or flag, `__master:=`, `$ROS_MASTER_URI`,
    /// else http://localhost:11311/.
    pub fn master(&self) -> String {
        self.master_uri
            .clone()
            .or_else(|| self.args.master.clone())
            .or_else(|| std::env::var("ROS_MASTER_URI").ok())
            .unwrap_or_else(|| "http://localhost:11311/".into())
    }
    /// The address others reach us at: the file or flag, `__ip:=` /
    /// `__hostname:=`, `$ROS_IP`, `$ROS_HOSTNAME`, else the host name.
    pub fn host(&self) -> String {
        mocomp_ros::default_host(self.ros_ip.as_deref().or(self.args.host.as_deref()))
    }
    /// The node's names: `name` under `__name:=`, `__ns:=` or
    /// `$ROS_NAMESPACE`, with the command line's remappings.
    pub fn names(&self, name: &str) -> Result<mocomp_ros::Names, NodeError> {
        let env_ns = std::env::var("ROS_NAMESPACE").ok();
        mocomp_ros::Names::new(name, &self.args, env_ns.as_deref())
            .map_err(|e| NodeError::Config(e.to_string()))
    }
    pub fn pose_topic(&self) -> String {
        self.pose_topic.clone().unwrap_or_else(|| {
            if self.crtk {
                "measured_cp".into()
            } else {
                "/eye_robot/FrameEE".into()
            }
        })
    }
    pub fn velocity_topic(&self) -> String {
        self.velocity_topic.clone().unwrap_or_else(|| {
            if self.crtk {
                "servo_cv".into()
            } else {
                "/eyerobot2/desiredTipVelocities".into()
            }
        })
    }
    pub fn validate(&self) -> Result<(), NodeError> {
        if !(self.connect_timeout_s.is_finite() && self.connect_timeout_s >= 0.0) {
            return Err(NodeError::Config(
                "ros.connect_timeout_s (--connect-timeout) must be a non-negative number of seconds"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// Everything `mocomp node` runs with besides the loop's sections.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeConfig {
    pub oct: OctConfig,
    pub robot: RobotConfig,
    pub node: NodeSection,
    pub ros: RosLink,
}

impl NodeConfig {
    /// Parses the hardware sections from TOML (unknown keys are errors;
    /// the values are checked by [`Self::validate`], once whatever
    /// overrides them is applied).
    pub fn from_toml(text: &str) -> Result<Self, NodeError> {
        toml::from_str(text).map_err(|e| NodeError::Config(format!("malformed node config: {e}")))
    }

    /// Checks every value; the message names it.
    pub fn validate(&self) -> Result<(), NodeError> {
        self.ros.validate()?;
        let bad = |m: String| Err(NodeError::Config(m));
        if self.robot.z_sign != 1.0 && self.robot.z_sign != -1.0 {
            return bad(format!(
                "robot.z_sign (--z-sign) must be 1 or -1, got {}",
                self.robot.z_sign
            ));
        }
        if self.oct.mono16_shift > 15 {
            return bad("oct.mono16_shift (--mono16-shift) must be 0..=15".into());
        }
        for (name, v) in [
            (
                "oct.max_bscan_gap_s (--max-bscan-gap)",
                self.oct.max_bscan_gap_s,
            ),
            (
                "oct.min_frame_gap_s (--min-frame-gap)",
                self.oct.min_frame_gap_s,
            ),
            (
                "node.stale_after_s (--stale-after)",
                self.node.stale_after_s,
            ),
            (
                "robot.pose_timeout_s (--pose-timeout)",
                self.robot.pose_timeout_s,
            ),
            ("oct.scan_period_s", self.oct.scan_period_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} must be a positive number of seconds"));
            }
        }
        let a = self.robot.needle_axis;
        if !(a.iter().all(|v| v.is_finite()) && a.iter().map(|v| v * v).sum::<f64>() > 1e-12) {
            return bad("robot.needle_axis must be a non-zero vector".into());
        }
        if !(1..=98).contains(&self.node.rt_priority) {
            return bad(format!(
                "node.rt_priority must be 1..=98, got {}",
                self.node.rt_priority
            ));
        }
        if !(self.robot.retract_um.is_finite() && self.robot.retract_um > 0.0) {
            return bad("robot.retract_um must be a positive distance".into());
        }
        if let Some(d) = self.node.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return bad(
                    "node.duration_s (--duration) must be a positive number of seconds".into(),
                );
            }
        }
        self.oct
            .geometry
            .validate()
            .map_err(|e| NodeError::Config(format!("oct.geometry: {e}")))
    }

    /// How the node groups its B-scan stream.
    pub fn framer(&self, stream: bool) -> FramerParams {
        FramerParams {
            n_bscans: self.oct.geometry.n_bscans,
            max_bscan_gap_s: self.oct.max_bscan_gap_s,
            min_frame_gap_s: self.oct.min_frame_gap_s,
            stale_after_s: self.node.stale_after_s,
            stream,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every section is optional; what is given replaces the default;
    /// unknown keys and bad values are errors that name them.
    #[test]
    fn the_hardware_file_is_validated() {
        let c = NodeConfig::from_toml("").unwrap();
        c.validate().unwrap();
        assert_eq!(c, NodeConfig::default());
        let c = NodeConfig::from_toml(
            "[oct]\nscan_period_s = 0.2\n[robot]\nz_sign = 1.0\n[ros]\ncrtk = true\n",
        )
        .unwrap();
        assert_eq!(
            (c.oct.scan_period_s, c.robot.z_sign, c.ros.crtk),
            (0.2, 1.0, true)
        );
        assert_eq!(c.ros.velocity_topic(), "servo_cv");
        assert_eq!(c.oct.mono16_shift, 8);
        for (bad, names) in [
            ("[oct]\nwobble = 1\n", "wobble"),
            ("[twin.robot]\nlatency_s = 0.1\n", "twin"),
            ("[robot]\nz_sign = 0.5\n", "z-sign"),
            ("[node]\nstale_after_s = -1.0\n", "stale-after"),
            ("[oct]\nscan_period_s = nan\n", "scan_period_s"),
        ] {
            let e = NodeConfig::from_toml(bad)
                .and_then(|c| c.validate())
                .unwrap_err()
                .to_string();
            assert!(e.contains(names), "{bad}: {e}");
        }
    }

    /// The framer follows the hardware and the pipeline's choice.
    #[test]
    fn the_framer_follows_the_oct() {
        let c = NodeConfig::default();
        let f = c.framer(true);
        assert_eq!((f.n_bscans, f.stream), (c.oct.geometry.n_bscans, true));
        assert_eq!(f.stale_after_s, c.node.stale_after_s);
        f.validate().unwrap();
    }
}
