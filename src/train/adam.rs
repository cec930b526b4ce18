//! Adam with saveable state (moments + step), for exact resume from checkpoints.
//!
//! candle's `AdamW` keeps its moments private, so a resumed run could not continue the same
//! trajectory; this one is the same algorithm (Kingma and Ba, with bias correction and optional
//! decoupled weight decay) and exposes its state as named tensors `m.<var>`, `v.<var>` plus a
//! `step` counter.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::tensors::{NamedTensor, TensorFile, serialize};

/// Adam hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay (AdamW); 0 = plain Adam.
    pub weight_decay: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Errors of the optimiser's state I/O.
#[derive(Debug, thiserror::Error)]
pub enum AdamError {
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("optimizer state {path}: {message}")]
    State { path: String, message: String },
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// Adam over named variables.
pub struct Adam {
    params: AdamParams,
    step: u64,
    slots: Vec<Slot>,
}

impl Adam {
    /// An optimiser over `vars` (name, variable); moments start at zero.
    pub fn new(vars: Vec<(String, Var)>, params: AdamParams) -> Result<Self, AdamError> {
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let m = var.as_tensor().zeros_like()?.detach();
                let v = m.clone();
                Ok(Slot { name, var, m, v })
            })
            .collect::<Result<Vec<_>, candle_core::Error>>()?;
        Ok(Self {
            params,
            step: 0,
            slots,
        })
    }

    /// Current learning rate.
    pub fn lr(&self) -> f64 {
        self.params.lr
    }

    /// Sets the learning rate (the schedule calls this).
    pub fn set_lr(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// L2 norm of all gradients of the optimised variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f32, AdamError> {
        let mut total = 0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(slot.var.as_tensor()) {
                total += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(total.sqrt() as f32)
    }

    /// One update with every gradient multiplied by `grad_scale` (for norm clipping).
    pub fn step(&mut self, grads: &GradStore, grad_scale: f64) -> Result<(), AdamError> {
        self.step += 1;
        let p = self.params;
        let t = self.step as i32;
        let scale_m = 1.0 / (1.0 - p.beta1.powi(t));
        let scale_v = 1.0 / (1.0 - p.beta2.powi(t));
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            let g = (g.detach() * grad_scale)?;
            let m = ((&slot.m * p.beta1)? + (&g * (1.0 - p.beta1))?)?.detach();
            let v = ((&slot.v * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?.detach();
            let update = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + p.eps)?)?;
            let theta = slot.var.as_tensor().detach();
            let theta = (theta * (1.0 - p.lr * p.weight_decay))?;
            slot.var.set(&(theta - (update * p.lr)?)?)?;
            slot.m = m;
            slot.v = v;
        }
        Ok(())
    }

    /// Saves moments (`m.<name>`, `v.<name>`, f32) and the step counter (`step`, u32 pair
    /// hi/lo) with the crate's one safetensors writer ([`crate::tensors`]).
    pub fn save_state(&self, path: &Path) -> Result<(), AdamError> {
        let mut tensors = Vec::with_capacity(2 * self.slots.len() + 1);
        for slot in &self.slots {
            for (prefix, t) in [("m", &slot.m), ("v", &slot.v)] {
                let values = t.flatten_all()?.to_vec1::<f32>()?;
                tensors.push(NamedTensor::f32(
                    format!("{prefix}.{}", slot.name),
                    t.dims().to_vec(),
                    values,
                ));
            }
        }
        let step = vec![(self.step >> 32) as u32, self.step as u32];
        tensors.push(NamedTensor::u32("step", vec![2], step));
        let bad = |message: String| AdamError::State {
            path: path.display().to_string(),
            message,
        };
        let bytes = serialize(&tensors, &BTreeMap::new()).map_err(bad)?;
        std::fs::write(path, bytes).map_err(|e| bad(e.to_string()))
    }

    /// Restores state written by [`Adam::save_state`] for the same variables.
    pub fn load_state(&mut self, path: &Path) -> Result<(), AdamError> {
        let bad = |message: String| AdamError::State {
            path: path.display().to_string(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let file = TensorFile::parse(path, &bytes).map_err(|e| bad(e.to_string()))?;
        let (_, step) = file
            .u32s("step", &[Some(2)])
            .map_err(|e| bad(e.to_string()))?;
        let moment = |slot: &Slot, prefix: &str| -> Result<Tensor, AdamError> {
            let shape: Vec<Option<usize>> = slot.var.dims().iter().map(|&d| Some(d)).collect();
            let key = format!("{prefix}.{}", slot.name);
            let (_, values) = file.f32s(&key, &shape).map_err(|e| bad(e.to_string()))?;
            Ok(Tensor::from_vec(
                values,
                slot.var.dims(),
                slot.var.device(),
            )?)
        };
        // everything is read before anything is replaced: a bad file leaves the state as it was
        let restored = self
            .slots
            .iter()
            .map(|slot| Ok((moment(slot, "m")?, moment(slot, "v")?)))
            .collect::<Result<Vec<_>, AdamError>>()?;
        for (slot, (m, v)) in self.slots.iter_mut().zip(restored) {
            slot.m = m;
            slot.v = v;
        }
        self.step = ((step[0] as u64) << 32) | step[1] as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_minimises_a_quadratic_and_restores_state() {
        let x = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let params = AdamParams {
            lr: 0.1,
            ..AdamParams::default()
        };
        let mut opt = Adam::new(vec![("x".into(), x.clone())], params).unwrap();
        for _ in 0..200 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            opt.step(&grads, 1.0).unwrap();
        }
        let v = x.as_tensor().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|a| a.abs() < 0.05), "{v:?}");
        assert_eq!(opt.step_count(), 200);

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adam.safetensors");
        opt.save_state(&path).unwrap();
        let y = Var::new(&[3f32, -2.0], &Device::Cpu).unwrap();
        let mut other = Adam::new(vec![("x".into(), y)], params).unwrap();
        other.load_state(&path).unwrap();
        assert_eq!(other.step_count(), 200);
        let m1 = opt.slots[0].m.to_vec1::<f32>().unwrap();
        let m2 = other.slots[0].m.to_vec1::<f32>().unwrap();
        assert_eq!(m1, m2);
    }
}
