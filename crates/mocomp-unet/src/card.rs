//! The JSON model card written next to a trained model's weights.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{UnetConfig, UnetError};

/// What a trained model is and how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// The network (MONAI `UNet` arguments).
    pub architecture: UnetConfig,
    /// Input convention: raw 8-bit intensities as f32, labels 0 background,
    /// 1 needle, 2 ILM, 3 RPE.
    pub input: String,
    /// Training data description.
    pub data: String,
    pub seed: u64,
    /// The exact command that reproduces the weights.
    pub command: String,
    /// Training settings and history (free-form JSON from the trainer).
    pub training: serde_json::Value,
    /// Validation figures per epoch.
    pub validation: Vec<serde_json::Value>,
}

impl ModelCard {
    /// `model.safetensors` -> `model.json`.
    pub fn path_for(weights: &Path) -> PathBuf {
        weights.with_extension("json")
    }

    pub fn read(path: &Path) -> Result<Self, UnetError> {
        let io = |m: String| UnetError::Io {
            path: path.display().to_string(),
            msg: m,
        };
        let text = std::fs::read_to_string(path).map_err(|e| io(e.to_string()))?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Parses a card's JSON (`origin` names it in errors).
    pub fn from_json(text: &str, origin: &str) -> Result<Self, UnetError> {
        let card: ModelCard = serde_json::from_str(text).map_err(|e| UnetError::Io {
            path: origin.to_string(),
            msg: format!("bad model card: {e}"),
        })?;
        card.architecture.validate()?;
        Ok(card)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}
