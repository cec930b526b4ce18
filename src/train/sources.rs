//! The dataset adapters of training: which identities and sequences a trainer sees, the landmark
//! normaliser, and the batch sources that feed the landmark-generator, decoder and classifier
//! trainers from an ICT-4D [`Dataset`].

use std::path::Path;
use std::sync::Arc;

use rand::{Rng, RngCore};

use super::decoder::{DecoderTrainError, FrameBatch, FrameBatchSource};
use super::lstm::{FnSource, LandmarkBatchSource, SampleError, SampledLandmarks};
use crate::data::{DataError, Dataset, Split};
use crate::nn::landmarks::fc_lstm::LandmarkNormalizer;
use crate::nn::landmarks::{Condition, LandmarkError};

/// Errors of reading what a trainer needs from a dataset or a bundle.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Landmark(#[from] LandmarkError),
}

/// Training identities (first 9/10 of the training split) and validation identities (the rest).
pub fn split_for_validation(ds: &Dataset) -> (Vec<usize>, Vec<usize>) {
    let mut ids: Vec<usize> = ds
        .split(Split::Train)
        .into_iter()
        .map(|s| ds.sequences()[s].identity)
        .collect();
    ids.sort_unstable();
    ids.dedup();
    let n_val = ids.len() / 10;
    let val = ids.split_off(ids.len() - n_val);
    (ids, val)
}

/// Pure sequence indices of the given identities (the dataset's grid).
pub fn sequences_of(ds: &Dataset, identities: &[usize]) -> Vec<usize> {
    ds.sequences()
        .iter()
        .filter(|s| s.kind.is_pure() && identities.binary_search(&s.identity).is_ok())
        .map(|s| s.index)
        .collect()
}

/// Every sequence index of the given identities, the varied and mixed ones included.
pub fn sequences_with_variations_of(ds: &Dataset, identities: &[usize]) -> Vec<usize> {
    ds.sequences()
        .iter()
        .filter(|s| identities.binary_search(&s.identity).is_ok())
        .map(|s| s.index)
        .collect()
}

/// What a sequence conditions a landmark generator on: its label weights, profile and true
/// controls (none for an imported dataset).
pub fn condition_of(ds: &Dataset, seq: usize) -> Result<Condition, DataError> {
    let info = ds
        .sequences()
        .get(seq)
        .copied()
        .ok_or_else(|| DataError::Invalid(format!("sequence {seq} is out of range")))?;
    Ok(Condition {
        label: ds.label_weights(seq)?,
        profile: info.profile,
        controls: ds.controls(seq),
    })
}

/// The landmark normaliser fitted on the neutral landmarks of `identities`.
pub fn fit_normalizer(
    ds: &Dataset,
    identities: &[usize],
) -> Result<LandmarkNormalizer, SourceError> {
    let mut sets = Vec::with_capacity(identities.len());
    for &id in identities {
        let neutral = ds.neutral(id)?;
        sets.push(crate::mesh::gather_points(&neutral, ds.landmark_ids()));
    }
    Ok(LandmarkNormalizer::fit(sets.iter().map(|s| s.as_slice()))?)
}

/// The landmark-generator batch source over `sequences`: landmark rollouts sampled from the
/// dataset at the length each batch asks for, normalised by `normalizer`.
pub fn landmark_source(
    ds: &Arc<Dataset>,
    sequences: Vec<usize>,
    normalizer: LandmarkNormalizer,
) -> Box<dyn LandmarkBatchSource> {
    let ds = Arc::clone(ds);
    let n_landmarks = ds.landmark_ids().len();
    Box::new(FnSource::new(
        sequences,
        n_landmarks,
        normalizer,
        move |seq: usize, n: usize| -> Result<SampledLandmarks, SampleError> {
            Ok(SampledLandmarks {
                frames: ds.sample_landmarks(seq, n)?,
                cond: condition_of(&ds, seq)?,
            })
        },
    ))
}

/// Identities a decoder trains on: a fold's training part, or the train split.
pub fn training_identities(ds: &Dataset, fold: Option<usize>) -> Vec<usize> {
    let split = fold.map_or(Split::Train, Split::FoldTrain);
    let mut ids: Vec<usize> = ds
        .split(split)
        .into_iter()
        .map(|s| ds.sequences()[s].identity)
        .collect();
    ids.sort_unstable();
    ids.dedup();
    ids
}

/// The landmark normaliser stored in the bundle (written by `train lstm`), or fitted afresh.
pub fn bundle_normalizer(bundle: &Path, ds: &Dataset) -> Result<LandmarkNormalizer, SourceError> {
    let spec_path = bundle.join("fc_lstm.json");
    if spec_path.exists() {
        let spec = crate::nn::landmarks::read_spec(&spec_path)?;
        if let Some(n) = spec.normalizer {
            return Ok(n);
        }
    }
    let (train, _) = split_for_validation(ds);
    fit_normalizer(ds, &train)
}

/// Random frames of random training sequences, normalised: the decoder trainers' source.
pub struct DatasetFrames {
    ds: Arc<Dataset>,
    sequences: Vec<usize>,
    norm: LandmarkNormalizer,
    landmark_ids: Vec<u32>,
}

impl DatasetFrames {
    /// Frames of `sequences` of `ds`, normalised by `norm`.
    pub fn new(ds: Arc<Dataset>, sequences: Vec<usize>, norm: LandmarkNormalizer) -> Self {
        Self {
            landmark_ids: ds.landmark_ids().to_vec(),
            ds,
            sequences,
            norm,
        }
    }

    /// `pts` normalised.
    pub fn norm_all(&self, pts: &[[f32; 3]]) -> Vec<[f32; 3]> {
        pts.iter().map(|p| self.norm.normalize(*p)).collect()
    }

    /// The landmark points of `mesh`.
    pub fn landmarks(&self, mesh: &[[f32; 3]]) -> Vec<[f32; 3]> {
        crate::mesh::gather_points(mesh, &self.landmark_ids)
    }
}

impl FrameBatchSource for DatasetFrames {
    fn batch(
        &mut self,
        rng: &mut dyn RngCore,
        frames: usize,
    ) -> Result<FrameBatch, DecoderTrainError> {
        let err = |e: DataError| DecoderTrainError::Batch(e.to_string());
        let seq = self.sequences[rng.random_range(0..self.sequences.len())];
        let n = 30;
        let sampled = self.ds.sample(seq, n).map_err(err)?;
        let picks: Vec<usize> = (0..frames).map(|_| rng.random_range(1..n)).collect();
        let neutral = self.norm_all(&sampled.neutral);
        let lm0 = self.landmarks(&neutral);
        let meshes: Vec<Vec<[f32; 3]>> = picks
            .iter()
            .map(|&i| self.norm_all(&sampled.frames[i]))
            .collect();
        let lms: Vec<Vec<[f32; 3]>> = meshes.iter().map(|m| self.landmarks(m)).collect();
        FrameBatch::from_meshes(&neutral, &lm0, &meshes, &lms)
    }
}

/// Append `lm_t - lm_0` (normalised) for every frame of one sequence.
pub fn append_displacements(out: &mut Vec<f32>, lms: &[Vec<[f32; 3]>], norm: &LandmarkNormalizer) {
    let Some(first) = lms.first() else { return };
    for frame in lms {
        for (p, p0) in frame.iter().zip(first) {
            for k in 0..3 {
                out.push((p[k] - p0[k]) / norm.scale);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn displacements_are_from_the_first_frame_and_scaled() {
        let norm = LandmarkNormalizer {
            center: [5.0, 5.0, 5.0],
            scale: 2.0,
        };
        let lms = vec![
            vec![[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]],
            vec![[3.0, 2.0, 1.0], [2.0, 4.0, -2.0]],
        ];
        let mut out = vec![9.0];
        append_displacements(&mut out, &lms, &norm);
        assert_eq!(
            out,
            vec![9.0, 0., 0., 0., 0., 0., 0., 1.0, 0.0, -1.0, 1.0, 2.0, -1.0]
        );
        append_displacements(&mut out, &[], &norm);
        assert_eq!(out.len(), 13, "no frames, nothing appended");
    }
}
