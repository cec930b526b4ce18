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

/// `--decode-precision`: the copies a frozen MIADNet streams the linear prior's and the
/// landmark MLP's matrices from (`ModelBundle::with_decode_precision`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum DecodePrecision {
    /// Rounded to f16 (11 significant bits; sums in f32): half the bytes, the default.
    #[default]
    F16,
    /// The stored f32 weights as they are.
    F32,
}

impl DecodePrecision {
    /// `f16` or `f32`, as the flag spells it.
    pub fn as_str(self) -> &'static str {
        fc4dfs::nn::ops::Precision::from(self).as_str()
    }
}

impl From<DecodePrecision> for fc4dfs::nn::ops::Precision {
    fn from(p: DecodePrecision) -> Self {
        match p {
            DecodePrecision::F16 => Self::F16,
            DecodePrecision::F32 => Self::F32,
        }
    }
}

/// The bundle at `dir` in the generation pipeline, decoding in `precision`; a refusal names the
/// directory.
pub fn load_bundle_generator(
    dir: &std::path::Path,
    precision: DecodePrecision,
) -> anyhow::Result<fc4dfs::pipeline::BundleGenerator> {
    tracing::debug!(precision = precision.as_str(), "decode precision");
    fc4dfs::pipeline::BundleGenerator::load_with_decode_precision(dir, precision.into())
        .map_err(|e| anyhow::anyhow!("model bundle {} refused: {e}", dir.display()))
}
