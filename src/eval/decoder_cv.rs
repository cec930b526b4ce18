//! The paper's Table 2 on ICT-4D: E_mesh (mm) of the mesh decoders with ground-truth landmarks, per identity fold, and per-vertex error heatmaps (the paper's Figure 4).

use serde::Serialize;

use super::e2e::{EvalError, decode_meshes};
use super::metrics::MeanStd;
use super::quality::{QualityAcc, QualityContext, QualitySummary};
use crate::data::{Dataset, Profile, Split};
use crate::nn::fc_lstm::LandmarkNormalizer;
use crate::nn::miadnet::MeshDecoder;
use crate::render::heat_color;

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
    /// Surface and motion quality against the ground truth.
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub quality: Option<QualitySummary>,
}

/// What [`evaluate_fold`] measured.
#[derive(Debug, Clone, Default)]
pub struct FoldResult {
    pub stats: MeanStd,
    pub quality: QualityAcc,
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

/// E_mesh and the quality measures of `decoder` on the test identities of `fold`,
/// ground-truth landmarks in.
pub fn evaluate_fold(
    ds: &Dataset,
    norm: &LandmarkNormalizer,
    mm: f32,
    decoder: &dyn MeshDecoder,
    fold: usize,
    cfg: &CvConfig,
) -> Result<FoldResult, EvalError> {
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
    let template = ds.template();
    let quality = QualityContext::new(&template.vertices, &template.faces, ds.landmark_ids());
    let mut out = FoldResult::default();
    let mut last_identity = None;
    for &seq in seqs.iter().step_by(cfg.stride.max(1)) {
        let s = ds.sample(seq, cfg.frames)?;
        let meshes = decode_meshes(decoder, norm, &s.neutral, &s.landmarks)?;
        for (g, t) in meshes.iter().zip(&s.frames).skip(1) {
            super::metrics::accumulate_point_errors(&mut out.stats, g, t, mm);
            out.frames += 1;
        }
        out.quality
            .push(s.info.label, &quality.sequence(&meshes, &s.frames, mm));
        out.sequences += 1;
        if let Some(id) = last_identity.filter(|&id| id != s.info.identity) {
            ds.clear_cache(id);
        }
        last_identity = Some(s.info.identity);
    }
    Ok(out)
}

/// The test sequence every heatmap shows: the first `return` sequence of `label` among the
/// test identities of `fold`.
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

/// Per-vertex colours of errors on `[0, max_mm]`: blue low, red high (the heatmaps).
pub fn error_colors(errors_mm: &[f32], max_mm: f32) -> Vec<[u8; 3]> {
    errors_mm
        .iter()
        .map(|e| heat_color(e / max_mm.max(1e-6)))
        .collect()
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

/// The quality table of `reports/decoder_cv.md`: one line per variant, from its all-folds
/// row when it has one, else one line per fold.
pub fn cv_quality_markdown(rows: &[CvRow]) -> String {
    let f = |x: Option<f64>, d: usize| x.map_or("-".to_string(), |v| format!("{v:.d$}"));
    let pooled: Vec<&str> = rows
        .iter()
        .filter(|r| matches!(r.fold, FoldId::All(_)))
        .map(|r| r.variant.as_str())
        .collect();
    let mut s = String::from(
        "| variant | fold | E_mesh (mm) | noise ratio median / max | extra flips max (pp) | extra tangles max (pp) | LVE (mm) | jerk ratio |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let shown = match r.fold {
            FoldId::All(_) => true,
            FoldId::Fold(_) => !pooled.contains(&r.variant.as_str()),
        };
        let Some(q) = r.quality.as_ref().filter(|_| shown) else {
            continue;
        };
        let fold = match r.fold {
            FoldId::All(_) => "all".to_string(),
            FoldId::Fold(k) => k.to_string(),
        };
        s.push_str(&format!(
            "| {} | {fold} | {:.3} | {} / {} ({}) | {} ({}) | {} ({}) | {} | {} |\n",
            r.variant,
            r.mean,
            f(q.noise_ratio_median, 2),
            f(q.noise_ratio_max, 2),
            q.noise_ratio_max_label.as_deref().unwrap_or("-"),
            f(q.extra_flips_pp_max, 3),
            q.extra_flips_max_label.as_deref().unwrap_or("-"),
            f(q.extra_tangles_pp_max, 3),
            q.extra_tangles_max_label.as_deref().unwrap_or("-"),
            f(q.lve_mm, 3),
            f(q.jerk_ratio, 2),
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_colors_run_from_blue_to_red_and_clamp() {
        let c = error_colors(&[0.0, 2.0, 9.0], 2.0);
        assert!(c[0][2] > 100 && c[0][0] == 0, "low is blue: {:?}", c[0]);
        assert!(c[1][0] > 100 && c[1][2] == 0, "max is red: {:?}", c[1]);
        assert_eq!(c[1], c[2], "above max clamps");
    }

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
            quality: None,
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
