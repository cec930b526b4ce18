//! Data: label recipes, the synthetic ICT-4D dataset, CoMA import, resampling, splits.

pub mod coma;
pub mod controls;
pub mod dataset;
pub mod motion;
pub mod recipe;
pub mod store;
pub mod synth;

#[cfg(test)]
mod tests;

pub use dataset::{DataError, Dataset, DatasetKind, SampledSequence, SequenceInfo, Split};

/// The motion profile is request vocabulary; it lives in the generation core.
pub use crate::core::Profile;
