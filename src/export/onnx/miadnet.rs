//! The MIADNet encoder (once per neutral) and decoder (per batch of frames) as ONNX graphs,
//! built from the bundle's decoder config, topology and weights with the same structure as
//! [`crate::nn::decoders::miadnet::MiadNet`]: the joins (cross-attention on levels with at most
//! `attention_max_vertices` vertices, skip joins above), the input and output scaling, the
//! linear prior of `miad-lp`, and the landmark normaliser at both ends (the encoder reads the
//! neutral in bundle units, the decoder answers displacements in bundle units).

use super::OnnxExportError;
use super::graph::{Attr, Dim, Elem, GraphBuilder};
use super::weights::Weights;
use crate::bundle::topology::Topology;
use crate::nn::decoders::miadnet::{
    MiadConfig, PRIOR_IDENTITY_VARS, PRIOR_TRANSFER_VARS, PRIOR_VARS,
};
use crate::nn::landmarks::fc_lstm::LandmarkNormalizer;
use std::ops::Range;

/// The dynamic batch dimension of the decoder (frames per call).
pub const BATCH: Dim = Dim::Named("frames");

/// How a generator level joins the identity features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Join {
    None,
    Skip,
    Attention,
}

/// The decoder's structure, read from its config and topology.
pub struct MiadGraphs<'a> {
    cfg: &'a MiadConfig,
    topo: &'a Topology,
    w: &'a Weights,
    norm: LandmarkNormalizer,
}

/// One spiral conv of the weights file: its name, level, channels and activation.
struct Conv {
    name: String,
    level: usize,
    c_in: usize,
    c_out: usize,
    elu: bool,
}

/// Name of the encoder output a level's join reads (`None` for levels without a join).
pub fn identity_output(level: usize, join: Join) -> Option<String> {
    match join {
        Join::None => None,
        Join::Skip => Some(format!("identity_skip_{level}")),
        Join::Attention => Some(format!("identity_keys_{level}")),
    }
}

/// The join of a level of `vertices` vertices, as `MiadNet::new` picks it.
pub fn join_of(cfg: &MiadConfig, vertices: usize) -> Join {
    if !cfg.variant.uses_identity() {
        Join::None
    } else if vertices <= cfg.attention_max_vertices {
        Join::Attention
    } else {
        Join::Skip
    }
}

/// The name of the generator's feature map after `level` inside the decoder (not an output:
/// `scripts/onnx_check.py` makes it one to compare it with Candle's before the output scaling,
/// which shrinks the network's share of the displacement).
pub fn generator_level_name(level: usize) -> String {
    format!("generator_level_{level}")
}

/// Name of the prior's identity-code output (prior identity modes only).
pub const PRIOR_CODE: &str = "prior_code";
/// Names of the decoder's inputs for a prior with a transferred share: its `K` output
/// directions and its mean carried onto the neutral, blend included (`[K, 3V]`, `[1, 3V]`;
/// `IdentityFeatures::prior_moved` split in two). A sparse least-squares solve per neutral makes
/// them, which no plain-operator graph expresses: `fc4dfs export onnx` writes the template's (and
/// with `--neutral`, another face's) beside the graphs.
pub const PRIOR_MOVED: [&str; 2] = ["prior_moved_basis", "prior_moved_mean"];

impl<'a> MiadGraphs<'a> {
    pub fn new(
        cfg: &'a MiadConfig,
        topo: &'a Topology,
        w: &'a Weights,
        norm: LandmarkNormalizer,
    ) -> Result<Self, OnnxExportError> {
        let levels = topo.levels.len();
        if levels == 0
            || topo.transitions.len() + 1 != levels
            || cfg.decoder_filters.len() != levels
            || (cfg.variant.uses_identity() && cfg.encoder_filters.len() != levels)
        {
            return Err(OnnxExportError::Unsupported(format!(
                "a decoder config of {} decoder filters over {levels} topology levels",
                cfg.decoder_filters.len()
            )));
        }
        Ok(Self { cfg, topo, w, norm })
    }

    fn levels(&self) -> usize {
        self.topo.levels.len()
    }

    fn top(&self) -> usize {
        self.levels() - 1
    }

    fn vertices(&self, level: usize) -> usize {
        self.topo.levels[level].vertex_count
    }

    fn landmarks(&self) -> usize {
        self.cfg.landmark_count
    }

    fn join(&self, level: usize) -> Join {
        join_of(self.cfg, self.vertices(level))
    }

    /// Identity channels of a level: level 0 is the first conv's output, level i >= 1 the map
    /// after down-sampling i-1.
    fn identity_channels(&self, level: usize) -> usize {
        if self.cfg.variant.uses_identity() {
            self.cfg.encoder_filters[level.max(1)]
        } else {
            0
        }
    }

    /// Decoder channels entering a level (`c_de`) and leaving it.
    fn decoder_channels(&self, level: usize) -> (usize, usize) {
        let k = self.top() - level;
        let c_de = if level == self.top() {
            self.cfg.decoder_filters[0]
        } else {
            self.cfg.decoder_filters[k - 1]
        };
        (c_de, self.cfg.decoder_filters[k])
    }

    /// Conv `conv` over input channels `cols` of its `c_in` (weights `[c_out, L*c_in]`), no
    /// bias or activation: `[B, V, cols] -> [B, V, c_out]`.
    fn conv_linear(
        &self,
        g: &mut GraphBuilder,
        x: &str,
        conv: &Conv,
        cols: Range<usize>,
    ) -> Result<String, OnnxExportError> {
        let l = &self.topo.levels[conv.level];
        let (len, c_in, c_out) = (l.spiral_len, conv.c_in, conv.c_out);
        let weight = self
            .w
            .get(&format!("{}.weight", conv.name), &[c_out, len * c_in])?;
        let c = cols.len();
        // columns `cols` of every spiral position, transposed: [L*c, c_out]
        let mut wt = vec![0f32; len * c * c_out];
        for o in 0..c_out {
            for k in 0..len {
                for (j, col) in cols.clone().enumerate() {
                    wt[(k * c + j) * c_out + o] = weight[o * len * c_in + k * c_in + col];
                }
            }
        }
        let key = format!("{}.weight_t[{}..{}]", conv.name, cols.start, cols.end);
        let wt = g.f32s(&key, &[len * c, c_out], &wt);
        let gathered = g.spiral_gather(x, conv.level, &l.spirals, l.vertex_count, len, c);
        Ok(g.op("MatMul", &[&gathered, &wt], &[]))
    }

    /// `act(conv(x) + bias)` over the first `c_x` input channels (all of them, or the
    /// decoder's share of a skip join, whose identity share is `extra`).
    fn conv(
        &self,
        g: &mut GraphBuilder,
        x: &str,
        conv: &Conv,
        c_x: usize,
        extra: Option<&str>,
    ) -> Result<String, OnnxExportError> {
        let y = self.conv_linear(g, x, conv, 0..c_x)?;
        let name = format!("{}.bias", conv.name);
        let bias = self.w.get(&name, &[conv.c_out])?;
        let bias = g.f32s(&name, &[conv.c_out], &bias);
        let y = match extra {
            // the per-vertex bias first, as the fused kernel adds it
            Some(part) => {
                let joined = g.op("Add", &[part, &bias], &[]);
                g.op("Add", &[&y, &joined], &[])
            }
            None => g.op("Add", &[&y, &bias], &[]),
        };
        Ok(if conv.elu {
            g.op("Elu", &[&y], &[Attr::Float("alpha", 1.0)])
        } else {
            y
        })
    }

    /// Level `level`'s decoder conv.
    fn decoder_conv(&self, level: usize) -> Conv {
        let (c_de, c_out) = self.decoder_channels(level);
        Conv {
            name: format!("dec.{level}"),
            level,
            c_in: c_de + self.identity_channels(level),
            c_out,
            elu: true,
        }
    }

    /// `(x - center) / scale` for points `[..., 3]`.
    fn normalise(&self, g: &mut GraphBuilder, x: &str) -> String {
        let c = g.f32s("normalizer.center", &[3], &self.norm.center);
        let s = g.scalar("normalizer.scale", self.norm.scale);
        let centred = g.op("Sub", &[x, &c], &[]);
        g.op("Div", &[&centred, &s], &[])
    }

    /// The encoder: `neutral` `[V, 3]` (bundle units) -> `lm0` `[1, L, 3]` (normalised) and
    /// the identity features of every join.
    pub fn encoder(&self) -> Result<GraphBuilder, OnnxExportError> {
        let mut g = GraphBuilder::new("fc4dfs_miadnet_encoder");
        let v0 = self.vertices(0);
        let neutral = g.input(
            "neutral",
            Elem::F32,
            &[Dim::Fixed(v0), Dim::Fixed(3)],
            "the neutral mesh, template topology, bundle units",
        );
        let n = self.normalise(&mut g, &neutral);
        let axes0 = g.i64s("axes[0]", &[1], &[0]);
        let n = g.op("Unsqueeze", &[&n, &axes0], &[]);
        let ids: Vec<i64> = self.topo.landmarks.iter().map(|&i| i64::from(i)).collect();
        let ids = g.i64s("landmark_ids", &[ids.len()], &ids);
        let lm0 = g.op("Gather", &[&n, &ids], &[Attr::Int("axis", 1)]);
        let lm_dims = [Dim::Fixed(1), Dim::Fixed(self.landmarks()), Dim::Fixed(3)];
        g.output(
            &lm0,
            "lm0",
            Elem::F32,
            &lm_dims,
            "the neutral's landmarks, normalised",
        );
        let maps = self.identity_maps(&mut g, &n)?;
        for (level, f_en) in maps.iter().enumerate() {
            let join = self.join(level);
            let Some(name) = identity_output(level, join) else {
                continue;
            };
            let v = Dim::Fixed(self.vertices(level));
            match join {
                Join::Skip => {
                    let conv = self.decoder_conv(level);
                    let c_de = self.decoder_channels(level).0;
                    let part = self.conv_linear(&mut g, f_en, &conv, c_de..conv.c_in)?;
                    let doc = "the skip join's share of the level's decoder conv";
                    let dims = [Dim::Fixed(1), v, Dim::Fixed(conv.c_out)];
                    g.output(&part, &name, Elem::F32, &dims, doc);
                }
                Join::Attention => {
                    let c = Dim::Fixed(self.identity_channels(level));
                    let doc = "the level's identity map F_en (attention keys and values)";
                    g.output(f_en, &name, Elem::F32, &[Dim::Fixed(1), v, c], doc);
                }
                Join::None => {}
            }
        }
        if self.cfg.prior_identity_modes > 0 {
            let code = self.prior_code(&mut g, &n)?;
            let dims = [Dim::Fixed(1), Dim::Fixed(self.cfg.prior_identity_modes)];
            g.output(
                &code,
                PRIOR_CODE,
                Elem::F32,
                &dims,
                "the prior's identity code",
            );
        }
        Ok(g)
    }

    /// `F_en^i` per level from the normalised neutral `[1, V, 3]` (empty without identity).
    fn identity_maps(&self, g: &mut GraphBuilder, n: &str) -> Result<Vec<String>, OnnxExportError> {
        let mut maps = Vec::new();
        if !self.cfg.variant.uses_identity() {
            return Ok(maps);
        }
        let mut x = n.to_string();
        for i in 0..self.top() {
            let (c_in, c_out) = (self.cfg.encoder_filters[i], self.cfg.encoder_filters[i + 1]);
            let conv = Conv {
                name: format!("enc.{i}"),
                level: i,
                c_in,
                c_out,
                elu: true,
            };
            x = self.conv(g, &x, &conv, c_in, None)?;
            if i == 0 {
                maps.push(x.clone());
            }
            x = g.downsample(&x, i, &self.topo.transitions[i].down);
            maps.push(x.clone());
        }
        Ok(maps)
    }

    /// The prior's identity code `(neutral - mean) directions` `[1, M]`.
    fn prior_code(&self, g: &mut GraphBuilder, n: &str) -> Result<String, OnnxExportError> {
        let nv = 3 * self.vertices(0);
        let modes = self.cfg.prior_identity_modes;
        let mean = self.w.get(PRIOR_IDENTITY_VARS[0], &[1, nv])?;
        let dirs = self.w.get(PRIOR_IDENTITY_VARS[1], &[nv, modes])?;
        let mean = g.f32s(PRIOR_IDENTITY_VARS[0], &[1, nv], &mean);
        let dirs = g.f32s(PRIOR_IDENTITY_VARS[1], &[nv, modes], &dirs);
        let flat = g.reshape(n, &[1, nv as i64]);
        let centred = g.op("Sub", &[&flat, &mean], &[]);
        Ok(g.op("MatMul", &[&centred, &dirs], &[]))
    }

    /// The decoder: `delta_lm` `[B, L, 3]`, `lm0` `[1, L, 3]` (normalised) and the encoder's
    /// identity features -> `displacement` `[B, V, 3]` in bundle units.
    pub fn decoder(&self) -> Result<GraphBuilder, OnnxExportError> {
        let mut g = GraphBuilder::new("fc4dfs_miadnet_decoder");
        let lms = self.landmarks();
        let lm_dim = 3 * lms;
        let delta = g.input(
            "delta_lm",
            Elem::F32,
            &[BATCH, Dim::Fixed(lms), Dim::Fixed(3)],
            "per frame, landmarks minus the neutral's landmarks, normalised",
        );
        let lm0 = g.input(
            "lm0",
            Elem::F32,
            &[Dim::Fixed(1), Dim::Fixed(lms), Dim::Fixed(3)],
            "the neutral's landmarks, normalised (the encoder's lm0)",
        );
        let mut identity = vec![None; self.levels()];
        for (level, slot) in identity.iter_mut().enumerate() {
            let join = self.join(level);
            let Some(name) = identity_output(level, join) else {
                continue;
            };
            let c = match join {
                Join::Skip => self.decoder_channels(level).1,
                _ => self.identity_channels(level),
            };
            let dims = [
                Dim::Fixed(1),
                Dim::Fixed(self.vertices(level)),
                Dim::Fixed(c),
            ];
            *slot = Some(g.input(&name, Elem::F32, &dims, "from the encoder"));
        }
        let code = (self.cfg.prior_identity_modes > 0).then(|| {
            let dims = [Dim::Fixed(1), Dim::Fixed(self.cfg.prior_identity_modes)];
            g.input(PRIOR_CODE, Elem::F32, &dims, "from the encoder")
        });
        let moved = self.cfg.prior_transfer.map(|_| {
            let (k, nv) = (self.cfg.prior_components, 3 * self.vertices(0));
            let doc = "the prior's transferred directions on this neutral (fc4dfs writes them; docs/onnx.md)";
            [
                g.input(PRIOR_MOVED[0], Elem::F32, &[Dim::Fixed(k), Dim::Fixed(nv)], doc),
                g.input(PRIOR_MOVED[1], Elem::F32, &[Dim::Fixed(1), Dim::Fixed(nv)], doc),
            ]
        });
        let delta = g.reshape(&delta, &[-1, lm_dim as i64]);
        let lm0 = g.reshape(&lm0, &[1, lm_dim as i64]);
        let prior = match self.cfg.prior_components {
            0 => None,
            k => Some(self.prior(&mut g, &delta, code.as_deref(), k, moved.as_ref())?),
        };
        let scaled = {
            let s = g.scalar(
                "input_scale_inv",
                (1.0 / f64::from(self.cfg.input_scale)) as f32,
            );
            g.op("Mul", &[&delta, &s], &[])
        };
        let mut z = self.mlp(&mut g, &scaled, "mlp_m")?;
        if self.cfg.variant.uses_landmark_decomposition() {
            let n = self.mlp(&mut g, &lm0, "mlp_n")?;
            let lambda = self.w.get("lambda", &[1])?;
            let lambda = g.f32s("lambda", &[1], &lambda);
            let n = g.op("Mul", &[&n, &lambda], &[]);
            z = g.op("Add", &[&z, &n], &[]);
        }
        let v_top = self.vertices(self.top()) as i64;
        let mut x = g.reshape(&z, &[-1, v_top, self.cfg.decoder_filters[0] as i64]);
        for level in (0..self.levels()).rev() {
            if level < self.top() {
                let t = &self.topo.transitions[level];
                x = g.upsample(
                    &x,
                    level,
                    &t.up_ids,
                    &t.up_weights,
                    self.vertices(level + 1),
                );
            }
            x = self.generator_level(&mut g, &x, level, identity[level].as_deref())?;
            x = g.name_value(&x, &generator_level_name(level));
        }
        let last = self.cfg.decoder_filters[self.top()];
        let conv = Conv {
            name: "out".into(),
            level: 0,
            c_in: last,
            c_out: 3,
            elu: false,
        };
        let mut out = self.conv(&mut g, &x, &conv, last, None)?;
        let s = g.scalar("output_scale", self.cfg.output_scale);
        out = g.op("Mul", &[&out, &s], &[]);
        if let Some(prior) = prior {
            let prior = g.reshape(&prior, &[-1, self.vertices(0) as i64, 3]);
            out = g.op("Add", &[&out, &prior], &[]);
        }
        let scale = g.scalar("normalizer.scale", self.norm.scale);
        let out = g.op("Mul", &[&out, &scale], &[]);
        let dims = [BATCH, Dim::Fixed(self.vertices(0)), Dim::Fixed(3)];
        let doc = "per frame, vertex displacements from the neutral, bundle units";
        g.output(&out, "displacement", Elem::F32, &dims, doc);
        Ok(g)
    }

    /// One generator level after the up-sampling: join, then the level's conv with ELU.
    fn generator_level(
        &self,
        g: &mut GraphBuilder,
        x: &str,
        level: usize,
        identity: Option<&str>,
    ) -> Result<String, OnnxExportError> {
        let conv = self.decoder_conv(level);
        let c_de = self.decoder_channels(level).0;
        match (self.join(level), identity) {
            (Join::Skip, Some(part)) => self.conv(g, x, &conv, c_de, Some(part)),
            (Join::Attention, Some(keys)) => {
                let d = self.identity_channels(level);
                let wq = self.w.get(&format!("att.{level}.weight"), &[d, c_de])?;
                let q = g.linear(x, &format!("att.{level}"), &wq, d, c_de, None);
                let kt = g.op("Transpose", &[keys], &[Attr::Ints("perm", vec![0, 2, 1])]);
                let scores = g.op("MatMul", &[&q, &kt], &[]);
                let s = g.scalar(&format!("att.{level}.scale"), 1.0 / (d as f32).sqrt());
                let scores = g.op("Mul", &[&scores, &s], &[]);
                let probs = g.op("Softmax", &[&scores], &[Attr::Int("axis", -1)]);
                let attended = g.op("MatMul", &[&probs, keys], &[]);
                let joined = g.op("Concat", &[x, &attended], &[Attr::Int("axis", 2)]);
                self.conv(g, &joined, &conv, conv.c_in, None)
            }
            _ => self.conv(g, x, &conv, c_de, None),
        }
    }

    /// Linear -> ELU -> Linear (`name.0`, `name.1`).
    fn mlp(&self, g: &mut GraphBuilder, x: &str, name: &str) -> Result<String, OnnxExportError> {
        let lm_dim = 3 * self.landmarks();
        let hidden = self.cfg.mlp_hidden;
        let z = self.vertices(self.top()) * self.cfg.decoder_filters[0];
        let w0 = self.w.get(&format!("{name}.0.weight"), &[hidden, lm_dim])?;
        let b0 = self.w.get(&format!("{name}.0.bias"), &[hidden])?;
        let w1 = self.w.get(&format!("{name}.1.weight"), &[z, hidden])?;
        let b1 = self.w.get(&format!("{name}.1.bias"), &[z])?;
        let h = g.linear(x, &format!("{name}.0"), &w0, hidden, lm_dim, Some(&b0));
        let h = g.op("Elu", &[&h], &[Attr::Float("alpha", 1.0)]);
        Ok(g.linear(&h, &format!("{name}.1"), &w1, z, hidden, Some(&b1)))
    }

    /// The frozen linear prior `((x - mu_L) C) B + mu_M` `[B, 3V]`, `x` the flat landmark
    /// displacements (times `[1, code]` with identity modes).
    fn prior(
        &self,
        g: &mut GraphBuilder,
        delta: &str,
        code: Option<&str>,
        k: usize,
        moved: Option<&[String; 2]>,
    ) -> Result<String, OnnxExportError> {
        let lm_dim = 3 * self.landmarks();
        let nv = 3 * self.vertices(0);
        let modes = self.cfg.prior_identity_modes;
        let nl = lm_dim * (modes + 1);
        let x = match code {
            None => delta.to_string(),
            Some(code) => {
                let one = g.f32s("one[1x1]", &[1, 1], &[1.0]);
                let weights = g.op("Concat", &[&one, code], &[Attr::Int("axis", 1)]);
                let weights = g.reshape(&weights, &[1, (modes + 1) as i64, 1]);
                let axes1 = g.i64s("axes[1]", &[1], &[1]);
                let d = g.op("Unsqueeze", &[delta, &axes1], &[]);
                let x = g.op("Mul", &[&d, &weights], &[]);
                g.reshape(&x, &[-1, nl as i64])
            }
        };
        let [mean_l, coef, basis, mean_m] = PRIOR_VARS;
        let shapes: [&[usize]; 4] = [&[1, nl], &[nl, k], &[k, nv], &[1, nv]];
        let mut parts = Vec::with_capacity(4);
        for (name, dims) in [mean_l, coef, basis, mean_m].into_iter().zip(shapes) {
            let values = self.w.get(name, dims)?;
            parts.push(g.f32s(name, dims, &values));
        }
        let centred = g.op("Sub", &[&x, &parts[0]], &[]);
        let c = g.op("MatMul", &[&centred, &parts[1]], &[]);
        let d = g.op("MatMul", &[&c, &parts[2]], &[]);
        let plain = g.op("Add", &[&d, &parts[3]], &[]);
        let (Some(cfg), Some([basis, mean])) = (self.cfg.prior_transfer, moved) else {
            return Ok(plain);
        };
        // (1 - beta) plain + ((x - mu_T) C_T) moved_basis + moved_mean (beta is in `moved`)
        let keep = g.scalar("prior.plain_share", 1.0 - cfg.blend);
        let plain = g.op("Mul", &[&plain, &keep], &[]);
        let mean_t = self.w.get(PRIOR_TRANSFER_VARS[0], &[1, lm_dim])?;
        let mean_t = g.f32s(PRIOR_TRANSFER_VARS[0], &[1, lm_dim], &mean_t);
        let coef_t = self.w.get(PRIOR_TRANSFER_VARS[1], &[lm_dim, k])?;
        let coef_t = g.f32s(PRIOR_TRANSFER_VARS[1], &[lm_dim, k], &coef_t);
        let centred = g.op("Sub", &[delta, &mean_t], &[]);
        let c = g.op("MatMul", &[&centred, &coef_t], &[]);
        let t = g.op("MatMul", &[&c, basis], &[]);
        let t = g.op("Add", &[&t, mean], &[]);
        Ok(g.op("Add", &[&plain, &t], &[]))
    }
}
