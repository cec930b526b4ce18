//! The paper's Table 2 on ICT-4D: E_mesh (mm) of the mesh decoders with ground-truth landmarks, per identity fold, and per-vertex error heatmaps (the paper's Figure 4).

use serde::Serialize;

use super::e2e::{EvalError, decode_meshes};
use super::metrics::MeanStd;
use crate::data::{Dataset, Profile, Split};
use crate::mesh::{Mesh, gather_points};
use crate::nn::fc_lstm::LandmarkNormalizer;
use crate::nn::miadnet::MeshDecoder;
use crate::render::{RenderError, heat_color, render_colored};

/// A fold index or `"all"` (every fold's errors pooled).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum FoldId {
    Fold(usize),
    All(AllFolds),
}

/// Serialises as the string `"all"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AllFolds;

impl Serialize for AllFolds {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str("all")
    }
}

/// One row of `reports/decoder_cv.json`.
#[derive(Debug, Clone, Serialize)]
pub struct CvRow {
    pub variant: String,
    pub fold: FoldId,
    pub mean: f64,
    pub std: f64,
    /// Test sequences and decoded frames the row averages over.
    pub sequences: usize,
    pub frames: usize,
}

/// Settings of [`evaluate_fold`].
#[derive(Debug, Clone)]
pub struct CvConfig {
    /// Frames sampled per test sequence (frame 0, the neutral, is not counted).
    pub frames: usize,
    /// Every `stride`-th test sequence of the fold is used.
    pub stride: usize,
}

/// E_mesh of `decoder` on the test identities of `fold`, ground-truth landmarks in.
pub fn evaluate_fold(
    ds: &Dataset,
    norm: &LandmarkNormalizer,
    mm: f32,
    decoder: &dyn MeshDecoder,
    fold: usize,
    cfg: &CvConfig,
) -> Result<(MeanStd, usize, usize), EvalError> {
    let seqs = ds.split(Split::FoldTest(fold));
    if seqs.is_empty() {
        return Err(EvalError::Setup(format!(
            "fold {fold} has no test sequences"
        )));
    }
    if cfg.frames < 2 {
        return Err(EvalError::Setup(
            "the CV needs at least 2 frames per sequence".into(),
        ));
    }
    let (mut stats, mut sequences, mut frames) = (MeanStd::default(), 0usize, 0usize);
    let mut last_identity = None;
    for &seq in seqs.iter().step_by(cfg.stride.max(1)) {
        let s = ds.sample(seq, cfg.frames)?;
        let meshes = decode_meshes(decoder, norm, &s.neutral, &s.landmarks)?;
        for (g, t) in meshes.iter().zip(&s.frames).skip(1) {
            super::metrics::accumulate_point_errors(&mut stats, g, t, mm);
            frames += 1;
        }
        sequences += 1;
        if let Some(id) = last_identity.filter(|&id| id != s.info.identity) {
            ds.clear_cache(id);
        }
        last_identity = Some(s.info.identity);
    }
    Ok((stats, sequences, frames))
}

/// The test sequence and frame every heatmap shows: the first test identity of `fold`,
/// `label` with the `return` profile, at the apex frame of an `n`-frame sampling.
pub fn heatmap_sequence(ds: &Dataset, fold: usize, label: &str) -> Result<usize, EvalError> {
    let li = ds
        .labels()
        .iter()
        .position(|l| l == label)
        .ok_or_else(|| EvalError::Setup(format!("the dataset has no label {label:?}")))?;
    ds.split(Split::FoldTest(fold))
        .into_iter()
        .find(|&s| {
            let info = ds.sequences()[s];
            info.label == li && info.profile == Profile::Return
        })
        .ok_or_else(|| EvalError::Setup(format!("fold {fold} has no `return` sequence of {label}")))
}

/// Per-vertex errors (mm) of `decoder` on frame `frame` of sequence `seq` sampled at `n`
/// frames (ground-truth landmarks), with the ground-truth mesh of that frame.
pub fn frame_errors(
    ds: &Dataset,
    norm: &LandmarkNormalizer,
    mm: f32,
    decoder: &dyn MeshDecoder,
    seq: usize,
    n: usize,
    frame: usize,
) -> Result<(Vec<f32>, Vec<[f32; 3]>), EvalError> {
    let s = ds.sample(seq, n)?;
    let (Some(truth), Some(lm)) = (s.frames.get(frame), s.landmarks.get(frame)) else {
        return Err(EvalError::Setup(format!(
            "frame {frame} is outside {n} frames"
        )));
    };
    let lms = [s.landmarks[0].clone(), lm.clone()];
    let meshes = decode_meshes(decoder, norm, &s.neutral, &lms)?;
    let errors = meshes[1]
        .iter()
        .zip(truth)
        .map(|(p, q)| {
            mm * ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .collect();
    Ok((errors, meshes[1].clone()))
}

/// A heatmap panel: the mesh coloured by per-vertex error on `[0, max_mm]` (blue low, red high).
pub fn heatmap_image(
    vertices: &[[f32; 3]],
    faces: &[[u32; 3]],
    errors_mm: &[f32],
    max_mm: f32,
    size: u32,
) -> Result<image::RgbImage, RenderError> {
    let colors: Vec<[u8; 3]> = errors_mm
        .iter()
        .map(|e| heat_color(e / max_mm.max(1e-6)))
        .collect();
    let mesh = Mesh::new(vertices.to_vec(), faces.to_vec());
    render_colored(&mesh, &colors, size, size)
}

/// Landmarks of a mesh in template order.
pub fn landmarks_of(ds: &Dataset, mesh: &[[f32; 3]]) -> Vec<[f32; 3]> {
    gather_points(mesh, ds.landmark_ids())
}

/// `reports/decoder_cv.md`'s table: variants down, folds across, then the pooled mean.
pub fn cv_markdown(rows: &[CvRow]) -> String {
    let mut variants: Vec<&str> = Vec::new();
    for r in rows {
        if !variants.contains(&r.variant.as_str()) {
            variants.push(&r.variant);
        }
    }
    let cell = |v: &str, f: FoldId| {
        rows.iter()
            .find(|r| r.variant == v && r.fold == f)
            .map_or("-".to_string(), |r| format!("{:.3} ± {:.3}", r.mean, r.std))
    };
    let mut s = String::from(
        "| variant | fold 0 | fold 1 | fold 2 | fold 3 | all folds |\n|---|---|---|---|---|---|\n",
    );
    for v in variants {
        s.push_str(&format!("| {v} |"));
        for k in 0..4 {
            s.push_str(&format!(" {} |", cell(v, FoldId::Fold(k))));
        }
        s.push_str(&format!(" {} |\n", cell(v, FoldId::All(AllFolds))));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fold_ids_serialise_as_numbers_and_all() {
        let rows = [FoldId::Fold(2), FoldId::All(AllFolds)];
        assert_eq!(serde_json::to_string(&rows).unwrap(), r#"[2,"all"]"#);
    }

    #[test]
    fn markdown_has_one_row_per_variant_and_dashes_for_missing_folds() {
        let row = |variant: &str, fold, mean| CvRow {
            variant: variant.into(),
            fold,
            mean,
            std: 0.5,
            sequences: 1,
            frames: 1,
        };
        let md = cv_markdown(&[
            row("miad", FoldId::Fold(0), 1.0),
            row("miad", FoldId::All(AllFolds), 1.25),
            row("pca", FoldId::Fold(0), 2.0),
        ]);
        assert!(
            md.contains("| miad | 1.000 ± 0.500 | - | - | - | 1.250 ± 0.500 |"),
            "{md}"
        );
        assert!(
            md.contains("| pca | 2.000 ± 0.500 | - | - | - | - |"),
            "{md}"
        );
    }
}
