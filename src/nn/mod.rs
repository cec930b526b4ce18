//! Candle network modules: the fused CPU kernels (`ops`), SpiralConv and the mesh hierarchy
//! (`spiral_conv`), the landmark generators (`landmarks`: FC-LSTM and its `lstm`/`mlp`
//! baselines), the mesh decoders (`decoders`: MIADNet and its variants, PCA, the linear prior)
//! and the expression classifier; the seeded initialisation of their variables (`init`). The
//! layout is in `docs/architecture.md`.

pub mod classifier;
pub mod decoders;
pub mod init;
pub mod landmarks;
pub mod ops;
pub mod spiral_conv;

/// Old paths still imported by `src/eval/` and `src/cli/eval.rs`, which the `nn/` layout change
/// left alone; new code imports the real paths (`nn::decoders`, `nn::landmarks`).
pub mod miadnet {
    pub use super::decoders::MeshDecoder;
}

/// Old path of [`landmarks::fc_lstm`], for `src/eval/` and `src/cli/eval.rs`.
pub mod fc_lstm {
    pub use super::landmarks::fc_lstm::LandmarkNormalizer;
}

/// Old path of [`landmarks::model`], for `src/eval/` and `src/cli/eval.rs`.
pub mod lstm_baselines {
    pub use super::landmarks::{LandmarkGenerator, LandmarkModel};
}

/// Helpers of the networks' unit tests.
#[cfg(test)]
pub(crate) mod test_support {
    use candle_core::Tensor;

    /// The largest absolute difference between two tensors of one shape.
    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    /// A tensor's values in row-major order, to compare bit for bit.
    pub(crate) fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// Every variable of `vars` with its values in row-major order, sorted by name: two models'
    /// weights, to compare.
    pub(crate) fn var_values(vars: &candle_nn::VarMap) -> Vec<(String, Vec<f32>)> {
        let data = vars.data().lock().unwrap();
        let mut named: Vec<_> = data
            .iter()
            .map(|(name, var)| (name.clone(), values(var.as_tensor())))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named
    }

    /// A rayon pool of `threads` threads, to run a kernel on a given thread count.
    pub(crate) fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
    }

    /// The largest absolute difference between two slices, element by element.
    pub(crate) fn max_abs_diff_slices(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }
}
