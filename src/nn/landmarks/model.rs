//! The one interface that treats the landmark generators `fc | lstm | mlp` alike:
//! [`LandmarkGenerator`], plus [`LandmarkModel`] (weights + save/load, seeded initialisation
//! by [`crate::nn::init`]). The two baselines ([`super::baselines`]):
//!
//! * `lstm`: the same model as FC-LSTM ([`RecurrentGenerator`]) with a standard LSTM cell: no
//!   frequency term in the gates (no `cell{k}.w_freq.*` tensors); the same `freq_t` embedding
//!   (`freq_emb.*`) is an ordinary input of layer 0 instead (see [`RecurrentGenerator`]).
//! * `mlp`: per-frame regression `lm_t = lm_0 + MLP(lm_0, E_label, E_profile, p~_t, PE(p~_t))`,
//!   all frames at once, no recurrence. Tensor names: `cond.label_emb.weight`,
//!   `cond.profile_emb.weight`, `mlp.l1_cond.weight/.bias` `[mlp_hidden, K + label_dim +
//!   profile_dim]`, `mlp.l1_pos.weight` `[mlp_hidden, 1 + pe_dim]`, `mlp.l2.weight/.bias`
//!   `[mlp_hidden, mlp_hidden]`, `head.weight/.bias` `[K, mlp_hidden]`.
//!
//! Weights are saved with `VarMap::save` (safetensors, f32, the names above and in
//! [`super::fc_lstm`]); the [`ModelSpec`] (variant + config) is saved as JSON beside them.

use std::collections::HashMap;
use std::path::Path;
use std::str::FromStr;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::LandmarkError;
use super::baselines::MlpGenerator;
use super::condition::{Condition, pure_conditions};
use super::fc_lstm::{LandmarkGeneratorConfig, LandmarkNormalizer, RecurrentGenerator};
use crate::nn::init::seeded_var_builder;

/// Which landmark generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// FC-LSTM (frequency term in the forget and input gates).
    Fc,
    /// Standard LSTM cell, otherwise the same model.
    Lstm,
    /// Per-frame MLP regression from lm_0, label, profile and relative position.
    Mlp,
}

impl Variant {
    /// All variants.
    pub const ALL: [Variant; 3] = [Variant::Fc, Variant::Lstm, Variant::Mlp];

    /// `fc`, `lstm` or `mlp`.
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Fc => "fc",
            Variant::Lstm => "lstm",
            Variant::Mlp => "mlp",
        }
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Variant {
    type Err = LandmarkError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.as_str() == s)
            .ok_or_else(|| LandmarkError::Invalid(format!("unknown variant {s:?} (fc|lstm|mlp)")))
    }
}

/// One interface over the three variants.
#[derive(Debug, Clone)]
pub enum LandmarkGenerator {
    /// `fc` or `lstm`.
    Recurrent(RecurrentGenerator),
    /// `mlp`.
    Mlp(MlpGenerator),
}

impl LandmarkGenerator {
    /// Builds `variant` sized by `cfg`, its tensors under `vb`.
    pub fn new(
        variant: Variant,
        cfg: &LandmarkGeneratorConfig,
        vb: VarBuilder,
    ) -> Result<Self, LandmarkError> {
        Ok(match variant {
            Variant::Fc => Self::Recurrent(RecurrentGenerator::new(cfg, true, vb)?),
            Variant::Lstm => Self::Recurrent(RecurrentGenerator::new(cfg, false, vb)?),
            Variant::Mlp => Self::Mlp(MlpGenerator::new(cfg, vb)?),
        })
    }

    /// The variant.
    pub fn variant(&self) -> Variant {
        match self {
            Self::Recurrent(r) if r.uses_freq() => Variant::Fc,
            Self::Recurrent(_) => Variant::Lstm,
            Self::Mlp(_) => Variant::Mlp,
        }
    }

    /// Generates `n >= 2` frames at `fps` from normalised `lm0` `[B, n_landmarks, 3]`, one label
    /// and one profile index per sequence, mean controls: `[B, n, n_landmarks, 3]`, frame 0 =
    /// `lm0` exactly.
    pub fn rollout(
        &self,
        lm0: &Tensor,
        labels: &[u32],
        profiles: &[u32],
        n: usize,
        fps: f32,
    ) -> Result<Tensor, LandmarkError> {
        let conds = pure_conditions(labels, profiles, self.config().n_labels)?;
        self.rollout_with(lm0, &conds, n, fps)
    }

    /// The same with one [`Condition`] per sequence: label weights, profile and controls.
    pub fn rollout_with(
        &self,
        lm0: &Tensor,
        conds: &[Condition],
        n: usize,
        fps: f32,
    ) -> Result<Tensor, LandmarkError> {
        match self {
            Self::Recurrent(r) => r.rollout(lm0, conds, n, fps),
            Self::Mlp(m) => m.rollout(lm0, conds, n, fps),
        }
    }

    /// The config the generator was built with.
    pub fn config(&self) -> &LandmarkGeneratorConfig {
        match self {
            Self::Recurrent(r) => r.config(),
            Self::Mlp(m) => m.config(),
        }
    }
}

/// What a saved landmark generator is: its variant and config (goes into the bundle manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    pub variant: Variant,
    pub config: LandmarkGeneratorConfig,
    /// The landmark normalisation the model was trained with (callers apply it to `lm_0` and
    /// invert it on the output).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalizer: Option<LandmarkNormalizer>,
}

impl ModelSpec {
    /// A spec without a normaliser.
    pub fn new(variant: Variant, config: LandmarkGeneratorConfig) -> Self {
        Self {
            variant,
            config,
            normalizer: None,
        }
    }
}

/// A generator with its variables: what training updates and what is saved and loaded.
#[derive(Clone)]
pub struct LandmarkModel {
    spec: ModelSpec,
    varmap: VarMap,
    generator: LandmarkGenerator,
}

impl std::fmt::Debug for LandmarkModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LandmarkModel")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

impl LandmarkModel {
    /// A freshly initialised model; the same `seed` gives the same weights.
    pub fn new(spec: ModelSpec, device: &Device, seed: u64) -> Result<Self, LandmarkError> {
        let (varmap, vb) = seeded_var_builder(seed, DType::F32, device);
        let generator = LandmarkGenerator::new(spec.variant, &spec.config, vb)?;
        Ok(Self {
            spec,
            varmap,
            generator,
        })
    }

    /// Loads weights saved by [`LandmarkModel::save_weights`] for `spec`. Every tensor must be
    /// present with its shape, no other tensor may be, and all values must be finite.
    pub fn load(weights: &Path, spec: ModelSpec, device: &Device) -> Result<Self, LandmarkError> {
        let model = Self::new(spec, device, 0)?;
        model.load_weights(weights)?;
        Ok(model)
    }

    /// Loads a model from its weights and its spec JSON.
    pub fn load_files(
        weights: &Path,
        spec_json: &Path,
        device: &Device,
    ) -> Result<Self, LandmarkError> {
        let spec = read_spec(spec_json)?;
        Self::load(weights, spec, device)
    }

    /// Overwrites this model's variables from a safetensors file (checked as in `load`).
    pub fn load_weights(&self, weights: &Path) -> Result<(), LandmarkError> {
        let bad = |message: String| LandmarkError::Weights {
            path: weights.to_path_buf(),
            message,
        };
        let device = self.device();
        let file =
            candle_core::safetensors::load(weights, &device).map_err(|e| bad(e.to_string()))?;
        let vars = self.named_vars();
        if let Some(extra) = file.keys().find(|k| !vars.iter().any(|(n, _)| n == *k)) {
            return Err(bad(format!(
                "unexpected tensor {extra:?} (not a {} model?)",
                self.spec.variant
            )));
        }
        for (name, var) in &vars {
            let t = file
                .get(name)
                .ok_or_else(|| bad(format!("missing tensor {name:?}")))?;
            if t.dims() != var.dims() {
                return Err(bad(format!(
                    "tensor {name:?} has shape {:?}, the config needs {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            let t = t.to_dtype(DType::F32)?;
            let values = t.flatten_all()?.to_vec1::<f32>()?;
            if values.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("tensor {name:?} has non-finite values")));
            }
            var.set(&t)?;
        }
        Ok(())
    }

    /// Saves the weights (safetensors, names as documented in the module docs).
    pub fn save_weights(&self, path: &Path) -> Result<(), LandmarkError> {
        self.varmap.save(path).map_err(|e| LandmarkError::Weights {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Saves the spec as pretty JSON.
    pub fn save_spec(&self, path: &Path) -> Result<(), LandmarkError> {
        write_json(path, &self.spec)
    }

    /// Variant and config.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The generator (for rollouts).
    pub fn generator(&self) -> &LandmarkGenerator {
        &self.generator
    }

    /// An inference copy: the same generator over detached tensors (not variables), so its
    /// rollouts record no backprop graph. Later training steps do not reach it.
    pub fn frozen(&self) -> Result<LandmarkGenerator, LandmarkError> {
        let tensors: HashMap<String, Tensor> = self
            .named_vars()
            .into_iter()
            .map(|(name, var)| (name, var.as_tensor().detach()))
            .collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &self.device());
        LandmarkGenerator::new(self.spec.variant, &self.spec.config, vb)
    }

    /// The variables.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Variables sorted by name.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self
            .varmap
            .data()
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let mut vars: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.named_vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// The device of the variables (CPU when the map is empty).
    pub fn device(&self) -> Device {
        self.named_vars()
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(Device::Cpu)
    }

    /// Shorthand for `generator().rollout(..)`.
    pub fn rollout(
        &self,
        lm0: &Tensor,
        labels: &[u32],
        profiles: &[u32],
        n: usize,
        fps: f32,
    ) -> Result<Tensor, LandmarkError> {
        self.generator.rollout(lm0, labels, profiles, n, fps)
    }

    /// Shorthand for `generator().rollout_with(..)`.
    pub fn rollout_with(
        &self,
        lm0: &Tensor,
        conds: &[Condition],
        n: usize,
        fps: f32,
    ) -> Result<Tensor, LandmarkError> {
        self.generator.rollout_with(lm0, conds, n, fps)
    }
}

/// Reads a [`ModelSpec`] JSON file.
pub fn read_spec(path: &Path) -> Result<ModelSpec, LandmarkError> {
    let text = std::fs::read_to_string(path).map_err(|source| LandmarkError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let spec: ModelSpec = serde_json::from_str(&text).map_err(|source| LandmarkError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    spec.config.validate()?;
    Ok(spec)
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), LandmarkError> {
    let text = serde_json::to_string_pretty(value).map_err(|source| LandmarkError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    std::fs::write(path, text).map_err(|source| LandmarkError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_config() -> LandmarkGeneratorConfig {
        LandmarkGeneratorConfig {
            n_landmarks: 5,
            n_labels: 3,
            n_profiles: 2,
            label_dim: 3,
            profile_dim: 2,
            feature_hidden: 8,
            input_dim: 6,
            hidden: 7,
            layers: 2,
            pe_dim: 4,
            freq_dim: 3,
            pe_scale: 1.0,
            mlp_hidden: 8,
            controls: None,
        }
    }

    fn model(variant: Variant, seed: u64) -> LandmarkModel {
        let spec = ModelSpec::new(variant, tiny_config());
        LandmarkModel::new(spec, &Device::Cpu, seed).unwrap()
    }

    fn lm0(batch: usize) -> Tensor {
        let values: Vec<f32> = (0..batch * 15)
            .map(|k| ((k * 7) % 11) as f32 / 11.0 - 0.5)
            .collect();
        Tensor::from_vec(values, (batch, 5, 3), &Device::Cpu).unwrap()
    }

    #[test]
    fn rollout_returns_the_requested_frames_and_starts_at_lm0() {
        for variant in Variant::ALL {
            let m = model(variant, 1);
            let start = lm0(2);
            for n in [2usize, 3, 200] {
                let out = m.rollout(&start, &[0, 2], &[1, 0], n, 30.0).unwrap();
                assert_eq!(out.dims(), &[2, n, 5, 3], "{variant} n={n}");
                let first = out.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
                assert_eq!(
                    first.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    start.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    "{variant}: frame 0 must be lm_0 exactly"
                );
                let last = out.narrow(1, n - 1, 1).unwrap();
                let moved = (last.squeeze(1).unwrap() - &start)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(moved > 0.0, "{variant}: later frames must move");
            }
        }
    }

    #[test]
    fn rollout_rejects_bad_requests() {
        let m = model(Variant::Fc, 1);
        let start = lm0(2);
        assert!(
            m.rollout(&start, &[0, 3], &[0, 0], 5, 30.0).is_err(),
            "label range"
        );
        assert!(
            m.rollout(&start, &[0, 1], &[0, 2], 5, 30.0).is_err(),
            "profile range"
        );
        assert!(
            m.rollout(&start, &[0], &[0], 5, 30.0).is_err(),
            "label count"
        );
        assert!(
            m.rollout(&start, &[0, 1], &[0, 0], 1, 30.0).is_err(),
            "n < 2"
        );
        assert!(m.rollout(&start, &[0, 1], &[0, 0], 5, -1.0).is_err(), "fps");
        let wrong = Tensor::zeros((2, 4, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(
            m.rollout(&wrong, &[0, 1], &[0, 0], 5, 30.0).is_err(),
            "shape"
        );
    }

    #[test]
    fn gradients_reach_every_parameter() {
        for variant in Variant::ALL {
            let m = model(variant, 2);
            let out = m.rollout(&lm0(2), &[0, 1], &[0, 1], 4, 30.0).unwrap();
            let loss = (out - 0.3).unwrap().abs().unwrap().mean_all().unwrap();
            let grads = loss.backward().unwrap();
            let vars = m.named_vars();
            assert!(!vars.is_empty());
            for (name, var) in vars {
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("{variant}: no gradient for {name}"));
                let size = g
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(size > 0.0, "{variant}: zero gradient for {name}");
            }
        }
    }

    #[test]
    fn variants_hold_the_documented_tensors() {
        let names = |v| {
            model(v, 0)
                .named_vars()
                .into_iter()
                .map(|(n, _)| n)
                .collect::<Vec<_>>()
        };
        let fc = names(Variant::Fc);
        for expected in [
            "cond.label_emb.weight",
            "cond.profile_emb.weight",
            "feat.l1_prev.weight",
            "feat.l1_cond.weight",
            "feat.l1_cond.bias",
            "feat.l2.weight",
            "freq_emb.weight",
            "cell0.w_hx.weight",
            "cell0.w_freq.weight",
            "cell1.w_hx.bias",
            "cell1.w_freq.weight",
            "head.weight",
            "head.bias",
        ] {
            assert!(
                fc.contains(&expected.to_string()),
                "fc lacks {expected}: {fc:?}"
            );
        }
        let lstm = names(Variant::Lstm);
        assert!(lstm.iter().all(|n| !n.contains("w_freq")), "{lstm:?}");
        assert!(lstm.contains(&"freq_emb.weight".to_string()), "{lstm:?}");
        // fc = lstm + one w_freq.weight per layer (2 layers).
        assert_eq!(lstm.len() + 2, fc.len());
        let mlp = names(Variant::Mlp);
        assert!(mlp.contains(&"mlp.l1_pos.weight".to_string()), "{mlp:?}");
        let shape = |v, name: &str| {
            model(v, 0)
                .named_vars()
                .into_iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| t.dims().to_vec())
                .unwrap()
        };
        assert_eq!(shape(Variant::Fc, "cell0.w_hx.weight"), vec![28, 13]);
        assert_eq!(shape(Variant::Fc, "cell1.w_hx.weight"), vec![28, 14]);
        assert_eq!(shape(Variant::Fc, "cell0.w_freq.weight"), vec![14, 3]);
        assert_eq!(shape(Variant::Fc, "freq_emb.weight"), vec![3, 12]);
        // the lstm's layer 0 reads [h, x, freq]: 3 more columns than fc's
        assert_eq!(shape(Variant::Lstm, "cell0.w_hx.weight"), vec![28, 16]);
        assert_eq!(shape(Variant::Lstm, "cell1.w_hx.weight"), vec![28, 14]);
    }

    #[test]
    fn same_seed_same_weights_other_seed_other_weights() {
        let flat = |m: &LandmarkModel| {
            m.named_vars()
                .into_iter()
                .flat_map(|(_, v)| {
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
                .collect::<Vec<f32>>()
        };
        assert_eq!(flat(&model(Variant::Fc, 5)), flat(&model(Variant::Fc, 5)));
        assert_ne!(flat(&model(Variant::Fc, 5)), flat(&model(Variant::Fc, 6)));
    }

    #[test]
    fn saved_and_reloaded_models_give_identical_outputs() {
        let dir = tempfile::tempdir().unwrap();
        for variant in Variant::ALL {
            let m = model(variant, 3);
            let w = dir.path().join(format!("{variant}.safetensors"));
            let j = dir.path().join(format!("{variant}.json"));
            m.save_weights(&w).unwrap();
            m.save_spec(&j).unwrap();
            let back = LandmarkModel::load_files(&w, &j, &Device::Cpu).unwrap();
            assert_eq!(back.spec(), m.spec());
            let a = m.rollout(&lm0(2), &[1, 2], &[0, 1], 9, 24.0).unwrap();
            let b = back.rollout(&lm0(2), &[1, 2], &[0, 1], 9, 24.0).unwrap();
            assert_eq!(
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "{variant}"
            );
        }
        // A file of another variant or config is refused with a message naming the fault.
        let fc = dir.path().join("fc.safetensors");
        let spec = ModelSpec::new(Variant::Lstm, tiny_config());
        let err = LandmarkModel::load(&fc, spec, &Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("unexpected tensor"), "{err}");
        let spec = ModelSpec::new(
            Variant::Fc,
            LandmarkGeneratorConfig {
                hidden: 9,
                ..tiny_config()
            },
        );
        let err = LandmarkModel::load(&fc, spec, &Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("shape"), "{err}");
        let missing = dir.path().join("none.safetensors");
        assert!(LandmarkModel::load(&missing, m_spec(), &Device::Cpu).is_err());
    }

    fn m_spec() -> ModelSpec {
        ModelSpec::new(Variant::Fc, tiny_config())
    }

    #[test]
    fn frozen_copy_matches_and_records_no_graph() {
        for variant in Variant::ALL {
            let m = model(variant, 8);
            let frozen = m.frozen().unwrap();
            assert_eq!(frozen.variant(), variant);
            let a = m.rollout(&lm0(1), &[2], &[1], 12, 30.0).unwrap();
            let b = frozen.rollout(&lm0(1), &[2], &[1], 12, 30.0).unwrap();
            assert_eq!(
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
            assert!(a.track_op(), "{variant}: the trainable model records ops");
            assert!(
                !b.track_op(),
                "{variant}: frozen rollout must not record ops"
            );
        }
    }

    #[test]
    fn generators_can_be_shared_across_threads() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<LandmarkGenerator>();
        assert_send_sync::<LandmarkModel>();
    }

    #[test]
    fn spec_json_round_trips_with_normalizer() {
        let mut spec = m_spec();
        let plain = serde_json::to_string(&spec).unwrap();
        assert!(!plain.contains("normalizer"));
        spec.normalizer = Some(LandmarkNormalizer {
            center: [1.0, 2.0, 3.0],
            scale: 4.5,
        });
        let json = serde_json::to_string(&spec).unwrap();
        assert_eq!(serde_json::from_str::<ModelSpec>(&json).unwrap(), spec);
        assert_eq!(serde_json::from_str::<ModelSpec>(&plain).unwrap(), m_spec());
    }

    #[test]
    fn non_finite_weights_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let m = model(Variant::Mlp, 3);
        let vars = m.named_vars();
        let (_, var) = &vars[0];
        let nan = (var.as_tensor().zeros_like().unwrap() + f64::NAN).unwrap();
        var.set(&nan).unwrap();
        let w = dir.path().join("bad.safetensors");
        m.save_weights(&w).unwrap();
        let err = LandmarkModel::load(&w, m.spec().clone(), &Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("non-finite"), "{err}");
    }

    #[test]
    fn variant_names_parse() {
        for v in Variant::ALL {
            assert_eq!(v.as_str().parse::<Variant>().unwrap(), v);
            let json = serde_json::to_string(&v).unwrap();
            assert_eq!(json, format!("\"{v}\""));
        }
        assert!("gru".parse::<Variant>().is_err());
    }

    #[test]
    fn every_rollout_depends_on_the_sequence_length() {
        // Every variant sees the relative position: the first step of a 5- and a 50-frame
        // rollout differ. (A standard LSTM without the positional input gave the same first
        // step whatever n was, so it could not time a `return`: 3.5x the label-mean error.)
        let first_step = |variant, n| {
            model(variant, 4)
                .rollout(&lm0(1), &[0], &[0], n, 30.0)
                .unwrap()
                .narrow(1, 1, 1)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_ne!(first_step(Variant::Fc, 5), first_step(Variant::Fc, 50));
        assert_ne!(first_step(Variant::Mlp, 5), first_step(Variant::Mlp, 50));
        assert_ne!(first_step(Variant::Lstm, 5), first_step(Variant::Lstm, 50));
    }
}
