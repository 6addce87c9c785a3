//! The paper's segmentation network: MONAI's 2D UNet in Rust (burn, flex
//! CPU backend), MONAI state-dict I/O, a `Segmenter` for the loop (full
//! resolution or a real-time band crop), and training.
//!
//! Why burn + flex: measured on this machine type
//! (`../shared/reference/dl-stack.md`), it was the fastest Rust engine for
//! both the forward pass (~95 ms for 5x1x320x256 vs candle ~205 ms) and a
//! training step (~183 ms vs ~375 ms), and it has autodiff for training;
//! tract cannot train and burn's ndarray backend is 50x slower here.
//! This crate is its own workspace member so nothing else waits for burn.

pub mod card;
pub mod net;
pub mod segmenter;
pub mod train;
pub mod weights;

pub use card::ModelCard;
pub use net::{Unet, UnetConfig};
pub use segmenter::{InferenceMode, UnetSegmenter};
pub use train::{Batch, EpochReport, TrainConfig, TrainData, TrainState, Trainer};
pub use weights::{
    read_state_dict, safetensors_bytes, state_dict_from_bytes, RawTensor, StateDict,
};

/// Errors of the network crate; every message names the file, key or field.
#[derive(Debug, thiserror::Error)]
pub enum UnetError {
    #[error("bad network configuration: {0}")]
    Config(String),
    #[error("weights file {file}: {msg}")]
    Weights { file: String, msg: String },
    #[error("weights: tensor `{0}` is missing (does the architecture match the file?)")]
    MissingKey(String),
    #[error("weights: unknown key `{0}` (not part of this architecture)")]
    UnknownKey(String),
    #[error("weights: tensor `{key}` has shape {got:?}, the architecture needs {expected:?}")]
    Shape {
        key: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("weights: tensor `{key}` holds a non-finite value {value}")]
    NonFinite { key: String, value: f32 },
    #[error("input: {0}")]
    Input(String),
    #[error("training: {0}")]
    Train(String),
    #[error("{path}: {msg}")]
    Io { path: String, msg: String },
}

/// The CPU device the inference and training run on.
pub fn cpu() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}
