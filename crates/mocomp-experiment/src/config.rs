//! Experiment configuration: one TOML file, parsed into validated structs
//! (`deny_unknown_fields` everywhere; no string-keyed settings).

use crate::ExperimentError;
pub use mocomp_loop::config::{
    ControllerConfig, Engage, LoopConfig, PipelineConfig, SegmenterConfig, SupervisorConfig,
    TaskConfig, UnetMode,
};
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
    /// SD (rows) of a whole-frame shift of the retina labels, rounded to
    /// whole rows and drawn per B5-scan: the frame-to-frame variability of
    /// a segmentation of real scans (not a gross error; those are
    /// `wrong_scan_rate`).
    pub segmentation_jitter_rows: f64,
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
            || self.segmentation_jitter_rows > 0.0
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
        num(
            "faults.segmentation_jitter_rows",
            self.segmentation_jitter_rows,
            0.0,
            50.0,
        )?;
        pair("faults.latency_spike_s", self.latency_spike_s, 0.0, 60.0)?;
        pair("faults.robot_dropout_s", self.robot_dropout_s, 0.0, 60.0)?;
        if let Some(b) = self.blackout {
            num("faults.blackout.start_s", b.start_s, 0.0, 1e6)?;
            num("faults.blackout.duration_s", b.duration_s, 0.0, 1e6)?;
        }
        Ok(())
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
    Ok(mocomp_loop::config::check_pair(name, p, lo, hi)?)
}

fn num(name: &str, v: f64, lo: f64, hi: f64) -> Result<(), ExperimentError> {
    Ok(mocomp_loop::config::check_range(name, v, lo, hi)?)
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

/// The document with its `extends` resolved: the named presets (or twin
/// profiles) laid over each other in order, then the document's own keys.
fn resolve_extends(table: toml::Table) -> Result<toml::Table, ExperimentError> {
    resolve_with(table, &mut Vec::new())
}

fn resolve_with(
    mut table: toml::Table,
    chain: &mut Vec<String>,
) -> Result<toml::Table, ExperimentError> {
    let Some(ext) = table.remove("extends") else {
        return Ok(table);
    };
    let expected = |other: &dyn std::fmt::Display| {
        err(format!(
            "extends must be a preset name or a list of them (strings), got {other}"
        ))
    };
    let names: Vec<String> = match ext {
        toml::Value::String(s) => vec![s],
        toml::Value::Array(a) if !a.is_empty() => a
            .into_iter()
            .map(|v| match v {
                toml::Value::String(s) => Ok(s),
                other => Err(expected(&other)),
            })
            .collect::<Result<_, _>>()?,
        other => return Err(expected(&other)),
    };
    let mut merged = toml::Table::new();
    for name in names {
        if chain.contains(&name) || chain.len() >= EXTENDS_MAX {
            chain.push(name);
            return Err(err(format!(
                "extends: a cycle or a chain of more than {EXTENDS_MAX} presets ({})",
                chain.join(" -> ")
            )));
        }
        let base: toml::Table = crate::presets::preset_text(&name)?
            .parse()
            .map_err(|e| err(format!("preset {name}: {e}")))?;
        chain.push(name);
        let base = resolve_with(base, chain)?;
        chain.pop();
        overlay(&mut merged, base);
    }
    overlay(&mut merged, table);
    Ok(merged)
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
        self.task.validate()?;
        self.controller.validate()?;
        self.supervisor.validate()?;
        self.faults.validate()?;
        self.segmenter.validate()?;
        Ok(())
    }

    /// The loop's settings for this experiment: the twin's OCT gives the
    /// scan period.
    pub fn loop_config(&self) -> LoopConfig {
        LoopConfig {
            task: self.task.clone(),
            controller: self.controller.clone(),
            supervisor: self.supervisor.clone(),
            pipeline: self.pipeline,
            scan_period_s: self.twin.timing.frame_period_s,
        }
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

    /// A list of bases is laid over in order: a twin profile after the
    /// experiment it calibrates, the document's own keys last.
    #[test]
    fn a_config_extends_a_preset_and_a_profile() {
        let c = ExperimentConfig::from_toml(
            "name = \"v\"\nextends = [\"paper-fig4c\", \"paper-calibrated\"]\n\
             [twin.robot]\ntau_s = 0.2\n",
        )
        .unwrap();
        let base = crate::presets::preset("paper-fig4c").unwrap();
        let cal = crate::presets::preset("paper-calibrated-fig4c").unwrap();
        assert_eq!((&c.motion, &c.controller), (&base.motion, &base.controller));
        assert_eq!(c.twin.robot.tau_s, 0.2);
        assert_eq!(c.twin.timing, cal.twin.timing);
        assert_eq!(c.faults, cal.faults);
        assert_eq!(
            c.twin.robot.deficit_asymmetry_um_per_s,
            cal.twin.robot.deficit_asymmetry_um_per_s
        );
        for (bad, names) in [
            ("extends = []\n", "extends"),
            ("extends = [\"paper-fig4a\", 3]\n", "extends"),
            ("extends = [\"paper-fig4a\", \"nope\"]\n", "nope"),
        ] {
            let e = ExperimentConfig::from_toml(bad).unwrap_err().to_string();
            assert!(e.contains(names), "{bad}: {e}");
        }
        // A profile alone is not an experiment.
        let e = crate::presets::preset("paper-calibrated").unwrap_err();
        assert!(e.to_string().contains("twin profile"), "{e}");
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
