//! Subcommand implementations of the `fc4dfs` binary, one module per job.

pub mod bench;
pub mod bundle;
pub mod data;
pub mod eval;
pub mod export;
pub mod fit;
pub mod generate;
pub mod render;
pub mod serve;
pub mod template;
pub mod train;
pub mod train_decoder;
