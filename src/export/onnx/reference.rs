//! Candle's outputs on fixed inputs, beside the exported graphs (`export onnx
//! --with-reference`): `reference.safetensors` holds, per graph and case, the inputs
//! (`<graph>.<case>.in.<input>`) and what the bundle's own networks answer
//! (`<graph>.<case>.out.<output>`; the decoder's inner feature maps as
//! `decoder.<case>.inner.generator_level_<i>`), for `scripts/onnx_check.py` to compare ONNX
//! Runtime with.
//!
//! Cases: `template` (the bundle's template; the decoder on 8 frames of a real rollout) and
//! `random` (a seeded perturbation of the template, random landmark displacements, random
//! labels and profiles). The landmark step's reference is the rollout's frames 1 to 3.

use super::OnnxExportError;
use super::miadnet::{Join, generator_level_name, identity_output, join_of};
use crate::bundle::model::{Decoder, ModelBundle};
use crate::nn::decoders::MeshDecoder;
use crate::tensors::{NamedTensor, serialize};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::collections::BTreeMap;
use std::path::Path;

/// File name of the reference tensors.
pub const REFERENCE_FILE: &str = "reference.safetensors";
/// Landmark steps compared.
pub const LSTM_STEPS: usize = 3;
/// Frames of the rollouts the references are taken from.
const ROLLOUT_FRAMES: usize = 30;
const FPS: f32 = 30.0;

fn reference_err(e: impl std::fmt::Display) -> OnnxExportError {
    OnnxExportError::Reference(e.to_string())
}

/// A tensor's values with its shape.
fn named(name: String, t: &Tensor) -> Result<NamedTensor, OnnxExportError> {
    let values = t
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(reference_err)?;
    Ok(NamedTensor::f32(name, t.dims().to_vec(), values))
}

fn tensor(values: Vec<f32>, dims: &[usize]) -> Result<Tensor, OnnxExportError> {
    Tensor::from_vec(values, dims, &Device::Cpu).map_err(reference_err)
}

/// `points` with seeded Gaussian noise of `sigma` on every coordinate.
fn perturbed(points: &[[f32; 3]], sigma: f32, seed: u64) -> Result<Vec<[f32; 3]>, OnnxExportError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0, sigma).map_err(reference_err)?;
    Ok(points
        .iter()
        .map(|p| std::array::from_fn(|k| p[k] + normal.sample(&mut rng)))
        .collect())
}

/// The bundle's networks on one neutral: its normalised tensors and landmarks.
struct Face {
    neutral_cm: Vec<[f32; 3]>,
    neutral: Tensor,
    lm0: Tensor,
}

impl Face {
    fn new(bundle: &ModelBundle, neutral_cm: Vec<[f32; 3]>) -> Result<Self, OnnxExportError> {
        let norm = &bundle.normalizer;
        let lms = crate::mesh::gather_points(&neutral_cm, &bundle.topology.landmarks);
        let neutral = tensor(norm.normalize_flat(&neutral_cm), &[1, neutral_cm.len(), 3])?;
        let lm0 = tensor(norm.normalize_flat(&lms), &[1, lms.len(), 3])?;
        Ok(Self {
            neutral_cm,
            neutral,
            lm0,
        })
    }
}

/// Computes every reference and writes [`REFERENCE_FILE`] into `out`.
pub fn write_reference(bundle: &ModelBundle, out: &Path) -> Result<(), OnnxExportError> {
    let Decoder::Miad(miad) = &bundle.decoder else {
        return Err(OnnxExportError::Unsupported("the pca decoder".into()));
    };
    let template = bundle.topology.template.vertices.clone();
    let label = bundle
        .labels
        .iter()
        .position(|l| l == "high_smile")
        .unwrap_or(0) as u32;
    let mut tensors = Vec::new();
    let cases = [
        ("template", Face::new(bundle, template.clone())?),
        ("random", Face::new(bundle, perturbed(&template, 0.1, 17)?)?),
    ];
    for (case, face) in &cases {
        let features = miad.encode(&face.neutral).map_err(reference_err)?;
        let mut identity = Vec::new();
        for level in 0..features.levels.len() {
            let vertices = bundle.topology.levels[level].vertex_count;
            let join = join_of(miad.config(), vertices);
            let Some(name) = identity_output(level, join) else {
                continue;
            };
            let value = match join {
                Join::Skip => features
                    .skip_parts
                    .get(level)
                    .cloned()
                    .flatten()
                    .ok_or_else(|| reference_err(format!("no skip part at level {level}")))?,
                _ => features.levels[level].clone(),
            };
            identity.push((name, value));
        }
        let enc = |io: &str, name: &str| format!("encoder.{case}.{io}.{name}");
        let dec = |io: &str, name: &str| format!("decoder.{case}.{io}.{name}");
        let neutral_cm: Vec<f32> = face.neutral_cm.iter().flatten().copied().collect();
        let neutral_cm = tensor(neutral_cm, &[face.neutral_cm.len(), 3])?;
        tensors.push(named(enc("in", "neutral"), &neutral_cm)?);
        tensors.push(named(enc("out", "lm0"), &face.lm0)?);
        for (name, value) in &identity {
            tensors.push(named(enc("out", name), value)?);
            tensors.push(named(dec("in", name), value)?);
        }
        let delta = match *case {
            "template" => {
                let rolled = rollout(bundle, &face.lm0, &[label], &[0])?;
                rolled
                    .narrow(1, 1, 8)
                    .and_then(|r| r.squeeze(0))
                    .and_then(|r| r.broadcast_sub(&face.lm0))
                    .map_err(reference_err)?
            }
            _ => random_delta(5, face.lm0.dim(1).map_err(reference_err)?, 18)?,
        };
        let (displacement, levels) = miad
            .decode_with_levels(&features, &delta, &face.lm0)
            .map_err(reference_err)?;
        let displacement =
            (displacement * f64::from(bundle.normalizer.scale)).map_err(reference_err)?;
        tensors.push(named(dec("in", "delta_lm"), &delta)?);
        tensors.push(named(dec("in", "lm0"), &face.lm0)?);
        tensors.push(named(dec("out", "displacement"), &displacement)?);
        for (level, map) in levels.iter().enumerate() {
            tensors.push(named(dec("inner", &generator_level_name(level)), map)?);
        }
    }
    tensors.extend(lstm_reference(
        bundle,
        "template",
        &[&cases[0].1, &cases[0].1],
        &[label, 0],
        &[0, 1],
    )?);
    let faces: Vec<Face> = (0..3)
        .map(|i| Face::new(bundle, perturbed(&template, 0.2, 30 + i)?))
        .collect::<Result<_, _>>()?;
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    let n_labels = bundle.labels.len() as u32;
    let labels: Vec<u32> = (0..3).map(|_| rng.random_range(0..n_labels)).collect();
    let profiles: Vec<u32> = (0..3).map(|_| rng.random_range(0..2)).collect();
    let refs: Vec<&Face> = faces.iter().collect();
    tensors.extend(lstm_reference(bundle, "random", &refs, &labels, &profiles)?);
    let mut meta = BTreeMap::new();
    meta.insert(
        "normalizer_scale".to_string(),
        bundle.normalizer.scale.to_string(),
    );
    meta.insert("lstm_steps".to_string(), LSTM_STEPS.to_string());
    let bytes = serialize(&tensors, &meta).map_err(reference_err)?;
    let path = out.join(super::reference::REFERENCE_FILE);
    crate::files::write_atomic(&path, &bytes).map_err(|e| OnnxExportError::Io {
        path,
        source: std::io::Error::other(e.to_string()),
    })
}

/// `[B, n, L, 3]` of the bundle's landmark generator.
fn rollout(
    bundle: &ModelBundle,
    lm0: &Tensor,
    labels: &[u32],
    profiles: &[u32],
) -> Result<Tensor, OnnxExportError> {
    bundle
        .landmarks
        .rollout(lm0, labels, profiles, ROLLOUT_FRAMES, FPS)
        .map_err(reference_err)
}

/// Seeded landmark displacements `[frames, L, 3]` of the size seen in training (normalised).
fn random_delta(frames: usize, landmarks: usize, seed: u64) -> Result<Tensor, OnnxExportError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0f32, 0.05).map_err(reference_err)?;
    let values = (0..frames * landmarks * 3)
        .map(|_| normal.sample(&mut rng))
        .collect();
    tensor(values, &[frames, landmarks, 3])
}

/// The landmark step's case: a batch of faces, labels and profiles, and the rollout's frames
/// 1..=[`LSTM_STEPS`] `[steps, B, L, 3]`.
fn lstm_reference(
    bundle: &ModelBundle,
    case: &str,
    faces: &[&Face],
    labels: &[u32],
    profiles: &[u32],
) -> Result<Vec<NamedTensor>, OnnxExportError> {
    let lms: Vec<&Tensor> = faces.iter().map(|f| &f.lm0).collect();
    let lm0 = Tensor::cat(&lms, 0).map_err(reference_err)?;
    let rolled = rollout(bundle, &lm0, labels, profiles)?;
    let steps = rolled
        .narrow(1, 1, LSTM_STEPS)
        .and_then(|s| s.transpose(0, 1))
        .and_then(|s| s.contiguous())
        .map_err(reference_err)?;
    let key = |io: &str, name: &str| format!("fc_lstm_step.{case}.{io}.{name}");
    let batch = labels.len();
    Ok(vec![
        named(key("in", "lm0"), &lm0)?,
        NamedTensor::u32(key("in", "label"), vec![batch], labels.to_vec()),
        NamedTensor::u32(key("in", "profile"), vec![batch], profiles.to_vec()),
        NamedTensor::f32(
            key("in", "frame_count"),
            vec![batch],
            vec![ROLLOUT_FRAMES as f32; batch],
        ),
        named(key("out", "lm_steps"), &steps)?,
    ])
}
