//! The loop's configuration: the task, the controller, the supervisor, the
//! segmenter and the pipeline. The same sections configure a twin
//! experiment and the ROS node (`deny_unknown_fields` everywhere), so a
//! recording made by either replays through the same loop.

use crate::LoopError;
use mocomp_control::{PredictiveParams, SupervisorParams};
use serde::{Deserialize, Serialize};

/// The task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TaskConfig {
    /// Paper experiment 1: keep the starting tip-to-retina distance.
    HoldDistance {
        /// Start height of the tip above the ILM, drawn uniformly (um).
        start_height_um: [f64; 2],
        /// The OCT and the pipeline run this long, robot still, before
        /// compensation starts (as when a surgeon engages it); the reference
        /// distance and all errors count from then.
        #[serde(default = "default_warmup")]
        warmup_s: f64,
        /// When compensation engages after the warm-up.
        #[serde(default)]
        engage: Engage,
    },
    /// Paper experiment 2: insert, then compensate while injecting.
    Injection {
        /// Number of injections (each a fresh eye, phase and height).
        trials: usize,
        /// Start height above the ILM, drawn uniformly (um).
        start_height_um: [f64; 2],
        /// Target relative depth (authors' code: 0.4).
        target_depth: f64,
        /// Insertion speed limit along the needle (authors: 0.4 mm/s).
        vmax_mm_per_s: f64,
        /// Stop tolerance, fraction of the target (authors: 0.1).
        tolerance: f64,
        /// Retraction speed on overshoot (authors: 0.2 mm/s).
        retract_mm_per_s: f64,
        /// Injected volume (paper: 0.1 ml).
        volume_ml: f64,
        /// Pump rate (paper: 1 ml/min).
        rate_ml_per_min: f64,
        /// Give up inserting after this long (s).
        insertion_timeout_s: f64,
    },
}

/// When compensation engages after the warm-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Engage {
    /// At a turning point, as a surgeon engages at end-expiration: no
    /// catch-up transient. The controller decides (`Controller::ready`),
    /// told whether the scan-to-scan median-ILM change just reversed sign:
    /// the paper's controller engages at that measured reversal, the
    /// predictive one where its own prediction says the retina stays slow
    /// (docs/control.md). After 6 s without one every scan counts as a
    /// turning point, and after 8 s compensation engages regardless
    /// ([`crate::EngageRule`]).
    #[default]
    AtTurningPoint,
    /// As soon as the warm-up ends.
    Immediately,
}

/// Controller selection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ControllerConfig {
    /// The paper's scan-to-scan direction rule.
    Paper {
        /// V = speed_factor x 4A/T (paper Eq. 1; 4A/T is the motion's mean
        /// absolute velocity, which also defines it for non-sinusoids).
        #[serde(default = "one")]
        speed_factor: f64,
        /// Override V directly (mm/s); `speed_factor` then scales it.
        #[serde(default)]
        speed_mm_per_s: Option<f64>,
        /// Dead band on the scan-to-scan ILM change (paper: 1 um).
        #[serde(default = "one")]
        threshold_um: f64,
    },
    /// The predictive, drift-free controller (docs/control.md).
    Predictive(Box<PredictiveParams>),
}

fn one() -> f64 {
    1.0
}

fn default_warmup() -> f64 {
    1.0
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig::Paper {
            speed_factor: 1.0,
            speed_mm_per_s: None,
            threshold_um: 1.0,
        }
    }
}

impl ControllerConfig {
    /// Name used on the command line.
    pub fn kind_name(&self) -> &'static str {
        match self {
            ControllerConfig::Paper { .. } => "paper",
            ControllerConfig::Predictive(_) => "predictive",
        }
    }
}

/// The supervisor section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    /// Supervise the predictive controller.
    pub enabled: bool,
    /// Also supervise the paper's controller (off: it runs as published).
    pub supervise_paper: bool,
    /// The rules' parameters.
    pub rules: SupervisorParams,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            supervise_paper: false,
            rules: SupervisorParams::default(),
        }
    }
}

/// Segmenter selection.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SegmenterConfig {
    /// Training-free detector on the rendered pixels.
    #[default]
    Classical,
    /// The twin's ground truth with injected wrong scans.
    Oracle {
        #[serde(default)]
        error_rate: f64,
    },
    /// The paper's UNet (needs a build with the `unet` feature of the CLI).
    Unet {
        /// Weights file (safetensors or MONAI `.pth`); the shipped model
        /// when absent.
        #[serde(default)]
        model: Option<String>,
        /// Architecture preset (`table1`, `authors`); read from the model
        /// card next to the weights when absent.
        #[serde(default)]
        arch: Option<String>,
        /// `realtime` (band crop, lateral decimation) or `full`.
        #[serde(default)]
        mode: UnetMode,
    },
}

/// How the UNet sees a B-scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnetMode {
    /// A full-resolution depth band around the retina, every 8th A-scan.
    #[default]
    Realtime,
    /// The whole 1024 x 1000 B-scan, padded to 1024 x 1024.
    Full,
    /// The real-time band at full lateral resolution (every A-scan): for
    /// nets trained on full-width scans, such as the authors'.
    Band,
}

/// The processing pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Segment and register each B-scan as soon as it is acquired, and
    /// hand its retinal sample to the controller then (each B-scan takes
    /// `1 / n_bscans` of the B5-scan's processing time), instead of only
    /// when the whole B5-scan is processed. The B5-scan's measurement
    /// (median ILM, tip, quality) still comes at the batch time. Only for a
    /// controller that uses B-scan samples (the predictive one; the paper's
    /// compares whole scans) and a segmenter that works per B-scan
    /// (classical, oracle; the UNet places its band crop from the whole
    /// B5-scan, so with it scans are processed whole). On by default: it
    /// helps physiological motion (physio-supine max 18.8 -> 11.9 um) and
    /// leaves the fault campaign's outcomes within their noise
    /// (docs/control.md, "Streaming").
    pub stream_bscans: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            stream_bscans: true,
        }
    }
}

/// The loop's settings: what [`crate::CommandLoop`] and [`crate::Driver`]
/// are built from. A twin experiment and the ROS node each make one from
/// their own configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    pub task: TaskConfig,
    pub controller: ControllerConfig,
    pub supervisor: SupervisorConfig,
    pub pipeline: PipelineConfig,
    /// The OCT's nominal B5-scan period (s): engagement's timing is derived
    /// from it.
    pub scan_period_s: f64,
}

fn err(msg: String) -> LoopError {
    LoopError::Config(msg)
}

/// `p` must be an ordered pair within `lo..=hi` (the message names `name`).
pub fn check_pair(name: &str, p: [f64; 2], lo: f64, hi: f64) -> Result<(), LoopError> {
    if p.iter().all(|v| v.is_finite() && *v >= lo && *v <= hi) && p[0] <= p[1] {
        Ok(())
    } else {
        Err(err(format!(
            "{name} must be an ordered pair within {lo}..={hi} (got {p:?})"
        )))
    }
}

/// `v` must be finite and within `lo..=hi` (the message names `name`).
pub fn check_range(name: &str, v: f64, lo: f64, hi: f64) -> Result<(), LoopError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(err(format!("{name} must be within {lo}..={hi} (got {v})")))
    }
}

impl TaskConfig {
    /// Checks every value; the message names the field.
    pub fn validate(&self) -> Result<(), LoopError> {
        let num = check_range;
        let pair = check_pair;
        match self {
            TaskConfig::HoldDistance {
                start_height_um,
                warmup_s,
                ..
            } => {
                pair("task.start_height_um", *start_height_um, 0.0, 2000.0)?;
                num("task.warmup_s", *warmup_s, 0.0, 600.0)?;
            }
            TaskConfig::Injection {
                trials,
                start_height_um,
                target_depth,
                vmax_mm_per_s,
                tolerance,
                retract_mm_per_s,
                volume_ml,
                rate_ml_per_min,
                insertion_timeout_s,
            } => {
                if *trials == 0 || *trials > 100_000 {
                    return Err(err(format!(
                        "task.trials must be in 1..=100000 (got {trials})"
                    )));
                }
                pair("task.start_height_um", *start_height_um, 0.0, 2000.0)?;
                num("task.target_depth", *target_depth, 0.01, 0.99)?;
                num("task.vmax_mm_per_s", *vmax_mm_per_s, 1e-3, 5.0)?;
                num("task.tolerance", *tolerance, 0.0, 1.0)?;
                num("task.retract_mm_per_s", *retract_mm_per_s, 0.0, 5.0)?;
                num("task.volume_ml", *volume_ml, 1e-6, 10.0)?;
                num("task.rate_ml_per_min", *rate_ml_per_min, 1e-3, 100.0)?;
                num(
                    "task.insertion_timeout_s",
                    *insertion_timeout_s,
                    0.5,
                    3600.0,
                )?;
            }
        }
        Ok(())
    }
}

impl ControllerConfig {
    /// Checks every value; the message names the field.
    pub fn validate(&self) -> Result<(), LoopError> {
        match self {
            ControllerConfig::Paper {
                speed_factor,
                speed_mm_per_s,
                threshold_um,
            } => {
                check_range("controller.speed_factor", *speed_factor, 0.0, 100.0)?;
                check_range("controller.threshold_um", *threshold_um, 0.0, 1000.0)?;
                if let Some(v) = speed_mm_per_s {
                    check_range("controller.speed_mm_per_s", *v, 0.0, 5.0)?;
                }
                Ok(())
            }
            ControllerConfig::Predictive(p) => p.validate().map_err(|e| err(e.to_string())),
        }
    }
}

impl SupervisorConfig {
    /// Checks the rules' parameters.
    pub fn validate(&self) -> Result<(), LoopError> {
        self.rules.validate().map_err(|e| err(e.to_string()))
    }
}

impl SegmenterConfig {
    /// Checks every value; the message names the field.
    pub fn validate(&self) -> Result<(), LoopError> {
        if let SegmenterConfig::Oracle { error_rate } = self {
            check_range("segmenter.error_rate", *error_rate, 0.0, 1.0)?;
        }
        Ok(())
    }

    /// Name used on the command line and in metrics.
    pub fn name(&self) -> &'static str {
        match self {
            SegmenterConfig::Classical => "classical",
            SegmenterConfig::Oracle { .. } => "oracle",
            SegmenterConfig::Unet { .. } => "unet",
        }
    }
}
