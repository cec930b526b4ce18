//! Candle network modules: FC-LSTM, SpiralConv, MIADNet and the ablation baselines.

pub mod classifier;
pub mod decoders;
pub mod fc_lstm;
pub mod lstm_baselines;
pub mod ops;
pub mod pos_enc;
pub mod spiral_conv;

/// Old paths still imported by `src/eval/` and `src/cli/eval.rs`, which the `nn/` layout change
/// left alone; new code imports the real paths (`nn::decoders`, `nn::landmarks`).
pub mod miadnet {
    pub use super::decoders::MeshDecoder;
}
