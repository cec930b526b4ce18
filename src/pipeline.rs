//! Generation pipeline: request -> landmark rollout -> chunked decode -> frames, over a loaded
//! bundle ([`BundleGenerator`], the real [`Generator`]). The request vocabulary and its one
//! validation live in [`crate::core`].

use crate::arkit::{ArkitBasis, DEFAULT_CACHE_CAPACITY};
use crate::core::validate::label_weights;
use crate::core::{
    Controls, ControlsInfo, Frame, GenerateError, Generator, ModelInfo, NeutralCache, Profile,
    ProfileControls, RigProvider,
};
use crate::data::controls::ControlStats;
use crate::mesh::Mesh;
use crate::nn::decoders::{DecoderError, IdentityFeatures, MeshDecoder};
use crate::nn::landmarks::Condition;
use candle_core::Tensor;
use std::ops::ControlFlow;
use std::sync::Arc;

// Re-exported from the vocabulary's old home for `cli/eval.rs`, which still imports them here.
pub use crate::core::{GenerateParams, OutputKind};

/// Frames decoded per MIADNet call: large enough to batch the matmuls, small enough to stream.
pub const DECODE_CHUNK: usize = 8;

/// Custom neutrals whose identity features are kept (the template's are held apart).
pub const FEATURE_CACHE_CAPACITY: usize = 16;

/// How many frames each decoder call of [`decode_chunked`] takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkPlan {
    /// Every call takes `n` frames (the last fewer): the evaluation's throughput decode.
    Fixed(usize),
    /// The first call takes one frame, each next one twice the last, up to `n`: the first
    /// generated frame waits for one single-frame call, the rest decode at the efficient batch.
    Ramp(usize),
}

impl ChunkPlan {
    /// The streaming plan of the pipeline: a ramp up to [`DECODE_CHUNK`].
    pub const STREAM: ChunkPlan = ChunkPlan::Ramp(DECODE_CHUNK);

    /// Frames of call number `call` (0-based), at least 1.
    pub fn len(self, call: usize) -> usize {
        match self {
            ChunkPlan::Fixed(n) => n.max(1),
            ChunkPlan::Ramp(n) => {
                let doubled = 1usize
                    .checked_shl(call.min(63) as u32)
                    .unwrap_or(usize::MAX);
                doubled.min(n.max(1))
            }
        }
    }
}

/// The real generator: FC-LSTM rollout, then MIADNet decoding in chunks, over a loaded bundle.
pub struct BundleGenerator {
    bundle: crate::bundle::model::ModelBundle,
    info: ModelInfo,
    /// The ARKit rig's basis (template rig built, custom neutrals cached), if the bundle has one.
    arkit: Option<Arc<ArkitBasis>>,
    /// The decoder's identity features of the template, encoded at load.
    template_features: IdentityFeatures,
    /// Those of custom neutrals, by a hash of their vertices.
    features: NeutralCache<IdentityFeatures>,
}

impl BundleGenerator {
    /// Wrap a loaded bundle; its ARKit basis (if any) is set up now: the transfer's factorisation
    /// and the template's rig.
    pub fn new(
        bundle: crate::bundle::model::ModelBundle,
    ) -> Result<Self, crate::bundle::model::BundleError> {
        let template = &bundle.topology.template;
        let info = ModelInfo {
            name: bundle.manifest.name.clone(),
            labels: bundle.labels.clone(),
            profiles: Profile::ALL
                .iter()
                .map(|p| p.as_str().to_string())
                .collect(),
            units: bundle.manifest.units.clone(),
            vertex_count: template.vertices.len(),
            landmark_count: bundle.topology.landmarks.len(),
            fps_min: bundle.limits.fps_min,
            fps_max: bundle.limits.fps_max,
            max_frames: bundle.limits.max_frames,
            decode_precision: bundle.decoder.decode_precision().as_str().to_string(),
            controls: bundle
                .landmarks
                .config()
                .controls
                .as_ref()
                .map(controls_info),
        };
        let arkit = arkit_basis_of(&bundle)?.map(Arc::new);
        let template_features = encode_neutral(&bundle, &template.vertices).map_err(|e| {
            crate::bundle::model::BundleError::Invalid {
                file: bundle.dir.clone(),
                message: format!("the decoder cannot encode the template: {e}"),
            }
        })?;
        Ok(Self {
            bundle,
            info,
            arkit,
            template_features,
            features: NeutralCache::new(FEATURE_CACHE_CAPACITY),
        })
    }

    /// Load a bundle directory and wrap it.
    pub fn load(dir: &std::path::Path) -> Result<Self, crate::bundle::model::BundleError> {
        Self::new(crate::bundle::model::ModelBundle::load(dir)?)
    }

    /// [`Self::load`] with the decoder streaming its large matrices in `precision`
    /// ([`crate::bundle::model::ModelBundle::with_decode_precision`]).
    pub fn load_with_decode_precision(
        dir: &std::path::Path,
        precision: crate::nn::ops::Precision,
    ) -> Result<Self, crate::bundle::model::BundleError> {
        let bundle = crate::bundle::model::ModelBundle::load(dir)?;
        Self::new(bundle.with_decode_precision(precision))
    }

    /// The ARKit basis, when the bundle ships one.
    pub fn arkit(&self) -> Option<&Arc<ArkitBasis>> {
        self.arkit.as_ref()
    }

    pub fn bundle(&self) -> &crate::bundle::model::ModelBundle {
        &self.bundle
    }

    /// The decoder's identity features of `neutral`: the template's (encoded at load), a cached
    /// custom neutral's, or a new encode (then cached).
    pub fn identity_features(
        &self,
        neutral: &[[f32; 3]],
    ) -> Result<IdentityFeatures, GenerateError> {
        if neutral == self.bundle.topology.template.vertices.as_slice() {
            return Ok(self.template_features.clone());
        }
        self.features
            .get_or_try_insert(neutral, || encode_neutral(&self.bundle, neutral))
    }

    /// Custom neutrals whose identity features are cached now.
    pub fn cached_features(&self) -> usize {
        self.features.len()
    }

    /// Generate a whole sequence into memory (offline use and tests).
    pub fn generate_all(&self, params: &GenerateParams) -> Result<Vec<Frame>, GenerateError> {
        let mut frames = Vec::with_capacity(params.frames);
        self.generate(params, &mut |f| {
            frames.push(f);
            ControlFlow::Continue(())
        })?;
        Ok(frames)
    }

    fn landmarks_of(&self, mesh: &[[f32; 3]]) -> Vec<[f32; 3]> {
        crate::mesh::gather_points(mesh, &self.bundle.topology.landmarks)
    }
}

/// The bundle's ARKit basis over its template's topology.
fn arkit_basis_of(
    bundle: &crate::bundle::model::ModelBundle,
) -> Result<Option<ArkitBasis>, crate::bundle::model::BundleError> {
    let Some(file) = &bundle.arkit_basis else {
        return Ok(None);
    };
    let template = &bundle.topology.template;
    let generic = Mesh::new(file.neutral.clone(), template.faces.clone());
    let started = std::time::Instant::now();
    let basis = ArkitBasis::new(
        &generic,
        &file.names,
        &file.shapes,
        &template.vertices,
        &bundle.manifest.units,
        DEFAULT_CACHE_CAPACITY,
    )
    .map_err(|e| crate::bundle::model::BundleError::Invalid {
        file: bundle
            .dir
            .join(crate::bundle::arkit_basis::ARKIT_BASIS_FILE),
        message: e.to_string(),
    })?;
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        "ARKit basis ready (template rig built)"
    );
    Ok(Some(basis))
}

/// The decoder's identity features of `neutral` (model units, normalised here) as the
/// pipeline caches them: encoded and bound to its landmarks.
pub(crate) fn encode_neutral(
    bundle: &crate::bundle::model::ModelBundle,
    neutral: &[[f32; 3]],
) -> Result<IdentityFeatures, GenerateError> {
    let norm = &bundle.normalizer;
    let decoder = bundle.decoder.as_dyn();
    let features = decoder
        .encode(&normalized_tensor(norm, neutral)?)
        .map_err(internal)?;
    let lm0 = crate::mesh::gather_points(neutral, &bundle.topology.landmarks);
    decoder
        .bind_landmarks(features, &normalized_tensor(norm, &lm0)?)
        .map_err(internal)
}

fn internal(e: impl std::fmt::Display) -> GenerateError {
    GenerateError::internal(e)
}

/// `[T, N, 3]` as T rows of N points.
fn rows(t: &Tensor) -> candle_core::Result<Vec<Vec<[f32; 3]>>> {
    Ok(t.to_vec3::<f32>()?
        .into_iter()
        .map(|frame| frame.into_iter().map(|p| [p[0], p[1], p[2]]).collect())
        .collect())
}

/// What [`decode_chunked`] hands each chunk to: (offset, landmark rows, normalised displacements).
pub type ChunkSink<'a> =
    dyn FnMut(usize, &Tensor, Tensor) -> Result<ControlFlow<()>, DecoderError> + 'a;

/// The one chunked decode, used by the pipeline, the evaluation and the benchmark: decode
/// `landmarks` (`[T, 68, 3]`, normalised) against `lm0` (`[68, 3]`) with `features` of one
/// neutral, as many frames per decoder call as `plan` says. Each call is reported to the thread's
/// [`GenerationObserver`](crate::core::GenerationObserver), then `on_chunk` gets the chunk's first
/// row (an offset into `landmarks`), its landmark rows and the decoder's normalised displacements
/// `[n, V, 3]`; `on_chunk` returning `Break` stops the decode.
pub fn decode_chunked(
    decoder: &dyn MeshDecoder,
    features: &IdentityFeatures,
    landmarks: &Tensor,
    lm0: &Tensor,
    plan: ChunkPlan,
    on_chunk: &mut ChunkSink<'_>,
) -> Result<(), DecoderError> {
    let total = landmarks.dim(0)?;
    let (mut start, mut call) = (0, 0);
    while start < total {
        let len = plan.len(call).min(total - start);
        call += 1;
        crate::core::report_decode_batch(len);
        let lm_chunk = landmarks.narrow(0, start, len)?;
        let delta = lm_chunk.broadcast_sub(lm0)?;
        // On rayon's pool, the decode's parallel kernels fork from a worker instead of each
        // injecting its job from this thread and waiting (about 8% of a single-frame call).
        let displacements = rayon::scope(|_| decoder.decode(features, &delta, lm0))?;
        if on_chunk(start, &lm_chunk, displacements)?.is_break() {
            break;
        }
        start += len;
    }
    Ok(())
}

fn normalized_tensor(
    norm: &crate::nn::landmarks::fc_lstm::LandmarkNormalizer,
    points: &[[f32; 3]],
) -> Result<Tensor, GenerateError> {
    Tensor::from_vec(
        norm.normalize_flat(points),
        (1, points.len(), 3),
        &candle_core::Device::Cpu,
    )
    .map_err(internal)
}

impl BundleGenerator {
    /// The landmark generator's conditioning for a request: its label weights, profile and the
    /// controls it resolves to (none when it sets none and has no seed: the mean).
    pub fn condition_of(&self, params: &GenerateParams) -> Result<Condition, GenerateError> {
        let label = label_weights(params, &self.info)?;
        let c = &params.controls;
        let controls = match &self.bundle.landmarks.config().controls {
            Some(stats) if c.any_motion_control() => {
                Some(stats.resolve(params.profile, c.timing, c.asymmetry, c.seed))
            }
            _ => None,
        };
        Ok(Condition {
            label,
            profile: params.profile,
            controls,
        })
    }
}

/// `/v1/model`'s view of a generator's control statistics.
fn controls_info(stats: &ControlStats) -> ControlsInfo {
    ControlsInfo {
        profiles: Profile::ALL
            .iter()
            .map(|&p| ProfileControls {
                profile: p.as_str().to_string(),
                mean: stats.mean_controls(p),
                min: Controls::from_array(stats.min[p.index()]),
                max: Controls::from_array(stats.max[p.index()]),
            })
            .collect(),
    }
}

impl Generator for BundleGenerator {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn template(&self) -> &Mesh {
        &self.bundle.topology.template
    }

    fn rigs(&self) -> Vec<Arc<dyn RigProvider>> {
        self.arkit
            .iter()
            .map(|a| a.clone() as Arc<dyn RigProvider>)
            .collect()
    }

    fn generate(
        &self,
        params: &GenerateParams,
        sink: &mut dyn FnMut(Frame) -> ControlFlow<()>,
    ) -> Result<usize, GenerateError> {
        self.validate(params)?;
        let condition = self.condition_of(params)?;
        let norm = &self.bundle.normalizer;
        let neutral: &[[f32; 3]] = params
            .neutral
            .as_deref()
            .unwrap_or(&self.bundle.topology.template.vertices);
        let lm0 = self.landmarks_of(neutral);
        let lm0_n = normalized_tensor(norm, &lm0)?;
        let rolled = self
            .bundle
            .landmarks
            .rollout_with(&lm0_n, &[condition], params.frames, params.fps)
            .map_err(internal)?
            .squeeze(0)
            .map_err(internal)?;
        let decoder = self.bundle.decoder.as_dyn();
        let features = self.identity_features(neutral)?;
        let lm0_flat = lm0_n.squeeze(0).map_err(internal)?;
        let frame_of = |index: usize, disp: Option<&[[f32; 3]]>, lm: Option<&[[f32; 3]]>| {
            let k = params.intensity;
            let values = neutral
                .iter()
                .enumerate()
                .map(|(v, p)| {
                    let d = disp.map_or([0.0; 3], |d| d[v]);
                    let d = [d[0] * k, d[1] * k, d[2] * k];
                    match params.output {
                        OutputKind::Positions => [p[0] + d[0], p[1] + d[1], p[2] + d[2]],
                        OutputKind::Displacements => d,
                    }
                })
                .collect();
            let landmarks = params.include_landmarks.then(|| {
                lm0.iter()
                    .enumerate()
                    .map(|(j, p0)| {
                        let p = lm.map_or(*p0, |l| l[j]);
                        std::array::from_fn(|c| p0[c] + k * (p[c] - p0[c]))
                    })
                    .collect()
            });
            Frame {
                index,
                time: index as f32 / params.fps,
                values,
                landmarks,
            }
        };
        if sink(frame_of(0, None, None)).is_break() {
            return Ok(1);
        }
        let mut sent = 1;
        let rest = rolled.narrow(0, 1, params.frames - 1).map_err(internal)?;
        let mut emit = |offset: usize, lm_chunk: &Tensor, disp_n: Tensor| {
            let disp = (disp_n * f64::from(norm.scale))?;
            let disp_rows = rows(&disp)?;
            let lm_rows = rows(lm_chunk)?;
            for (j, (d, l)) in disp_rows.iter().zip(&lm_rows).enumerate() {
                let l: Vec<[f32; 3]> = l.iter().map(|p| norm.denormalize(*p)).collect();
                sent += 1;
                if sink(frame_of(1 + offset + j, Some(d), Some(&l))).is_break() {
                    return Ok(ControlFlow::Break(()));
                }
            }
            Ok(ControlFlow::Continue(()))
        };
        decode_chunked(
            decoder,
            &features,
            &rest,
            &lm0_flat,
            ChunkPlan::STREAM,
            &mut emit,
        )
        .map_err(internal)?;
        Ok(sent)
    }
}

#[cfg(test)]
mod tests {
    use super::ChunkPlan;

    #[test]
    fn chunk_plans() {
        let ramp: Vec<usize> = (0..6).map(|c| ChunkPlan::Ramp(8).len(c)).collect();
        assert_eq!(ramp, [1, 2, 4, 8, 8, 8]);
        assert_eq!(ChunkPlan::Ramp(5).len(3), 5);
        assert_eq!(
            ChunkPlan::Ramp(8).len(usize::MAX),
            8,
            "no overflow far into a sequence"
        );
        assert_eq!(ChunkPlan::Fixed(8).len(0), 8);
        assert_eq!(ChunkPlan::Fixed(0).len(0), 1, "at least one frame per call");
        assert_eq!(ChunkPlan::Ramp(0).len(2), 1);
    }
}
