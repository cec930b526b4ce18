//! The landmark generators: FC-LSTM ([`fc_lstm`]), its `lstm` and `mlp` ablation baselines
//! ([`baselines`]), the positional and frequency encodings they share ([`pos_enc`]), and the one
//! interface that treats `fc | lstm | mlp` alike ([`model`]: [`LandmarkGenerator`],
//! [`LandmarkModel`]). The error type of them all, [`LandmarkError`], lives
//! here so that no file imports another for it.

use std::path::PathBuf;

pub mod baselines;
pub mod condition;
pub mod fc_lstm;
pub mod model;
pub mod pos_enc;

pub use crate::nn::init::SeededVarMap;
pub use condition::{Condition, pure_conditions};
pub use model::{LandmarkGenerator, LandmarkModel, ModelSpec, Variant, read_spec};

/// Errors of the landmark generators.
#[derive(Debug, thiserror::Error)]
pub enum LandmarkError {
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("invalid input: {0}")]
    Invalid(String),
    #[error("invalid model config: {0}")]
    Config(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: {message}")]
    Weights { path: PathBuf, message: String },
}
