//! One step of the recurrent landmark generator (FC-LSTM, or the plain `lstm` baseline) as an
//! ONNX graph, with the rollout's state as inputs and outputs, built from the bundle's weights
//! with the same structure as [`crate::nn::landmarks::fc_lstm::RecurrentGenerator::rollout`].
//!
//! Step `t` (1..n-1) reads `lm_prev` (frame t-1's landmarks; `lm0` at t = 1), the states `h`
//! and `c` of every layer (zeros at t = 1), the label weights (one-hot or a mix), the profile,
//! the normalised controls (a model conditioned on them, DESIGN section 10) and `progress`, the
//! warped relative positions of frames t-1, t, t+1; it answers frame t's landmarks and the next
//! states. The positional encoding of `progress` is computed in the graph; the timing warp is
//! the caller's ([`progress`] and `docs/onnx.md` give the formula).

use super::OnnxExportError;
use super::graph::{Attr, Dim, Elem, GraphBuilder};
use super::weights::Weights;
use crate::data::controls::N_CONTROLS;
use crate::nn::landmarks::LandmarkError;
use crate::nn::landmarks::Variant;
use crate::nn::landmarks::fc_lstm::{Conditioning, LandmarkGeneratorConfig};
use crate::nn::landmarks::pos_enc::{TimeWarp, step_positions};

/// The dynamic batch dimension of the step (sequences stepped together).
pub const BATCH: Dim = Dim::Named("batch");

/// The `progress` input of every step t = 1..n-1 of an `n`-frame sequence at `fps`, as the
/// Candle rollout computes its positions: `[W(p~_{t-1}), W(p~_t), W(p~_{t+1})]` with
/// `p~_k = k / (n - 1)` (`p~_n = n / (n - 1)`, one frame past the end) and `W` the sequence's
/// timing warp (the identity without one).
pub fn progress(
    n: usize,
    fps: f32,
    warp: Option<&TimeWarp>,
) -> Result<Vec<[f32; 3]>, OnnxExportError> {
    step_positions(n, fps, warp)
        .map_err(|e: LandmarkError| OnnxExportError::Unsupported(format!("progress: {e}")))
}

/// The step graph of `variant` (`fc` or `lstm`) sized by `cfg`.
pub fn step_graph(
    variant: Variant,
    cfg: &LandmarkGeneratorConfig,
    w: &Weights,
) -> Result<GraphBuilder, OnnxExportError> {
    let use_freq = match variant {
        Variant::Fc => true,
        Variant::Lstm => false,
        Variant::Mlp => {
            return Err(OnnxExportError::Unsupported(
                "the `mlp` landmark generator (not recurrent: no step to export)".into(),
            ));
        }
    };
    let mut g = GraphBuilder::new("fc4dfs_fc_lstm_step");
    let k = cfg.flat_dim();
    let (hidden, layers) = (cfg.hidden, cfg.layers);
    let lm_dims = [BATCH, Dim::Fixed(cfg.n_landmarks), Dim::Fixed(3)];
    let state_dims = [Dim::Fixed(layers), BATCH, Dim::Fixed(hidden)];
    let lm0 = g.input(
        "lm0",
        Elem::F32,
        &lm_dims,
        "the neutral's landmarks, normalised",
    );
    let lm_prev = g.input(
        "lm_prev",
        Elem::F32,
        &lm_dims,
        "frame t-1's landmarks (the last step's lm; lm0 at t = 1)",
    );
    let h = g.input("h", Elem::F32, &state_dims, "hidden state (zeros at t = 1)");
    let c = g.input("c", Elem::F32, &state_dims, "cell state (zeros at t = 1)");
    let label_weights = g.input(
        "label_weights",
        Elem::F32,
        &[BATCH, Dim::Fixed(cfg.n_labels)],
        "one weight per label of fc4dfs.labels, non-negative, summing to 1 (one-hot for a pure \
         label, a mix otherwise)",
    );
    let profile = g.input(
        "profile",
        Elem::I64,
        &[BATCH],
        "profile index (0 return, 1 hold)",
    );
    let controls = cfg.controls.is_some().then(|| {
        g.input(
            "controls",
            Elem::F32,
            &[BATCH, Dim::Fixed(N_CONTROLS)],
            "normalised controls (onset, apex, offset, asymmetry, intensity): \
             (c - mean[profile]) / scale with fc4dfs.controls; zeros = the mean controls",
        )
    });
    let progress = g.input(
        "progress",
        Elem::F32,
        &[BATCH, Dim::Fixed(3)],
        "relative positions of frames t-1, t, t+1 (k / (n - 1)) after the timing warp",
    );

    let lm0_flat = g.reshape(&lm0, &[0, k as i64]);
    let prev = g.op("Sub", &[&lm_prev, &lm0], &[]);
    let prev = g.reshape(&prev, &[0, k as i64]);
    let cond = conditioning(
        &mut g,
        cfg,
        w,
        &lm0_flat,
        &label_weights,
        &profile,
        controls.as_deref(),
    )?;
    let mut x = features(&mut g, cfg, w, &prev, &cond)?;
    let freq = frequency(&mut g, cfg, w, &progress)?;
    if !use_freq {
        x = g.op("Concat", &[&x, &freq], &[Attr::Int("axis", 1)]);
    }
    let (mut hs, mut cs) = (Vec::new(), Vec::new());
    for layer in 0..layers {
        let input = match (layer, use_freq) {
            (0, true) => cfg.input_dim,
            (0, false) => cfg.input_dim + cfg.freq_dim,
            _ => hidden,
        };
        let index = g.i64s(&format!("layer[{layer}]"), &[], &[layer as i64]);
        let h_l = g.op("Gather", &[&h, &index], &[Attr::Int("axis", 0)]);
        let c_l = g.op("Gather", &[&c, &index], &[Attr::Int("axis", 0)]);
        let freq_gates = use_freq.then_some(freq.as_str());
        let (h_new, c_new) = cell(&mut g, cfg, w, layer, input, (&h_l, &c_l), &x, freq_gates)?;
        x = h_new.clone();
        let axes0 = g.i64s("axes[0]", &[1], &[0]);
        hs.push(g.op("Unsqueeze", &[&h_new, &axes0], &[]));
        cs.push(g.op("Unsqueeze", &[&c_new, &axes0], &[]));
    }
    let head_w = w.get("head.weight", &[k, hidden])?;
    let head_b = w.get("head.bias", &[k])?;
    let disp = g.linear(&x, "head", &head_w, k, hidden, Some(&head_b));
    let lm = g.op("Add", &[&lm0_flat, &disp], &[]);
    let lm = g.reshape(&lm, &[0, cfg.n_landmarks as i64, 3]);
    g.output(
        &lm,
        "lm",
        Elem::F32,
        &lm_dims,
        "frame t's landmarks, normalised",
    );
    let stack = |g: &mut GraphBuilder, parts: &[String]| {
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        g.op("Concat", &refs, &[Attr::Int("axis", 0)])
    };
    let h_out = stack(&mut g, &hs);
    let c_out = stack(&mut g, &cs);
    g.output(&h_out, "h_out", Elem::F32, &state_dims, "the next step's h");
    g.output(&c_out, "c_out", Elem::F32, &state_dims, "the next step's c");
    Ok(g)
}

/// `l1_cond([lm_0, E_label, E_profile, c])`: the feature network's constant term
/// `[B, hidden]`, `E_label = label_weights @ label_emb` (the embedding row for a one-hot
/// label), `c` the normalised controls when the model takes them.
fn conditioning(
    g: &mut GraphBuilder,
    cfg: &LandmarkGeneratorConfig,
    w: &Weights,
    lm0: &str,
    label_weights: &str,
    profile: &str,
    controls: Option<&str>,
) -> Result<String, OnnxExportError> {
    let labels = w.get("cond.label_emb.weight", &[cfg.n_labels, cfg.label_dim])?;
    let profiles = w.get(
        "cond.profile_emb.weight",
        &[cfg.n_profiles, cfg.profile_dim],
    )?;
    let labels = g.f32s(
        "cond.label_emb.weight",
        &[cfg.n_labels, cfg.label_dim],
        &labels,
    );
    let profiles = g.f32s(
        "cond.profile_emb.weight",
        &[cfg.n_profiles, cfg.profile_dim],
        &profiles,
    );
    let e_label = g.op("MatMul", &[label_weights, &labels], &[]);
    let e_profile = g.op("Gather", &[&profiles, profile], &[Attr::Int("axis", 0)]);
    let mut parts = vec![lm0, e_label.as_str(), e_profile.as_str()];
    parts.extend(controls);
    let joined = g.op("Concat", &parts, &[Attr::Int("axis", 1)]);
    let width = Conditioning::width(cfg);
    let w1 = w.get("feat.l1_cond.weight", &[cfg.feature_hidden, width])?;
    let b1 = w.get("feat.l1_cond.bias", &[cfg.feature_hidden])?;
    Ok(g.linear(
        &joined,
        "feat.l1_cond",
        &w1,
        cfg.feature_hidden,
        width,
        Some(&b1),
    ))
}

/// `x_t = l2(silu(l1_prev(lm_{t-1} - lm_0) + cond))`.
fn features(
    g: &mut GraphBuilder,
    cfg: &LandmarkGeneratorConfig,
    w: &Weights,
    prev: &str,
    cond: &str,
) -> Result<String, OnnxExportError> {
    let k = cfg.flat_dim();
    let w_prev = w.get("feat.l1_prev.weight", &[cfg.feature_hidden, k])?;
    let a = g.linear(prev, "feat.l1_prev", &w_prev, cfg.feature_hidden, k, None);
    let a = g.op("Add", &[&a, cond], &[]);
    let sig = g.op("Sigmoid", &[&a], &[]);
    let a = g.op("Mul", &[&a, &sig], &[]);
    let w2 = w.get("feat.l2.weight", &[cfg.input_dim, cfg.feature_hidden])?;
    let b2 = w.get("feat.l2.bias", &[cfg.input_dim])?;
    Ok(g.linear(
        &a,
        "feat.l2",
        &w2,
        cfg.input_dim,
        cfg.feature_hidden,
        Some(&b2),
    ))
}

/// `freq_t = Emb(PE(p_{t-1}), PE(p_t), PE(p_{t+1}))` with `p` the `progress` input `[B, 3]`
/// (the warped `k / (n - 1)`) and `PE(p)^{2j} = sin(s p / 10000^{2j/d})`,
/// `PE(p)^{2j+1} = cos(...)`: `[B, freq_dim]`.
fn frequency(
    g: &mut GraphBuilder,
    cfg: &LandmarkGeneratorConfig,
    w: &Weights,
    progress: &str,
) -> Result<String, OnnxExportError> {
    let d = cfg.pe_dim;
    let rates: Vec<f32> = (0..d / 2)
        .map(|j| (f64::from(cfg.pe_scale) / 10000f64.powf(2.0 * j as f64 / d as f64)) as f32)
        .collect();
    let rates = g.f32s("pe.rates", &[1, 1, d / 2], &rates);
    let axes2 = g.i64s("axes[2]", &[1], &[2]);
    let p = g.op("Unsqueeze", &[progress, &axes2], &[]);
    let angle = g.op("Mul", &[&p, &rates], &[]); // [B, 3, d/2]
    let axes3 = g.i64s("axes[3]", &[1], &[3]);
    let sin = g.op("Sin", &[&angle], &[]);
    let cos = g.op("Cos", &[&angle], &[]);
    let sin = g.op("Unsqueeze", &[&sin, &axes3], &[]);
    let cos = g.op("Unsqueeze", &[&cos, &axes3], &[]);
    let pairs = g.op("Concat", &[&sin, &cos], &[Attr::Int("axis", 3)]); // [B, 3, d/2, 2]
    let table = g.reshape(&pairs, &[0, (3 * d) as i64]);
    let we = w.get("freq_emb.weight", &[cfg.freq_dim, 3 * d])?;
    let be = w.get("freq_emb.bias", &[cfg.freq_dim])?;
    Ok(g.linear(&table, "freq_emb", &we, cfg.freq_dim, 3 * d, Some(&be)))
}

/// One layer's cell: gates `f, i, c~, o` from `W_hx [h, x] + b` (plus `W_freq freq` in the
/// `f, i` rows of an FC cell); `c' = f c + i c~`, `h' = o tanh(c')`.
#[allow(clippy::too_many_arguments)]
fn cell(
    g: &mut GraphBuilder,
    cfg: &LandmarkGeneratorConfig,
    w: &Weights,
    layer: usize,
    input: usize,
    (h, c): (&str, &str),
    x: &str,
    freq: Option<&str>,
) -> Result<(String, String), OnnxExportError> {
    let hidden = cfg.hidden;
    let name = format!("cell{layer}");
    let w_hx = w.get(
        &format!("{name}.w_hx.weight"),
        &[4 * hidden, hidden + input],
    )?;
    let b_hx = w.get(&format!("{name}.w_hx.bias"), &[4 * hidden])?;
    let hx = g.op("Concat", &[h, x], &[Attr::Int("axis", 1)]);
    let mut z = g.linear(
        &hx,
        &format!("{name}.w_hx"),
        &w_hx,
        4 * hidden,
        hidden + input,
        Some(&b_hx),
    );
    if let Some(freq) = freq {
        // W_freq `[2H, F]` padded with zero rows for the c and o gates: `[4H, F]`
        let w_freq = w.get(
            &format!("{name}.w_freq.weight"),
            &[2 * hidden, cfg.freq_dim],
        )?;
        let mut padded = w_freq;
        padded.resize(4 * hidden * cfg.freq_dim, 0.0);
        let fg = g.linear(
            freq,
            &format!("{name}.w_freq"),
            &padded,
            4 * hidden,
            cfg.freq_dim,
            None,
        );
        z = g.op("Add", &[&z, &fg], &[]);
    }
    let split = g.i64s("split[4H]", &[4], &[hidden as i64; 4]);
    let gates = g.op_n("Split", &[&z, &split], 4, &[Attr::Int("axis", 1)]);
    let f = g.op("Sigmoid", &[&gates[0]], &[]);
    let i = g.op("Sigmoid", &[&gates[1]], &[]);
    let c_tilde = g.op("Tanh", &[&gates[2]], &[]);
    let o = g.op("Sigmoid", &[&gates[3]], &[]);
    let keep = g.op("Mul", &[&f, c], &[]);
    let write = g.op("Mul", &[&i, &c_tilde], &[]);
    let c_new = g.op("Add", &[&keep, &write], &[]);
    let squashed = g.op("Tanh", &[&c_new], &[]);
    let h_new = g.op("Mul", &[&o, &squashed], &[]);
    Ok((h_new, c_new))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Profile;
    use crate::data::controls::{ControlStats, Controls, Timing};
    use crate::data::motion::MotionConfig;
    use crate::nn::landmarks::{LandmarkModel, ModelSpec};
    use candle_core::Device;

    fn small_config(controls: Option<ControlStats>) -> LandmarkGeneratorConfig {
        LandmarkGeneratorConfig {
            n_landmarks: 4,
            n_labels: 3,
            label_dim: 4,
            profile_dim: 2,
            feature_hidden: 8,
            input_dim: 6,
            hidden: 5,
            pe_dim: 4,
            freq_dim: 3,
            controls,
            ..Default::default()
        }
    }

    fn stats() -> ControlStats {
        let samples: Vec<(Profile, Controls)> = (0..8)
            .flat_map(|s| Profile::ALL.map(|p| (p, Controls::draw(p, &MotionConfig::default(), s))))
            .collect();
        ControlStats::from_samples(&samples, MotionConfig::default()).unwrap()
    }

    /// The step graph of a freshly initialised model of `cfg`: its inputs as `name[dims]`.
    fn step_inputs(variant: Variant, cfg: LandmarkGeneratorConfig) -> Vec<String> {
        let model =
            LandmarkModel::new(ModelSpec::new(variant, cfg.clone()), &Device::Cpu, 3).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        model.save_weights(&path).unwrap();
        let graph = step_graph(variant, &cfg, &Weights::load(&path).unwrap())
            .unwrap()
            .finish("");
        graph
            .input
            .iter()
            .map(|v| {
                let Some(crate::export::onnx::proto::type_proto::Value::TensorType(t)) =
                    v.r#type.as_ref().and_then(|t| t.value.clone())
                else {
                    panic!("{} untyped", v.name);
                };
                let dims: Vec<String> = t
                    .shape
                    .into_iter()
                    .flat_map(|s| s.dim)
                    .filter_map(|d| d.value)
                    .map(|d| match d {
                        crate::export::onnx::proto::tensor_shape_proto::dimension::Value::DimValue(n) => n.to_string(),
                        crate::export::onnx::proto::tensor_shape_proto::dimension::Value::DimParam(s) => s,
                    })
                    .collect();
                format!("{}[{}]", v.name, dims.join(","))
            })
            .collect()
    }

    #[test]
    fn a_model_without_controls_exports_without_the_controls_input() {
        let inputs = step_inputs(Variant::Fc, small_config(None));
        assert_eq!(
            inputs,
            [
                "lm0[batch,4,3]",
                "lm_prev[batch,4,3]",
                "h[1,batch,5]",
                "c[1,batch,5]",
                "label_weights[batch,3]",
                "profile[batch]",
                "progress[batch,3]",
            ]
        );
    }

    #[test]
    fn a_model_with_controls_takes_them_beside_the_label_weights() {
        for variant in [Variant::Fc, Variant::Lstm] {
            let inputs = step_inputs(variant, small_config(Some(stats())));
            assert_eq!(
                inputs[4..],
                [
                    "label_weights[batch,3]",
                    "profile[batch]",
                    "controls[batch,5]",
                    "progress[batch,3]"
                ]
            );
        }
    }

    #[test]
    fn progress_is_the_warped_relative_position_of_three_neighbours() {
        let identity = progress(5, 30.0, None).unwrap();
        assert_eq!(identity.len(), 4);
        assert_eq!(identity[0], [0.0, 0.25, 0.5]);
        assert_eq!(identity[3], [0.75, 1.0, 1.25]);
        let s = stats();
        let slow = Controls {
            timing: Timing {
                onset: 0.5,
                apex: 0.3,
                offset: 0.2,
            },
            ..s.mean_controls(Profile::Return)
        };
        let warp = crate::nn::landmarks::condition::timing_warp(&s, Profile::Return, &slow)
            .expect("a timing other than the mean warps");
        let warped = progress(5, 30.0, Some(&warp)).unwrap();
        let mean_onset = s.mean[Profile::Return.index()][0];
        // p~ = 0.5 is the requested end of the rise: it lands on the mean's
        assert!((warped[0][2] - mean_onset).abs() < 1e-6, "{warped:?}");
        assert_eq!(warped[0][0], 0.0);
        assert!((warped[2][2] - 1.0).abs() < 1e-6, "p~ = 1 stays the end");
        assert!(warped[3][2] > 1.0, "one frame past the end stays past it");
        assert!(progress(1, 30.0, None).is_err());
    }
}
