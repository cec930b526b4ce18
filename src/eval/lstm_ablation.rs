//! The paper's Table 3 on ICT-4D: E_lm (mm) of the landmark generators and of the label-mean baseline on the test identities, per profile and length.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use serde::Serialize;

use super::e2e::{EvalError, label_means, model_err, offset_trajectory};
use super::metrics::{MeanStd, accumulate_point_errors};
use crate::data::{Dataset, Profile, Split};
use crate::nn::fc_lstm::LandmarkNormalizer;
use crate::nn::lstm_baselines::LandmarkGenerator;

/// The baseline's name in the table.
pub const LABEL_MEAN: &str = "label-mean";

/// One row of `reports/lstm_ablation.json`.
#[derive(Debug, Clone, Serialize)]
pub struct LstmRow {
    pub variant: String,
    pub profile: String,
    pub length: usize,
    pub mean: f64,
    pub std: f64,
    pub sequences: usize,
    /// Whether `length` lies inside the lengths the generators were trained on.
    pub seen_in_training: bool,
}

/// Settings of [`evaluate_lstm`].
#[derive(Debug, Clone)]
pub struct LstmEvalConfig {
    pub lengths: Vec<usize>,
    pub fps: f32,
    /// Inclusive range of training lengths (for the `seen_in_training` flag).
    pub train_lengths: (usize, usize),
    /// Sequences per rollout call.
    pub batch: usize,
}

/// A landmark generator under its table name (`mlp`, `lstm+tl`, `fc+tl`, ...).
pub struct NamedGenerator {
    pub name: String,
    pub generator: LandmarkGenerator,
}

/// Ground truth of the test split at one length.
struct TestSet {
    profiles: Vec<Profile>,
    labels: Vec<u32>,
    gt: Vec<Vec<Vec<[f32; 3]>>>,
}

fn test_set(ds: &Dataset, n: usize) -> Result<TestSet, EvalError> {
    let test = ds.split(Split::Test);
    if test.is_empty() {
        return Err(EvalError::Setup("the dataset has no test sequences".into()));
    }
    let mut set = TestSet {
        profiles: Vec::new(),
        labels: Vec::new(),
        gt: Vec::new(),
    };
    for seq in test {
        let info = ds.sequences()[seq];
        set.profiles.push(info.profile);
        set.labels.push(info.label as u32);
        set.gt.push(ds.sample_landmarks(seq, n)?);
    }
    Ok(set)
}

/// Rolls `generator` out from every test sequence's `lm_0`, in batches, in world units.
fn rollouts(
    generator: &LandmarkGenerator,
    norm: &LandmarkNormalizer,
    set: &TestSet,
    n: usize,
    cfg: &LstmEvalConfig,
) -> Result<Vec<Vec<Vec<[f32; 3]>>>, EvalError> {
    let l = set.gt[0][0].len();
    let mut out = Vec::with_capacity(set.gt.len());
    for start in (0..set.gt.len()).step_by(cfg.batch.max(1)) {
        let end = (start + cfg.batch.max(1)).min(set.gt.len());
        let lm0: Vec<f32> = set.gt[start..end]
            .iter()
            .flat_map(|g| norm.normalize_flat(&g[0]))
            .collect();
        let lm0 = Tensor::from_vec(lm0, (end - start, l, 3), &Device::Cpu).map_err(model_err)?;
        let profiles: Vec<u32> = set.profiles[start..end]
            .iter()
            .map(|p| p.index() as u32)
            .collect();
        let flat: Vec<f32> = generator
            .rollout(&lm0, &set.labels[start..end], &profiles, n, cfg.fps)
            .map_err(model_err)?
            .flatten_all()
            .map_err(model_err)?
            .to_vec1()
            .map_err(model_err)?;
        for seq in flat.chunks_exact(n * l * 3) {
            out.push(
                seq.chunks_exact(l * 3)
                    .map(|f| {
                        f.chunks_exact(3)
                            .map(|p| norm.denormalize([p[0], p[1], p[2]]))
                            .collect()
                    })
                    .collect(),
            );
        }
    }
    Ok(out)
}

/// Label-mean trajectories added to every test sequence's `lm_0`.
fn label_mean_predictions(
    ds: &Dataset,
    set: &TestSet,
    n: usize,
) -> Result<Vec<Vec<Vec<[f32; 3]>>>, EvalError> {
    let means = label_means(ds, n)?;
    set.gt
        .iter()
        .zip(set.labels.iter().zip(&set.profiles))
        .map(|(gt, (&label, &profile))| {
            let mean = means.get(&(label as usize, profile)).ok_or_else(|| {
                EvalError::Setup(format!(
                    "no training sequence for label {label} ({})",
                    profile.as_str()
                ))
            })?;
            Ok(offset_trajectory(mean, &gt[0]))
        })
        .collect()
}

/// E_lm (frames 1..n; frame 0 is `lm_0` for every method) per profile.
fn rows_for(
    name: &str,
    pred: &[Vec<Vec<[f32; 3]>>],
    set: &TestSet,
    n: usize,
    mm: f32,
    seen: bool,
) -> Vec<LstmRow> {
    let mut acc: BTreeMap<Profile, (MeanStd, usize)> = BTreeMap::new();
    for ((p, gt), profile) in pred.iter().zip(&set.gt).zip(&set.profiles) {
        let a = acc.entry(*profile).or_default();
        for (g, t) in p.iter().zip(gt).skip(1) {
            accumulate_point_errors(&mut a.0, g, t, mm);
        }
        a.1 += 1;
    }
    acc.into_iter()
        .map(|(profile, (stats, sequences))| LstmRow {
            variant: name.to_string(),
            profile: profile.as_str().into(),
            length: n,
            mean: stats.mean(),
            std: stats.std(),
            sequences,
            seen_in_training: seen,
        })
        .collect()
}

/// Every generator and the label-mean baseline, at every length, on every test sequence.
pub fn evaluate_lstm(
    ds: &Dataset,
    norm: &LandmarkNormalizer,
    mm: f32,
    generators: &[NamedGenerator],
    cfg: &LstmEvalConfig,
) -> Result<Vec<LstmRow>, EvalError> {
    let mut rows = Vec::new();
    for &n in &cfg.lengths {
        if n < 2 {
            return Err(EvalError::Setup(format!("length {n} is below 2 frames")));
        }
        let seen = (cfg.train_lengths.0..=cfg.train_lengths.1).contains(&n);
        let set = test_set(ds, n)?;
        rows.extend(rows_for(
            LABEL_MEAN,
            &label_mean_predictions(ds, &set, n)?,
            &set,
            n,
            mm,
            seen,
        ));
        for g in generators {
            let pred = rollouts(&g.generator, norm, &set, n, cfg)?;
            rows.extend(rows_for(&g.name, &pred, &set, n, mm, seen));
        }
        tracing::info!(frames = n, "lstm ablation length done");
    }
    Ok(rows)
}

/// The mean of relative changes as a signed percentage, `-` for none.
fn mean_change(changes: &[f64]) -> String {
    if changes.is_empty() {
        return "-".into();
    }
    format!(
        "{:+.1}%",
        100.0 * changes.iter().sum::<f64>() / changes.len() as f64
    )
}

/// `reports/lstm_ablation.md`'s tables: per profile, variants down, lengths across (mean ± std,
/// lengths outside the training range marked `*`), and each variant's change against the
/// label-mean baseline averaged over the seen and over the unseen lengths.
pub fn lstm_markdown(rows: &[LstmRow]) -> String {
    let mut variants: Vec<&str> = Vec::new();
    let mut lengths: Vec<(usize, bool)> = Vec::new();
    let mut profiles: Vec<&str> = Vec::new();
    for r in rows {
        if !variants.contains(&r.variant.as_str()) {
            variants.push(&r.variant);
        }
        if !lengths.iter().any(|l| l.0 == r.length) {
            lengths.push((r.length, r.seen_in_training));
        }
        if !profiles.contains(&r.profile.as_str()) {
            profiles.push(&r.profile);
        }
    }
    lengths.sort_unstable();
    let find = |v: &str, p: &str, n: usize| {
        rows.iter()
            .find(|r| r.variant == v && r.profile == p && r.length == n)
    };
    let mut s = String::new();
    for p in profiles {
        s.push_str(&format!("### Profile `{p}`\n\n| variant |"));
        for (n, seen) in &lengths {
            s.push_str(&format!(" {n}{} |", if *seen { "" } else { "*" }));
        }
        s.push_str(" vs label-mean, seen | unseen |\n|---|");
        s.push_str(&"---|".repeat(lengths.len() + 2));
        s.push('\n');
        for v in &variants {
            s.push_str(&format!("| {v} |"));
            let (mut seen, mut unseen) = (Vec::new(), Vec::new());
            for (n, in_range) in &lengths {
                match find(v, p, *n) {
                    Some(r) => {
                        s.push_str(&format!(" {:.4} ± {:.3} |", r.mean, r.std));
                        if let Some(base) = find(LABEL_MEAN, p, *n) {
                            let change = r.mean / base.mean - 1.0;
                            if *in_range {
                                seen.push(change)
                            } else {
                                unseen.push(change)
                            }
                        }
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push_str(&format!(
                " {} | {} |\n",
                mean_change(&seen),
                mean_change(&unseen)
            ));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(variant: &str, length: usize, mean: f64) -> LstmRow {
        LstmRow {
            variant: variant.into(),
            profile: "return".into(),
            length,
            mean,
            std: 0.1,
            sequences: 3,
            seen_in_training: length <= 60,
        }
    }

    #[test]
    fn markdown_marks_unseen_lengths_and_compares_with_the_baseline() {
        let rows = vec![
            row(LABEL_MEAN, 30, 0.5),
            row(LABEL_MEAN, 90, 1.0),
            row("fc+tl", 30, 0.4),
            row("fc+tl", 90, 0.9),
        ];
        let md = lstm_markdown(&rows);
        assert!(md.contains("| 30 | 90* |"), "{md}");
        // fc+tl: -20% at 30 (seen), -10% at 90 (unseen)
        assert!(
            md.contains("| fc+tl | 0.4000 ± 0.100 | 0.9000 ± 0.100 | -20.0% | -10.0% |"),
            "{md}"
        );
        assert!(
            md.contains("| label-mean | 0.5000 ± 0.100 | 1.0000 ± 0.100 | +0.0% | +0.0% |"),
            "{md}"
        );
    }
}
