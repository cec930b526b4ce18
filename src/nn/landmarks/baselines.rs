//! The landmark generator's ablation baselines: `lstm` (the FC-LSTM model with a standard LSTM
//! cell) and `mlp` (per-frame regression, no recurrence); their tensor names are listed in
//! [`super::model`].

use candle_core::Tensor;
use candle_nn::{Linear, Module, VarBuilder};

use super::LandmarkError;
use super::condition::Condition;
use super::fc_lstm::{
    Conditioning, FcLstmCell, LandmarkGeneratorConfig, check_rollout_input, linear_with_gain,
};
use super::pos_enc::PositionalEncoding;

/// A standard LSTM cell: the FC-LSTM cell without its frequency term.
pub fn plain_lstm_cell(
    input: usize,
    hidden: usize,
    vb: VarBuilder,
) -> Result<FcLstmCell, LandmarkError> {
    FcLstmCell::without_freq(input, hidden, vb)
}

/// The `mlp` baseline.
#[derive(Debug, Clone)]
pub struct MlpGenerator {
    cfg: LandmarkGeneratorConfig,
    encoding: PositionalEncoding,
    cond: Conditioning,
    l1_cond: Linear,
    l1_pos: Linear,
    l2: Linear,
    head: Linear,
}

impl MlpGenerator {
    /// Builds the baseline sized by `cfg` (`mlp_hidden`, `pe_dim`, `pe_scale`, embeddings).
    pub fn new(cfg: &LandmarkGeneratorConfig, vb: VarBuilder) -> Result<Self, LandmarkError> {
        cfg.validate()?;
        let encoding = cfg.encoding()?;
        let h = cfg.mlp_hidden;
        let mvb = vb.pp("mlp");
        Ok(Self {
            cfg: cfg.clone(),
            encoding,
            cond: Conditioning::new(cfg, vb.pp("cond"))?,
            l1_cond: candle_nn::linear(Conditioning::width(cfg), h, mvb.pp("l1_cond"))?,
            l1_pos: candle_nn::linear_no_bias(1 + cfg.pe_dim, h, mvb.pp("l1_pos"))?,
            l2: candle_nn::linear(h, h, mvb.pp("l2"))?,
            head: linear_with_gain(h, cfg.flat_dim(), 0.1, vb.pp("head"))?,
        })
    }

    /// The config the model was built with.
    pub fn config(&self) -> &LandmarkGeneratorConfig {
        &self.cfg
    }

    /// `n` frames `[B, n, n_landmarks, 3]`, frame 0 = `lm0` exactly, frames regressed independently.
    pub fn rollout(
        &self,
        lm0: &Tensor,
        conds: &[Condition],
        n: usize,
        fps: f32,
    ) -> Result<Tensor, LandmarkError> {
        let input = check_rollout_input(&self.cfg, lm0, conds, n, fps)?;
        let device = input.lm0.device().clone();
        let joined = self.cond.joined(&input.lm0, &input.cond)?;
        let cond_term = self.l1_cond.forward(&joined)?.unsqueeze(1)?; // [B, 1, H]
        let pos_term = if input.cond.warps.iter().all(Option::is_none) {
            let pos = self.encoding.frame_table(n, fps, &device)?;
            self.l1_pos.forward(&pos)?.unsqueeze(0)? // [1, n-1, H]
        } else {
            let pos = self
                .encoding
                .frame_table_warped(n, fps, &input.cond.warps, &device)?;
            self.l1_pos.forward(&pos)? // [B, n-1, H]
        };
        let a = cond_term.broadcast_add(&pos_term)?.silu()?;
        let a = self.l2.forward(&a)?.silu()?;
        let disp = self.head.forward(&a)?; // [B, n-1, K]
        let rest = disp.broadcast_add(&input.lm0.unsqueeze(1)?)?;
        let out = Tensor::cat(&[&input.lm0.unsqueeze(1)?, &rest], 1)?;
        Ok(out.reshape((input.batch, n, self.cfg.n_landmarks, 3))?)
    }
}
