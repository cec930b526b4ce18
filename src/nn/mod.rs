//! Candle network modules: FC-LSTM, SpiralConv, MIADNet and the ablation baselines.

pub mod classifier;
pub mod fc_lstm;
pub mod linear_map;
pub mod lstm_baselines;
pub mod miadnet;
pub mod ops;
pub mod pca;
pub mod pos_enc;
pub mod spiral_conv;
