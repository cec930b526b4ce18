//! Training checkpoints, shared by the landmark-generator and decoder trainers: one directory
//! whose files are each replaced atomically (written beside, then renamed), the weights and the
//! optimiser state through the crate's one safetensors writer ([`crate::tensors`]), and the state
//! file written last, so a checkpoint interrupted half-way is never resumed.
//!
//! The file names, and what each holds, are the trainers' own: see `train::lstm` and
//! `train::decoder`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;
use candle_nn::VarMap;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::files::{FileError, replace_with};
use crate::tensors::{NamedTensor, TensorFile, serialize};
use crate::train::adam::{Adam, AdamError};

/// A checkpoint file that cannot be written or read; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: {message}", path.display())]
    Tensors { path: PathBuf, message: String },
    #[error(transparent)]
    Optimizer(#[from] AdamError),
}

/// A checkpoint directory and the name of its state file (the one written last, whose presence
/// means there is a checkpoint to resume).
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    dir: PathBuf,
    state: &'static str,
}

impl CheckpointDir {
    /// The checkpoint in `dir` (created if needed) whose state file is `state`.
    pub fn create(dir: &Path, state: &'static str) -> Result<Self, CheckpointError> {
        std::fs::create_dir_all(dir).map_err(|e| FileError::new(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            state,
        })
    }

    /// The checkpoint in `dir` as it is (nothing is created: for reading).
    pub fn open(dir: &Path, state: &'static str) -> Self {
        Self {
            dir: dir.to_path_buf(),
            state,
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The path of file `name` of this checkpoint.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Whether a complete checkpoint is there (its state file exists).
    pub fn has_state(&self) -> bool {
        self.path(self.state).exists()
    }

    /// Replaces file `name` with what `write` puts at the temporary path it is given.
    pub fn replace<E, F>(&self, name: &str, write: F) -> Result<(), E>
    where
        E: From<FileError>,
        F: FnOnce(&Path) -> Result<(), E>,
    {
        replace_with(&self.path(name), write)
    }

    /// Replaces file `name` with the variables of `varmap` (f32, sorted by name).
    pub fn save_vars(&self, name: &str, varmap: &VarMap) -> Result<(), CheckpointError> {
        let path = self.path(name);
        let bytes = vars_to_safetensors(&path, varmap)?;
        self.replace::<CheckpointError, _>(name, |tmp| {
            std::fs::write(tmp, &bytes).map_err(|e| FileError::new(tmp, e).into())
        })
    }

    /// Sets every variable of `varmap` from file `name` (each must be there, f32, finite, of the
    /// variable's shape; other tensors in the file are ignored).
    pub fn load_vars(&self, name: &str, varmap: &VarMap) -> Result<(), CheckpointError> {
        let path = self.path(name);
        let bad = |message: String| CheckpointError::Tensors {
            path: path.clone(),
            message,
        };
        let bytes = std::fs::read(&path).map_err(|e| FileError::new(&path, e))?;
        let file = TensorFile::parse(&path, &bytes).map_err(|e| bad(e.to_string()))?;
        let vars = varmap
            .data()
            .lock()
            .map_err(|_| bad("variable map lock poisoned".into()))?;
        for (name, var) in vars.iter() {
            let shape: Vec<Option<usize>> = var.dims().iter().map(|&d| Some(d)).collect();
            let (_, values) = file.f32s(name, &shape).map_err(|e| bad(e.to_string()))?;
            let t = Tensor::from_vec(values, var.dims(), var.device())
                .map_err(|e| bad(e.to_string()))?;
            var.set(&t).map_err(|e| bad(e.to_string()))?;
        }
        Ok(())
    }

    /// Replaces file `name` with the optimiser's state.
    pub fn save_optimizer(&self, name: &str, adam: &Adam) -> Result<(), CheckpointError> {
        self.replace::<CheckpointError, _>(name, |tmp| Ok(adam.save_state(tmp)?))
    }

    /// Restores the optimiser's state from file `name`; `false` when the file is absent.
    pub fn load_optimizer(&self, name: &str, adam: &mut Adam) -> Result<bool, CheckpointError> {
        let path = self.path(name);
        if !path.exists() {
            return Ok(false);
        }
        adam.load_state(&path)?;
        Ok(true)
    }

    /// Replaces file `name` with `value` as pretty JSON.
    pub fn write_json<T: Serialize + ?Sized>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), CheckpointError> {
        Ok(crate::files::write_json(&self.path(name), value)?)
    }

    /// Ends a checkpoint: the loss history as `history`, then the state, last.
    pub fn finish<H: Serialize + ?Sized, S: Serialize + ?Sized>(
        &self,
        history_name: &str,
        history: &H,
        state: &S,
    ) -> Result<(), CheckpointError> {
        self.write_json(history_name, history)?;
        self.write_json(self.state, state)
    }

    /// The state of the checkpoint, or `None` when there is none.
    pub fn read_state<S: DeserializeOwned>(&self) -> Result<Option<S>, CheckpointError> {
        if !self.has_state() {
            return Ok(None);
        }
        read_json(&self.path(self.state)).map(Some)
    }
}

/// A JSON file, with errors naming it.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, CheckpointError> {
    let text = std::fs::read_to_string(path).map_err(|e| FileError::new(path, e))?;
    serde_json::from_str(&text).map_err(|source| CheckpointError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// The variables of `varmap` as safetensors bytes (f32, sorted by name).
fn vars_to_safetensors(path: &Path, varmap: &VarMap) -> Result<Vec<u8>, CheckpointError> {
    let bad = |message: String| CheckpointError::Tensors {
        path: path.to_path_buf(),
        message,
    };
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| bad("variable map lock poisoned".into()))?;
    let tensors = vars
        .iter()
        .map(|(name, var)| {
            let values = var
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| bad(format!("variable `{name}`: {e}")))?;
            Ok(NamedTensor::f32(name.clone(), var.dims().to_vec(), values))
        })
        .collect::<Result<Vec<_>, CheckpointError>>()?;
    serialize(&tensors, &BTreeMap::new()).map_err(bad)
}

/// The top-level settings in which two run descriptions differ (`["settings"]` when they are
/// not both objects), sorted: empty when they describe the same run. A description read from a
/// checkpoint compares with a new one only through [`as_read_back`].
pub fn run_differences(a: &serde_json::Value, b: &serde_json::Value) -> Vec<String> {
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return match a == b {
            true => Vec::new(),
            false => vec!["settings".into()],
        };
    };
    let mut keys: Vec<String> = a
        .keys()
        .chain(b.keys())
        .filter(|k| a.get(*k) != b.get(*k))
        .cloned()
        .collect();
    keys.sort();
    keys.dedup();
    keys
}

/// `value` written as JSON text and parsed again, as a checkpoint's state is: serde_json's
/// parser may read a float back an ulp away from the one written, so a value read from a
/// checkpoint equals only a new one that came through the text too.
pub fn as_read_back(value: &serde_json::Value) -> serde_json::Value {
    serde_json::from_str(&value.to_string()).unwrap_or_else(|_| value.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::adam::AdamParams;
    use candle_core::{DType, Device};
    use candle_nn::{Init, VarBuilder};

    fn varmap(seed: f64) -> VarMap {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        vb.get_with_hints((2, 3), "a.weight", Init::Const(seed))
            .unwrap();
        vb.get_with_hints(4, "b", Init::Const(-seed)).unwrap();
        map
    }

    fn values(map: &VarMap, name: &str) -> Vec<f32> {
        map.data().lock().unwrap()[name]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn vars_and_optimizer_round_trip_and_the_state_marks_a_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = CheckpointDir::create(&dir.path().join("ck"), "state.json").unwrap();
        assert!(!ckpt.has_state());
        assert!(ckpt.read_state::<Vec<u32>>().unwrap().is_none());
        let saved = varmap(1.5);
        ckpt.save_vars("w.safetensors", &saved).unwrap();
        // candle reads the file back too (the format is plain safetensors)
        let read = candle_core::safetensors::load(ckpt.path("w.safetensors"), &Device::Cpu);
        assert_eq!(read.unwrap().len(), 2);
        let loaded = varmap(0.0);
        ckpt.load_vars("w.safetensors", &loaded).unwrap();
        assert_eq!(values(&loaded, "a.weight"), vec![1.5; 6]);
        assert_eq!(values(&loaded, "b"), vec![-1.5; 4]);
        let vars: Vec<_> = saved
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let adam = Adam::new(vars.clone(), AdamParams::default()).unwrap();
        ckpt.save_optimizer("adam.safetensors", &adam).unwrap();
        let mut other = Adam::new(vars, AdamParams::default()).unwrap();
        assert!(ckpt.load_optimizer("adam.safetensors", &mut other).unwrap());
        assert!(!ckpt.load_optimizer("none.safetensors", &mut other).unwrap());
        ckpt.finish("history.json", &[1, 2], &vec![7u32]).unwrap();
        assert_eq!(ckpt.read_state::<Vec<u32>>().unwrap(), Some(vec![7]));
        let leftovers = std::fs::read_dir(ckpt.dir())
            .unwrap()
            .filter(|e| e.as_ref().unwrap().path().extension() == Some("tmp".as_ref()))
            .count();
        assert_eq!(leftovers, 0);
    }

    #[test]
    fn a_file_of_another_shape_is_refused_and_names_file_and_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = CheckpointDir::create(dir.path(), "state.json").unwrap();
        ckpt.save_vars("w.safetensors", &varmap(1.0)).unwrap();
        let other = VarMap::new();
        let vb = VarBuilder::from_varmap(&other, DType::F32, &Device::Cpu);
        vb.get_with_hints((3, 3), "a.weight", Init::Const(0.0))
            .unwrap();
        let err = ckpt.load_vars("w.safetensors", &other).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("w.safetensors") && text.contains("a.weight") && text.contains("shape"),
            "{text}"
        );
        std::fs::write(ckpt.path("state.json"), "not json").unwrap();
        let err = ckpt.read_state::<Vec<u32>>().unwrap_err();
        assert!(err.to_string().contains("state.json"), "{err}");
    }
}
