//! `fc4dfs bundle pack`: gather what the `train` commands wrote into a bundle's manifest.

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};

use fc4dfs::bundle::WeightsDtype;
use fc4dfs::bundle::model::{Limits, ModelBundle, pack_with_dtype};
use fc4dfs::data::Dataset;

#[derive(Debug, Args)]
pub struct BundleArgs {
    #[command(subcommand)]
    pub command: BundleCommand,
}

#[derive(Debug, Subcommand)]
pub enum BundleCommand {
    /// Record labels, normaliser, network sections and every file's sha256 in manifest.json
    /// (the network weights first rewritten in --weights-dtype), then load the bundle back to
    /// check it.
    Pack(PackArgs),
}

#[derive(Debug, Args)]
pub struct PackArgs {
    #[arg(long, env = "FC4DFS_BUNDLE")]
    pub bundle: PathBuf,
    /// The dataset the networks were trained on (its labels, in index order).
    #[arg(long, env = "FC4DFS_DATA")]
    pub data: PathBuf,
    #[arg(long, default_value_t = 2000, env = "FC4DFS_MAX_FRAMES")]
    pub max_frames: usize,
    /// The dtype the network weights (fc_lstm, miadnet, classifier) are stored in: f16 halves
    /// them on disk (computation stays f32); the topology and the ARKit basis stay f32.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32, env = "FC4DFS_WEIGHTS_DTYPE")]
    pub weights_dtype: DtypeArg,
}

/// `--weights-dtype`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
}

impl From<DtypeArg> for WeightsDtype {
    fn from(d: DtypeArg) -> Self {
        match d {
            DtypeArg::F32 => WeightsDtype::F32,
            DtypeArg::F16 => WeightsDtype::F16,
        }
    }
}

pub fn run(args: BundleArgs) -> anyhow::Result<()> {
    match args.command {
        BundleCommand::Pack(a) => {
            let ds = Dataset::open(&a.data)?;
            let limits = Limits {
                max_frames: a.max_frames,
                ..Limits::default()
            };
            let dtype = WeightsDtype::from(a.weights_dtype);
            let manifest = pack_with_dtype(&a.bundle, ds.labels().to_vec(), limits, dtype)?;
            ModelBundle::load(&a.bundle)?;
            tracing::info!(
                files = manifest.files.len(),
                weights_dtype = %manifest.weights_dtype,
                "bundle packed and verified"
            );
            Ok(())
        }
    }
}
