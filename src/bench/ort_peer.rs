//! The ONNX Runtime peer of the decode benchmark (DESIGN.md section 7): the bundle exported by
//! [`crate::export::onnx`] into a temporary directory, `scripts/ort_bench.py` timing the
//! exported decoder in onnxruntime on the benchmark's own decode inputs (the template, the same
//! rollout's frames 1..=32) with our thread count, and the ratio of fc4dfs's decode throughput
//! to ORT's. When Python or onnxruntime is missing the peer is recorded as absent, with the
//! reason, unless it was required.
//!
//! Self-contained on purpose: it takes the run's fc4dfs decode figures as a map and answers
//! the keys it adds to the report ([`OrtKeys`]).

use super::{DECODE_BATCHES, REQUEST_FPS, REQUEST_FRAMES};
use crate::bundle::model::ModelBundle;
use crate::core::Profile;
use crate::export::onnx::export_bundle;
use crate::tensors::{NamedTensor, serialize};
use candle_core::{Device, Tensor};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The timing script, relative to the repository root.
pub const ORT_SCRIPT: &str = "scripts/ort_bench.py";
/// The Python interpreter to use (default `python3`), e.g. a virtual environment's.
pub const PYTHON_ENV: &str = "FC4DFS_ORT_PYTHON";

/// Why a required peer could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum OrtPeerError {
    #[error("ONNX Runtime peer: {0}")]
    Failed(String),
}

/// The peer's figures, or why there are none.
#[derive(Debug, Clone, Serialize)]
pub struct OrtPeer {
    /// `measured` or `absent`.
    pub status: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub python: String,
    /// ORT's version, as the script reports it.
    pub onnxruntime: Option<String>,
    /// `intra_op_num_threads` given to ORT: our rayon pool's size.
    pub threads: usize,
    /// By batch size.
    pub ort_decode_ms_per_frame: BTreeMap<usize, f64>,
    /// The same run's fc4dfs decode figures the ratios use.
    pub fc4dfs_decode_ms_per_frame: BTreeMap<usize, f64>,
    /// fc4dfs frames/s over ORT frames/s (ORT ms per frame over ours), by batch size.
    pub fc4dfs_over_ort: BTreeMap<usize, f64>,
    /// The script's whole answer (per-call times, runs, ORT settings).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub script: Option<Value>,
}

/// What to measure the peer against.
pub struct OrtPeerRequest<'a> {
    pub bundle: &'a Path,
    /// The label of the benchmark's rollout.
    pub label: &'a str,
    /// Timed runs per batch size.
    pub runs: usize,
    /// fc4dfs's decode ms per frame of the same run, by batch size.
    pub fc4dfs_ms_per_frame: BTreeMap<usize, f64>,
}

/// The peer's keys in the bench report: the headline figures at the top level (null when the
/// peer is absent) and the whole [`OrtPeer`] under `ort_peer`.
#[derive(Debug, Clone, Serialize)]
pub struct OrtKeys {
    pub ort_decode_ms_per_frame: Option<BTreeMap<usize, f64>>,
    pub fc4dfs_over_ort_b1: Option<f64>,
    pub fc4dfs_over_ort_b8: Option<f64>,
    pub ort_peer: OrtPeer,
}

impl From<OrtPeer> for OrtKeys {
    fn from(peer: OrtPeer) -> Self {
        let ratio = |b: usize| peer.fc4dfs_over_ort.get(&b).copied();
        Self {
            ort_decode_ms_per_frame: (peer.status == "measured")
                .then(|| peer.ort_decode_ms_per_frame.clone()),
            fc4dfs_over_ort_b1: ratio(1),
            fc4dfs_over_ort_b8: ratio(8),
            ort_peer: peer,
        }
    }
}

fn python() -> String {
    std::env::var(PYTHON_ENV).unwrap_or_else(|_| "python3".to_string())
}

/// Measures the peer; a missing Python or onnxruntime gives an absent peer unless `required`.
pub fn ort_peer(req: &OrtPeerRequest, required: bool) -> Result<OrtPeer, OrtPeerError> {
    let python = python();
    let threads = rayon::current_num_threads();
    let ours = req.fc4dfs_ms_per_frame.clone();
    let absent = |reason: String| OrtPeer {
        status: "absent",
        reason: Some(reason),
        python: python.clone(),
        onnxruntime: None,
        threads,
        ort_decode_ms_per_frame: BTreeMap::new(),
        fc4dfs_decode_ms_per_frame: ours.clone(),
        fc4dfs_over_ort: BTreeMap::new(),
        script: None,
    };
    if let Err(reason) = probe(&python) {
        if required {
            return Err(OrtPeerError::Failed(reason));
        }
        tracing::info!(%reason, "bench: ONNX Runtime peer absent");
        return Ok(absent(reason));
    }
    let dir = std::env::temp_dir().join(format!("fc4dfs-ort-peer-{}", std::process::id()));
    let result = measure(req, &python, threads, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    let script = result.map_err(OrtPeerError::Failed)?;
    let ort_ms: BTreeMap<usize, f64> = script
        .get("decode_ms_per_frame")
        .and_then(Value::as_object)
        .into_iter()
        .flatten()
        .filter_map(|(b, v)| Some((b.parse().ok()?, v.as_f64()?)))
        .collect();
    let fc4dfs_over_ort = ort_ms
        .iter()
        .filter_map(|(b, ort)| Some((*b, ort / ours.get(b)?)))
        .collect();
    Ok(OrtPeer {
        status: "measured",
        reason: None,
        python,
        onnxruntime: script
            .get("onnxruntime")
            .and_then(Value::as_str)
            .map(String::from),
        threads,
        ort_decode_ms_per_frame: ort_ms,
        fc4dfs_decode_ms_per_frame: ours,
        fc4dfs_over_ort,
        script: Some(script),
    })
}

/// Whether `python` imports numpy and onnxruntime.
fn probe(python: &str) -> Result<(), String> {
    let out = Command::new(python)
        .args(["-c", "import numpy, onnxruntime"])
        .output()
        .map_err(|e| format!("cannot run {python}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{python} cannot import numpy and onnxruntime (pip install numpy onnxruntime, or set {PYTHON_ENV}): {}",
            String::from_utf8_lossy(&out.stderr)
                .trim()
                .lines()
                .last()
                .unwrap_or("")
        ))
    }
}

/// Export, write the inputs, run the script; its JSON.
fn measure(
    req: &OrtPeerRequest,
    python: &str,
    threads: usize,
    dir: &Path,
) -> Result<Value, String> {
    let bundle = ModelBundle::load(req.bundle).map_err(|e| e.to_string())?;
    export_bundle(&bundle, dir).map_err(|e| e.to_string())?;
    let inputs = write_inputs(&bundle, req.label, dir)?;
    let batches: Vec<String> = DECODE_BATCHES.iter().map(usize::to_string).collect();
    tracing::info!(threads, "bench: ONNX Runtime peer");
    let out = Command::new(python)
        .arg(ORT_SCRIPT)
        .arg(dir)
        .arg("--inputs")
        .arg(&inputs)
        .args(["--threads", &threads.to_string()])
        .args(["--runs", &req.runs.max(1).to_string()])
        .args(["--batches", &batches.join(",")])
        .output()
        .map_err(|e| {
            format!("cannot run {python} {ORT_SCRIPT} (run from the repository root): {e}")
        })?;
    if !out.status.success() {
        return Err(format!(
            "{ORT_SCRIPT} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("{ORT_SCRIPT} printed no JSON: {e}"))
}

/// The decoder's `prior_moved_*` inputs for the template (a prior with a transferred share),
/// which the exported graphs cannot compute.
fn prior_moved_inputs(bundle: &ModelBundle) -> Result<Vec<NamedTensor>, String> {
    let crate::bundle::model::Decoder::Miad(miad) = &bundle.decoder else {
        return Ok(Vec::new());
    };
    let Some(prior) = miad.prior_only() else {
        return Ok(Vec::new());
    };
    let template = &bundle.topology.template.vertices;
    let flat = bundle.normalizer.normalize_flat(template);
    let err = |e: crate::nn::decoders::DecoderError| e.to_string();
    let neutral =
        Tensor::from_vec(flat, (1, template.len(), 3), &Device::Cpu).map_err(|e| e.to_string())?;
    let Some(moved) = prior.moved(&neutral).map_err(err)? else {
        return Ok(Vec::new());
    };
    let (rows, cols) = moved.dims2().map_err(|e| e.to_string())?;
    let values = moved
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| e.to_string())?;
    let [basis, mean] = crate::export::onnx::miadnet::PRIOR_MOVED;
    Ok(vec![
        NamedTensor::f32(
            basis,
            vec![rows - 1, cols],
            values[..(rows - 1) * cols].to_vec(),
        ),
        NamedTensor::f32(mean, vec![1, cols], values[(rows - 1) * cols..].to_vec()),
    ])
}

/// The decode benchmark's inputs: the template (bundle units) and frames 1..=32 of the same
/// rollout (`REQUEST_FPS`, the `return` profile, 33 frames) as landmark displacements.
fn write_inputs(bundle: &ModelBundle, label: &str, dir: &Path) -> Result<PathBuf, String> {
    let err = |e: candle_core::Error| e.to_string();
    let label = bundle
        .labels
        .iter()
        .position(|l| l == label)
        .ok_or_else(|| format!("unknown label {label}"))? as u32;
    let template = &bundle.topology.template.vertices;
    let lms = crate::mesh::gather_points(template, &bundle.topology.landmarks);
    let norm = &bundle.normalizer;
    let lm0 = Tensor::from_vec(norm.normalize_flat(&lms), (1, lms.len(), 3), &Device::Cpu)
        .map_err(err)?;
    let longest = DECODE_BATCHES.iter().copied().max().unwrap_or(1);
    let frames = longest.max(REQUEST_FRAMES) + 1;
    let rolled = bundle
        .landmarks
        .rollout(
            &lm0,
            &[label],
            &[Profile::Return.index() as u32],
            frames,
            REQUEST_FPS,
        )
        .map_err(|e| e.to_string())?;
    let delta = rolled
        .squeeze(0)
        .and_then(|r| r.narrow(0, 1, longest))
        .and_then(|r| r.broadcast_sub(&lm0.squeeze(0)?))
        .and_then(|d| d.flatten_all()?.to_vec1::<f32>())
        .map_err(err)?;
    let neutral: Vec<f32> = template.iter().flatten().copied().collect();
    let mut tensors = vec![
        NamedTensor::f32("neutral", vec![template.len(), 3], neutral),
        NamedTensor::f32("delta_lm", vec![longest, lms.len(), 3], delta),
    ];
    tensors.extend(prior_moved_inputs(bundle)?);
    let bytes = serialize(&tensors, &BTreeMap::new())?;
    let path = dir.join("ort_inputs.safetensors");
    crate::files::write_atomic(&path, &bytes).map_err(|e| e.to_string())?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peer(status: &'static str, ort: &[(usize, f64)], ours: &[(usize, f64)]) -> OrtPeer {
        let map = |v: &[(usize, f64)]| v.iter().copied().collect();
        let ort: BTreeMap<usize, f64> = map(ort);
        let ours: BTreeMap<usize, f64> = map(ours);
        let ratios = ort
            .iter()
            .filter_map(|(b, o)| Some((*b, o / ours.get(b)?)))
            .collect();
        OrtPeer {
            status,
            reason: None,
            python: "python3".into(),
            onnxruntime: None,
            threads: 2,
            ort_decode_ms_per_frame: ort,
            fc4dfs_decode_ms_per_frame: ours,
            fc4dfs_over_ort: ratios,
            script: None,
        }
    }

    #[test]
    fn the_headline_keys_are_the_ratios_of_the_same_run() {
        let measured = peer("measured", &[(1, 5.0), (8, 6.0)], &[(1, 4.0), (8, 4.0)]);
        let keys = serde_json::to_value(OrtKeys::from(measured)).unwrap();
        assert_eq!(keys["fc4dfs_over_ort_b1"], 1.25);
        assert_eq!(keys["fc4dfs_over_ort_b8"], 1.5);
        assert_eq!(keys["ort_decode_ms_per_frame"]["8"], 6.0);
        assert_eq!(keys["ort_peer"]["status"], "measured");
        let keys = serde_json::to_value(OrtKeys::from(peer("absent", &[], &[(1, 4.0)]))).unwrap();
        assert!(keys["fc4dfs_over_ort_b1"].is_null());
        assert!(keys["ort_decode_ms_per_frame"].is_null());
        assert_eq!(keys["ort_peer"]["fc4dfs_decode_ms_per_frame"]["1"], 4.0);
    }
}
