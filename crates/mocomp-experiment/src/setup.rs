//! What a trial is built from: the segmenter, the controller, the
//! insertion controller, the retina's motion and the tip's start, each as
//! the config names it. Replay and the ROS node build theirs with the same
//! functions, so a trial replays with the controller it ran.

use crate::config::{ControllerConfig, ExperimentConfig, SegmenterConfig, TaskConfig};
use crate::ExperimentError;
use mocomp_control::{
    Controller, InsertionController, InsertionParams, PaperController, PaperParams,
    PredictiveController,
};
use mocomp_core::Rng;
use mocomp_loop::EngageRule;
use mocomp_perception::{ClassicalSegmenter, OracleSegmenter, Segmenter};
use mocomp_twin::{Motion, Twin};

/// Builds the segmenter a config names. The runner's own builds the
/// classical and oracle segmenters; the CLI adds the UNet (whose crate this
/// one does not depend on, so that experiments build without burn).
pub trait SegmenterFactory {
    fn make(&self, cfg: &SegmenterConfig, seed: u64)
        -> Result<Box<dyn Segmenter>, ExperimentError>;
}

/// The classical and oracle segmenters.
pub struct BuiltinSegmenters;

impl SegmenterFactory for BuiltinSegmenters {
    fn make(
        &self,
        cfg: &SegmenterConfig,
        seed: u64,
    ) -> Result<Box<dyn Segmenter>, ExperimentError> {
        match cfg {
            SegmenterConfig::Classical => Ok(Box::new(ClassicalSegmenter::default())),
            SegmenterConfig::Oracle { error_rate } => {
                Ok(Box::new(OracleSegmenter::new(*error_rate, seed)))
            }
            SegmenterConfig::Unet { .. } => Err(ExperimentError::Config(
                "segmenter.kind = \"unet\" needs the `mocomp` binary built with its `unet` feature"
                    .into(),
            )),
        }
    }
}

/// The controller a config names (the paper's speed comes from `motion`).
pub fn make_controller(
    cfg: &ControllerConfig,
    motion: &Motion,
    duration_s: f64,
) -> Result<Box<dyn Controller>, ExperimentError> {
    match cfg {
        ControllerConfig::Paper {
            speed_factor,
            speed_mm_per_s,
            threshold_um,
        } => {
            let base = match speed_mm_per_s {
                Some(v) => v * 1000.0,
                None => motion.mean_abs_velocity_um_per_s(duration_s),
            };
            let c = PaperController::new(PaperParams {
                speed_um_per_s: speed_factor * base,
                threshold_um: *threshold_um,
            })
            .map_err(|e| ExperimentError::Config(e.to_string()))?;
            Ok(Box::new(c))
        }
        ControllerConfig::Predictive(p) => Ok(Box::new(
            PredictiveController::new(**p).map_err(|e| ExperimentError::Config(e.to_string()))?,
        )),
    }
}

/// Number of trials and the longest a trial can last (s).
pub fn trials_and_length(cfg: &ExperimentConfig) -> (usize, f64) {
    match &cfg.task {
        TaskConfig::HoldDistance { .. } => (1, cfg.duration_s),
        TaskConfig::Injection {
            trials,
            volume_ml,
            rate_ml_per_min,
            insertion_timeout_s,
            ..
        } => (
            *trials,
            insertion_timeout_s + 60.0 * volume_ml / rate_ml_per_min + 1.0,
        ),
    }
}

/// Longest time before compensation engages in `cfg`'s trials (s).
pub fn max_warmup_s(cfg: &ExperimentConfig) -> f64 {
    EngageRule::new(&cfg.task, cfg.twin.timing.frame_period_s).max_warmup_s()
}

/// The retina's motion for one trial. It covers the whole trial, warm-up
/// included (a table shorter than a run that engaged late would freeze the
/// retina in its last seconds).
pub fn trial_motion(
    cfg: &ExperimentConfig,
    seed: u64,
    max_len_s: f64,
) -> Result<Motion, ExperimentError> {
    Motion::new(&cfg.motion, seed, max_len_s + max_warmup_s(cfg) + 1.0)
        .map_err(|e| ExperimentError::Config(e.to_string()))
}

/// The controller of one trial, as the runner builds it.
pub fn trial_controller(
    cfg: &ExperimentConfig,
    seed: u64,
) -> Result<Box<dyn Controller>, ExperimentError> {
    let (_, max_len_s) = trials_and_length(cfg);
    let motion = trial_motion(cfg, seed, max_len_s)?;
    make_controller(&cfg.controller, &motion, cfg.duration_s.max(max_len_s))
}

/// Puts the needle tip at the trial's start height above the ILM (drawn
/// from the task's range on the trial's own stream).
pub fn place_tip(cfg: &ExperimentConfig, twin: &mut Twin, seed: u64) {
    let mut rng = Rng::derive(seed, "task");
    let (lo, hi) = match &cfg.task {
        TaskConfig::HoldDistance {
            start_height_um, ..
        }
        | TaskConfig::Injection {
            start_height_um, ..
        } => (start_height_um[0], start_height_um[1]),
    };
    twin.place_tip_above_ilm(rng.range(lo, hi));
}

/// The insertion controller of an injection task (`None` for a hold task).
pub fn make_insertion(
    cfg: &ExperimentConfig,
    tool_axis: (f64, f64),
) -> Result<Option<InsertionController>, ExperimentError> {
    match &cfg.task {
        TaskConfig::HoldDistance { .. } => Ok(None),
        TaskConfig::Injection {
            target_depth,
            vmax_mm_per_s,
            tolerance,
            retract_mm_per_s,
            ..
        } => Ok(Some(
            InsertionController::new(InsertionParams {
                target_depth: *target_depth,
                vmax_mm_per_s: *vmax_mm_per_s,
                tolerance: *tolerance,
                retract_mm_per_s: *retract_mm_per_s,
                axis: tool_axis,
            })
            .map_err(|e| ExperimentError::Config(e.to_string()))?,
        )),
    }
}
