//! Built-in experiments (TOML files in `presets/`).

use crate::{ExperimentConfig, ExperimentError};

/// (name, TOML text) of every preset.
pub const PRESETS: &[(&str, &str)] = &[
    (
        "faults-campaign",
        include_str!("../presets/faults-campaign.toml"),
    ),
    ("paper-fig4a", include_str!("../presets/paper-fig4a.toml")),
    ("paper-fig4b", include_str!("../presets/paper-fig4b.toml")),
    ("paper-fig4c", include_str!("../presets/paper-fig4c.toml")),
    ("paper-fig4d", include_str!("../presets/paper-fig4d.toml")),
    (
        "paper-injection",
        include_str!("../presets/paper-injection.toml"),
    ),
    (
        "paper-calibrated-fig4a",
        include_str!("../presets/paper-calibrated-fig4a.toml"),
    ),
    (
        "paper-calibrated-fig4b",
        include_str!("../presets/paper-calibrated-fig4b.toml"),
    ),
    (
        "paper-calibrated-fig4c",
        include_str!("../presets/paper-calibrated-fig4c.toml"),
    ),
    (
        "paper-calibrated-fig4d",
        include_str!("../presets/paper-calibrated-fig4d.toml"),
    ),
    (
        "paper-calibrated-injection",
        include_str!("../presets/paper-calibrated-injection.toml"),
    ),
    (
        "physio-supine",
        include_str!("../presets/physio-supine.toml"),
    ),
    (
        "physio-seated",
        include_str!("../presets/physio-seated.toml"),
    ),
    (
        "physio-supine-windkessel",
        include_str!("../presets/physio-supine-windkessel.toml"),
    ),
    (
        "physio-seated-windkessel",
        include_str!("../presets/physio-seated-windkessel.toml"),
    ),
];

/// (name, TOML text) of every twin profile: twin and fault settings
/// without an experiment, for `extends = ["<preset>", "<profile>"]`.
pub const PROFILES: &[(&str, &str)] = &[(
    "paper-calibrated",
    include_str!("../presets/profiles/paper-calibrated.toml"),
)];

/// The TOML text of preset or profile `name`.
pub fn preset_text(name: &str) -> Result<&'static str, ExperimentError> {
    PRESETS
        .iter()
        .chain(PROFILES)
        .find(|(n, _)| *n == name)
        .map(|(_, t)| *t)
        .ok_or_else(|| ExperimentError::UnknownPreset(name.to_string()))
}

/// The parsed preset `name`.
pub fn preset(name: &str) -> Result<ExperimentConfig, ExperimentError> {
    if PROFILES.iter().any(|(n, _)| *n == name) {
        return Err(ExperimentError::Config(format!(
            "`{name}` is a twin profile, not an experiment: extend a preset with it, \
             extends = [\"paper-fig4a\", \"{name}\"]"
        )));
    }
    ExperimentConfig::from_toml(preset_text(name)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn every_preset_parses_and_is_named_after_itself() {
        for (name, _) in PRESETS {
            let c = preset(name).unwrap();
            assert_eq!(&c.name, name);
            assert!(!c.description.is_empty());
        }
        assert!(matches!(
            preset("nope"),
            Err(ExperimentError::UnknownPreset(_))
        ));
    }
}
