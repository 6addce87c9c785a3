//! The closed loop, written once: perception (segmenter -> surfaces ->
//! measurement, whole B5-scans or B-scan by B-scan), B5 grouping of
//! stamped B-scan streams, engagement, the command loop (task phases,
//! controller, insertion, supervisor), the [`Driver`] that makes the loop's
//! calls in one order, and the events a recording logs. Adapters (the twin
//! runner, the ROS node, replay) feed it timed inputs; it knows nothing of
//! where they come from, and never reads a clock.

pub mod command_loop;
pub mod config;
pub mod driver;
pub mod engage;
pub mod events;
pub mod framer;
pub mod perception;

pub use command_loop::{CommandLoop, ScanStep, StepEnd};
pub use config::{
    ControllerConfig, Engage, LoopConfig, PipelineConfig, SegmenterConfig, SupervisorConfig,
    TaskConfig, UnetMode,
};
pub use driver::{BscanArrival, DeliveredScan, Driver, Plant, ScanArrival, StepReport};
pub use engage::EngageRule;
pub use events::{Fired, LoopEvent, LoopObserver, NoObserver, Phase, Sample, TrialStart};
pub use framer::{Admit, FrameProblem, Framer, FramerParams, Slot};
pub use perception::{MeasuredScan, Perception, RetinaSample};

use thiserror::Error;

/// Errors of the loop.
#[derive(Debug, Error)]
pub enum LoopError {
    /// A bad setting (the message names the field).
    #[error("{0}")]
    Config(String),
    /// The segmenter failed on a scan.
    #[error("segmentation failed")]
    Segmenter(#[from] mocomp_perception::PerceptionError),
    /// A streamed B-scan came out of order.
    #[error("B-scan {b} of scan {seq} out of order (expected B-scan {expected} of {n_bscans})")]
    BscanOutOfOrder {
        seq: u64,
        b: usize,
        expected: usize,
        n_bscans: usize,
    },
    /// A streamed B-scan without its acquisition time.
    #[error("scan {seq} has no time for B-scan {b}")]
    BscanWithoutTime { seq: u64, b: usize },
    /// A streamed B5-scan finished before all its B-scans were measured.
    #[error("scan {seq} finished before all its B-scans were measured")]
    ScanUnfinished { seq: u64 },
    /// A streamed B5-scan finished without having begun.
    #[error("scan {seq} was not begun")]
    ScanNotBegun { seq: u64 },
    /// An injection task's insert phase without an insertion controller.
    #[error("insert phase without insertion controller")]
    InsertWithoutInsertion,
    /// The robot did not take a command.
    #[error("the robot refused a command")]
    Robot(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// An observer (a recorder) failed: the run stops rather than leave a
    /// recording truncated silently.
    #[error("observer failed")]
    Observer(#[source] Box<dyn std::error::Error + Send + Sync>),
}
