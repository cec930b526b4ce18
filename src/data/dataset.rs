//! The dataset interface the trainers read: sequences, identity splits, and
//! meshes materialised on demand at any number of frames.
//!
//! A synthetic (ICT-4D) dataset holds parameters only. Each identity's 55
//! transferred expression shapes are computed on first use and cached in
//! memory (per-identity locks, so different identities fill in parallel):
//! about 4.4 MB per identity for full meshes, 45 KB for the landmark-only
//! cache that [`Dataset::sample_landmarks`] uses. An imported dataset (CoMA)
//! holds meshes and resamples them linearly in time.

use super::Profile;
use super::controls::{ControlStats, Controls};
use super::motion::{MotionConfig, MotionParams};
use super::recipe::RecipeError;
use super::store::{
    self, FaceModelRef, MeshStore, MixPart, SequenceKind, StoredDataset, StoredSource,
    SynthSequence, SyntheticStore,
};
use crate::face_model::{DeformationTransfer, FaceModel, FaceModelError, TransferError};
use crate::mesh::{Mesh, rows3};
use crate::tensors::{TensorFile, TensorFileError};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// A subset of sequences chosen by identity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Split {
    /// The first three quarters of the identities.
    Train,
    /// The last quarter of the identities.
    Test,
    /// Cross-validation fold k (0..4): every identity outside fold k.
    FoldTrain(usize),
    /// Cross-validation fold k (0..4): the k-th quarter of the identities.
    FoldTest(usize),
}

/// Number of identity folds.
pub const FOLDS: usize = 4;

/// One sequence's identity, label and profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SequenceInfo {
    pub index: usize,
    pub identity: usize,
    /// The label (a mix's first label).
    pub label: usize,
    pub profile: Profile,
    pub kind: SequenceKind,
}

/// A sequence materialised at `n` frames.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledSequence {
    pub info: SequenceInfo,
    /// The identity's neutral mesh, template vertex order, cm.
    pub neutral: Vec<[f32; 3]>,
    /// n meshes; `frames[0] == neutral` exactly.
    pub frames: Vec<Vec<[f32; 3]>>,
    /// n x 68 landmark positions.
    pub landmarks: Vec<Vec<[f32; 3]>>,
}

/// Dataset failures.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot read {path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error(transparent)]
    FaceModel(#[from] FaceModelError),
    #[error(transparent)]
    Transfer(#[from] TransferError),
    #[error(transparent)]
    Recipe(#[from] RecipeError),
    #[error(
        "dataset {dir}: no face model with sha256 {sha256} found (tried: {tried}); set FC4DFS_FACE_MODEL"
    )]
    FaceModelNotFound {
        dir: PathBuf,
        sha256: String,
        tried: String,
    },
    #[error("sequence {index} does not exist (the dataset has {count})")]
    NoSuchSequence { index: usize, count: usize },
    #[error("identity {index} does not exist (the dataset has {count})")]
    NoSuchIdentity { index: usize, count: usize },
    #[error("a sequence is sampled at 2 frames or more, not {n}")]
    FrameCount { n: usize },
    #[error("{path}: {message}")]
    Mesh { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// Which kind of source a dataset has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetKind {
    /// ICT-4D: parameters, meshes from the face model.
    Synthetic,
    /// Imported meshes (CoMA).
    Meshes,
}

/// An opened dataset.
pub struct Dataset {
    dir: PathBuf,
    labels: Vec<String>,
    landmark_ids: Vec<u32>,
    template: Mesh,
    sequences: Vec<SequenceInfo>,
    identity_count: usize,
    source: Source,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("dir", &self.dir)
            .field("labels", &self.labels)
            .field("sequences", &self.sequences.len())
            .field("identities", &self.identity_count)
            .field("vertices", &self.template.vertices.len())
            .finish()
    }
}

enum Source {
    Synthetic(Box<Synthetic>),
    Meshes(Box<Meshes>),
}

type Shapes = Vec<Vec<[f32; 3]>>;

struct Synthetic {
    model: FaceModel,
    face_model: FaceModelRef,
    transfer: DeformationTransfer,
    identities: Vec<IdentityCache>,
    sequences: Vec<SynthSequence>,
    /// Per sequence, per track: the shape index.
    track_shapes: Vec<Vec<usize>>,
}

struct IdentityCache {
    coefficients: Vec<f32>,
    neutral: Mutex<Option<Arc<Vec<[f32; 3]>>>>,
    shapes: Mutex<Option<Arc<Shapes>>>,
    /// Per shape: the 68 landmark rows of the transferred shape.
    landmark_shapes: Mutex<Option<Arc<Shapes>>>,
}

struct Meshes {
    store: MeshStore,
    neutrals: Vec<Vec<[f32; 3]>>,
    /// Per sequence, per source frame: 68 landmark displacements.
    landmark_tracks: Vec<Vec<Vec<[f32; 3]>>>,
}

impl Dataset {
    /// Open a dataset directory written by `data synth` or `data import-coma`.
    ///
    /// A synthetic dataset needs its face model (same sha256): the recorded
    /// path, `FC4DFS_FACE_MODEL`, or the default path are tried.
    pub fn open(dir: &Path) -> Result<Self, DataError> {
        Self::open_with_face_model(dir, None)
    }

    /// Like [`Dataset::open`], trying `face_model` first.
    pub fn open_with_face_model(dir: &Path, face_model: Option<&Path>) -> Result<Self, DataError> {
        let stored = store::read_dataset(dir)?;
        let labels = stored.labels.clone();
        match stored.source {
            StoredSource::Synthetic(s) => {
                let (model, _) = find_face_model(dir, &s.face_model, face_model)?;
                Self::from_synthetic(dir, labels, s, model)
            }
            StoredSource::Meshes(m) => Self::from_meshes(dir, labels, m),
        }
    }

    /// Build a synthetic dataset from its stored parameters and an already loaded model.
    pub(crate) fn from_synthetic(
        dir: &Path,
        labels: Vec<String>,
        s: SyntheticStore,
        model: FaceModel,
    ) -> Result<Self, DataError> {
        let path = dir.join(store::DATASET_FILE);
        let bad = |message: String| DataError::Format {
            path: path.clone(),
            message,
        };
        let identity_count = s.identities.len();
        for (i, id) in s.identities.iter().enumerate() {
            if id.coefficients.len() > model.identity_modes()
                || !id.coefficients.iter().all(|c| c.is_finite())
            {
                return Err(bad(format!("identity {i} has invalid coefficients")));
            }
        }
        let mut sequences = Vec::with_capacity(s.sequences.len());
        let mut track_shapes = Vec::with_capacity(s.sequences.len());
        for (index, seq) in s.sequences.iter().enumerate() {
            check_sequence(index, seq.identity, identity_count, seq.label, labels.len())
                .map_err(&bad)?;
            seq.motion
                .validate()
                .map_err(|e| bad(format!("sequence {index}: {e}")))?;
            if seq.motion.profile != seq.profile {
                return Err(bad(format!(
                    "sequence {index}: motion profile differs from the sequence's"
                )));
            }
            let shapes = seq
                .motion
                .tracks
                .iter()
                .map(|t| {
                    model.expression_index(&t.name).ok_or_else(|| {
                        bad(format!(
                            "sequence {index}: the face model has no shape `{}`",
                            t.name
                        ))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            check_mix(index, seq, labels.len()).map_err(&bad)?;
            track_shapes.push(shapes);
            sequences.push(SequenceInfo {
                index,
                identity: seq.identity,
                label: seq.label,
                profile: seq.profile,
                kind: seq.kind,
            });
        }
        let transfer = DeformationTransfer::from_model(&model)?;
        let identities = s
            .identities
            .iter()
            .map(|id| IdentityCache {
                coefficients: id.coefficients.clone(),
                neutral: Mutex::new(None),
                shapes: Mutex::new(None),
                landmark_shapes: Mutex::new(None),
            })
            .collect();
        Ok(Self {
            dir: dir.to_path_buf(),
            labels,
            landmark_ids: model.landmarks.clone(),
            template: model.neutral.clone(),
            sequences,
            identity_count,
            source: Source::Synthetic(Box::new(Synthetic {
                model,
                face_model: s.face_model,
                transfer,
                identities,
                sequences: s.sequences,
                track_shapes,
            })),
        })
    }

    fn from_meshes(dir: &Path, labels: Vec<String>, m: MeshStore) -> Result<Self, DataError> {
        let template_path = dir.join(&m.template);
        let tbytes = read_file(&template_path)?;
        let st = parse_safetensors(&template_path, &tbytes)?;
        let (tshape, tverts) = tensor_f32(&st, "vertices")?;
        let (fshape, tfaces) = tensor_u32(&st, "faces")?;
        let (_, landmark_ids) = tensor_u32(&st, "landmarks")?;
        let bad = |path: &Path, message: String| DataError::Format {
            path: path.to_path_buf(),
            message,
        };
        if tshape.len() != 2 || tshape[1] != 3 || fshape.len() != 2 || fshape[1] != 3 {
            return Err(bad(&template_path, "vertices/faces must be [N,3]".into()));
        }
        let v = tshape[0];
        if tfaces.iter().any(|&i| i as usize >= v) || landmark_ids.iter().any(|&i| i as usize >= v)
        {
            return Err(bad(
                &template_path,
                "a face or landmark refers to a missing vertex".into(),
            ));
        }
        let template = Mesh::new(rows3(&tverts), rows3(&tfaces));
        let neutrals_path = dir.join(&m.neutrals);
        let nbytes = read_file(&neutrals_path)?;
        let nst = parse_safetensors(&neutrals_path, &nbytes)?;
        let (nshape, nvals) = tensor_f32(&nst, "neutrals")?;
        if nshape != [m.subjects.len(), v, 3] {
            return Err(bad(
                &neutrals_path,
                format!("neutrals has shape {nshape:?}"),
            ));
        }
        let neutrals: Vec<Vec<[f32; 3]>> = nvals.chunks_exact(v * 3).map(rows3).collect();
        let lm_path = dir.join(&m.landmarks);
        let lbytes = read_file(&lm_path)?;
        let lst = parse_safetensors(&lm_path, &lbytes)?;
        let l = landmark_ids.len();
        let mut landmark_tracks = Vec::with_capacity(m.sequences.len());
        let mut sequences = Vec::with_capacity(m.sequences.len());
        let path = dir.join(store::DATASET_FILE);
        for (index, seq) in m.sequences.iter().enumerate() {
            check_sequence(
                index,
                seq.identity,
                m.subjects.len(),
                seq.label,
                labels.len(),
            )
            .map_err(|e| bad(&path, e))?;
            if seq.frames < 2 {
                return Err(bad(
                    &path,
                    format!("sequence {index} has {} frames", seq.frames),
                ));
            }
            let (shape, vals) = tensor_f32(&lst, &format!("seq{index}"))?;
            if shape != [seq.frames, l, 3] {
                return Err(bad(&lm_path, format!("seq{index} has shape {shape:?}")));
            }
            landmark_tracks.push(vals.chunks_exact(l * 3).map(rows3).collect());
            sequences.push(SequenceInfo {
                index,
                identity: seq.identity,
                label: seq.label,
                profile: seq.profile,
                kind: SequenceKind::Pure,
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            labels,
            landmark_ids,
            template,
            sequences,
            identity_count: m.subjects.len(),
            source: Source::Meshes(Box::new(Meshes {
                store: m,
                neutrals,
                landmark_tracks,
            })),
        })
    }

    pub fn labels(&self) -> &[String] {
        &self.labels
    }

    /// The 68 landmark vertex ids into the template.
    pub fn landmark_ids(&self) -> &[u32] {
        &self.landmark_ids
    }

    /// The generic neutral (synthetic: the face model's region crop; imported: the template).
    pub fn template(&self) -> &Mesh {
        &self.template
    }

    pub fn sequences(&self) -> &[SequenceInfo] {
        &self.sequences
    }

    /// Pure sequence indices of a split (empty for a fold index >= 4): the grid every table
    /// and the decoder and classifier training read.
    pub fn split(&self, s: Split) -> Vec<usize> {
        self.split_members(s, false)
    }

    /// Every sequence index of a split, the varied and mixed ones included.
    pub fn split_with_variations(&self, s: Split) -> Vec<usize> {
        self.split_members(s, true)
    }

    fn split_members(&self, s: Split, variations: bool) -> Vec<usize> {
        let ids = split_identities(self.identity_count, s);
        let mut member = vec![false; self.identity_count];
        for i in ids {
            member[i] = true;
        }
        self.sequences
            .iter()
            .filter(|q| member[q.identity] && (variations || q.kind.is_pure()))
            .map(|q| q.index)
            .collect()
    }

    /// A sequence's label weights (one per label, summing to 1): one-hot, or a mix's two.
    pub fn label_weights(&self, seq: usize) -> Result<Vec<f32>, DataError> {
        self.check_sequence(seq)?;
        let info = self.sequences[seq];
        let mut w = vec![0.0; self.labels.len()];
        match self.mix_of(seq) {
            Some(m) => {
                w[info.label] += 1.0 - m.weight;
                w[m.label] += m.weight;
            }
            None => w[info.label] = 1.0,
        }
        Ok(w)
    }

    /// A mixed sequence's second label.
    pub fn mix_of(&self, seq: usize) -> Option<MixPart> {
        match &self.source {
            Source::Synthetic(s) => s.sequences.get(seq).and_then(|q| q.mix),
            Source::Meshes(_) => None,
        }
    }

    /// The controls of a synthetic sequence (timing, asymmetry, intensity of its motion).
    pub fn controls(&self, seq: usize) -> Option<Controls> {
        self.motion(seq).map(Controls::of_motion)
    }

    /// The controls' statistics over `sequences`, with `draw` the distribution a seed draws
    /// from; `None` when a profile has no sequence with controls (an imported dataset).
    pub fn control_stats(&self, sequences: &[usize], draw: MotionConfig) -> Option<ControlStats> {
        let samples: Vec<_> = sequences
            .iter()
            .filter_map(|&s| Some((self.sequences.get(s)?.profile, self.controls(s)?)))
            .collect();
        ControlStats::from_samples(&samples, draw)
    }

    pub fn identity_count(&self) -> usize {
        self.identity_count
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn kind(&self) -> DatasetKind {
        match self.source {
            Source::Synthetic(_) => DatasetKind::Synthetic,
            Source::Meshes(_) => DatasetKind::Meshes,
        }
    }

    /// The face model of a synthetic dataset.
    pub fn face_model(&self) -> Option<&FaceModel> {
        match &self.source {
            Source::Synthetic(s) => Some(&s.model),
            Source::Meshes(_) => None,
        }
    }

    /// Where a synthetic dataset's face model was found and its hash.
    pub fn face_model_ref(&self) -> Option<&FaceModelRef> {
        match &self.source {
            Source::Synthetic(s) => Some(&s.face_model),
            Source::Meshes(_) => None,
        }
    }

    /// The motion parameters of a synthetic sequence.
    pub fn motion(&self, seq: usize) -> Option<&MotionParams> {
        match &self.source {
            Source::Synthetic(s) => s.sequences.get(seq).map(|q| &q.motion),
            Source::Meshes(_) => None,
        }
    }

    /// The identity coefficients of a synthetic identity.
    pub fn identity_coefficients(&self, identity: usize) -> Option<&[f32]> {
        match &self.source {
            Source::Synthetic(s) => s
                .identities
                .get(identity)
                .map(|i| i.coefficients.as_slice()),
            Source::Meshes(_) => None,
        }
    }

    /// The identity's neutral mesh (template order, cm).
    pub fn neutral(&self, identity: usize) -> Result<Vec<[f32; 3]>, DataError> {
        Ok(self.neutral_arc(identity)?.as_ref().clone())
    }

    fn neutral_arc(&self, identity: usize) -> Result<Arc<Vec<[f32; 3]>>, DataError> {
        self.check_identity(identity)?;
        match &self.source {
            Source::Synthetic(s) => {
                let id = &s.identities[identity];
                cached(&id.neutral, || {
                    Ok(s.model.identity_neutral(&id.coefficients)?)
                })
            }
            Source::Meshes(m) => Ok(Arc::new(m.neutrals[identity].clone())),
        }
    }

    /// A synthetic identity's transferred expression shapes (offsets, one per
    /// model shape), computed once and cached.
    pub fn transferred_shapes(
        &self,
        identity: usize,
    ) -> Result<Arc<Vec<Vec<[f32; 3]>>>, DataError> {
        self.check_identity(identity)?;
        let Source::Synthetic(s) = &self.source else {
            return Err(DataError::Invalid(
                "an imported dataset has no expression shapes".into(),
            ));
        };
        let neutral = self.neutral_arc(identity)?;
        cached(&s.identities[identity].shapes, || {
            Ok(s.transfer.transfer_all(&neutral)?)
        })
    }

    /// Drop an identity's cached meshes (they are recomputed on the next use).
    pub fn clear_cache(&self, identity: usize) {
        if let Source::Synthetic(s) = &self.source
            && let Some(id) = s.identities.get(identity)
        {
            *lock(&id.shapes) = None;
            *lock(&id.landmark_shapes) = None;
            *lock(&id.neutral) = None;
        }
    }

    /// Landmark rows of the transferred shapes; reuses the full cache if present,
    /// otherwise solves once and keeps only the landmark rows.
    fn landmark_shapes(&self, s: &Synthetic, identity: usize) -> Result<Arc<Shapes>, DataError> {
        let id = &s.identities[identity];
        cached(&id.landmark_shapes, || {
            let full = lock(&id.shapes).clone();
            let full = match full {
                Some(f) => f,
                None => Arc::new(s.transfer.transfer_all(&self.neutral_arc(identity)?)?),
            };
            Ok(full
                .iter()
                .map(|shape| self.pick_landmarks(shape))
                .collect())
        })
    }

    fn pick_landmarks(&self, mesh: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.landmark_ids
            .iter()
            .map(|&i| mesh[i as usize])
            .collect()
    }

    /// The normalised time at which the sequence is at its apex (synthetic: exact;
    /// imported: the source frame with the largest mean landmark displacement).
    pub fn apex_time(&self, seq: usize) -> Result<f32, DataError> {
        self.check_sequence(seq)?;
        match &self.source {
            Source::Synthetic(s) => Ok(s.sequences[seq].motion.apex_time()),
            Source::Meshes(m) => {
                let track = &m.landmark_tracks[seq];
                let score = |f: &Vec<[f32; 3]>| f.iter().map(|d| norm(*d)).sum::<f32>();
                let best = track
                    .iter()
                    .enumerate()
                    .max_by(|a, b| score(a.1).total_cmp(&score(b.1)))
                    .map_or(0, |(i, _)| i);
                Ok(best as f32 / (track.len() - 1).max(1) as f32)
            }
        }
    }

    /// One mesh of a sequence at normalised time `t` in [0, 1].
    pub fn mesh_at(&self, seq: usize, t: f32) -> Result<Vec<[f32; 3]>, DataError> {
        self.check_sequence(seq)?;
        let mut frames = self.frames_at(seq, &[t])?;
        Ok(frames.pop().unwrap_or_default())
    }

    /// `n` frames evenly over the sequence's normalised time (frame i at t = i/(n-1)).
    pub fn sample(&self, seq: usize, n: usize) -> Result<SampledSequence, DataError> {
        self.check_sequence(seq)?;
        let times = frame_times(n)?;
        let info = self.sequences[seq];
        let neutral = self.neutral_arc(info.identity)?.as_ref().clone();
        let frames = self.frames_at(seq, &times)?;
        let landmarks = frames.iter().map(|f| self.pick_landmarks(f)).collect();
        Ok(SampledSequence {
            info,
            neutral,
            frames,
            landmarks,
        })
    }

    /// The n x 68 landmark positions only (cheap: no full mesh is built).
    /// Equal to `sample(seq, n).landmarks`.
    pub fn sample_landmarks(&self, seq: usize, n: usize) -> Result<Vec<Vec<[f32; 3]>>, DataError> {
        self.landmarks_at_times(seq, &frame_times(n)?)
    }

    /// A sequence's landmarks at normalised times `times` (each in [0, 1]).
    pub fn landmarks_at_times(
        &self,
        seq: usize,
        times: &[f32],
    ) -> Result<Vec<Vec<[f32; 3]>>, DataError> {
        self.check_sequence(seq)?;
        let times = times.to_vec();
        let info = self.sequences[seq];
        let neutral = self.neutral_arc(info.identity)?;
        let base = self.pick_landmarks(&neutral);
        match &self.source {
            Source::Synthetic(s) => {
                let shapes = self.landmark_shapes(s, info.identity)?;
                Ok(synth_frames(s, seq, &base, &shapes, &times))
            }
            Source::Meshes(m) => Ok(times
                .iter()
                .map(|&t| resample(&base, &m.landmark_tracks[seq], t))
                .collect()),
        }
    }

    fn frames_at(&self, seq: usize, times: &[f32]) -> Result<Vec<Vec<[f32; 3]>>, DataError> {
        let info = self.sequences[seq];
        let neutral = self.neutral_arc(info.identity)?;
        match &self.source {
            Source::Synthetic(s) => {
                let shapes = self.transferred_shapes(info.identity)?;
                Ok(synth_frames(s, seq, &neutral, &shapes, times))
            }
            Source::Meshes(m) => {
                let disp = m.read_displacements(&self.dir, seq, self.template.vertices.len())?;
                Ok(times
                    .iter()
                    .map(|&t| resample(&neutral, &disp, t))
                    .collect())
            }
        }
    }

    fn check_sequence(&self, seq: usize) -> Result<(), DataError> {
        if seq < self.sequences.len() {
            Ok(())
        } else {
            Err(DataError::NoSuchSequence {
                index: seq,
                count: self.sequences.len(),
            })
        }
    }

    fn check_identity(&self, identity: usize) -> Result<(), DataError> {
        if identity < self.identity_count {
            Ok(())
        } else {
            Err(DataError::NoSuchIdentity {
                index: identity,
                count: self.identity_count,
            })
        }
    }
}

impl Meshes {
    fn read_displacements(
        &self,
        dir: &Path,
        seq: usize,
        v: usize,
    ) -> Result<Vec<Vec<[f32; 3]>>, DataError> {
        let entry = &self.store.sequences[seq];
        let path = dir.join(&entry.file);
        let bytes = read_file(&path)?;
        let st = parse_safetensors(&path, &bytes)?;
        let (shape, vals) = tensor_f32(&st, "displacements")?;
        if shape != [entry.frames, v, 3] {
            return Err(DataError::Format {
                path,
                message: format!(
                    "displacements has shape {shape:?}, expected [{}, {v}, 3]",
                    entry.frames
                ),
            });
        }
        Ok(vals.chunks_exact(v * 3).map(rows3).collect())
    }
}

/// Identities of a split: train = [0, 3n/4), test = [3n/4, n), fold k = [k n/4, (k+1) n/4).
pub fn split_identities(n: usize, s: Split) -> Vec<usize> {
    let bound = |k: usize| k * n / FOLDS;
    match s {
        Split::Train => (0..bound(FOLDS - 1)).collect(),
        Split::Test => (bound(FOLDS - 1)..n).collect(),
        Split::FoldTest(k) if k < FOLDS => (bound(k)..bound(k + 1)).collect(),
        Split::FoldTrain(k) if k < FOLDS => (0..n)
            .filter(|&i| i < bound(k) || i >= bound(k + 1))
            .collect(),
        Split::FoldTest(k) | Split::FoldTrain(k) => {
            tracing::warn!(fold = k, "there are only {FOLDS} identity folds");
            Vec::new()
        }
    }
}

/// Normalised times of `n` evenly spread frames.
pub fn frame_times(n: usize) -> Result<Vec<f32>, DataError> {
    if n < 2 {
        return Err(DataError::FrameCount { n });
    }
    let last = (n - 1) as f32;
    Ok((0..n)
        .map(|i| if i + 1 == n { 1.0 } else { i as f32 / last })
        .collect())
}

/// `base + sum_k w_k(t) * shapes[k]` for a synthetic sequence at each time.
/// Shapes with zero weight are skipped, so t = 0 gives `base` exactly.
fn synth_frames(
    s: &Synthetic,
    seq: usize,
    base: &[[f32; 3]],
    shapes: &Shapes,
    times: &[f32],
) -> Vec<Vec<[f32; 3]>> {
    let motion = &s.sequences[seq].motion;
    let track_shapes = &s.track_shapes[seq];
    times
        .iter()
        .map(|&t| {
            let mut out = base.to_vec();
            for (w, &k) in motion.track_weights(t).iter().zip(track_shapes) {
                if *w == 0.0 {
                    continue;
                }
                for (o, d) in out.iter_mut().zip(&shapes[k]) {
                    for c in 0..3 {
                        o[c] += w * d[c];
                    }
                }
            }
            out
        })
        .collect()
}

/// `base + displacement(t)`, the displacement linearly interpolated between source frames.
fn resample(base: &[[f32; 3]], disp: &[Vec<[f32; 3]>], t: f32) -> Vec<[f32; 3]> {
    let last = disp.len().saturating_sub(1);
    let p = t.clamp(0.0, 1.0) * last as f32;
    let i0 = (p.floor() as usize).min(last);
    let i1 = (i0 + 1).min(last);
    let f = p - i0 as f32;
    base.iter()
        .zip(disp[i0].iter().zip(&disp[i1]))
        .map(|(b, (a, c))| std::array::from_fn(|k| b[k] + (a[k] + (c[k] - a[k]) * f)))
        .collect()
}

/// A mix names another label with a weight in (0, 1); other kinds have no mix.
fn check_mix(index: usize, seq: &SynthSequence, n_labels: usize) -> Result<(), String> {
    match (seq.kind, seq.mix) {
        (SequenceKind::Mix, Some(m)) => {
            if m.label >= n_labels || m.label == seq.label || !(m.weight > 0.0 && m.weight < 1.0) {
                return Err(format!(
                    "sequence {index}: mix of label {} with {} at weight {} is invalid",
                    seq.label, m.label, m.weight
                ));
            }
            Ok(())
        }
        (SequenceKind::Mix, None) => {
            Err(format!("sequence {index}: a mix without its second label"))
        }
        (_, Some(_)) => Err(format!("sequence {index}: only a mix has a second label")),
        _ => Ok(()),
    }
}

fn check_sequence(
    index: usize,
    identity: usize,
    ids: usize,
    label: usize,
    labels: usize,
) -> Result<(), String> {
    if identity >= ids {
        return Err(format!(
            "sequence {index} refers to identity {identity} of {ids}"
        ));
    }
    if label >= labels {
        return Err(format!(
            "sequence {index} refers to label {label} of {labels}"
        ));
    }
    Ok(())
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Fill `slot` once (callers for the same slot wait; an error leaves it empty).
fn cached<T>(
    slot: &Mutex<Option<Arc<T>>>,
    make: impl FnOnce() -> Result<T, DataError>,
) -> Result<Arc<T>, DataError> {
    let mut guard = lock(slot);
    if let Some(v) = guard.as_ref() {
        return Ok(v.clone());
    }
    let v = Arc::new(make()?);
    *guard = Some(v.clone());
    Ok(v)
}

/// Find the face model a synthetic dataset was made with (by sha256).
pub(crate) fn find_face_model(
    dir: &Path,
    reference: &FaceModelRef,
    first: Option<&Path>,
) -> Result<(FaceModel, PathBuf), DataError> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    candidates.extend(first.map(Path::to_path_buf));
    candidates.extend(std::env::var_os("FC4DFS_FACE_MODEL").map(PathBuf::from));
    candidates.push(PathBuf::from(&reference.absolute_path));
    candidates.push(PathBuf::from(&reference.path));
    candidates.push(dir.join(&reference.path));
    candidates.push(PathBuf::from(crate::DEFAULT_FACE_MODEL));
    let mut tried = Vec::new();
    for c in candidates {
        if tried.contains(&c) {
            continue;
        }
        tried.push(c.clone());
        let Ok(bytes) = std::fs::read(&c) else {
            continue;
        };
        if crate::files::sha256_hex(&bytes) != reference.sha256 {
            tracing::debug!(path = %c.display(), "face model candidate has another sha256");
            continue;
        }
        let model = FaceModel::from_bytes(&c, &bytes, reference.region)?;
        return Ok((model, c));
    }
    Err(DataError::FaceModelNotFound {
        dir: dir.to_path_buf(),
        sha256: reference.sha256.clone(),
        tried: tried
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
    })
}

fn read_file(path: &Path) -> Result<Vec<u8>, DataError> {
    std::fs::read(path).map_err(|error| DataError::Io {
        path: path.to_path_buf(),
        error,
    })
}

fn parse_safetensors<'a>(path: &Path, bytes: &'a [u8]) -> Result<TensorFile<'a>, DataError> {
    Ok(TensorFile::parse(path, bytes)?)
}

impl From<TensorFileError> for DataError {
    fn from(e: TensorFileError) -> Self {
        match e {
            TensorFileError::Format { path, message } => DataError::Format {
                path,
                message: format!("not a valid safetensors file: {message}"),
            },
            TensorFileError::Tensor {
                path,
                name,
                message,
            } => DataError::Format {
                path,
                message: format!("tensor `{name}` {message}"),
            },
        }
    }
}

fn tensor_f32(st: &TensorFile<'_>, name: &str) -> Result<(Vec<usize>, Vec<f32>), DataError> {
    Ok(st.f32s_any_shape(name)?)
}

fn tensor_u32(st: &TensorFile<'_>, name: &str) -> Result<(Vec<usize>, Vec<u32>), DataError> {
    Ok(st.u32s_any_shape(name)?)
}

pub(crate) fn norm(d: [f32; 3]) -> f32 {
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// The dataset's stored parameters (for tools that rewrite or inspect them).
pub fn read_stored(dir: &Path) -> Result<StoredDataset, DataError> {
    store::read_dataset(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint_and_cover() {
        for n in [1usize, 4, 7, 12, 100, 101] {
            let train = split_identities(n, Split::Train);
            let test = split_identities(n, Split::Test);
            assert_eq!(train.len() + test.len(), n);
            assert!(train.iter().all(|i| !test.contains(i)));
            assert_eq!(train.len(), 3 * n / 4);
            let mut all: Vec<usize> = Vec::new();
            for k in 0..FOLDS {
                let ft = split_identities(n, Split::FoldTest(k));
                let fr = split_identities(n, Split::FoldTrain(k));
                assert_eq!(ft.len() + fr.len(), n);
                assert!(ft.iter().all(|i| !fr.contains(i)));
                all.extend(ft);
            }
            all.sort();
            assert_eq!(
                all,
                (0..n).collect::<Vec<_>>(),
                "folds partition the identities"
            );
            assert_eq!(split_identities(n, Split::FoldTest(3)), test);
        }
        assert!(split_identities(10, Split::FoldTest(4)).is_empty());
        assert_eq!(
            split_identities(100, Split::Test),
            (75..100).collect::<Vec<_>>()
        );
    }

    #[test]
    fn frame_times_are_even_and_end_at_one() {
        assert!(matches!(
            frame_times(1),
            Err(DataError::FrameCount { n: 1 })
        ));
        let t = frame_times(31).unwrap();
        assert_eq!(t[0], 0.0);
        assert_eq!(t[30], 1.0);
        assert!((t[15] - 0.5).abs() < 1e-7);
    }

    #[test]
    fn resample_interpolates_linearly() {
        let base = vec![[1.0f32, 2.0, 3.0]];
        let disp = vec![
            vec![[0.0; 3]],
            vec![[1.0, 0.0, 0.0]],
            vec![[3.0, 0.0, -2.0]],
        ];
        assert_eq!(resample(&base, &disp, 0.0), base);
        assert_eq!(resample(&base, &disp, 0.5), vec![[2.0, 2.0, 3.0]]);
        assert_eq!(resample(&base, &disp, 0.75), vec![[3.0, 2.0, 2.0]]);
        assert_eq!(resample(&base, &disp, 1.0), vec![[4.0, 2.0, 1.0]]);
    }
}
