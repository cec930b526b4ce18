//! Evaluation: the paper's metrics (E_lm, E_mesh, CA) and report tables.

pub mod decoder_cv;
pub mod e2e;
pub mod lstm_ablation;
pub mod metrics;
pub mod plot;
