//! Experiment configuration: one TOML file, parsed into validated structs
//! (`deny_unknown_fields` everywhere; no string-keyed settings).

use crate::ExperimentError;
use mocomp_control::{PredictiveParams, SupervisorParams};
use mocomp_twin::{MotionSpec, TwinSpec};
use serde::{Deserialize, Serialize};

/// A whole experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Short name (presets use theirs).
    pub name: String,
    /// What the experiment reproduces.
    #[serde(default)]
    pub description: String,
    /// Master seed: the same seed gives bit-identical outputs.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Simulated duration of a hold-distance run (s).
    #[serde(default = "default_duration")]
    pub duration_s: f64,
    /// Eye motion.
    pub motion: MotionSpec,
    /// What the robot is asked to do.
    pub task: TaskConfig,
    /// Which controller compensates the motion.
    #[serde(default)]
    pub controller: ControllerConfig,
    /// Which segmenter reads the scans.
    #[serde(default)]
    pub segmenter: SegmenterConfig,
    /// The safety supervisor between controller and robot.
    #[serde(default)]
    pub supervisor: SupervisorConfig,
    /// Injected faults (all off by default).
    #[serde(default)]
    pub faults: FaultConfig,
    /// Digital-twin parameters (all defaulted; see docs/twin.md).
    #[serde(default)]
    pub twin: TwinSpec,
    /// How the processing pipeline takes the scans in.
    #[serde(default)]
    pub pipeline: PipelineConfig,
    /// Output sampling.
    #[serde(default)]
    pub output: OutputConfig,
}

fn default_seed() -> u64 {
    1
}
fn default_duration() -> f64 {
    60.0
}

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
    /// turning point, and after 8 s compensation engages regardless.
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

/// A period without any scan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Blackout {
    pub start_s: f64,
    pub duration_s: f64,
}

/// Injected faults, for robustness campaigns. Rates are per event (scan,
/// command, encoder reading); all default to 0.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultConfig {
    /// Fraction of acquired B5-scans lost before processing.
    pub dropped_scan_rate: f64,
    /// Fraction of scans whose processing is delayed by a spike.
    pub latency_spike_rate: f64,
    /// Size range of a latency spike, s.
    pub latency_spike_s: [f64; 2],
    /// Fraction of scans wrongly segmented (ILM/RPE shifted over 30..70% of
    /// the A-scans by 10..60 rows), whatever the segmenter.
    pub wrong_scan_rate: f64,
    /// A period without scans (per trial, from its start).
    pub blackout: Option<Blackout>,
    /// Fraction of robot velocity commands lost (the robot keeps the last).
    pub lost_command_rate: f64,
    /// Probability per command period that the encoder reading drops out.
    pub robot_dropout_rate: f64,
    /// Duration range of an encoder dropout, s.
    pub robot_dropout_s: [f64; 2],
}

impl FaultConfig {
    /// Whether any fault is configured.
    pub fn any(&self) -> bool {
        self.dropped_scan_rate > 0.0
            || self.latency_spike_rate > 0.0
            || self.wrong_scan_rate > 0.0
            || self.blackout.is_some()
            || self.lost_command_rate > 0.0
            || self.robot_dropout_rate > 0.0
    }
    fn validate(&self) -> Result<(), ExperimentError> {
        for (n, v) in [
            ("faults.dropped_scan_rate", self.dropped_scan_rate),
            ("faults.latency_spike_rate", self.latency_spike_rate),
            ("faults.wrong_scan_rate", self.wrong_scan_rate),
            ("faults.lost_command_rate", self.lost_command_rate),
            ("faults.robot_dropout_rate", self.robot_dropout_rate),
        ] {
            num(n, v, 0.0, 1.0)?;
        }
        pair("faults.latency_spike_s", self.latency_spike_s, 0.0, 60.0)?;
        pair("faults.robot_dropout_s", self.robot_dropout_s, 0.0, 60.0)?;
        if let Some(b) = self.blackout {
            num("faults.blackout.start_s", b.start_s, 0.0, 1e6)?;
            num("faults.blackout.duration_s", b.duration_s, 0.0, 1e6)?;
        }
        Ok(())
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
    /// `twin.timing.processing_s / n_bscans` of the pipeline), instead of
    /// only when the whole B5-scan is processed. The B5-scan's measurement
    /// (median ILM, tip, quality) still comes at the batch time. Only for a
    /// controller that uses B-scan samples (the predictive one; the paper's
    /// compares whole scans and runs as before), and a segmenter that works
    /// per B-scan (classical, oracle; the UNet places its band crop from
    /// the whole B5-scan, so with it scans are processed whole). The twin
    /// runner and the ROS node stream. On by default since session 17: it
    /// helps physiological motion (physio-supine max 18.8 -> 11.9 um, the
    /// windkessel presets 107 -> 84 um seated and 28 -> 19 supine), and
    /// the fault campaign's outcomes are the same within their noise
    /// (seeds 1-60: 363 successes of 420 against 365 with whole scans, 6
    /// into the vitreous against 4, 0 RPE violations either way);
    /// docs/control.md, "Where the targets stand (session 17)".
    pub stream_bscans: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            stream_bscans: true,
        }
    }
}

/// Output sampling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    /// Period of the time series rows (s).
    pub sample_period_s: f64,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            sample_period_s: 0.01,
        }
    }
}

fn err(msg: String) -> ExperimentError {
    ExperimentError::Config(msg)
}

fn pair(name: &str, p: [f64; 2], lo: f64, hi: f64) -> Result<(), ExperimentError> {
    if p.iter().all(|v| v.is_finite() && *v >= lo && *v <= hi) && p[0] <= p[1] {
        Ok(())
    } else {
        Err(err(format!(
            "{name} must be an ordered pair within {lo}..={hi} (got {p:?})"
        )))
    }
}

fn num(name: &str, v: f64, lo: f64, hi: f64) -> Result<(), ExperimentError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(err(format!("{name} must be within {lo}..={hi} (got {v})")))
    }
}

/// Most presets a chain of `extends` may pass through.
const EXTENDS_MAX: usize = 8;

/// `over`'s keys laid over `base`: tables merge key by key, anything else
/// replaces. A table whose `kind` differs from the base's replaces it
/// whole (another controller's or motion's keys would not belong).
fn overlay(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o))
                if o.get("kind").is_none_or(|kind| b.get("kind") == Some(kind)) =>
            {
                overlay(b, o)
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// The document with its `extends` chain resolved: each named preset
/// under the keys of the document that extends it.
fn resolve_extends(mut table: toml::Table) -> Result<toml::Table, ExperimentError> {
    let mut chain: Vec<String> = Vec::new();
    while let Some(base) = table.remove("extends") {
        let name = match base {
            toml::Value::String(s) => s,
            other => {
                return Err(err(format!(
                    "extends must be a preset name (a string), got {other}"
                )))
            }
        };
        if chain.contains(&name) || chain.len() >= EXTENDS_MAX {
            chain.push(name);
            return Err(err(format!(
                "extends: a cycle or a chain of more than {EXTENDS_MAX} presets ({})",
                chain.join(" -> ")
            )));
        }
        let mut merged: toml::Table = crate::presets::preset_text(&name)?
            .parse()
            .map_err(|e| err(format!("preset {name}: {e}")))?;
        overlay(&mut merged, table);
        chain.push(name);
        table = merged;
    }
    Ok(table)
}

impl ExperimentConfig {
    /// Parses and validates a TOML document. A top-level `extends =
    /// "<preset>"` starts from that preset: the document's keys replace
    /// the preset's, tables merge key by key (a table with another `kind`
    /// replaces the preset's whole), so a variant states only what it
    /// changes.
    pub fn from_toml(text: &str) -> Result<Self, ExperimentError> {
        let malformed = |e: &dyn std::fmt::Display| err(format!("malformed config: {e}"));
        let table: toml::Table = text.parse().map_err(|e| malformed(&e))?;
        let cfg: ExperimentConfig = if table.contains_key("extends") {
            toml::Value::Table(resolve_extends(table)?)
                .try_into()
                .map_err(|e| malformed(&e))?
        } else {
            // Parsed from the text, so that errors point at the line.
            toml::from_str(text).map_err(|e| malformed(&e))?
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Serialises back to TOML (what `--print-config` shows).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# cannot serialise: {e}\n"))
    }

    /// Checks every value; the message names the field.
    pub fn validate(&self) -> Result<(), ExperimentError> {
        num("duration_s", self.duration_s, 0.5, 36_000.0)?;
        self.motion.validate().map_err(|e| err(e.to_string()))?;
        self.twin.validate().map_err(|e| err(e.to_string()))?;
        num(
            "output.sample_period_s",
            self.output.sample_period_s,
            0.001,
            1.0,
        )?;
        match &self.task {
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
        match &self.controller {
            ControllerConfig::Paper {
                speed_factor,
                speed_mm_per_s,
                threshold_um,
            } => {
                num("controller.speed_factor", *speed_factor, 0.0, 100.0)?;
                num("controller.threshold_um", *threshold_um, 0.0, 1000.0)?;
                if let Some(v) = speed_mm_per_s {
                    num("controller.speed_mm_per_s", *v, 0.0, 5.0)?;
                }
            }
            ControllerConfig::Predictive(p) => p.validate().map_err(|e| err(e.to_string()))?,
        }
        self.supervisor
            .rules
            .validate()
            .map_err(|e| err(e.to_string()))?;
        self.faults.validate()?;
        if let SegmenterConfig::Oracle { error_rate } = self.segmenter {
            num("segmenter.error_rate", error_rate, 0.0, 1.0)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
name = "t"
[motion]
kind = "sinusoid"
amplitude_um = 25.0
period_s = 5.0
[task]
kind = "hold_distance"
start_height_um = [100.0, 300.0]
"#;

    #[test]
    fn minimal_config_parses_with_defaults_and_round_trips() {
        let c = ExperimentConfig::from_toml(MINIMAL).unwrap();
        assert_eq!(c.seed, 1);
        assert_eq!(c.duration_s, 60.0);
        assert_eq!(c.segmenter, SegmenterConfig::Classical);
        let back = ExperimentConfig::from_toml(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }

    /// A variant states only what it changes: keys replace the preset's,
    /// tables merge, a table of another `kind` replaces the preset's whole.
    #[test]
    fn a_config_extends_a_preset() {
        let base = crate::presets::preset("physio-seated").unwrap();
        let c = ExperimentConfig::from_toml(
            "name = \"v\"\nextends = \"physio-seated\"\nseed = 7\n\
             [motion]\nheart_model = \"windkessel\"\n\
             [controller]\nkind = \"predictive\"\n",
        )
        .unwrap();
        assert_eq!((c.name.as_str(), c.seed), ("v", 7));
        assert_eq!(c.description, base.description);
        assert_eq!(
            (c.duration_s, &c.task, &c.segmenter),
            (base.duration_s, &base.task, &base.segmenter)
        );
        match (&c.motion, &base.motion) {
            (
                MotionSpec::Physiological {
                    heart_model,
                    total_amplitude_um,
                    ..
                },
                MotionSpec::Physiological {
                    total_amplitude_um: a0,
                    ..
                },
            ) => {
                assert_eq!(*heart_model, mocomp_twin::HeartModel::Windkessel);
                assert_eq!(total_amplitude_um, a0);
            }
            m => panic!("motion {m:?}"),
        }
        // The paper controller's keys went with its table.
        assert_eq!(c.controller, ControllerConfig::Predictive(Box::default()));
        // The built-in variants are the presets they extend plus their lines.
        let wk = crate::presets::preset("physio-supine-windkessel").unwrap();
        let su = crate::presets::preset("physio-supine").unwrap();
        assert_eq!((&wk.task, &wk.controller), (&su.task, &su.controller));
        assert_ne!(wk.motion, su.motion);
        for (bad, names) in [
            ("extends = \"nope\"\n", "nope"),
            ("extends = 3\n", "extends"),
            (
                "extends = \"physio-seated\"\n[motion]\nwobble = 1\n",
                "wobble",
            ),
        ] {
            let e = ExperimentConfig::from_toml(bad).unwrap_err().to_string();
            assert!(e.contains(names), "{bad}: {e}");
        }
    }

    #[test]
    fn unknown_keys_are_rejected_everywhere() {
        for bad in [
            format!("{MINIMAL}\nbogus = 1\n"),
            MINIMAL.replace("period_s = 5.0", "period_s = 5.0\nwobble = 2"),
            format!("{MINIMAL}\n[twin.robot]\nlatency = 0.1\n"),
            format!("{MINIMAL}\n[controller]\nkind = \"paper\"\nspeed = 2\n"),
        ] {
            let e = ExperimentConfig::from_toml(&bad).unwrap_err().to_string();
            assert!(e.contains("unknown"), "{e}");
        }
    }

    #[test]
    fn bad_values_name_the_field() {
        let cases = [
            ("period_s = 5.0", "period_s = -5.0", "period_s"),
            ("amplitude_um = 25.0", "amplitude_um = nan", "amplitude_um"),
            ("amplitude_um = 25.0", "amplitude_um = -1.0", "amplitude_um"),
            ("[100.0, 300.0]", "[300.0, 100.0]", "start_height_um"),
        ];
        for (from, to, field) in cases {
            let e = ExperimentConfig::from_toml(&MINIMAL.replace(from, to))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{to}: {e}");
        }
        let e = ExperimentConfig::from_toml("name = 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("malformed"), "{e}");
    }
}
