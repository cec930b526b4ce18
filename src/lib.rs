//! fc4dfs: frequency-controlled 4D facial expression synthesis (FC-4DFS, ACM MM 2024).
//!
//! A Candle model library (FC-LSTM landmark generator, MIADNet mesh decoder),
//! the data, training and evaluation machinery around it, and an axum server.

pub mod alloc;
pub mod arkit;
pub mod bench;
pub mod bench_fit;
pub mod bundle;
pub mod core;
pub mod data;
pub mod eval;
pub mod export;
pub mod face_model;
pub mod files;
pub mod fit;
pub mod mesh;
pub mod nn;
pub mod pipeline;
pub mod render;
pub mod server;
pub mod tensors;
pub mod train;

/// Default path of the ICT Face Model Light, relative to the repository root.
pub const DEFAULT_FACE_MODEL: &str = "../shared/data/ict-face-light/ict_face_light.safetensors";

/// The face-model path: `FC4DFS_FACE_MODEL` if set, else [`DEFAULT_FACE_MODEL`].
pub fn face_model_path() -> std::path::PathBuf {
    std::env::var_os("FC4DFS_FACE_MODEL")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(DEFAULT_FACE_MODEL))
}
