//! The closed loop over ROS 1: `mocomp node` drops in for the authors'
//! Python nodes on their topics (B-scans in, robot pose in, tip velocities
//! out), `mocomp twin-node` runs the twin as an OCT and a robot over a
//! real master. Both are thin adapters: the loop is `mocomp-loop`'s
//! [`mocomp_loop::Driver`], the ROS client `mocomp-ros`; here is only the
//! wiring (topics, frames, the perception thread, wall-clock time).
//!
//! Frames: the robot's Cartesian frame (mm) has x along the OCT fast axis
//! and z = `z_sign` x OCT depth. The default `z_sign = -1` assumes the
//! robot's +Z points up, away from the eye (SHER's base frame as we read
//! it; not verified on the robot: check it before closing the loop).
//!
//! Time: everything runs on ROS (wall-clock) time, shifted so that the
//! node starts at t = 0; B-scan stamps are acquisition times.

pub mod config;
pub mod io;
pub mod logging;
pub mod node;
pub mod params;
pub mod realtime;
pub mod task;
pub mod twin_node;
pub mod worker;

pub use config::{NodeConfig, NodeSection, OctConfig, PumpType, RobotConfig, RosLink, StartTask};
pub use node::run_node;
pub use twin_node::{run_twin_node, TwinNodeSettings};

use thiserror::Error;

/// Errors of the ROS adapters.
#[derive(Debug, Error)]
pub enum NodeError {
    /// A bad setting (the message names it): the user's to fix.
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Ros(#[from] mocomp_ros::RosError),
    #[error(transparent)]
    Loop(#[from] mocomp_loop::LoopError),
    #[error(transparent)]
    Experiment(#[from] mocomp_experiment::ExperimentError),
    #[error(transparent)]
    Record(#[from] mocomp_record::RecordError),
    #[error(transparent)]
    Twin(#[from] mocomp_twin::TwinError),
    /// The perception thread stopped or could not start.
    #[error("the perception thread: {0}")]
    Worker(String),
    #[error("cannot write {path}")]
    Write {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl NodeError {
    /// Whether the error is the user's input (exit code 2 in the CLI).
    pub fn is_bad_input(&self) -> bool {
        match self {
            NodeError::Config(_) => true,
            NodeError::Experiment(e) => e.is_bad_input(),
            NodeError::Loop(mocomp_loop::LoopError::Config(_)) => true,
            // Reaching the master, advertising, subscribing: the setup's.
            NodeError::Ros(_) => true,
            _ => false,
        }
    }
}
