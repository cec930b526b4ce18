//! `fc4dfs train lstm`: trains the landmark generator (`fc`) or an ablation variant (`lstm`, `mlp`).
//!
//! Output (under `--bundle`, unless `--out` says otherwise): `fc_lstm.safetensors` for the
//! default model (`fc`, temporal weight 0.3), `ablations/lm_<variant>_tw<W>.safetensors`
//! otherwise; beside it `<stem>.json` (model spec), `<stem>.training.json` (provenance) and
//! `<stem>.history.json` (per-epoch losses). Checkpoints go to
//! `<bundle>/checkpoints/lm_<variant>_tw<W>/` and a rerun resumes from them unless `--fresh`
//! (a rerun with another seed, batch size, frame range or clip is refused).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};

use fc4dfs::data::Dataset;
use fc4dfs::data::controls::ControlStats;
use fc4dfs::data::motion::MotionConfig;
use fc4dfs::data::store::read_manifest;
use fc4dfs::nn::landmarks::fc_lstm::{LandmarkGeneratorConfig, LandmarkNormalizer};
use fc4dfs::nn::landmarks::{ModelSpec, Variant};
use fc4dfs::train::lstm::{LandmarkBatchSource, LstmJob, LstmTrainConfig, run_job};
use fc4dfs::train::sources::{
    fit_normalizer, landmark_source, sequences_of, sequences_with_variations_of,
    split_for_validation,
};

/// `fc4dfs train <model>`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(subcommand)]
    pub command: TrainCommand,
}

/// Which model to train.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// The landmark generator (FC-LSTM) or its ablation variants.
    Lstm(TrainLstmArgs),
    /// The mesh decoder (MIADNet) or its ablation variants.
    Decoder(super::train_decoder::TrainDecoderArgs),
    /// The expression classifier used by the CA metric.
    Classifier(super::train_decoder::TrainClassifierArgs),
}

/// The landmark generator variant, as a command-line value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VariantArg {
    Fc,
    Lstm,
    Mlp,
}

impl From<VariantArg> for Variant {
    fn from(v: VariantArg) -> Self {
        match v {
            VariantArg::Fc => Variant::Fc,
            VariantArg::Lstm => Variant::Lstm,
            VariantArg::Mlp => Variant::Mlp,
        }
    }
}

/// `fc4dfs train lstm` flags.
#[derive(Debug, Args)]
pub struct TrainLstmArgs {
    /// Dataset directory (`data synth` / `data import-coma` output).
    #[arg(long, env = "FC4DFS_DATA")]
    pub data: PathBuf,
    /// Bundle directory the trained generator is written into.
    #[arg(long, env = "FC4DFS_BUNDLE")]
    pub bundle: PathBuf,
    /// fc (FC-LSTM), lstm (standard LSTM cell) or mlp (per-frame regression).
    #[arg(long, env = "FC4DFS_LSTM_VARIANT", value_enum, default_value = "fc")]
    pub variant: VariantArg,
    /// W in L1(lm) + W * L1(m); 0 turns the temporal loss off.
    #[arg(long, env = "FC4DFS_LSTM_TEMPORAL_WEIGHT", default_value_t = 0.3)]
    pub temporal_weight: f32,
    /// Training epochs (each visits every training sequence once).
    #[arg(long, env = "FC4DFS_LSTM_EPOCHS", default_value_t = LstmTrainConfig::default().epochs)]
    pub epochs: usize,
    /// Seed of the initial weights and the per-epoch shuffles and lengths.
    #[arg(long, env = "FC4DFS_LSTM_SEED", default_value_t = 0)]
    pub seed: u64,
    /// Peak learning rate (cosine decay to 5% of it).
    #[arg(long, env = "FC4DFS_LSTM_LR", default_value_t = LstmTrainConfig::default().lr)]
    pub lr: f64,
    /// Sequences per batch.
    #[arg(long, env = "FC4DFS_LSTM_BATCH", default_value_t = LstmTrainConfig::default().batch_size)]
    pub batch: usize,
    /// Shortest training length in frames.
    #[arg(long, env = "FC4DFS_LSTM_MIN_FRAMES", default_value_t = LstmTrainConfig::default().min_frames)]
    pub min_frames: usize,
    /// Longest training length in frames.
    #[arg(long, env = "FC4DFS_LSTM_MAX_FRAMES", default_value_t = LstmTrainConfig::default().max_frames)]
    pub max_frames: usize,
    /// LSTM hidden width.
    #[arg(long, env = "FC4DFS_LSTM_HIDDEN", default_value_t = LandmarkGeneratorConfig::default().hidden)]
    pub hidden: usize,
    /// Stacked LSTM layers.
    #[arg(long, env = "FC4DFS_LSTM_LAYERS", default_value_t = LandmarkGeneratorConfig::default().layers)]
    pub layers: usize,
    /// Output weights file (default: see the module docs).
    #[arg(long, env = "FC4DFS_LSTM_OUT")]
    pub out: Option<PathBuf>,
    /// Checkpoint directory (default: <bundle>/checkpoints/lm_<variant>_tw<W>).
    #[arg(long, env = "FC4DFS_LSTM_CHECKPOINTS")]
    pub checkpoints: Option<PathBuf>,
    /// Ignore an existing checkpoint and start from scratch.
    #[arg(long, env = "FC4DFS_LSTM_FRESH")]
    pub fresh: bool,
    /// Train a generator of label and profile only, on the pure sequences (no controls, no
    /// varied or mixed sequences): the model of the bundles before DESIGN section 10.
    #[arg(long, env = "FC4DFS_LSTM_NO_CONTROLS")]
    pub no_controls: bool,
}

/// The training and validation sources for `train lstm`, already normalised.
pub struct LstmSources {
    pub train: Box<dyn LandmarkBatchSource>,
    pub val: Option<Box<dyn LandmarkBatchSource>>,
    pub normalizer: LandmarkNormalizer,
    /// Label names in index order.
    pub labels: Vec<String>,
    /// The training sequences' control statistics, when the generator takes controls.
    pub controls: Option<ControlStats>,
}

/// Runs `fc4dfs train ...`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    match args.command {
        TrainCommand::Lstm(a) => run_lstm(a),
        TrainCommand::Decoder(a) => super::train_decoder::run_decoder(a),
        TrainCommand::Classifier(a) => super::train_decoder::run_classifier(a),
    }
}

/// Runs `fc4dfs train lstm`.
pub fn run_lstm(args: TrainLstmArgs) -> anyhow::Result<()> {
    let sources = open_sources(&args)?;
    run_lstm_with(&args, sources)
}

/// Opens the dataset: the normaliser is fitted on the training identities' neutral landmarks;
/// training uses the training split less its last tenth of identities, which is held out for
/// validation (the test identities are never seen while training).
fn open_sources(args: &TrainLstmArgs) -> anyhow::Result<LstmSources> {
    let ds = Arc::new(
        Dataset::open(&args.data)
            .with_context(|| format!("cannot open dataset {}", args.data.display()))?,
    );
    let (train_ids, val_ids) = split_for_validation(&ds);
    let normalizer = fit_normalizer(&ds, &train_ids)?;
    let train_seqs = if args.no_controls {
        sequences_of(&ds, &train_ids)
    } else {
        sequences_with_variations_of(&ds, &train_ids)
    };
    let controls = if args.no_controls {
        None
    } else {
        let draw = read_manifest(&args.data)
            .ok()
            .and_then(|m| m.motion)
            .unwrap_or_else(|| {
                tracing::warn!(
                    "the dataset's manifest records no motion ranges; seeds draw from the defaults"
                );
                MotionConfig::default()
            });
        ds.control_stats(&train_seqs, draw)
    };
    if !args.no_controls && controls.is_none() {
        tracing::warn!(
            "the dataset records no controls: training a generator of label and profile only"
        );
    }
    let train = landmark_source(&ds, train_seqs, normalizer);
    // validation on the pure grid, as before the controls, so that its curve stays comparable
    let val = (!val_ids.is_empty())
        .then(|| landmark_source(&ds, sequences_of(&ds, &val_ids), normalizer));
    Ok(LstmSources {
        train,
        val,
        normalizer,
        labels: ds.labels().to_vec(),
        controls,
    })
}

/// Trains with given sources and writes the outputs.
pub fn run_lstm_with(args: &TrainLstmArgs, mut sources: LstmSources) -> anyhow::Result<()> {
    let variant = Variant::from(args.variant);
    let config = LandmarkGeneratorConfig {
        n_labels: sources.labels.len().max(1),
        hidden: args.hidden,
        layers: args.layers,
        controls: sources.controls.clone(),
        ..LandmarkGeneratorConfig::default()
    };
    let train = LstmTrainConfig {
        epochs: args.epochs,
        batch_size: args.batch,
        lr: args.lr,
        temporal_weight: args.temporal_weight,
        seed: args.seed,
        min_frames: args.min_frames,
        max_frames: args.max_frames,
        ..LstmTrainConfig::default()
    };
    let mut tag = run_tag(variant, args.temporal_weight);
    if config.controls.is_some() {
        tag.push_str("_ctl");
    }
    let job = LstmJob {
        spec: ModelSpec {
            variant,
            config,
            normalizer: Some(sources.normalizer),
        },
        train,
        checkpoint_dir: args
            .checkpoints
            .clone()
            .unwrap_or_else(|| args.bundle.join("checkpoints").join(&tag)),
        resume: !args.fresh,
        out_weights: args
            .out
            .clone()
            .unwrap_or_else(|| default_output(&args.bundle, variant, args.temporal_weight)),
        labels: sources.labels.clone(),
        progress: None,
    };
    let val = sources
        .val
        .as_mut()
        .map(|v| v.as_mut() as &mut dyn LandmarkBatchSource);
    let out = run_job(&job, sources.train.as_mut(), val)
        .with_context(|| format!("training {variant} failed"))?;
    tracing::info!(
        "wrote {}, {}, {}",
        out.weights.display(),
        out.spec.display(),
        out.history_path.display()
    );
    Ok(())
}

/// `lm_<variant>_tw<W>` (W with the point dropped: 0.3 -> `tw0p3`).
fn run_tag(variant: Variant, temporal_weight: f32) -> String {
    format!(
        "lm_{variant}_tw{}",
        temporal_weight.to_string().replace('.', "p")
    )
}

/// `<bundle>/fc_lstm.safetensors` for the default model, else `<bundle>/ablations/<tag>.safetensors`.
fn default_output(bundle: &Path, variant: Variant, temporal_weight: f32) -> PathBuf {
    if variant == Variant::Fc && (temporal_weight - 0.3).abs() < 1e-6 {
        bundle.join("fc_lstm.safetensors")
    } else {
        bundle
            .join("ablations")
            .join(format!("{}.safetensors", run_tag(variant, temporal_weight)))
    }
}
