//! Experiments on the digital twin: validated configuration, built-in
//! presets, the closed-loop runner, metrics, and their text outputs (CSV and
//! JSON as strings; the CLI writes the files).

pub mod config;
pub mod metrics;
pub mod output;
pub mod pipeline;
pub mod presets;
pub mod replay;
pub mod runner;
pub mod scenes;

pub use config::{
    ControllerConfig, Engage, ExperimentConfig, FaultConfig, PipelineConfig, SegmenterConfig,
    SupervisorConfig, TaskConfig, UnetMode,
};
pub use metrics::Metrics;
pub use pipeline::{CommandLoop, LoopEvent, LoopObserver, Perception, TrialStart};
pub use replay::{ReplayReport, Replayer};
pub use runner::{
    run, run_observed, run_with, BuiltinSegmenters, Phase, RunResult, Sample, ScanEvent,
    SegmenterFactory, TrialOutcome,
};

use thiserror::Error;

/// Errors of the experiment crate.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ExperimentError {
    /// A bad configuration (the message names the field).
    #[error("{0}")]
    Config(String),
    /// An unknown preset name.
    #[error("unknown preset `{0}` (run `mocomp presets` for the list)")]
    UnknownPreset(String),
    /// Something failed while running.
    #[error("run failed: {0}")]
    Runtime(String),
}
