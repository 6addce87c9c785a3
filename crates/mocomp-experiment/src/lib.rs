//! Experiments on the digital twin: validated configuration, built-in
//! presets, the twin runner (an adapter of the closed loop in
//! `mocomp-loop`: twin + fault injection on simulated time), replay of
//! recordings (another adapter), metrics, and their text outputs (CSV and
//! JSON as strings; the CLI writes the files).

pub mod config;
pub mod faults;
pub mod floor;
pub mod metrics;
pub mod output;
pub mod paper_fit;
pub mod presets;
pub mod replay;
pub mod results;
pub mod runner;
pub mod scenes;
pub mod setup;
pub mod sweep;
pub mod trial;

pub use config::{
    ControllerConfig, Engage, ExperimentConfig, FaultConfig, PipelineConfig, SegmenterConfig,
    SupervisorConfig, TaskConfig, UnetMode,
};
pub use metrics::Metrics;
pub use mocomp_loop::{
    CommandLoop, Driver, LoopError, LoopEvent, LoopObserver, NoObserver, Perception, Phase, Sample,
    TrialStart,
};
pub use replay::{ReplayReport, Replayer};
pub use runner::{
    run, run_observed, run_with, BuiltinSegmenters, Intervention, RunResult, ScanEvent,
    SegmenterFactory, TrialOutcome,
};

use thiserror::Error;

/// Errors of the experiment crate.
#[derive(Debug, Error)]
pub enum ExperimentError {
    /// A bad configuration (the message names the field).
    #[error("{0}")]
    Config(String),
    /// An unknown preset name.
    #[error("unknown preset `{0}` (run `mocomp presets` for the list)")]
    UnknownPreset(String),
    /// The loop failed (or, for a config error, refused its settings).
    #[error(transparent)]
    Loop(#[from] LoopError),
    /// The twin failed while running.
    #[error("the twin failed")]
    Twin(#[from] mocomp_twin::TwinError),
    /// A segmenter failed outside the loop (segmenter evaluation).
    #[error("segmentation failed")]
    Segmenter(#[from] mocomp_perception::PerceptionError),
    /// A recording does not hold together (replay).
    #[error("recording: {0}")]
    Recording(String),
    /// A segmenter could not be made (a model file, its cache).
    #[error("cannot make the segmenter")]
    SegmenterSetup(#[source] Box<dyn std::error::Error + Send + Sync>),
}

impl ExperimentError {
    /// Whether the error is the user's input (a config, a preset name):
    /// the CLI's exit code 2.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            ExperimentError::Config(_)
                | ExperimentError::UnknownPreset(_)
                | ExperimentError::Loop(LoopError::Config(_))
        )
    }
}
