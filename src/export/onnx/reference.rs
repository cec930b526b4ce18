//! Candle's outputs on fixed inputs, beside the exported graphs (`export onnx
//! --with-reference`): `reference.safetensors` holds, per graph and case, the inputs
//! (`<graph>.<case>.in.<input>`) and what the bundle's own networks answer
//! (`<graph>.<case>.out.<output>`; the decoder's inner feature maps as
//! `decoder.<case>.inner.generator_level_<i>`), for `scripts/onnx_check.py` to compare ONNX
//! Runtime with.
//!
//! Cases: `template` (the bundle's template; the decoder on 8 frames of a real rollout) and
//! `random` (a seeded perturbation of the template, random landmark displacements). The
//! landmark step's reference is the rollout's frames 1 to 3 ([`rollout_with`] on per-sequence
//! [`Condition`]s), with its inputs: `label_weights`, `profile`, `frame_count`, `progress` (every
//! step's warped positions, `[n - 1, B, 3]`) and, for a model with controls, `controls` (the
//! normalised input) beside `controls_raw` (the controls themselves; the profile's mean where a
//! sequence has none), so that a checker can rebuild `controls` and `progress` from the
//! documented formulas. Its cases: `template` (pure labels, mean controls), `random` (30
//! frames: a pure label at the mean controls, two-label mixes, drawn and set controls whose
//! timing is not the mean) and `short` (4 frames, so that the 3 steps cover the whole warp).
//!
//! [`rollout_with`]: crate::nn::landmarks::LandmarkModel::rollout_with

use super::OnnxExportError;
use super::miadnet::{Join, PRIOR_MOVED, generator_level_name, identity_output, join_of};
use crate::bundle::model::{Decoder, ModelBundle};
use crate::data::Profile;
use crate::data::controls::{Controls, N_CONTROLS, Timing};
use crate::nn::decoders::miadnet::MiadNet;
use crate::nn::decoders::{IdentityFeatures, MeshDecoder};
use crate::nn::landmarks::Condition;
use crate::nn::landmarks::condition::timing_warp;
use crate::nn::ops::Precision;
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
/// Frames of the `short` landmark case: its [`LSTM_STEPS`] steps are the whole sequence.
const SHORT_FRAMES: usize = LSTM_STEPS + 1;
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
    // the graphs hold the weights as they are: the reference is Candle's decode with its
    // streamed matrices kept f32, not the default f16 panels (which round them)
    let exact = miad.clone().with_decode_precision(Precision::F32);
    let miad = &exact;
    let template = bundle.topology.template.vertices.clone();
    let label = bundle
        .labels
        .iter()
        .position(|l| l == "high_smile")
        .unwrap_or(0) as u32;
    let template_face = Face::new(bundle, template.clone())?;
    let random_face = Face::new(bundle, perturbed(&template, 0.1, 17)?)?;
    let template_delta = rollout(bundle, &template_face.lm0, &[label], &[0])?
        .narrow(1, 1, 8)
        .and_then(|r| r.squeeze(0))
        .and_then(|r| r.broadcast_sub(&template_face.lm0))
        .map_err(reference_err)?;
    let landmarks = bundle.topology.landmarks.len();
    let random_delta = random_delta(5, landmarks, 18)?;
    let mut tensors = Vec::new();
    for (case, face, delta) in [
        ("template", &template_face, &template_delta),
        ("random", &random_face, &random_delta),
    ] {
        tensors.extend(decoder_case(bundle, miad, case, face, delta)?);
    }
    let n_labels = bundle.labels.len();
    let pair = [&template_face, &template_face];
    let pure = [
        Condition::pure(label as usize, n_labels, Profile::Return),
        Condition::pure(0, n_labels, Profile::Hold),
    ];
    tensors.extend(lstm_reference(
        bundle,
        "template",
        &pair,
        &pure,
        ROLLOUT_FRAMES,
    )?);
    let faces: Vec<Face> = (0..4)
        .map(|i| Face::new(bundle, perturbed(&template, 0.2, 30 + i)?))
        .collect::<Result<_, _>>()?;
    let refs: Vec<&Face> = faces.iter().collect();
    let (random, short) = random_conditions(bundle, 19)?;
    tensors.extend(lstm_reference(
        bundle,
        "random",
        &refs,
        &random,
        ROLLOUT_FRAMES,
    )?);
    tensors.extend(lstm_reference(
        bundle,
        "short",
        &refs[..2],
        &short,
        SHORT_FRAMES,
    )?);
    let mut meta = BTreeMap::new();
    meta.insert(
        "normalizer_scale".to_string(),
        bundle.normalizer.scale.to_string(),
    );
    meta.insert("lstm_steps".to_string(), LSTM_STEPS.to_string());
    let bytes = serialize(&tensors, &meta).map_err(reference_err)?;
    let path = out.join(REFERENCE_FILE);
    crate::files::write_atomic(&path, &bytes).map_err(|e| OnnxExportError::Io {
        path,
        source: std::io::Error::other(e.to_string()),
    })
}

/// The encoder's outputs the decoder reads, by name, from Candle's features (a skip join's
/// identity share made from them: a frozen encode keeps only the whole bias).
fn identity_tensors(
    bundle: &ModelBundle,
    miad: &MiadNet,
    features: &IdentityFeatures,
) -> Result<Vec<(String, Tensor)>, OnnxExportError> {
    let shares = miad.skip_shares(features).map_err(reference_err)?;
    let mut identity = Vec::new();
    for level in 0..features.levels.len() {
        let join = join_of(miad.config(), bundle.topology.levels[level].vertex_count);
        let Some(name) = identity_output(level, join) else {
            continue;
        };
        let value = match join {
            Join::Skip => shares
                .get(level)
                .cloned()
                .flatten()
                .ok_or_else(|| reference_err(format!("no skip part at level {level}")))?,
            _ => features.levels[level].clone(),
        };
        identity.push((name, value));
    }
    Ok(identity)
}

/// The encoder's and the decoder's case on one face: the neutral, its features, the frames'
/// landmark displacements `delta` and what Candle decodes from them (with the generator's
/// feature maps).
fn decoder_case(
    bundle: &ModelBundle,
    miad: &MiadNet,
    case: &str,
    face: &Face,
    delta: &Tensor,
) -> Result<Vec<NamedTensor>, OnnxExportError> {
    let features = miad.encode(&face.neutral).map_err(reference_err)?;
    let enc = |io: &str, name: &str| format!("encoder.{case}.{io}.{name}");
    let dec = |io: &str, name: &str| format!("decoder.{case}.{io}.{name}");
    let neutral_cm: Vec<f32> = face.neutral_cm.iter().flatten().copied().collect();
    let neutral_cm = tensor(neutral_cm, &[face.neutral_cm.len(), 3])?;
    let mut tensors = vec![
        named(enc("in", "neutral"), &neutral_cm)?,
        named(enc("out", "lm0"), &face.lm0)?,
    ];
    for (name, value) in identity_tensors(bundle, miad, &features)? {
        tensors.push(named(enc("out", &name), &value)?);
        tensors.push(named(dec("in", &name), &value)?);
    }
    let (displacement, levels) = miad
        .decode_with_levels(&features, delta, &face.lm0)
        .map_err(reference_err)?;
    let displacement =
        (displacement * f64::from(bundle.normalizer.scale)).map_err(reference_err)?;
    // a frozen encode carries the neutral's directions as panels only: the graph's inputs are
    // the row-major ones, carried here again
    let moved = match miad.prior_only() {
        Some(prior) => prior.moved(&features.neutral).map_err(reference_err)?,
        None => None,
    };
    if let Some(moved) = &moved {
        let k = moved.dim(0).map_err(reference_err)? - 1;
        let [basis, mean] = PRIOR_MOVED;
        tensors.push(named(
            dec("in", basis),
            &moved.narrow(0, 0, k).map_err(reference_err)?,
        )?);
        tensors.push(named(
            dec("in", mean),
            &moved.narrow(0, k, 1).map_err(reference_err)?,
        )?);
    }
    tensors.push(named(dec("in", "delta_lm"), delta)?);
    tensors.push(named(dec("in", "lm0"), &face.lm0)?);
    tensors.push(named(dec("out", "displacement"), &displacement)?);
    for (level, map) in levels.iter().enumerate() {
        tensors.push(named(dec("inner", &generator_level_name(level)), map)?);
    }
    Ok(tensors)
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

/// Seeded conditions of the `random` case (4 sequences) and the `short` one (2): pure labels
/// and two-label mixes; with a model of controls, drawn and set controls whose timing is not
/// the mean (one `random` sequence keeps the mean: a zero `controls` row, no warp).
fn random_conditions(
    bundle: &ModelBundle,
    seed: u64,
) -> Result<(Vec<Condition>, Vec<Condition>), OnnxExportError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = bundle.labels.len();
    if n < 2 {
        return Err(reference_err(format!(
            "a mix needs two labels, the bundle has {n}"
        )));
    }
    let stats = bundle.landmarks.config().controls.clone();
    let pick = |rng: &mut ChaCha8Rng| rng.random_range(0..n);
    let mix = |rng: &mut ChaCha8Rng, a: usize, share: f32| {
        let mut b = rng.random_range(0..n - 1);
        if b >= a {
            b += 1;
        }
        let mut w = vec![0.0; n];
        w[a] = share;
        w[b] = 1.0 - share;
        w
    };
    let set = |onset, apex, offset, asymmetry, intensity| Controls {
        timing: Timing {
            onset,
            apex,
            offset,
        },
        asymmetry,
        intensity,
    };
    let cond = |label: Vec<f32>, profile: Profile, controls: Option<Controls>| Condition {
        label,
        profile,
        controls: stats.as_ref().and(controls),
    };
    let one_hot = |a: usize| {
        let mut w = vec![0.0; n];
        w[a] = 1.0;
        w
    };
    let drawn = stats
        .as_ref()
        .map(|s| Controls::draw(Profile::Return, &s.draw, seed));
    let (a, b, c, d) = (
        pick(&mut rng),
        pick(&mut rng),
        pick(&mut rng),
        pick(&mut rng),
    );
    let random = vec![
        cond(one_hot(a), Profile::Return, None),
        cond(mix(&mut rng, b, 0.65), Profile::Return, drawn),
        cond(
            one_hot(c),
            Profile::Hold,
            Some(set(0.3, 0.7, 0.0, -0.4, 0.95)),
        ),
        cond(
            mix(&mut rng, d, 0.3),
            Profile::Return,
            Some(set(0.2, 0.3, 0.5, 0.6, 0.7)),
        ),
    ];
    let (e, f) = (pick(&mut rng), pick(&mut rng));
    let short = vec![
        cond(
            mix(&mut rng, e, 0.6),
            Profile::Return,
            Some(set(0.5, 0.3, 0.2, 0.25, 0.9)),
        ),
        cond(
            one_hot(f),
            Profile::Hold,
            Some(set(0.25, 0.75, 0.0, -0.7, 0.8)),
        ),
    ];
    Ok((random, short))
}

/// The landmark step's case: a batch of faces with their conditions, the step's inputs and the
/// rollout's frames 1..=[`LSTM_STEPS`] `[steps, B, L, 3]` of `frames` frames.
fn lstm_reference(
    bundle: &ModelBundle,
    case: &str,
    faces: &[&Face],
    conds: &[Condition],
    frames: usize,
) -> Result<Vec<NamedTensor>, OnnxExportError> {
    let lms: Vec<&Tensor> = faces.iter().map(|f| &f.lm0).collect();
    let lm0 = Tensor::cat(&lms, 0).map_err(reference_err)?;
    let rolled = bundle
        .landmarks
        .rollout_with(&lm0, conds, frames, FPS)
        .map_err(reference_err)?;
    let steps = rolled
        .narrow(1, 1, LSTM_STEPS)
        .and_then(|s| s.transpose(0, 1))
        .and_then(|s| s.contiguous())
        .map_err(reference_err)?;
    let key = |io: &str, name: &str| format!("fc_lstm_step.{case}.{io}.{name}");
    let batch = conds.len();
    let stats = bundle.landmarks.config().controls.as_ref();
    let mut progress = vec![Vec::new(); batch];
    let mut raw = Vec::with_capacity(batch * N_CONTROLS);
    let mut normalised = Vec::with_capacity(batch * N_CONTROLS);
    for (row, c) in progress.iter_mut().zip(conds) {
        let warp = match (stats, &c.controls) {
            (Some(stats), Some(ctl)) => timing_warp(stats, c.profile, ctl),
            _ => None,
        };
        *row = super::fc_lstm::progress(frames, FPS, warp.as_ref())?;
        if let Some(stats) = stats {
            let ctl = c.controls.unwrap_or_else(|| stats.mean_controls(c.profile));
            raw.extend(ctl.to_array());
            normalised.extend(match &c.controls {
                Some(ctl) => stats.normalise(c.profile, ctl),
                None => [0.0; N_CONTROLS],
            });
        }
    }
    // [n - 1, B, 3]: step-major, as the steps are fed
    let progress: Vec<f32> = (0..frames - 1)
        .flat_map(|t| progress.iter().flat_map(move |row| row[t]))
        .collect();
    let labels: Vec<f32> = conds.iter().flat_map(|c| c.label.iter().copied()).collect();
    let profiles: Vec<u32> = conds.iter().map(|c| c.profile.index() as u32).collect();
    let mut tensors = vec![
        named(key("in", "lm0"), &lm0)?,
        NamedTensor::f32(
            key("in", "label_weights"),
            vec![batch, bundle.labels.len()],
            labels,
        ),
        NamedTensor::u32(key("in", "profile"), vec![batch], profiles),
        NamedTensor::f32(
            key("in", "frame_count"),
            vec![batch],
            vec![frames as f32; batch],
        ),
        NamedTensor::f32(key("in", "progress"), vec![frames - 1, batch, 3], progress),
        named(key("out", "lm_steps"), &steps)?,
    ];
    if stats.is_some() {
        tensors.push(NamedTensor::f32(
            key("in", "controls"),
            vec![batch, N_CONTROLS],
            normalised,
        ));
        tensors.push(NamedTensor::f32(
            key("in", "controls_raw"),
            vec![batch, N_CONTROLS],
            raw,
        ));
    }
    Ok(tensors)
}
