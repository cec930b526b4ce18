//! The paper's Table 1 on ICT-4D: E_lm, E_mesh (mm) and CA of whole pipelines on test identities.
//!
//! Pipelines: `gt` (CA of the classifier on ground truth), `label-mean/<decoder>` (each
//! label-and-profile's mean training landmark trajectory added to the test neutral's
//! landmarks, then decoded) and `fc+tl/<decoder>` (the bundle's FC-LSTM rollout, decoded).
//! Beside E_mesh, every decoded row reports the surface and motion quality of
//! [`super::quality`] (noise ratio, extra flipped triangles, LVE, jerk ratio) and, when the
//! bundle has an ARKit basis, the residual of the decoded frames' ARKit-52 fit.

use super::metrics::{MeanStd, accumulate_point_errors, mm_per_unit};
use super::quality::{QualityAcc, QualityContext, QualitySummary};
use crate::arkit::ArkitBasis;
use crate::bundle::model::ModelBundle;
use crate::data::{DataError, Dataset, Profile, Split};
use crate::nn::fc_lstm::LandmarkNormalizer;
use crate::nn::landmarks::Condition;
use crate::nn::lstm_baselines::LandmarkGenerator;
use crate::nn::miadnet::MeshDecoder;
use candle_core::{Device, Tensor};
use serde::Serialize;
use std::collections::BTreeMap;

/// Evaluation failures.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("model failure: {0}")]
    Model(String),
    #[error("{0}")]
    Setup(String),
}

pub(crate) fn model_err(e: impl std::fmt::Display) -> EvalError {
    EvalError::Model(e.to_string())
}

/// One row of `reports/e2e.json`.
#[derive(Debug, Clone, Serialize)]
pub struct E2eRow {
    pub pipeline: String,
    pub profile: String,
    pub frames: usize,
    #[serde(rename = "E_lm", skip_serializing_if = "Option::is_none")]
    pub e_lm: Option<f64>,
    #[serde(rename = "E_lm_std", skip_serializing_if = "Option::is_none")]
    pub e_lm_std: Option<f64>,
    #[serde(rename = "E_mesh", skip_serializing_if = "Option::is_none")]
    pub e_mesh: Option<f64>,
    #[serde(rename = "E_mesh_std", skip_serializing_if = "Option::is_none")]
    pub e_mesh_std: Option<f64>,
    #[serde(rename = "CA", skip_serializing_if = "Option::is_none")]
    pub ca: Option<f64>,
    pub sequences: usize,
    pub mesh_sequences: usize,
    /// Surface and motion quality of the decoded meshes (rows with E_mesh only).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub quality: Option<QualitySummary>,
    /// The ARKit fit residual (mm) of the decoded frames: per label the mean over its frames,
    /// then the mean over the labels, the worst label and its name.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arkit_residual_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arkit_residual_mm_worst: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arkit_residual_worst_label: Option<String>,
}

/// Settings of [`evaluate_e2e`].
#[derive(Debug, Clone)]
pub struct E2eConfig {
    pub lengths: Vec<usize>,
    /// E_mesh is measured on the sequences of this many test identities (decoding is the cost).
    pub mesh_identities: usize,
    /// ... and at these of `lengths` only (empty: all of them).
    pub mesh_lengths: Vec<usize>,
    pub fps: f32,
    /// Fit the decoded frames with this ARKit basis and report the residual (`None`: skip).
    pub arkit: Option<std::sync::Arc<ArkitBasis>>,
}

impl E2eConfig {
    fn meshes_at(&self, n: usize) -> bool {
        self.mesh_lengths.is_empty() || self.mesh_lengths.contains(&n)
    }
}

/// Per-frame point sets of one sequence.
type Trajectory = Vec<Vec<[f32; 3]>>;

/// Running sums of a trajectory and how many were added.
type TrajectorySum = (Vec<Vec<[f64; 3]>>, usize);

/// Per (label, profile), the mean of landmark-displacement trajectories (each frame minus the
/// trajectory's frame 0, scaled by a weight).
#[derive(Default)]
pub(crate) struct TrajectoryMeans {
    sums: BTreeMap<(usize, Profile), TrajectorySum>,
}

impl TrajectoryMeans {
    /// Adds `frames`' displacements from `frames[0]`, times `scale`, to `key`'s sum.
    pub(crate) fn add(&mut self, key: (usize, Profile), frames: &[Vec<[f32; 3]>], scale: f64) {
        let Some(first) = frames.first() else { return };
        let entry = self
            .sums
            .entry(key)
            .or_insert_with(|| (vec![vec![[0.0; 3]; first.len()]; frames.len()], 0));
        for (t, frame) in frames.iter().enumerate() {
            for (j, p) in frame.iter().enumerate() {
                for k in 0..3 {
                    entry.0[t][j][k] += f64::from(p[k] - first[j][k]) * scale;
                }
            }
        }
        entry.1 += 1;
    }

    /// The mean trajectory of every key.
    pub(crate) fn finish(self) -> BTreeMap<(usize, Profile), Trajectory> {
        self.sums
            .into_iter()
            .map(|(key, (sum, count))| {
                let mean = sum
                    .into_iter()
                    .map(|f| {
                        f.into_iter()
                            .map(|p| p.map(|x| (x / count as f64) as f32))
                            .collect()
                    })
                    .collect();
                (key, mean)
            })
            .collect()
    }
}

/// Mean training landmark-displacement trajectory per (label, profile) at `n` frames.
pub(crate) fn label_means(
    ds: &Dataset,
    n: usize,
) -> Result<BTreeMap<(usize, Profile), Trajectory>, EvalError> {
    let mut means = TrajectoryMeans::default();
    for seq in ds.split(Split::Train) {
        let info = ds.sequences()[seq];
        means.add(
            (info.label, info.profile),
            &ds.sample_landmarks(seq, n)?,
            1.0,
        );
    }
    Ok(means.finish())
}

/// A displacement trajectory added to starting points `lm0`: the label-mean prediction.
pub(crate) fn offset_trajectory(displacements: &[Vec<[f32; 3]>], lm0: &[[f32; 3]]) -> Trajectory {
    displacements
        .iter()
        .map(|f| {
            f.iter()
                .zip(lm0)
                .map(|(d, p)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
                .collect()
        })
        .collect()
}

struct Acc {
    lm: MeanStd,
    mesh: MeshAcc,
    quality: QualityAcc,
    correct: usize,
    total: usize,
}

#[derive(Default)]
struct MeshAcc {
    stats: MeanStd,
    sequences: usize,
    /// Per label: the ARKit fit residuals' sum (mm) and frame count.
    arkit: BTreeMap<usize, (f64, usize)>,
}

impl MeshAcc {
    /// Mean over labels of each label's mean residual, and the worst label.
    fn arkit_summary(&self) -> Option<(f64, f64, usize)> {
        let means: Vec<(usize, f64)> = self
            .arkit
            .iter()
            .filter(|(_, (_, n))| *n > 0)
            .map(|(&l, (sum, n))| (l, sum / *n as f64))
            .collect();
        let worst = means.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1))?;
        let mean = means.iter().map(|m| m.1).sum::<f64>() / means.len() as f64;
        Some((mean, worst.1, worst.0))
    }
}

/// Each decoded frame's ARKit fit residual (mm) on `neutral`'s rig (frame 0, the neutral, skipped).
fn arkit_residuals(
    basis: &ArkitBasis,
    neutral: &[[f32; 3]],
    meshes: &[Vec<[f32; 3]>],
) -> Result<Vec<f64>, EvalError> {
    let rig = basis.rig_for(neutral).map_err(model_err)?;
    let displacements: Vec<Vec<[f32; 3]>> = meshes
        .iter()
        .skip(1)
        .map(|m| {
            m.iter()
                .zip(neutral)
                .map(|(p, n)| std::array::from_fn(|c| p[c] - n[c]))
                .collect()
        })
        .collect();
    let refs: Vec<&[[f32; 3]]> = displacements.iter().map(Vec::as_slice).collect();
    Ok(rig
        .solve_sequence(&refs)
        .map_err(model_err)?
        .iter()
        .map(|f| f64::from(f.residual_mm))
        .collect())
}

impl Acc {
    fn new() -> Self {
        Self {
            lm: MeanStd::default(),
            mesh: MeshAcc::default(),
            quality: QualityAcc::default(),
            correct: 0,
            total: 0,
        }
    }
}

/// Decode landmark trajectories (world units) for one neutral into meshes; frame 0 is the neutral.
pub fn decode_meshes(
    decoder: &dyn MeshDecoder,
    norm: &LandmarkNormalizer,
    neutral: &[[f32; 3]],
    lms: &[Vec<[f32; 3]>],
) -> Result<Vec<Vec<[f32; 3]>>, EvalError> {
    let dev = Device::Cpu;
    let flat = |pts: &[[f32; 3]]| norm.normalize_flat(pts);
    let m0 = Tensor::from_vec(flat(neutral), (1, neutral.len(), 3), &dev).map_err(model_err)?;
    let features = decoder.encode(&m0).map_err(model_err)?;
    let l = lms[0].len();
    let lm0 = Tensor::from_vec(flat(&lms[0]), (l, 3), &dev).map_err(model_err)?;
    let mut out = vec![neutral.to_vec()];
    if lms.len() < 2 {
        return Ok(out);
    }
    let data: Vec<f32> = lms[1..].iter().flat_map(|f| flat(f)).collect();
    let rest = Tensor::from_vec(data, (lms.len() - 1, l, 3), &dev).map_err(model_err)?;
    let chunk = crate::pipeline::ChunkPlan::Fixed(crate::pipeline::DECODE_CHUNK);
    crate::pipeline::decode_chunked(decoder, &features, &rest, &lm0, chunk, &mut |_, _, disp| {
        let disp = (disp * f64::from(norm.scale))?;
        for frame in disp.to_vec3::<f32>()? {
            out.push(
                frame
                    .iter()
                    .zip(neutral)
                    .map(|(d, p)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
                    .collect(),
            );
        }
        Ok(std::ops::ControlFlow::Continue(()))
    })
    .map_err(model_err)?;
    Ok(out)
}

fn rollout(
    generator: &LandmarkGenerator,
    norm: &LandmarkNormalizer,
    lm0: &[[f32; 3]],
    cond: Condition,
    n: usize,
    fps: f32,
) -> Result<Vec<Vec<[f32; 3]>>, EvalError> {
    let t = Tensor::from_vec(norm.normalize_flat(lm0), (1, lm0.len(), 3), &Device::Cpu)
        .map_err(model_err)?;
    let out = generator
        .rollout_with(&t, &[cond], n, fps)
        .map_err(model_err)?
        .squeeze(0)
        .map_err(model_err)?
        .to_vec3::<f32>()
        .map_err(model_err)?;
    Ok(out
        .into_iter()
        .map(|f| {
            f.into_iter()
                .map(|p| norm.denormalize([p[0], p[1], p[2]]))
                .collect()
        })
        .collect())
}

fn classify(bundle: &ModelBundle, lms: &[Vec<[f32; 3]>]) -> Result<Option<usize>, EvalError> {
    let Some(cls) = &bundle.classifier else {
        return Ok(None);
    };
    let scale = bundle.normalizer.scale;
    let l = lms[0].len();
    let data: Vec<f32> = lms
        .iter()
        .flat_map(|f| {
            f.iter()
                .zip(&lms[0])
                .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]) / scale))
        })
        .collect();
    let t = Tensor::from_vec(data, (1, lms.len(), l * 3), &Device::Cpu).map_err(model_err)?;
    Ok(cls
        .predict(&t)
        .map_err(model_err)?
        .first()
        .map(|&x| x as usize))
}

/// Where a pipeline's landmarks come from.
#[derive(Clone, Copy)]
pub enum LandmarkSource<'a> {
    /// The ground-truth landmarks (the `gt` row: CA only).
    GroundTruth,
    /// Each label-and-profile's mean training trajectory added to the test `lm_0`.
    LabelMean,
    /// A landmark generator's rollout from the test `lm_0`.
    Generator(&'a LandmarkGenerator),
    /// The same, conditioned on each test sequence's true controls.
    GeneratorWithControls(&'a LandmarkGenerator),
}

/// One row group of Table 1: a landmark source and the decoder that turns it into meshes.
pub struct E2ePipeline<'a> {
    pub name: String,
    pub landmarks: LandmarkSource<'a>,
    /// `None` for the ground-truth row.
    pub decoder: Option<&'a dyn MeshDecoder>,
}

/// The bundle's own pipelines: `gt`, `label-mean/<decoder>` and `fc+tl/<decoder>`.
pub fn bundle_pipelines(bundle: &ModelBundle) -> Vec<E2ePipeline<'_>> {
    let decoder_name = bundle.decoder_variant_name();
    let decoder = Some(bundle.decoder.as_dyn() as &dyn MeshDecoder);
    vec![
        E2ePipeline {
            name: "gt".into(),
            landmarks: LandmarkSource::GroundTruth,
            decoder: None,
        },
        E2ePipeline {
            name: format!("label-mean/{decoder_name}"),
            landmarks: LandmarkSource::LabelMean,
            decoder,
        },
        E2ePipeline {
            name: format!("fc+tl/{decoder_name}"),
            landmarks: LandmarkSource::Generator(&bundle.landmarks),
            decoder,
        },
    ]
    .into_iter()
    .chain(controls_pipeline(bundle))
    .collect()
}

/// `fc+tl+controls/<decoder>`: the shipped pipeline given each test sequence's true controls,
/// when its generator takes them.
pub fn controls_pipeline(bundle: &ModelBundle) -> Option<E2ePipeline<'_>> {
    bundle.landmarks.config().controls.as_ref()?;
    Some(E2ePipeline {
        name: format!("fc+tl+controls/{}", bundle.decoder_variant_name()),
        landmarks: LandmarkSource::GeneratorWithControls(&bundle.landmarks),
        decoder: Some(bundle.decoder.as_dyn() as &dyn MeshDecoder),
    })
}

/// Run the evaluation of the bundle's own pipelines ([`bundle_pipelines`]).
pub fn evaluate_e2e(
    ds: &Dataset,
    bundle: &ModelBundle,
    cfg: &E2eConfig,
) -> Result<Vec<E2eRow>, EvalError> {
    evaluate_pipelines(ds, bundle, cfg, &bundle_pipelines(bundle))
}

/// Rows for every pipeline, profile and length. The bundle gives the units, labels,
/// normaliser and the CA classifier.
pub fn evaluate_pipelines(
    ds: &Dataset,
    bundle: &ModelBundle,
    cfg: &E2eConfig,
    pipelines: &[E2ePipeline<'_>],
) -> Result<Vec<E2eRow>, EvalError> {
    let mm = mm_per_unit(&bundle.manifest.units)
        .ok_or_else(|| EvalError::Setup(format!("unknown units {}", bundle.manifest.units)))?;
    if ds.labels() != bundle.labels.as_slice() {
        return Err(EvalError::Setup(
            "the dataset's labels differ from the bundle's".into(),
        ));
    }
    let test = ds.split(Split::Test);
    let mut mesh_ids: Vec<usize> = test.iter().map(|&s| ds.sequences()[s].identity).collect();
    mesh_ids.sort_unstable();
    mesh_ids.dedup();
    mesh_ids.truncate(cfg.mesh_identities);
    let template = ds.template();
    let quality = QualityContext::new(&template.vertices, &template.faces, ds.landmark_ids());
    let mut rows = Vec::new();
    for &n in &cfg.lengths {
        let means = label_means(ds, n)?;
        let mut acc: BTreeMap<(usize, Profile), Acc> = BTreeMap::new();
        let mut last_identity = None;
        for &seq in &test {
            let info = ds.sequences()[seq];
            let with_mesh = cfg.meshes_at(n) && mesh_ids.binary_search(&info.identity).is_ok();
            let gt_lms = ds.sample_landmarks(seq, n)?;
            let gt_meshes = if with_mesh {
                Some(ds.sample(seq, n)?.frames)
            } else {
                None
            };
            let neutral = ds.neutral(info.identity)?;
            let mean = means.get(&(info.label, info.profile)).ok_or_else(|| {
                EvalError::Setup(format!("no training sequence for label {}", info.label))
            })?;
            let lm_mean = offset_trajectory(mean, &gt_lms[0]);
            for (p, pipeline) in pipelines.iter().enumerate() {
                let generated;
                let lms = match pipeline.landmarks {
                    LandmarkSource::GroundTruth => &gt_lms,
                    LandmarkSource::LabelMean => &lm_mean,
                    LandmarkSource::Generator(g) | LandmarkSource::GeneratorWithControls(g) => {
                        let controls = match pipeline.landmarks {
                            LandmarkSource::GeneratorWithControls(_) => ds.controls(seq),
                            _ => None,
                        };
                        let cond = Condition::pure(info.label, g.config().n_labels, info.profile)
                            .with_controls(controls);
                        generated = rollout(g, &bundle.normalizer, &gt_lms[0], cond, n, cfg.fps)?;
                        &generated
                    }
                };
                let a = acc.entry((p, info.profile)).or_insert_with(Acc::new);
                if let Some(pred) = classify(bundle, lms)? {
                    a.total += 1;
                    a.correct += usize::from(pred == info.label);
                }
                if matches!(pipeline.landmarks, LandmarkSource::GroundTruth) {
                    continue;
                }
                for (g, t) in lms.iter().zip(&gt_lms).skip(1) {
                    accumulate_point_errors(&mut a.lm, g, t, mm);
                }
                if let (Some(gt_m), Some(decoder)) = (&gt_meshes, pipeline.decoder) {
                    let meshes = decode_meshes(decoder, &bundle.normalizer, &neutral, lms)?;
                    for (g, t) in meshes.iter().zip(gt_m).skip(1) {
                        accumulate_point_errors(&mut a.mesh.stats, g, t, mm);
                    }
                    a.quality
                        .push(info.label, &quality.sequence(&meshes, gt_m, mm));
                    a.mesh.sequences += 1;
                    if let Some(basis) = &cfg.arkit {
                        let r = arkit_residuals(basis, &neutral, &meshes)?;
                        let e = a.mesh.arkit.entry(info.label).or_insert((0.0, 0));
                        e.0 += r.iter().sum::<f64>();
                        e.1 += r.len();
                    }
                }
            }
            // identities' sequences are contiguous: drop a face's cache once it is done
            if let Some(id) = last_identity.filter(|&id| id != info.identity) {
                ds.clear_cache(id);
            }
            last_identity = Some(info.identity);
        }
        for ((p, profile), a) in acc {
            let learned = !matches!(pipelines[p].landmarks, LandmarkSource::GroundTruth);
            let arkit = a.mesh.arkit_summary();
            rows.push(E2eRow {
                pipeline: pipelines[p].name.clone(),
                profile: profile.as_str().into(),
                frames: n,
                e_lm: learned.then(|| a.lm.mean()),
                e_lm_std: learned.then(|| a.lm.std()),
                e_mesh: (learned && a.mesh.sequences > 0).then(|| a.mesh.stats.mean()),
                e_mesh_std: (learned && a.mesh.sequences > 0).then(|| a.mesh.stats.std()),
                ca: (a.total > 0).then(|| a.correct as f64 / a.total as f64),
                sequences: a.total.max(if learned { 1 } else { 0 }),
                mesh_sequences: a.mesh.sequences,
                quality: (learned && a.mesh.sequences > 0).then(|| a.quality.summary(ds.labels())),
                arkit_residual_mm: arkit.map(|a| a.0),
                arkit_residual_mm_worst: arkit.map(|a| a.1),
                arkit_residual_worst_label: arkit.and_then(|a| ds.labels().get(a.2).cloned()),
            });
        }
        tracing::info!(frames = n, "e2e length done");
    }
    Ok(rows)
}

/// The Markdown table of `reports/e2e.md`.
pub fn e2e_markdown(rows: &[E2eRow]) -> String {
    let f = |x: Option<f64>, d: usize| x.map_or("-".to_string(), |v| format!("{v:.d$}"));
    let mut s = String::from(
        "| pipeline | profile | frames | E_lm (mm) | E_mesh (mm) | noise ratio median / max | extra flips max (pp) | extra tangles max (pp) | LVE (mm) | jerk ratio | ARKit fit (mm) mean / worst | CA |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let q = r.quality.as_ref();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.pipeline,
            r.profile,
            r.frames,
            f(r.e_lm, 3),
            f(r.e_mesh, 3),
            q.map_or("-".into(), |q| format!(
                "{} / {} ({})",
                f(q.noise_ratio_median, 2),
                f(q.noise_ratio_max, 2),
                q.noise_ratio_max_label.as_deref().unwrap_or("-")
            )),
            q.map_or("-".into(), |q| format!(
                "{} ({})",
                f(q.extra_flips_pp_max, 3),
                q.extra_flips_max_label.as_deref().unwrap_or("-")
            )),
            q.map_or("-".into(), |q| format!(
                "{} ({})",
                f(q.extra_tangles_pp_max, 3),
                q.extra_tangles_max_label.as_deref().unwrap_or("-")
            )),
            f(q.and_then(|q| q.lve_mm), 3),
            f(q.and_then(|q| q.jerk_ratio), 2),
            r.arkit_residual_mm.map_or("-".into(), |m| format!(
                "{m:.4} / {} ({})",
                f(r.arkit_residual_mm_worst, 4),
                r.arkit_residual_worst_label.as_deref().unwrap_or("-")
            )),
            r.ca.map_or("-".into(), |c| format!("{:.1}%", c * 100.0))
        ));
    }
    s
}
