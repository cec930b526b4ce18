//! `fc4dfs train decoder` and `fc4dfs train classifier`: the mesh decoder and the CA classifier,
//! trained on a dataset's training identities, written into a bundle.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::{Args, ValueEnum};
use rand::Rng;

use fc4dfs::bundle::Topology;
use fc4dfs::bundle::model::{self as bmodel, DecoderSection};
use fc4dfs::data::{Dataset, Split};
use fc4dfs::face_model::DeformationTransfer;
use fc4dfs::mesh::Mesh;
use fc4dfs::mesh::laplacian::UniformLaplacian;
use fc4dfs::nn::classifier::{self, ClassifierBatch, ClassifierConfig, ClassifierTrainConfig};
use fc4dfs::nn::decoders::MeshDecoder;
use fc4dfs::nn::decoders::linear_map::{IdentityCode, LinearMapFit, identity_features};
use fc4dfs::nn::decoders::miadnet::{
    LinearPrior, MiadConfig, MiadNet, PriorTransferConfig, TransferredMap, Variant, install_prior,
    install_prior_transfer,
};
use fc4dfs::nn::decoders::pca::PcaConfig;
use fc4dfs::nn::landmarks::fc_lstm::LandmarkNormalizer;
use fc4dfs::train::decoder::{
    DecoderLoss, DecoderTrainConfig, FrameBatchSource, LossConfig, LrSchedule, displacement_scales,
    fit_pca, train_decoder, vertex_loss_weights,
};
use fc4dfs::train::sources::{
    DatasetFrames, append_displacements, bundle_normalizer, sequences_of, training_identities,
};

/// Decoder variants on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DecoderVariantArg {
    Miad,
    S2d,
    #[value(name = "s2d-lmn")]
    S2dLmn,
    #[value(name = "s2d-meshn")]
    S2dMeshn,
    /// MIADNet over a frozen linear prior (the default bundle's decoder).
    #[value(name = "miad-lp")]
    MiadLp,
    Pca,
}

/// How `miad-lp`'s linear prior is fitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PriorArg {
    /// Reduced-rank ridge regression of vertex on landmark displacements (`nn::linear_map`).
    Regression,
    /// The `pca` baseline's map (a joint PCA read off from the landmarks).
    Pca,
}

/// Learning-rate schedules on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LrScheduleArg {
    /// Multiplied by `--lr-decay` after every epoch (the paper).
    Exponential,
    /// Per-step cosine from `--lr` to `--lr-min-ratio` of it.
    Cosine,
}

impl From<DecoderVariantArg> for Variant {
    fn from(v: DecoderVariantArg) -> Self {
        match v {
            DecoderVariantArg::Miad => Variant::Miad,
            DecoderVariantArg::S2d => Variant::S2d,
            DecoderVariantArg::S2dLmn => Variant::S2dLmn,
            DecoderVariantArg::S2dMeshn => Variant::S2dMeshn,
            DecoderVariantArg::MiadLp => Variant::MiadLp,
            DecoderVariantArg::Pca => Variant::Pca,
        }
    }
}

/// `fc4dfs train decoder`.
#[derive(Debug, Args)]
pub struct TrainDecoderArgs {
    /// Dataset directory (`data synth` or `data import-coma`).
    #[arg(long, env = "FC4DFS_DATA")]
    pub data: PathBuf,
    /// Bundle directory holding `topology.safetensors` and the landmark normaliser.
    #[arg(long, env = "FC4DFS_BUNDLE")]
    pub bundle: PathBuf,
    #[arg(
        long,
        value_enum,
        default_value = "miad-lp",
        env = "FC4DFS_DECODER_VARIANT"
    )]
    pub variant: DecoderVariantArg,
    /// Identity fold (0..4) for cross-validation; omitted: the train/test split.
    #[arg(long, env = "FC4DFS_DECODER_FOLD")]
    pub fold: Option<usize>,
    #[arg(long, default_value_t = 20, env = "FC4DFS_DECODER_EPOCHS")]
    pub epochs: usize,
    #[arg(long, default_value_t = 100, env = "FC4DFS_DECODER_STEPS")]
    pub steps_per_epoch: usize,
    /// Frames per optimisation step.
    #[arg(long, default_value_t = 16, env = "FC4DFS_DECODER_FRAMES")]
    pub frames_per_batch: usize,
    /// Sequences (identity x expression) each step draws its frames from.
    #[arg(long, default_value_t = 4, env = "FC4DFS_DECODER_SEQUENCES")]
    pub sequences_per_batch: usize,
    #[arg(long, default_value_t = 1e-3, env = "FC4DFS_DECODER_LR")]
    pub lr: f64,
    /// The learning rate is multiplied by this after every epoch (`--lr-schedule exponential`).
    #[arg(long, default_value_t = 0.99, env = "FC4DFS_DECODER_LR_DECAY")]
    pub lr_decay: f64,
    #[arg(
        long,
        value_enum,
        default_value = "exponential",
        env = "FC4DFS_DECODER_LR_SCHEDULE"
    )]
    pub lr_schedule: LrScheduleArg,
    /// Where the cosine schedule ends, as a share of `--lr`.
    #[arg(long, default_value_t = 0.02, env = "FC4DFS_DECODER_LR_MIN_RATIO")]
    pub lr_min_ratio: f64,
    /// Weight of the smoothness term (L1 on the uniform Laplacian of the displacement error);
    /// 0 is the paper's loss.
    #[arg(long, default_value_t = 0.0, env = "FC4DFS_DECODER_LAPLACIAN_WEIGHT")]
    pub laplacian_weight: f32,
    /// `pca`, and `miad-lp`'s linear prior: principal components kept.
    #[arg(long, default_value_t = PcaConfig::default().components, env = "FC4DFS_DECODER_PRIOR_COMPONENTS")]
    pub prior_components: usize,
    /// `pca` and `miad-lp`: ridge strength of the landmark fit, relative to the mean diagonal.
    #[arg(long, default_value_t = PcaConfig::default().ridge, env = "FC4DFS_DECODER_PRIOR_RIDGE")]
    pub prior_ridge: f64,
    /// `miad-lp`: batches of `--frames-per-batch` frames the prior is fitted on (with the
    /// run's seed; `--prior pca` with this many is the same fit as `--variant pca
    /// --steps-per-epoch` this many).
    #[arg(long, default_value_t = 1000, env = "FC4DFS_DECODER_PRIOR_BATCHES")]
    pub prior_batches: usize,
    /// `miad-lp`: how the linear prior is fitted.
    #[arg(
        long,
        value_enum,
        default_value = "regression",
        env = "FC4DFS_DECODER_PRIOR"
    )]
    pub prior: PriorArg,
    /// `miad-lp` with `--prior regression`: identity modes of the prior (the training
    /// neutrals' principal directions its map is bilinear in; 0 = one map for every face).
    #[arg(long, default_value_t = 0, env = "FC4DFS_DECODER_PRIOR_IDENTITY_MODES")]
    pub prior_identity_modes: usize,
    /// `miad-lp` with `--prior regression`: the weight `beta` of the prior's transferred share
    /// (0 = none): a second map fitted on the training displacements carried back onto the
    /// template by deformation transfer and carried onto each neutral the same way, blended
    /// as `(1 - beta) prior + beta transferred` (`miadnet::TransferredMap`).
    #[arg(
        long,
        default_value_t = 0.0,
        env = "FC4DFS_DECODER_PRIOR_TRANSFER_BLEND"
    )]
    pub prior_transfer_blend: f32,
    /// Seeds the batches, the prior's frames and the network's initial weights: one machine
    /// gives the same weights for the same seed.
    #[arg(long, default_value_t = 0, env = "FC4DFS_DECODER_SEED")]
    pub seed: u64,
    /// Output weights; default `<bundle>/miadnet.safetensors` for `miad-lp` on the train split,
    /// else `<bundle>/ablations/dec_<variant>_<train|foldK>.safetensors`.
    #[arg(long, env = "FC4DFS_DECODER_OUT")]
    pub out: Option<PathBuf>,
    /// Start over instead of resuming from the checkpoint.
    #[arg(long, env = "FC4DFS_DECODER_FRESH")]
    pub fresh: bool,
}

/// `fc4dfs train classifier`.
#[derive(Debug, Args)]
pub struct TrainClassifierArgs {
    #[arg(long, env = "FC4DFS_DATA")]
    pub data: PathBuf,
    #[arg(long, env = "FC4DFS_BUNDLE")]
    pub bundle: PathBuf,
    #[arg(long, default_value_t = 1500, env = "FC4DFS_CLASSIFIER_STEPS")]
    pub steps: usize,
    #[arg(long, default_value_t = 3e-3, env = "FC4DFS_CLASSIFIER_LR")]
    pub lr: f64,
    #[arg(long, default_value_t = 32, env = "FC4DFS_CLASSIFIER_BATCH")]
    pub batch: usize,
    /// Seeds the batches and the initial weights: one machine gives the same weights for the
    /// same seed.
    #[arg(long, default_value_t = 0, env = "FC4DFS_CLASSIFIER_SEED")]
    pub seed: u64,
}

/// The output conv's initial weights are scaled by this, so that a fresh decoder starts near
/// zero displacement (the neutral). Before the output scale existed, the default Xavier init
/// gave first outputs about 25x the data's typical displacement, and a short run spent most of
/// its steps unlearning them.
const OUTPUT_INIT_SCALE: f64 = 0.1;

/// Batches drawn (before training, from their own seed) to measure the decoder's
/// input and output scales.
const SCALE_BATCHES: usize = 24;
const SCALE_SEED: u64 = 0x5ca1e;
/// Mixed into the run's seed for the network's initial weights (decoder and classifier), so
/// that they are not drawn from the same stream as the batches.
const INIT_SEED: u64 = 0x1417;

/// Scales the output conv's initial weights (0: the conv and its bias start at zero).
fn shrink_output_layer(varmap: &candle_nn::VarMap, scale: f64) -> anyhow::Result<()> {
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("decoder variables are poisoned"))?;
    let weight = vars
        .get("out.weight")
        .ok_or_else(|| anyhow::anyhow!("decoder has no `out.weight`"))?;
    weight.set(&(weight.as_tensor() * scale)?)?;
    if scale == 0.0
        && let Some(bias) = vars.get("out.bias")
    {
        bias.set(&bias.as_tensor().zeros_like()?)?;
    }
    Ok(())
}

/// The PCA settings of `--variant pca` and of `miad-lp`'s prior.
fn pca_config(args: &TrainDecoderArgs) -> anyhow::Result<PcaConfig> {
    anyhow::ensure!(
        args.prior_components > 0,
        "--prior-components must be positive"
    );
    anyhow::ensure!(
        args.prior_ridge.is_finite() && args.prior_ridge >= 0.0,
        "--prior-ridge must be finite and non-negative"
    );
    Ok(PcaConfig {
        components: args.prior_components,
        ridge: args.prior_ridge,
        ..PcaConfig::default()
    })
}

/// A fitted `miad-lp` prior: `[mu_L, C, B, mu_M]` and the identity code its inputs use.
struct FittedPrior {
    parts: [candle_core::Tensor; 4],
    identity: Option<IdentityCode>,
    transfer: Option<TransferredMap>,
}

/// The identity code of `--prior-identity-modes` modes over the training identities' neutrals
/// (normalised), or `None` for 0 modes.
fn fit_identity_code(
    args: &TrainDecoderArgs,
    ds: &Dataset,
    identities: &[usize],
    norm: &LandmarkNormalizer,
) -> anyhow::Result<Option<IdentityCode>> {
    if args.prior_identity_modes == 0 {
        return Ok(None);
    }
    anyhow::ensure!(
        args.prior == PriorArg::Regression,
        "--prior-identity-modes needs --prior regression"
    );
    let neutrals = identities
        .iter()
        .map(|&id| Ok(norm.normalize_flat(&ds.neutral(id)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Some(IdentityCode::fit(
        &neutrals,
        args.prior_identity_modes,
    )?))
}

/// The `miad-lp` linear prior, fitted on `--prior-batches` batches of the run's training
/// frames drawn with the run's seed, as `[mu_L, C, B, mu_M]` (see `nn::decoders::linear_map`),
/// bilinear in the landmarks and `identity`'s code when given.
fn fit_prior(
    args: &TrainDecoderArgs,
    source: &mut dyn FrameBatchSource,
    topology: &Topology,
    identity: Option<IdentityCode>,
    norm: &LandmarkNormalizer,
) -> anyhow::Result<FittedPrior> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let config = pca_config(args)?;
    let started = std::time::Instant::now();
    let (vertices, landmarks) = (topology.template.vertices.len(), topology.landmarks.len());
    let carry_back = transfer_template(args, norm, topology, identity.as_ref())?;
    let mut transfer = None;
    let parts = match args.prior {
        PriorArg::Pca => fit_pca(
            source,
            &mut rng,
            config,
            vertices,
            landmarks,
            args.prior_batches,
            args.frames_per_batch,
        )?
        .linear_parts()?,
        PriorArg::Regression => {
            let groups = 1 + identity.as_ref().map_or(0, IdentityCode::modes);
            let mut fit = LinearMapFit::new(3 * landmarks * groups, 3 * vertices)?;
            let mut back = carry_back
                .as_ref()
                .map(|_| LinearMapFit::new(3 * landmarks, 3 * vertices))
                .transpose()?;
            for _ in 0..args.prior_batches {
                let b = source.batch(&mut rng, args.frames_per_batch)?;
                b.check(vertices, landmarks)?;
                let delta = b.delta_lm.reshape((b.frames(), 3 * landmarks))?;
                if let (Some(fit), Some((dt, template))) = (back.as_mut(), carry_back.as_ref()) {
                    fit.push(&delta, &carried_back(dt, template, &b)?)?;
                }
                let x = match &identity {
                    Some(code) => identity_features(&delta, &code.code(&b.neutral)?)?,
                    None => delta,
                };
                fit.push(&x, &b.target_disp)?;
            }
            if let (Some(back), Some((_, template))) = (back, carry_back.as_ref()) {
                let parts = back.fit(config.components, config.ridge)?;
                transfer = Some(TransferredMap::from_parts(
                    parts,
                    template,
                    args.prior_transfer_blend,
                )?);
            }
            fit.fit(config.components, config.ridge)?
        }
    };
    tracing::info!(
        prior = ?args.prior,
        components = parts[1].dims().get(1).copied().unwrap_or(0),
        identity_modes = identity.as_ref().map_or(0, IdentityCode::modes),
        seconds = started.elapsed().as_secs_f64(),
        "linear prior fitted"
    );
    Ok(FittedPrior {
        parts,
        identity,
        transfer,
    })
}

/// With `--prior-transfer-blend`: the normalised template (the transferred map's generic face)
/// and a deformation transfer over its triangles whose factorisation every batch reuses.
fn transfer_template(
    args: &TrainDecoderArgs,
    norm: &LandmarkNormalizer,
    topology: &Topology,
    identity: Option<&IdentityCode>,
) -> anyhow::Result<Option<(DeformationTransfer, Mesh)>> {
    let blend = args.prior_transfer_blend;
    if blend == 0.0 {
        return Ok(None);
    }
    anyhow::ensure!(
        blend > 0.0 && blend <= 1.0,
        "--prior-transfer-blend must be in [0, 1], got {blend}"
    );
    anyhow::ensure!(
        args.prior == PriorArg::Regression && identity.is_none(),
        "--prior-transfer-blend needs --prior regression without identity modes"
    );
    let template = Mesh::new(
        topology
            .template
            .vertices
            .iter()
            .map(|&p| norm.normalize(p))
            .collect(),
        topology.template.faces.clone(),
    );
    let dt = DeformationTransfer::new(&template, &[])?;
    Ok(Some((dt, template)))
}

/// A batch's displacements carried back from its identity onto the template `[T, 3V]`.
fn carried_back(
    dt: &DeformationTransfer,
    template: &Mesh,
    b: &fc4dfs::train::decoder::FrameBatch,
) -> anyhow::Result<candle_core::Tensor> {
    let points = |t: &candle_core::Tensor| -> anyhow::Result<Vec<[f32; 3]>> {
        Ok(fc4dfs::mesh::rows3(&t.flatten_all()?.to_vec1::<f32>()?))
    };
    let neutral = Mesh::new(points(&b.neutral)?, template.faces.clone());
    let frames = b.frames();
    let v = template.vertices.len();
    let all = points(&b.target_disp)?;
    let shapes: Vec<Vec<[f32; 3]>> = all.chunks_exact(v).map(<[_]>::to_vec).collect();
    let back = dt
        .rebased(&neutral, &shapes)?
        .transfer_all(&template.vertices)?;
    let data: Vec<f32> = back.into_iter().flatten().flatten().collect();
    Ok(candle_core::Tensor::from_vec(
        data,
        (frames, 3 * v),
        &candle_core::Device::Cpu,
    )?)
}

fn decoder_output(args: &TrainDecoderArgs, variant: Variant) -> PathBuf {
    if let Some(out) = &args.out {
        return out.clone();
    }
    match (variant, args.fold) {
        (Variant::MiadLp, None) => args.bundle.join(bmodel::MIADNET_FILE),
        (v, fold) => args.bundle.join("ablations").join(format!(
            "dec_{}_{}.safetensors",
            v.as_str(),
            fold.map_or("train".to_string(), |k| format!("fold{k}"))
        )),
    }
}

/// Runs `fc4dfs train decoder`.
pub fn run_decoder(args: TrainDecoderArgs) -> anyhow::Result<()> {
    let variant = Variant::from(args.variant);
    if let Some(k) = args.fold {
        anyhow::ensure!(k < 4, "--fold must be 0..=3, got {k}");
    }
    let ds = Arc::new(
        Dataset::open(&args.data)
            .with_context(|| format!("cannot open dataset {}", args.data.display()))?,
    );
    let topo_path = args.bundle.join(bmodel::TOPOLOGY_FILE);
    let topology = Topology::load(&topo_path)?;
    anyhow::ensure!(
        topology.template.vertices.len() == ds.template().vertices.len(),
        "the bundle's template has {} vertices, the dataset {}",
        topology.template.vertices.len(),
        ds.template().vertices.len()
    );
    let norm = bundle_normalizer(&args.bundle, &ds)?;
    let ids = training_identities(&ds, args.fold);
    let sequences = sequences_of(&ds, &ids);
    let identity_code = fit_identity_code(&args, &ds, &ids, &norm)?;
    let mut source = DatasetFrames::new(Arc::clone(&ds), sequences, norm);
    let out = decoder_output(&args, variant);
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let started = std::time::Instant::now();
    let section = if variant == Variant::Pca {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
        let pca = fit_pca(
            &mut source,
            &mut rng,
            pca_config(&args)?,
            topology.template.vertices.len(),
            topology.landmarks.len(),
            args.steps_per_epoch,
            args.frames_per_batch,
        )?;
        pca.save(&out)?;
        DecoderSection {
            variant,
            config: None,
        }
    } else {
        let prior = if variant.uses_linear_prior() {
            Some(fit_prior(
                &args,
                &mut source,
                &topology,
                identity_code,
                &norm,
            )?)
        } else {
            None
        };
        let hierarchy = Arc::new(bmodel::hierarchy_of(&topology).map_err(anyhow::Error::msg)?);
        // with a prior, the network's output scale is the RMS of the residual over it
        let baseline = prior
            .as_ref()
            .map(|p| {
                let prior = LinearPrior::from_parts(p.parts.clone(), p.identity.clone())?;
                match &p.transfer {
                    Some(map) => prior.with_transfer(map.clone()),
                    None => Ok(prior),
                }
            })
            .transpose()?;
        let mut scale_rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ SCALE_SEED);
        let (input_scale, output_scale) = displacement_scales(
            &mut source,
            &mut scale_rng,
            SCALE_BATCHES,
            args.frames_per_batch,
            baseline.as_ref().map(|p| p as &dyn MeshDecoder),
        )?;
        tracing::info!(
            input_scale,
            output_scale,
            "decoder displacement scales (normalised units; output: of the residual over the prior, if any)"
        );
        let config = MiadConfig {
            input_scale,
            output_scale,
            prior_components: prior
                .as_ref()
                .map_or(0, |p| p.parts[1].dims().get(1).copied().unwrap_or(0)),
            prior_identity_modes: prior
                .as_ref()
                .and_then(|p| p.identity.as_ref())
                .map_or(0, IdentityCode::modes),
            prior_transfer: prior.as_ref().and_then(|p| p.transfer.as_ref()).map(|_| {
                PriorTransferConfig {
                    blend: args.prior_transfer_blend,
                    faces: topology.template.faces.len(),
                }
            }),
            ..MiadConfig::for_variant(variant)
        };
        let (model, mut varmap) =
            MiadNet::fresh_seeded(config.clone(), hierarchy, args.seed ^ INIT_SEED)?;
        match &prior {
            // the residual starts at exactly zero: a fresh miad-lp is its linear prior
            Some(FittedPrior {
                parts: [a, b, c, d],
                identity,
                transfer,
            }) => {
                install_prior(&varmap, [a, b, c, d], identity.as_ref())?;
                if let Some(map) = transfer {
                    install_prior_transfer(&varmap, map)?;
                }
                shrink_output_layer(&varmap, 0.0)?;
            }
            None => shrink_output_layer(&varmap, OUTPUT_INIT_SCALE)?,
        }
        let template_n = source.norm_all(&topology.template.vertices);
        let lm_n = source.landmarks(&template_n);
        let loss_cfg = LossConfig {
            laplacian_weight: args.laplacian_weight,
            ..LossConfig::default()
        };
        let weights = vertex_loss_weights(&template_n, &lm_n, loss_cfg.weight_floor);
        let mut loss = DecoderLoss::new(&weights, loss_cfg)?;
        if args.laplacian_weight > 0.0 {
            let lap = UniformLaplacian::new(template_n.len(), &topology.template.faces);
            loss = loss.with_laplacian(&lap)?;
        }
        let train_cfg = DecoderTrainConfig {
            epochs: args.epochs,
            steps_per_epoch: args.steps_per_epoch,
            frames_per_batch: args.frames_per_batch,
            sequences_per_batch: args.sequences_per_batch,
            learning_rate: args.lr,
            lr_decay: args.lr_decay,
            lr_schedule: match args.lr_schedule {
                LrScheduleArg::Exponential => LrSchedule::Exponential,
                LrScheduleArg::Cosine => LrSchedule::Cosine,
            },
            lr_min_ratio: args.lr_min_ratio,
            loss: loss_cfg,
            seed: args.seed,
            progress: fc4dfs::train::progress::on_terminal(),
            run: run_settings(&args, &config, &loss_cfg),
        };
        let ckpt = args.bundle.join("checkpoints").join(
            out.file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "decoder".into()),
        );
        if args.fresh && ckpt.exists() {
            std::fs::remove_dir_all(&ckpt)?;
        }
        let report = train_decoder(
            &model,
            &mut varmap,
            &mut source,
            &loss,
            &train_cfg,
            Some(&ckpt),
        )?;
        MiadNet::save(&varmap, &out)?;
        let history = out.with_extension("history.json");
        let record = serde_json::json!({
            "history": report.history,
            "resumed_from_epoch": report.resumed_from_epoch,
            "seconds": report.seconds,
            "train": train_cfg,
        });
        fc4dfs::files::write_json(&history, &record)?;
        DecoderSection {
            variant,
            config: Some(config),
        }
    };
    let spec_path = out.with_extension("json");
    fc4dfs::files::write_json(&spec_path, &section)?;
    tracing::info!(
        out = %out.display(),
        seconds = started.elapsed().as_secs_f64(),
        "decoder trained"
    );
    Ok(())
}

use rand::SeedableRng;

/// Landmark-displacement sequences of the training identities, one length per batch.
fn classifier_batch(
    ds: &Dataset,
    sequences: &[usize],
    norm: &LandmarkNormalizer,
    rng: &mut rand_chacha::ChaCha8Rng,
    batch: usize,
) -> anyhow::Result<ClassifierBatch> {
    let n = rng.random_range(16..=48);
    let mut data = Vec::with_capacity(batch * n * 68 * 3);
    let mut labels = Vec::with_capacity(batch);
    for _ in 0..batch {
        let seq = sequences[rng.random_range(0..sequences.len())];
        let lms = ds.sample_landmarks(seq, n)?;
        append_displacements(&mut data, &lms, norm);
        labels.push(ds.sequences()[seq].label as u32);
    }
    let dev = candle_core::Device::Cpu;
    let l = ds.landmark_ids().len();
    Ok(ClassifierBatch {
        disp: candle_core::Tensor::from_vec(data, (batch, n, l * 3), &dev)?,
        labels: candle_core::Tensor::new(labels.as_slice(), &dev)?,
    })
}

/// What a `train decoder` run is, for its checkpoint (`DecoderTrainConfig::run`): a rerun
/// resumes the checkpoint only with the same network (its config holds the measured scales),
/// fold, prior, batches, loss and seed; the epochs and the learning-rate schedule may change.
fn run_settings(
    args: &TrainDecoderArgs,
    config: &MiadConfig,
    loss: &LossConfig,
) -> serde_json::Value {
    serde_json::json!({
        "network": config,
        "fold": args.fold,
        "prior": {
            "kind": format!("{:?}", args.prior),
            "components": args.prior_components,
            "ridge": args.prior_ridge,
            "batches": args.prior_batches,
            "identity_modes": args.prior_identity_modes,
            "transfer_blend": args.prior_transfer_blend,
        },
        "batches": {
            "frames": args.frames_per_batch,
            "sequences": args.sequences_per_batch,
        },
        "loss": loss,
        "seed": args.seed,
    })
}

/// Runs `fc4dfs train classifier`.
pub fn run_classifier(args: TrainClassifierArgs) -> anyhow::Result<()> {
    let ds = Dataset::open(&args.data)
        .with_context(|| format!("cannot open dataset {}", args.data.display()))?;
    let norm = bundle_normalizer(&args.bundle, &ds)?;
    let sequences = ds.split(Split::Train);
    anyhow::ensure!(
        !sequences.is_empty(),
        "the dataset has no training sequences"
    );
    let cfg = ClassifierConfig {
        landmark_count: ds.landmark_ids().len(),
        n_labels: ds.labels().len(),
        ..ClassifierConfig::default()
    };
    let (model, varmap) = classifier::build(&cfg, args.seed ^ INIT_SEED)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let train_cfg = ClassifierTrainConfig {
        steps: args.steps,
        lr: args.lr,
    };
    let started = std::time::Instant::now();
    let losses = classifier::train(
        &model,
        &varmap,
        &train_cfg,
        |_| {
            classifier_batch(&ds, &sequences, &norm, &mut rng, args.batch)
                .map_err(candle_core::Error::wrap)
        },
        |step, loss| {
            if step % 100 == 0 {
                tracing::info!(step, loss, "classifier");
            }
        },
    )?;
    std::fs::create_dir_all(&args.bundle)?;
    let out = args.bundle.join(bmodel::CLASSIFIER_FILE);
    varmap.save(&out)?;
    fc4dfs::files::write_json(
        &out.with_extension("json"),
        &serde_json::json!({
            "config": cfg,
            "train": train_cfg,
            "seed": args.seed,
            "final_loss": losses.last(),
            "seconds": started.elapsed().as_secs_f64(),
        }),
    )?;
    tracing::info!(out = %out.display(), seconds = started.elapsed().as_secs_f64(), "classifier trained");
    Ok(())
}
