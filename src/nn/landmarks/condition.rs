//! What a landmark rollout is conditioned on, per sequence: label weights (one-hot or a mix),
//! profile and the controls (DESIGN section 10), and their checked tensors.

use candle_core::{Device, Tensor};

use super::LandmarkError;
use super::fc_lstm::LandmarkGeneratorConfig;
use super::pos_enc::TimeWarp;
use crate::data::Profile;
use crate::data::controls::{ControlStats, Controls, N_CONTROLS};

/// One sequence's conditioning.
#[derive(Debug, Clone, PartialEq)]
pub struct Condition {
    /// One weight per label, non-negative, summing to 1 (one-hot for a pure label).
    pub label: Vec<f32>,
    pub profile: Profile,
    /// The controls; `None` gives the profile's mean controls (a zero input).
    pub controls: Option<Controls>,
}

impl Condition {
    /// A pure label with the mean controls.
    pub fn pure(label: usize, n_labels: usize, profile: Profile) -> Self {
        let mut w = vec![0.0; n_labels];
        if let Some(x) = w.get_mut(label) {
            *x = 1.0;
        }
        Self {
            label: w,
            profile,
            controls: None,
        }
    }

    /// The same with `controls`.
    pub fn with_controls(mut self, controls: Option<Controls>) -> Self {
        self.controls = controls;
        self
    }
}

/// Conditions from label and profile indices (mean controls), as the older interface gave them.
pub fn pure_conditions(
    labels: &[u32],
    profiles: &[u32],
    n_labels: usize,
) -> Result<Vec<Condition>, LandmarkError> {
    if labels.len() != profiles.len() {
        return Err(LandmarkError::Invalid(format!(
            "{} labels for {} profiles",
            labels.len(),
            profiles.len()
        )));
    }
    labels
        .iter()
        .zip(profiles)
        .map(|(&l, &p)| {
            if l as usize >= n_labels {
                return Err(LandmarkError::Invalid(format!(
                    "label index {l} out of range (model has {n_labels})"
                )));
            }
            let profile = Profile::ALL.get(p as usize).copied().ok_or_else(|| {
                LandmarkError::Invalid(format!("profile index {p} out of range (model has 2)"))
            })?;
            Ok(Condition::pure(l as usize, n_labels, profile))
        })
        .collect()
}

/// The conditioning tensors of a batch.
pub(crate) struct ConditionTensors {
    /// `[B, n_labels]` label weights.
    pub labels: Tensor,
    /// `[B]` u32 profile indices.
    pub profiles: Tensor,
    /// `[B, N_CONTROLS]` normalised controls, when the model takes them.
    pub controls: Option<Tensor>,
    /// Per sequence, the warp of relative time its timing asks for (none: the mean timing).
    pub warps: Vec<Option<TimeWarp>>,
}

/// The warp of relative time that takes `controls`' timing to the mean timing of `profile`.
pub fn timing_warp(
    stats: &ControlStats,
    profile: Profile,
    controls: &Controls,
) -> Option<TimeWarp> {
    TimeWarp::between(&controls.timing, &stats.mean_controls(profile).timing)
}

/// Checks `conds` against `cfg` (a batch of `batch`) and builds their tensors.
pub(crate) fn condition_tensors(
    cfg: &LandmarkGeneratorConfig,
    conds: &[Condition],
    batch: usize,
    device: &Device,
) -> Result<ConditionTensors, LandmarkError> {
    if conds.len() != batch {
        return Err(LandmarkError::Invalid(format!(
            "{} conditions for a batch of {batch}",
            conds.len()
        )));
    }
    let mut labels = Vec::with_capacity(batch * cfg.n_labels);
    for c in conds {
        check_label_weights(&c.label, cfg.n_labels)?;
        labels.extend_from_slice(&c.label);
    }
    let profiles: Vec<u32> = conds.iter().map(|c| c.profile.index() as u32).collect();
    if let Some(bad) = profiles.iter().find(|&&p| p as usize >= cfg.n_profiles) {
        return Err(LandmarkError::Invalid(format!(
            "profile index {bad} out of range (model has {})",
            cfg.n_profiles
        )));
    }
    let warps = match &cfg.controls {
        None => vec![None; batch],
        Some(stats) => conds
            .iter()
            .map(|c| {
                c.controls
                    .as_ref()
                    .and_then(|ctl| timing_warp(stats, c.profile, ctl))
            })
            .collect(),
    };
    let controls = match &cfg.controls {
        None => None,
        Some(stats) => {
            let mut v = Vec::with_capacity(batch * N_CONTROLS);
            for c in conds {
                let z = match &c.controls {
                    Some(ctl) => stats.normalise(c.profile, ctl),
                    None => [0.0; N_CONTROLS],
                };
                if z.iter().any(|x| !x.is_finite()) {
                    return Err(LandmarkError::Invalid("non-finite controls".into()));
                }
                v.extend_from_slice(&z);
            }
            Some(Tensor::from_vec(v, (batch, N_CONTROLS), device)?)
        }
    };
    Ok(ConditionTensors {
        labels: Tensor::from_vec(labels, (batch, cfg.n_labels), device)?,
        profiles: Tensor::from_vec(profiles, batch, device)?,
        controls,
        warps,
    })
}

/// Label weights: one per label, finite, non-negative, summing to 1.
pub fn check_label_weights(w: &[f32], n_labels: usize) -> Result<(), LandmarkError> {
    if w.len() != n_labels {
        return Err(LandmarkError::Invalid(format!(
            "{} label weights for a model of {n_labels} labels",
            w.len()
        )));
    }
    if w.iter().any(|x| !x.is_finite() || *x < 0.0) {
        return Err(LandmarkError::Invalid(
            "label weights must be finite and non-negative".into(),
        ));
    }
    let sum: f32 = w.iter().sum();
    if (sum - 1.0).abs() > 1e-3 {
        return Err(LandmarkError::Invalid(format!(
            "label weights must sum to 1, got {sum}"
        )));
    }
    Ok(())
}
