//! Training loops, losses, optimiser and checkpoints, and the dataset adapters that feed them.

pub mod adam;
pub mod checkpoint;
pub mod decoder;
pub mod lstm;
pub mod progress;
pub mod sources;
