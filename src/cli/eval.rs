//! `fc4dfs eval`: the paper's tables on the held-out identities as Markdown, JSON and PNG: Table 1 (end to end), Table 2 (decoder cross-validation) and Table 3 (landmark-generator ablation).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};

use fc4dfs::bundle::model::{DecoderSection, ModelBundle, load_decoder_file};
use fc4dfs::data::{Dataset, Profile, Split};
use fc4dfs::eval::decoder_cv::{
    AllFolds, CvConfig, CvRow, FoldId, cv_markdown, cv_quality_markdown, error_colors,
    evaluate_fold, frame_errors, heatmap_sequence,
};
use fc4dfs::eval::e2e::{
    E2eConfig, E2ePipeline, LandmarkSource, bundle_pipelines, e2e_markdown, evaluate_pipelines,
};
use fc4dfs::eval::lstm_ablation::{LstmEvalConfig, NamedGenerator, evaluate_lstm, lstm_markdown};
use fc4dfs::eval::metrics::mm_per_unit;
use fc4dfs::eval::plot::{PALETTE, PlotSpec, Series, line_plot};
use fc4dfs::nn::lstm_baselines::LandmarkModel;
use fc4dfs::nn::miadnet::MeshDecoder;
use fc4dfs::pipeline::{BundleGenerator, GenerateParams, OutputKind};
use fc4dfs::render::{Sequence, save_png, sheet_from_sequences};

/// The report tables `eval` can write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Table {
    /// Table 1: whole pipelines (`reports/e2e.*`).
    E2e,
    /// Table 3: landmark generators (`reports/lstm_ablation.*`).
    Lstm,
    /// Table 2: decoder cross-validation (`reports/decoder_cv.*`).
    Decoder,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    #[arg(long, env = "FC4DFS_DATA")]
    pub data: PathBuf,
    /// The bundle; ablation models are read from its `ablations/` folder.
    #[arg(long, default_value = "models/default", env = "FC4DFS_BUNDLE")]
    pub bundle: PathBuf,
    /// The copies every evaluated decoder (the bundle's and the ablations') streams its linear
    /// prior and landmark MLP from: f16 (the default) or f32 (the stored weights as they are).
    #[arg(long, value_enum, default_value_t, env = "FC4DFS_DECODE_PRECISION")]
    pub decode_precision: super::DecodePrecision,
    #[arg(long, default_value = "reports", env = "FC4DFS_REPORTS")]
    pub out: PathBuf,
    /// Which tables to write.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "e2e,lstm,decoder",
        env = "FC4DFS_EVAL_TABLES"
    )]
    pub tables: Vec<Table>,
    /// Sequence lengths of Table 1.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "30,20,60",
        env = "FC4DFS_EVAL_LENGTHS"
    )]
    pub lengths: Vec<usize>,
    /// Sequence lengths of Table 3 (include some outside the training range).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "6,20,25,30,90,120",
        env = "FC4DFS_EVAL_LSTM_LENGTHS"
    )]
    pub lstm_lengths: Vec<usize>,
    /// Table 1's E_mesh and quality are measured on the sequences of this many test identities.
    #[arg(long, default_value_t = 25, env = "FC4DFS_EVAL_MESH_IDENTITIES")]
    pub mesh_identities: usize,
    /// ... at these of the Table 1 lengths (decoding is the cost; empty: every length).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "30",
        env = "FC4DFS_EVAL_MESH_LENGTHS"
    )]
    pub mesh_lengths: Vec<usize>,
    /// Table 2: frames sampled per test sequence.
    #[arg(long, default_value_t = 10, env = "FC4DFS_EVAL_CV_FRAMES")]
    pub cv_frames: usize,
    /// Table 2: every n-th test sequence of a fold.
    #[arg(long, default_value_t = 1, env = "FC4DFS_EVAL_CV_STRIDE")]
    pub cv_stride: usize,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let ds = Dataset::open(&args.data)
        .with_context(|| format!("cannot open dataset {}", args.data.display()))?;
    let generator = super::load_bundle_generator(&args.bundle, args.decode_precision)?;
    std::fs::create_dir_all(&args.out)?;
    provenance(&args, &ds);
    if args.tables.contains(&Table::Lstm) {
        lstm_table(&args, &ds, generator.bundle())?;
    }
    if args.tables.contains(&Table::Decoder) {
        decoder_table(&args, &ds, generator.bundle())?;
    }
    if args.tables.contains(&Table::E2e) {
        e2e_table(&args, &ds, &generator)?;
    }
    Ok(())
}

fn write_json(path: &Path, value: &serde_json::Value) -> anyhow::Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}

/// What produced a report: the git commit, the bundle's manifest and the dataset, read once
/// when `eval` starts (a long run's reports all name the tree it started from).
fn provenance(args: &EvalArgs, ds: &Dataset) -> serde_json::Value {
    static PROVENANCE: std::sync::OnceLock<serde_json::Value> = std::sync::OnceLock::new();
    PROVENANCE.get_or_init(|| read_provenance(args, ds)).clone()
}

fn read_provenance(args: &EvalArgs, ds: &Dataset) -> serde_json::Value {
    let git = |what: &[&str]| {
        std::process::Command::new("git")
            .args(what)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = git(&["rev-parse", "HEAD"]);
    // the reports being written are not what produced them
    let dirty = git(&[
        "status",
        "--porcelain",
        "--untracked-files=no",
        "--",
        ".",
        ":(exclude)reports",
    ])
    .map(|s| !s.is_empty());
    let sha = |path: &Path| {
        std::fs::read(path)
            .ok()
            .map(|b| fc4dfs::bundle::manifest::sha256_hex(&b))
    };
    let data_manifest: Option<serde_json::Value> =
        std::fs::read_to_string(args.data.join("manifest.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
    let seed = data_manifest.as_ref().and_then(|m| m.get("seed").cloned());
    serde_json::json!({
        "git_commit": commit,
        "git_dirty": dirty,
        "bundle": args.bundle.display().to_string(),
        "bundle_manifest_sha256": sha(&args.bundle.join("manifest.json")),
        "decode_precision": args.decode_precision.as_str(),
        "dataset": {
            "dir": args.data.display().to_string(),
            "manifest_sha256": sha(&args.data.join("manifest.json")),
            "seed": seed,
            "identities": ds.identity_count(),
            "sequences": ds.sequences().len(),
            "labels": ds.labels().len(),
            "test_sequences": ds.split(Split::Test).len(),
        },
    })
}

fn bundle_mm(bundle: &ModelBundle) -> anyhow::Result<f32> {
    mm_per_unit(&bundle.manifest.units)
        .ok_or_else(|| anyhow::anyhow!("unknown units {:?}", bundle.manifest.units))
}

/// Landmark generators of Table 3: `(table name, weights file)`, the bundle's own `fc+tl` last.
fn lstm_files(bundle: &Path) -> Vec<(String, PathBuf)> {
    let ab = bundle.join("ablations");
    let mut out: Vec<(String, PathBuf)> = ["mlp", "lstm", "fc"]
        .iter()
        .flat_map(|v| {
            [
                (v.to_string(), ab.join(format!("lm_{v}_tw0.safetensors"))),
                (
                    format!("{v}+tl"),
                    ab.join(format!("lm_{v}_tw0p3.safetensors")),
                ),
            ]
        })
        .filter(|(name, _)| name != "fc+tl")
        .collect();
    out.push((
        "fc+tl".into(),
        bundle.join(fc4dfs::bundle::model::FC_LSTM_FILE),
    ));
    out
}

fn load_generator(path: &Path) -> anyhow::Result<fc4dfs::nn::lstm_baselines::LandmarkGenerator> {
    let model = LandmarkModel::load_files(
        path,
        &path.with_extension("json"),
        &candle_core::Device::Cpu,
    )
    .with_context(|| format!("cannot load landmark generator {}", path.display()))?;
    Ok(model.frozen()?)
}

/// Table 3 both ways: without controls, then (when the data records them) with each test
/// sequence's true controls given, against the control-aware label-mean.
fn controls_markdown(rows: &[fc4dfs::eval::lstm_ablation::LstmRow]) -> String {
    let part = |mode: &str| -> Vec<_> {
        rows.iter()
            .filter(|r| r.controls == mode)
            .cloned()
            .collect()
    };
    let (none, given) = (part("none"), part("given"));
    let mut s = format!(
        "## Without controls\n\nEvery generator at the mean controls (no seed), as a request that sets no control; `label-mean` is the plain mean trajectory.\n\n{}",
        lstm_markdown(&none)
    );
    if !given.is_empty() {
        s.push_str(&format!(
            "## With the true controls given\n\nEvery generator conditioned on each test sequence's true timing, asymmetry and intensity (its real job with controls). `label-mean` here is the control-aware label-mean: per label and profile, the mean of the training trajectories after each is warped in time to the mean timing and divided by its intensity, then warped to the test sequence's timing and scaled by its intensity. Generators trained without controls have no row.\n\n{}",
            lstm_markdown(&given)
        ));
    }
    s
}

fn lstm_table(args: &EvalArgs, ds: &Dataset, bundle: &ModelBundle) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let mut generators = Vec::new();
    let mut missing = Vec::new();
    let mut curves = Vec::new();
    for (name, path) in lstm_files(&args.bundle) {
        if !path.exists() {
            tracing::warn!(variant = %name, path = %path.display(), "landmark generator missing: train it with `fc4dfs train lstm`");
            missing.push(name);
            continue;
        }
        generators.push(NamedGenerator {
            name: name.clone(),
            generator: load_generator(&path)?,
        });
        curves.push((name, path.with_extension("history.json")));
    }
    let cfg = LstmEvalConfig {
        lengths: args.lstm_lengths.clone(),
        fps: 30.0,
        train_lengths: bundle_train_lengths(&args.bundle),
        batch: 128,
    };
    let rows = evaluate_lstm(
        ds,
        &bundle.normalizer,
        bundle_mm(bundle)?,
        &generators,
        &cfg,
    )?;
    let models: Vec<serde_json::Value> = curves
        .iter()
        .map(|(name, h)| training_summary(name, h))
        .collect();
    let unseen: Vec<usize> = cfg
        .lengths
        .iter()
        .copied()
        .filter(|n| !(cfg.train_lengths.0..=cfg.train_lengths.1).contains(n))
        .collect();
    write_json(
        &args.out.join("lstm_ablation.json"),
        &serde_json::json!({"metric": "E_lm", "unit": "mm", "rows": rows,
            "train_lengths": [cfg.train_lengths.0, cfg.train_lengths.1], "missing": missing, "models": models,
            "seconds": started.elapsed().as_secs_f64(), "provenance": provenance(args, ds)}),
    )?;
    let md = format!(
        "# Landmark-generator ablation (paper Table 3 on ICT-4D)\n\nE_lm (mm, mean ± std over every landmark of every generated frame but frame 0) on all {} test sequences of `{}`, at {} fps. Training lengths were {}..={} frames; lengths marked `*` ({:?}) were never seen in training. `+tl`: trained with the temporal loss (weight 0.3). `label-mean`: each label-and-profile's mean training landmark-displacement trajectory added to the test neutral's landmarks. The last two columns are the mean relative change against label-mean over the seen and over the unseen lengths.{}\n\n{}![training curves](lstm_training.png)\n",
        ds.split(Split::Test).len(),
        args.data.display(),
        cfg.fps,
        cfg.train_lengths.0,
        cfg.train_lengths.1,
        unseen,
        if missing.is_empty() {
            String::new()
        } else {
            format!(" Missing (not trained): {missing:?}.")
        },
        models_markdown(&models) + &controls_markdown(&rows)
    );
    std::fs::write(args.out.join("lstm_ablation.md"), md)?;
    write_training_curves(&curves, &args.out.join("lstm_training.png"))?;
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        "lstm ablation written"
    );
    Ok(())
}

/// The sequence lengths the bundle's FC-LSTM trained on (its `fc_lstm.training.json`), else
/// the training default.
fn bundle_train_lengths(bundle: &Path) -> (usize, usize) {
    let default = fc4dfs::train::lstm::LstmTrainConfig::default();
    let record: Option<serde_json::Value> =
        std::fs::read_to_string(bundle.join("fc_lstm.training.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
    let get = |key: &str, fallback: usize| {
        record
            .as_ref()
            .and_then(|r| r.get("config")?.get(key)?.as_u64())
            .map_or(fallback, |v| v as usize)
    };
    (
        get("min_frames", default.min_frames),
        get("max_frames", default.max_frames),
    )
}

/// Epochs, summed epoch wall time and last validation L1 of a generator, from its history file.
fn training_summary(name: &str, history: &Path) -> serde_json::Value {
    let json: serde_json::Value = std::fs::read_to_string(history)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let epochs = json["epochs"].as_array().cloned().unwrap_or_default();
    let seconds: f64 = epochs.iter().filter_map(|e| e["seconds"].as_f64()).sum();
    serde_json::json!({
        "variant": name,
        "epochs": epochs.len(),
        "train_seconds": seconds,
        "final_val_l1_lm": epochs.last().and_then(|e| e["val_l1_lm"].as_f64()),
    })
}

/// The table of trained models above the results.
fn models_markdown(models: &[serde_json::Value]) -> String {
    let mut s = String::from(
        "### Models\n\n| variant | epochs | training s (sum of epochs) | final validation L1 (normalised) |\n|---|---|---|---|\n",
    );
    for m in models {
        s.push_str(&format!(
            "| {} | {} | {:.0} | {} |\n",
            m["variant"].as_str().unwrap_or("?"),
            m["epochs"],
            m["train_seconds"].as_f64().unwrap_or(0.0),
            m["final_val_l1_lm"]
                .as_f64()
                .map_or("-".into(), |v| format!("{v:.5}"))
        ));
    }
    s.push('\n');
    s
}

/// Train and validation loss per epoch of every landmark generator, one panel each.
fn write_training_curves(curves: &[(String, PathBuf)], path: &Path) -> anyhow::Result<()> {
    let mut train = Vec::new();
    let mut val = Vec::new();
    for (i, (name, history)) in curves.iter().enumerate() {
        let Ok(text) = std::fs::read_to_string(history) else {
            tracing::warn!(path = %history.display(), "no training history");
            continue;
        };
        let json: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", history.display()))?;
        let epochs = json["epochs"].as_array().cloned().unwrap_or_default();
        let pick = |key: &str| -> Vec<(f64, f64)> {
            epochs
                .iter()
                .filter_map(|e| Some((e["epoch"].as_f64()?, e[key].as_f64()?)))
                .collect()
        };
        let color = PALETTE[i % PALETTE.len()];
        train.push(Series {
            name: name.clone(),
            color,
            points: pick("train_loss"),
        });
        val.push(Series {
            name: name.clone(),
            color,
            points: pick("val_l1_lm"),
        });
    }
    let spec = |title: &str, y: &str| PlotSpec {
        title: title.into(),
        x_label: "EPOCH".into(),
        y_label: y.into(),
        log_y: true,
    };
    let a = line_plot(
        &spec("TRAINING LOSS", "L1 + W L1(M), NORMALISED"),
        &train,
        760,
        360,
    );
    let b = line_plot(
        &spec("VALIDATION L1 (IDS 68-74)", "L1(LM), NORMALISED"),
        &val,
        760,
        360,
    );
    let mut img = image::RgbImage::new(a.width(), a.height() + b.height());
    image::imageops::replace(&mut img, &a, 0, 0);
    image::imageops::replace(&mut img, &b, 0, i64::from(a.height()));
    save_png(&img, path)?;
    Ok(())
}

/// Decoder ablations found in `<bundle>/ablations`: `(name, fold, weights)` for every
/// `dec_<name>_fold<K>.safetensors`, the paper's variants first, then the other names
/// (ideas tried beyond the paper) in alphabetical order.
fn decoder_files(bundle: &Path) -> Vec<(String, usize, PathBuf)> {
    const ORDER: [&str; 6] = ["pca", "s2d", "s2d-lmn", "s2d-meshn", "miad", "miad-lp"];
    let mut out: Vec<(String, usize, PathBuf)> = std::fs::read_dir(bundle.join("ablations"))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let file = entry.file_name().to_string_lossy().to_string();
            let stem = file.strip_prefix("dec_")?.strip_suffix(".safetensors")?;
            let (name, fold) = stem.rsplit_once("_fold")?;
            let fold: usize = fold.parse().ok().filter(|k| *k < 4)?;
            Some((name.to_string(), fold, entry.path()))
        })
        .collect();
    let rank = |name: &str| ORDER.iter().position(|v| *v == name).unwrap_or(ORDER.len());
    out.sort_by(|a, b| (rank(&a.0), &a.0, a.1).cmp(&(rank(&b.0), &b.0, b.1)));
    out
}

fn load_ablation_decoder(
    path: &Path,
    bundle: &ModelBundle,
    precision: super::DecodePrecision,
) -> anyhow::Result<fc4dfs::bundle::model::Decoder> {
    let spec_path = path.with_extension("json");
    let text = std::fs::read_to_string(&spec_path)
        .with_context(|| format!("cannot read {}", spec_path.display()))?;
    let section: DecoderSection = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a decoder spec", spec_path.display()))?;
    let decoder = load_decoder_file(path, &section, &bundle.topology)?;
    Ok(decoder.with_decode_precision(precision.into()))
}

fn decoder_table(args: &EvalArgs, ds: &Dataset, bundle: &ModelBundle) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let mm = bundle_mm(bundle)?;
    let files = decoder_files(&args.bundle);
    anyhow::ensure!(
        !files.is_empty(),
        "no decoder ablations in {}/ablations (train them with `fc4dfs train decoder --variant V --fold K`)",
        args.bundle.display()
    );
    let cfg = CvConfig {
        frames: args.cv_frames,
        stride: args.cv_stride,
    };
    let mut table = CvTable::default();
    let heat_fold = 3;
    let heat_seq = heatmap_sequence(ds, heat_fold, "high_smile")?;
    let heat_n = 21;
    let heat_frame = 10;
    let mut panels = Vec::new();
    for (variant, fold, path) in &files {
        let decoder = load_ablation_decoder(path, bundle, args.decode_precision)?;
        let t = std::time::Instant::now();
        let result = evaluate_fold(ds, &bundle.normalizer, mm, decoder.as_dyn(), *fold, &cfg)?;
        tracing::info!(%variant, fold, mean = result.stats.mean(), seconds = t.elapsed().as_secs_f64(), "decoder fold evaluated");
        table.add(variant, *fold, result, ds.labels());
        // a miad-lp's linear prior alone: what its network improves on
        if let fc4dfs::bundle::model::Decoder::Miad(m) = &decoder
            && let Some(prior) = m.prior_only()
        {
            let result = evaluate_fold(ds, &bundle.normalizer, mm, prior, *fold, &cfg)?;
            table.add(
                &format!("{variant} (prior only)"),
                *fold,
                result,
                ds.labels(),
            );
        }
        if *fold == heat_fold {
            let (errors, mesh) = frame_errors(
                ds,
                &bundle.normalizer,
                mm,
                decoder.as_dyn(),
                heat_seq,
                heat_n,
                heat_frame,
            )?;
            panels.push((variant.clone(), errors, mesh));
        }
    }
    let mut rows = table.finish(ds.labels());
    let carried = carried_over_rows(&args.out.join("decoder_cv.json"), &rows);
    rows.extend(carried.iter().map(|(row, _)| row.clone()));
    let json_rows: Vec<serde_json::Value> = rows
        .iter()
        .map(|r| {
            let mut v = serde_json::to_value(r).unwrap_or_default();
            if let Some((_, from)) = carried.iter().find(|(c, _)| c.variant == r.variant) {
                v["carried_over_from"] = serde_json::Value::String(from.clone());
            }
            v
        })
        .collect();
    write_json(
        &args.out.join("decoder_cv.json"),
        &serde_json::json!({"metric": "E_mesh", "unit": "mm", "rows": json_rows,
            "frames_per_sequence": cfg.frames, "sequence_stride": cfg.stride,
            "landmarks": "ground truth", "seconds": started.elapsed().as_secs_f64(),
            "provenance": provenance(args, ds)}),
    )?;
    let md = format!(
        "# Decoder cross-validation (paper Table 2 on ICT-4D)\n\nE_mesh (mm, mean ± std over every vertex of every decoded frame) with ground-truth landmarks, on the test identities of each of the 4 identity folds of `{}` (fold k tests identities 25k..25k+24 and trains on the other 75). {} frames sampled per sequence (frame 0, the neutral, excluded), every {} test sequence(s). `all folds` pools the errors of the 4 folds (equal-size folds: the mean over folds).\n\n{}\n![per-vertex error heatmaps](decoder_heatmap.png)\n\nHeatmaps: fold {heat_fold}, sequence {heat_seq} (`high_smile`, `return`), frame {heat_frame} of {heat_n}; left the ground truth, right the decoder's mesh coloured by per-vertex error, blue 0 to red {:.1} mm.\n",
        args.data.display(),
        cfg.frames,
        cfg.stride,
        cv_markdown(&rows)
            + &carried_note(&carried)
            + "\nSurface and motion quality (docs/metrics.md) on the same frames:\n\n"
            + &cv_quality_markdown(&rows),
        heat_max(&panels)
    );
    std::fs::write(args.out.join("decoder_cv.md"), md)?;
    if panels.is_empty() {
        tracing::warn!("no decoder trained on fold {heat_fold}: no heatmap written");
        return Ok(());
    }
    write_heatmaps(
        ds,
        &panels,
        heat_seq,
        heat_n,
        heat_frame,
        &args.out.join("decoder_heatmap.png"),
    )?;
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        "decoder table written"
    );
    Ok(())
}

/// Table 2's rows as they are measured, and each variant's pooled figures.
#[derive(Default)]
struct CvTable {
    rows: Vec<CvRow>,
    pooled: Vec<(String, fc4dfs::eval::decoder_cv::FoldResult, usize)>,
}

impl CvTable {
    fn add(
        &mut self,
        variant: &str,
        fold: usize,
        result: fc4dfs::eval::decoder_cv::FoldResult,
        labels: &[String],
    ) {
        self.rows.push(CvRow {
            variant: variant.to_string(),
            fold: FoldId::Fold(fold),
            mean: result.stats.mean(),
            std: result.stats.std(),
            sequences: result.sequences,
            frames: result.frames,
            quality: Some(result.quality.summary(labels)),
        });
        match self.pooled.iter_mut().find(|p| p.0 == variant) {
            Some((_, all, folds)) => {
                all.stats.merge(&result.stats);
                all.quality.merge(&result.quality);
                all.sequences += result.sequences;
                all.frames += result.frames;
                *folds += 1;
            }
            None => self.pooled.push((variant.to_string(), result, 1)),
        }
    }

    /// The rows, with an `all` row for every variant measured on the 4 folds.
    fn finish(mut self, labels: &[String]) -> Vec<CvRow> {
        for (variant, all, folds) in self.pooled {
            if folds == 4 {
                self.rows.push(CvRow {
                    variant,
                    fold: FoldId::All(AllFolds),
                    mean: all.stats.mean(),
                    std: all.stats.std(),
                    sequences: all.sequences,
                    frames: all.frames,
                    quality: Some(all.quality.summary(labels)),
                });
            }
        }
        self.rows
    }
}

/// Rows of the previous `decoder_cv.json` whose variant has no model in this run (the
/// ablations are not shipped, and retraining them all is hours of CPU): kept, marked with
/// the report they came from, so the table still compares against them.
fn carried_over_rows(path: &Path, fresh: &[CvRow]) -> Vec<(CvRow, String)> {
    let Some(old) = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    else {
        return Vec::new();
    };
    let from = old["provenance"]["git_commit"]
        .as_str()
        .map(|c| format!("decoder_cv.json of commit {c}"))
        .unwrap_or_else(|| "an earlier decoder_cv.json (before provenance was recorded)".into());
    let rows = old["rows"].as_array().cloned().unwrap_or_default();
    rows.iter()
        .filter_map(|r| {
            let variant = r["variant"].as_str()?.to_string();
            if fresh.iter().any(|f| f.variant == variant) {
                return None;
            }
            let fold = match &r["fold"] {
                serde_json::Value::String(s) if s == "all" => FoldId::All(AllFolds),
                v => FoldId::Fold(v.as_u64()? as usize),
            };
            let from = r["carried_over_from"]
                .as_str()
                .map_or_else(|| from.clone(), String::from);
            let row = CvRow {
                variant,
                fold,
                mean: r["mean"].as_f64()?,
                std: r["std"].as_f64()?,
                sequences: r["sequences"].as_u64()? as usize,
                frames: r["frames"].as_u64()? as usize,
                quality: None,
            };
            Some((row, from))
        })
        .collect()
}

fn carried_note(carried: &[(CvRow, String)]) -> String {
    let mut names: Vec<(&str, &str)> = Vec::new();
    for (r, from) in carried {
        if !names.iter().any(|(v, _)| *v == r.variant) {
            names.push((r.variant.as_str(), from.as_str()));
        }
    }
    if names.is_empty() {
        return String::new();
    }
    let list: Vec<String> = names
        .iter()
        .map(|(v, from)| format!("`{v}` ({from})"))
        .collect();
    format!(
        "\nRows not re-run here (no model in `ablations/`), carried over from an earlier report, without quality measures: {}.\n",
        list.join(", ")
    )
}

/// A heatmap panel: variant, per-vertex errors (mm), the decoded mesh.
type Panel = (String, Vec<f32>, Vec<[f32; 3]>);

/// A sheet row: label, frames, per-frame vertex colours.
type ColoredRow = (String, Vec<Vec<[f32; 3]>>, Vec<Vec<[u8; 3]>>);

/// The colour scale's top: the 99th percentile of every panel's errors.
fn heat_max(panels: &[Panel]) -> f32 {
    let mut all: Vec<f32> = panels
        .iter()
        .flat_map(|p| p.1.iter().copied())
        .filter(|e| e.is_finite())
        .collect();
    if all.is_empty() {
        return 1.0;
    }
    all.sort_unstable_by(f32::total_cmp);
    all[(all.len() * 99 / 100).min(all.len() - 1)].max(0.1)
}

fn write_heatmaps(
    ds: &Dataset,
    panels: &[Panel],
    seq: usize,
    n: usize,
    frame: usize,
    path: &Path,
) -> anyhow::Result<()> {
    let max = heat_max(panels);
    let gt = ds.sample(seq, n)?;
    let truth = gt
        .frames
        .get(frame)
        .cloned()
        .context("heatmap frame out of range")?;
    let grey = vec![[200u8, 200, 200]; truth.len()];
    let owned: Vec<ColoredRow> = panels
        .iter()
        .map(|(variant, errors, mesh)| {
            let mean =
                errors.iter().map(|&e| f64::from(e)).sum::<f64>() / errors.len().max(1) as f64;
            let colors = error_colors(errors, max);
            (
                format!("{variant} {mean:.2}MM"),
                vec![truth.clone(), mesh.clone()],
                vec![grey.clone(), colors],
            )
        })
        .collect();
    let faces = &ds.template().faces;
    let seqs: Vec<Sequence> = owned
        .iter()
        .map(|(label, frames, colors)| Sequence {
            label: Some(label),
            faces,
            frames,
            colors: Some(colors),
        })
        .collect();
    save_png(&sheet_from_sequences(&seqs, 220, None)?, path)?;
    Ok(())
}

fn e2e_table(args: &EvalArgs, ds: &Dataset, generator: &BundleGenerator) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let bundle = generator.bundle();
    let cfg = E2eConfig {
        lengths: args.lengths.clone(),
        mesh_identities: args.mesh_identities,
        mesh_lengths: args.mesh_lengths.clone(),
        fps: 30.0,
        arkit: generator.arkit().cloned(),
    };
    let lstm_path = args
        .bundle
        .join("ablations")
        .join("lm_lstm_tw0p3.safetensors");
    // Prefer an s2d trained like the bundle's decoder (`train decoder --variant s2d` without
    // --fold), else fold 3's (the same identities, the CV's shorter schedule).
    let s2d_path = ["dec_s2d_train.safetensors", "dec_s2d_fold3.safetensors"]
        .iter()
        .map(|f| args.bundle.join("ablations").join(f))
        .find(|p| p.exists())
        .unwrap_or_else(|| {
            args.bundle
                .join("ablations")
                .join("dec_s2d_train.safetensors")
        });
    let lstm = lstm_path
        .exists()
        .then(|| load_generator(&lstm_path))
        .transpose()?;
    let s2d = s2d_path
        .exists()
        .then(|| load_ablation_decoder(&s2d_path, bundle, args.decode_precision))
        .transpose()?;
    let mut pipelines = bundle_pipelines(bundle);
    let main = pipelines.pop();
    match &s2d {
        Some(s2d) => {
            let dec = Some(s2d.as_dyn() as &dyn MeshDecoder);
            pipelines.push(E2ePipeline {
                name: "label-mean/s2d".into(),
                landmarks: LandmarkSource::LabelMean,
                decoder: dec,
            });
            if let Some(l) = &lstm {
                pipelines.push(E2ePipeline {
                    name: "lstm+tl/s2d".into(),
                    landmarks: LandmarkSource::Generator(l),
                    decoder: dec,
                });
            } else {
                tracing::warn!(path = %lstm_path.display(), "no lstm+tl generator: its Table 1 row is skipped");
            }
            pipelines.push(E2ePipeline {
                name: "fc+tl/s2d".into(),
                landmarks: LandmarkSource::Generator(&bundle.landmarks),
                decoder: dec,
            });
        }
        None => {
            tracing::warn!(path = %s2d_path.display(), "no s2d decoder trained on the train split: its Table 1 rows are skipped")
        }
    }
    let prior = match &bundle.decoder {
        fc4dfs::bundle::model::Decoder::Miad(m) => m.prior_only(),
        _ => None,
    };
    if let Some(prior) = prior {
        pipelines.push(E2ePipeline {
            name: "fc+tl/lp".into(),
            landmarks: LandmarkSource::Generator(&bundle.landmarks),
            decoder: Some(prior as &dyn MeshDecoder),
        });
    }
    pipelines.extend(main);
    let rows = evaluate_pipelines(ds, bundle, &cfg, &pipelines)?;
    let mut test_ids: Vec<usize> = ds
        .split(Split::Test)
        .iter()
        .map(|&s| ds.sequences()[s].identity)
        .collect();
    test_ids.sort_unstable();
    test_ids.dedup();
    let identities = test_ids.len().min(args.mesh_identities);
    let note = format!(
        "E_lm and CA over every test sequence at every length; E_mesh and the quality measures over the sequences of the first {identities} test identities at {} frames",
        if cfg.mesh_lengths.is_empty() {
            "every length".to_string()
        } else {
            format!("{:?}", cfg.mesh_lengths)
        }
    );
    write_json(
        &args.out.join("e2e.json"),
        &serde_json::json!({"unit": "mm", "bundle": bundle.manifest.name, "identities": identities,
            "mesh_lengths": cfg.mesh_lengths, "rows": rows,
            "seconds": started.elapsed().as_secs_f64(), "note": note,
            "provenance": provenance(args, ds)}),
    )?;
    let md = format!(
        "# End-to-end evaluation (paper Table 1 on ICT-4D)\n\nBundle `{}`, test identities of `{}`. {note}. Errors in mm. The `*/s2d` rows use the ablation models `ablations/lm_lstm_tw0p3` and `{}` (trained on the same identities as the bundle); `fc+tl/lp` decodes with the linear prior of the bundle's `miad-lp` decoder alone (what its network improves on); compare each pipeline with the label-mean row of its decoder. Quality (docs/metrics.md): noise ratio `r(gen)/r(gt)` at the apex frame, per label, its median and worst label (1 = as smooth as the data); extra flipped triangles, worst frame, generated minus ground truth, worst label; LVE, the largest lip-vertex error per frame; jerk ratio, generated over ground truth; ARKit fit, the RMS residual (mm) of the decoded frames' ARKit-52 solve on the test neutral's rig (docs/formats.md), per label averaged over its frames, then the mean and the worst of the labels.\n\n{}\n![ground truth above generated](e2e.png)\n",
        bundle.manifest.name,
        args.data.display(),
        s2d_path
            .strip_prefix(&args.bundle)
            .unwrap_or(&s2d_path)
            .display(),
        e2e_markdown(&rows)
    );
    std::fs::write(args.out.join("e2e.md"), md)?;
    write_sheet(ds, generator, &args.out.join("e2e.png"))?;
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        "e2e table written"
    );
    Ok(())
}

/// Ground truth above generated, for three test identities and three labels.
fn write_sheet(ds: &Dataset, generator: &BundleGenerator, path: &Path) -> anyhow::Result<()> {
    let mut ids: Vec<usize> = ds
        .split(Split::Test)
        .iter()
        .map(|&s| ds.sequences()[s].identity)
        .collect();
    ids.sort_unstable();
    ids.dedup();
    let labels = ["high_smile", "mouth_open", "surprise"];
    let faces = &ds.template().faces;
    let mut owned: Vec<(String, Vec<Vec<[f32; 3]>>)> = Vec::new();
    for (&id, label) in ids.iter().take(3).zip(labels) {
        let Some(li) = ds.labels().iter().position(|l| l == label) else {
            continue;
        };
        let Some(seq) = ds
            .sequences()
            .iter()
            .find(|s| s.identity == id && s.label == li && s.profile == Profile::Return)
        else {
            continue;
        };
        let gt = ds.sample(seq.index, 30)?;
        let params = GenerateParams {
            label: label.to_string(),
            profile: Profile::Return,
            frames: 30,
            fps: 30.0,
            neutral: Some(gt.neutral.clone()),
            intensity: 1.0,
            output: OutputKind::Positions,
            include_landmarks: false,
            controls: Default::default(),
        };
        let generated = generator
            .generate_all(&params)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        owned.push((format!("GT {label} id{id}"), gt.frames));
        owned.push((
            format!("GEN {label} id{id}"),
            generated.into_iter().map(|f| f.values).collect(),
        ));
    }
    let seqs: Vec<Sequence> = owned
        .iter()
        .map(|(l, frames)| Sequence {
            label: Some(l),
            faces,
            frames,
            colors: None,
        })
        .collect();
    let img = sheet_from_sequences(&seqs, 160, Some(8))?;
    save_png(&img, path)?;
    write_mouth_sheet(ds, &owned, &path.with_file_name("e2e_mouth.png"))?;
    Ok(())
}

/// The same rows, cropped to the mouth (the template vertices within one mouth width of the
/// lips' centre) and drawn large, where surface noise and folded lips show first.
fn write_mouth_sheet(
    ds: &Dataset,
    rows: &[(String, Vec<Vec<[f32; 3]>>)],
    path: &Path,
) -> anyhow::Result<()> {
    let template = ds.template();
    let lm = ds.landmark_ids();
    anyhow::ensure!(lm.len() == 68, "the mouth close-up needs 68 landmarks");
    let at = |i: usize| template.vertices[lm[i] as usize];
    let lips: Vec<[f32; 3]> = (48..68).map(at).collect();
    let centre = [0, 1, 2].map(|k| lips.iter().map(|p| p[k]).sum::<f32>() / lips.len() as f32);
    let (a, b) = (at(48), at(54));
    let width = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let near = |p: &[f32; 3]| {
        (0..3)
            .map(|k| (p[k] - centre[k]).powi(2))
            .sum::<f32>()
            .sqrt()
            <= width
    };
    let keep: Vec<usize> = (0..template.vertices.len())
        .filter(|&v| near(&template.vertices[v]))
        .collect();
    let mut new_id = vec![u32::MAX; template.vertices.len()];
    for (i, &v) in keep.iter().enumerate() {
        new_id[v] = i as u32;
    }
    let faces: Vec<[u32; 3]> = template
        .faces
        .iter()
        .filter_map(|f| {
            let g = f.map(|v| new_id[v as usize]);
            g.iter().all(|&v| v != u32::MAX).then_some(g)
        })
        .collect();
    let cropped: Vec<(String, Vec<Vec<[f32; 3]>>)> = rows
        .iter()
        .map(|(label, frames)| {
            let frames = frames
                .iter()
                .map(|f| keep.iter().map(|&v| f[v]).collect())
                .collect();
            (label.clone(), frames)
        })
        .collect();
    let seqs: Vec<Sequence> = cropped
        .iter()
        .map(|(l, frames)| Sequence {
            label: Some(l),
            faces: &faces,
            frames,
            colors: None,
        })
        .collect();
    save_png(&sheet_from_sequences(&seqs, 220, Some(6))?, path)?;
    Ok(())
}
