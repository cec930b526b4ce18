//! The paper's Table 3 on ICT-4D: E_lm (mm) of the landmark generators and of the label-mean baseline on the test identities, per profile and length, two ways: without controls (every model at the mean controls, against the label-mean trajectory) and with each test sequence's true controls given (against the control-aware label-mean).

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use serde::Serialize;

use super::e2e::{EvalError, TrajectoryMeans, label_means, model_err, offset_trajectory};
use super::metrics::{MeanStd, accumulate_point_errors};
use crate::data::controls::{ControlStats, Controls};
use crate::data::motion::MotionConfig;
use crate::data::{Dataset, Profile, Split};
use crate::nn::fc_lstm::LandmarkNormalizer;
use crate::nn::landmarks::Condition;
use crate::nn::landmarks::pos_enc::TimeWarp;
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
    /// `none`: every method at the mean controls; `given`: each test sequence's true controls
    /// (the label-mean row is then the control-aware label-mean).
    pub controls: String,
}

/// The two ways of Table 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlsMode {
    None,
    Given,
}

impl ControlsMode {
    pub fn as_str(self) -> &'static str {
        match self {
            ControlsMode::None => "none",
            ControlsMode::Given => "given",
        }
    }
}

/// Points of the control-aware label-mean's canonical trajectories over [0, 1].
const CANONICAL_STEPS: usize = 241;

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
    controls: Vec<Option<Controls>>,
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
        controls: Vec::new(),
        gt: Vec::new(),
    };
    for seq in test {
        let info = ds.sequences()[seq];
        set.profiles.push(info.profile);
        set.labels.push(info.label as u32);
        set.controls.push(ds.controls(seq));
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
    mode: ControlsMode,
) -> Result<Vec<Vec<Vec<[f32; 3]>>>, EvalError> {
    let l = set.gt[0][0].len();
    let n_labels = generator.config().n_labels;
    let mut out = Vec::with_capacity(set.gt.len());
    for start in (0..set.gt.len()).step_by(cfg.batch.max(1)) {
        let end = (start + cfg.batch.max(1)).min(set.gt.len());
        let lm0: Vec<f32> = set.gt[start..end]
            .iter()
            .flat_map(|g| norm.normalize_flat(&g[0]))
            .collect();
        let lm0 = Tensor::from_vec(lm0, (end - start, l, 3), &Device::Cpu).map_err(model_err)?;
        let conds: Vec<Condition> = (start..end)
            .map(|i| {
                let c = Condition::pure(set.labels[i] as usize, n_labels, set.profiles[i]);
                match mode {
                    ControlsMode::None => c,
                    ControlsMode::Given => c.with_controls(set.controls[i]),
                }
            })
            .collect();
        let flat: Vec<f32> = generator
            .rollout_with(&lm0, &conds, n, cfg.fps)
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

/// The control-aware label-mean: per label and profile, the mean of the training sequences'
/// landmark displacements after each is warped in time to the mean timing and divided by its
/// intensity (a canonical trajectory, sharper than the plain mean); for a test sequence, that
/// trajectory warped to its true timing and scaled by its true intensity, added to its `lm_0`.
struct ControlAwareMean {
    /// Per (label, profile): displacements at `CANONICAL_STEPS` canonical times.
    canonical: BTreeMap<(usize, Profile), Vec<Vec<[f32; 3]>>>,
    /// Per profile, the training sequences' mean controls.
    stats: ControlStats,
}

impl ControlAwareMean {
    fn fit(ds: &Dataset) -> Result<Self, EvalError> {
        let train = ds.split(Split::Train);
        let stats = ds
            .control_stats(&train, MotionConfig::default())
            .ok_or_else(|| {
                EvalError::Setup(
                    "the control-aware label-mean needs controls for both profiles".into(),
                )
            })?;
        let grid: Vec<f32> = (0..CANONICAL_STEPS)
            .map(|j| j as f32 / (CANONICAL_STEPS - 1) as f32)
            .collect();
        let mut means = TrajectoryMeans::default();
        for &seq in &train {
            let info = ds.sequences()[seq];
            let Some(c) = ds.controls(seq) else { continue };
            // canonical time q is sequence time p = warp(mean -> this sequence)(q); q = 0 is
            // p = 0, so frame 0 is the neutral the displacements are taken from
            let to_seq = TimeWarp::between(&stats.mean_controls(info.profile).timing, &c.timing);
            let times: Vec<f32> = grid
                .iter()
                .map(|&q| to_seq.map_or(q, |w| w.apply(q)).clamp(0.0, 1.0))
                .collect();
            let scale = 1.0 / f64::from(c.intensity.max(1e-3));
            means.add(
                (info.label, info.profile),
                &ds.landmarks_at_times(seq, &times)?,
                scale,
            );
        }
        let canonical = means.finish();
        Ok(Self { canonical, stats })
    }

    /// The prediction for a test sequence of `label`/`profile` with `controls`, at `n` frames.
    fn predict(
        &self,
        label: usize,
        profile: Profile,
        controls: &Controls,
        lm0: &[[f32; 3]],
        n: usize,
    ) -> Result<Vec<Vec<[f32; 3]>>, EvalError> {
        let canon = self.canonical.get(&(label, profile)).ok_or_else(|| {
            EvalError::Setup(format!(
                "no training sequence for label {label} ({profile})"
            ))
        })?;
        let to_mean =
            TimeWarp::between(&controls.timing, &self.stats.mean_controls(profile).timing);
        let frames = (0..n)
            .map(|t| {
                let p = t as f32 / (n - 1) as f32;
                let q = to_mean.map_or(p, |w| w.apply(p)).clamp(0.0, 1.0);
                let x = q * (CANONICAL_STEPS - 1) as f32;
                let i = (x.floor() as usize).min(CANONICAL_STEPS - 2);
                let a = x - i as f32;
                lm0.iter()
                    .enumerate()
                    .map(|(j, p0)| {
                        std::array::from_fn(|d| {
                            let v = (1.0 - a) * canon[i][j][d] + a * canon[i + 1][j][d];
                            p0[d] + v * controls.intensity
                        })
                    })
                    .collect()
            })
            .collect();
        Ok(frames)
    }
}

fn control_aware_predictions(
    model: &ControlAwareMean,
    set: &TestSet,
    n: usize,
) -> Result<Vec<Vec<Vec<[f32; 3]>>>, EvalError> {
    set.gt
        .iter()
        .enumerate()
        .map(|(i, gt)| {
            let c = set.controls[i]
                .ok_or_else(|| EvalError::Setup("a test sequence has no controls".into()))?;
            model.predict(set.labels[i] as usize, set.profiles[i], &c, &gt[0], n)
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
    mode: ControlsMode,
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
            controls: mode.as_str().into(),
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
    // the second way only where the data records controls
    let aware = match ds.controls(ds.split(Split::Test).first().copied().unwrap_or(0)) {
        Some(_) => Some(ControlAwareMean::fit(ds)?),
        None => None,
    };
    for &n in &cfg.lengths {
        if n < 2 {
            return Err(EvalError::Setup(format!("length {n} is below 2 frames")));
        }
        let seen = (cfg.train_lengths.0..=cfg.train_lengths.1).contains(&n);
        let set = test_set(ds, n)?;
        let none = ControlsMode::None;
        rows.extend(rows_for(
            LABEL_MEAN,
            &label_mean_predictions(ds, &set, n)?,
            &set,
            n,
            mm,
            seen,
            none,
        ));
        for g in generators {
            let pred = rollouts(&g.generator, norm, &set, n, cfg, none)?;
            rows.extend(rows_for(&g.name, &pred, &set, n, mm, seen, none));
        }
        if let Some(aware) = &aware {
            let given = ControlsMode::Given;
            let pred = control_aware_predictions(aware, &set, n)?;
            rows.extend(rows_for(LABEL_MEAN, &pred, &set, n, mm, seen, given));
            for g in generators
                .iter()
                .filter(|g| g.generator.config().controls.is_some())
            {
                let pred = rollouts(&g.generator, norm, &set, n, cfg, given)?;
                rows.extend(rows_for(&g.name, &pred, &set, n, mm, seen, given));
            }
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
            controls: "none".into(),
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
