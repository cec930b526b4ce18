//! Evaluation: the paper's metrics (E_lm, E_mesh, CA), surface and motion quality, and the report tables.

pub mod decoder_cv;
pub mod e2e;
pub mod lstm_ablation;
pub mod metrics;
pub mod plot;
pub mod quality;
