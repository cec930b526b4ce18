//! Seeded initialisation of a network's variables: [`SeededVarMap`], a `VarMap` backend drawing
//! new variables from a ChaCha generator, and [`seeded_var_builder`]. Candle's own initialisers
//! draw from an unseedable CPU generator, so a network built on a plain `VarMap` starts from
//! other weights in every run and its training cannot be reproduced.

use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A fresh `VarMap` and a builder whose new variables go into it, drawn from `seed`: the same
/// seed and the same order of variables give the same weights.
pub fn seeded_var_builder(
    seed: u64,
    dtype: DType,
    device: &Device,
) -> (VarMap, VarBuilder<'static>) {
    let varmap = VarMap::new();
    let backend = SeededVarMap::new(varmap.clone(), seed);
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, device.clone());
    (varmap, vb)
}

/// A `VarMap` backend whose new variables are drawn from a seeded ChaCha generator (candle's own
/// initialisers use an unseedable CPU generator). Same init distributions as candle's `Init`.
pub struct SeededVarMap {
    varmap: VarMap,
    rng: Mutex<ChaCha8Rng>,
}

impl SeededVarMap {
    /// New variables go into `varmap`, drawn from `seed`.
    pub fn new(varmap: VarMap, seed: u64) -> Self {
        Self {
            varmap,
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        }
    }

    fn sample(&self, shape: &Shape, init: Init) -> Vec<f32> {
        let count = shape.elem_count();
        let mut rng = self.rng.lock().unwrap_or_else(|p| p.into_inner());
        let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f32> {
            (0..count)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(rng);
                    (mean + std * z) as f32
                })
                .collect()
        };
        let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f32> {
            (0..count)
                .map(|_| (lo + (up - lo) * rng.random::<f64>()) as f32)
                .collect()
        };
        match init {
            Init::Const(v) => vec![v as f32; count],
            Init::Randn { mean, stdev } => normal(&mut rng, mean, stdev),
            Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
            Init::Kaiming {
                dist,
                fan,
                non_linearity,
            } => {
                let std = non_linearity.gain() / (fan.for_shape(shape).max(1) as f64).sqrt();
                match dist {
                    candle_nn::init::NormalOrUniform::Normal => normal(&mut rng, 0.0, std),
                    candle_nn::init::NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        uniform(&mut rng, -bound, bound)
                    }
                }
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(var) = self.lookup(name)? {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = self.sample(&s, h);
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?
            .insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        match self.lookup(name)? {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("cannot find tensor {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        matches!(self.lookup(name), Ok(Some(_)))
    }
}

impl SeededVarMap {
    fn lookup(&self, name: &str) -> candle_core::Result<Option<Var>> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
        Ok(data.get(name).cloned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `[rows, cols]` variable drawn with `init` by a builder seeded with `seed`.
    fn draw(seed: u64, init: Init, (rows, cols): (usize, usize)) -> Vec<f32> {
        let (_, vb) = seeded_var_builder(seed, DType::F32, &Device::Cpu);
        let t = vb.get_with_hints((rows, cols), "w", init).unwrap();
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn mean_and_std(values: &[f32]) -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = values
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        (mean, var.sqrt())
    }

    #[test]
    fn the_same_seed_draws_the_same_values_and_another_seed_others() {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        assert_eq!(draw(3, init, (4, 5)), draw(3, init, (4, 5)));
        assert_ne!(draw(3, init, (4, 5)), draw(4, init, (4, 5)));
    }

    #[test]
    fn draws_follow_candles_init_distributions() {
        let (mean, std) = mean_and_std(&draw(
            1,
            Init::Randn {
                mean: 2.0,
                stdev: 0.5,
            },
            (200, 100),
        ));
        assert!(
            (mean - 2.0).abs() < 0.02 && (std - 0.5).abs() < 0.01,
            "{mean} {std}"
        );
        let uniform = draw(1, Init::Uniform { lo: -0.3, up: 0.1 }, (200, 100));
        assert!(uniform.iter().all(|&v| (-0.3..0.1).contains(&v)));
        let (mean, _) = mean_and_std(&uniform);
        assert!((mean + 0.1).abs() < 0.01, "{mean}");
        // Kaiming normal, fan in 100, linear gain 1: std 1 / sqrt(100)
        let kaiming = Init::Kaiming {
            dist: candle_nn::init::NormalOrUniform::Normal,
            fan: candle_nn::init::FanInOut::FanIn,
            non_linearity: candle_nn::init::NonLinearity::Linear,
        };
        let (mean, std) = mean_and_std(&draw(1, kaiming, (200, 100)));
        assert!(
            mean.abs() < 0.005 && (std - 0.1).abs() < 0.003,
            "{mean} {std}"
        );
        assert_eq!(draw(1, Init::Const(0.25), (2, 3)), vec![0.25; 6]);
    }

    #[test]
    fn a_second_request_for_a_variable_returns_it_and_a_wrong_shape_is_an_error() {
        let (varmap, vb) = seeded_var_builder(0, DType::F32, &Device::Cpu);
        let init = Init::Uniform { lo: 0.0, up: 1.0 };
        let a = vb.get_with_hints((2, 2), "w", init).unwrap();
        let b = vb.get_with_hints((2, 2), "w", init).unwrap();
        assert_eq!(
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert_eq!(varmap.all_vars().len(), 1);
        assert!(vb.get_with_hints((3, 2), "w", init).is_err());
    }
}
