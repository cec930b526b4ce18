//! `fc4dfs export onnx`: a bundle's networks as three ONNX graphs (opset 17, plain operators,
//! weights embedded) for ONNX Runtime, Unity Sentis or Unreal NNE: the MIADNet encoder (once
//! per neutral), the decoder (per batch of frames) and one FC-LSTM step (state in, state out).
//! Their inputs and outputs are documented in `docs/onnx.md`; [`reference`] writes Candle's
//! outputs on fixed inputs so `scripts/onnx_check.py` can hold ONNX Runtime to them.

pub mod fc_lstm;
pub mod graph;
pub mod miadnet;
pub mod proto;
pub mod reference;
pub mod weights;

use crate::bundle::model::{
    BundleError, DecoderSection, FC_LSTM_FILE, KEY_DECODER, KEY_FC_LSTM, MANIFEST_FILE,
    MIADNET_FILE, ModelBundle, section,
};
use crate::core::Profile;
use crate::data::controls::{CONTROL_NAMES, ControlStats};
use crate::nn::decoders::miadnet::Variant as DecoderVariant;
use crate::nn::landmarks::ModelSpec;
use graph::GraphBuilder;
use prost::Message;
use proto::{ModelProto, OperatorSetIdProto, StringStringEntryProto};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The ONNX operator set the graphs use.
pub const OPSET: i64 = 17;
/// IR version 8 (ONNX 1.12, the release that introduced opset 17).
pub const IR_VERSION: i64 = 8;
/// File names in the output directory.
pub const ENCODER_FILE: &str = "miadnet_encoder.onnx";
pub const DECODER_FILE: &str = "miadnet_decoder.onnx";
pub const LSTM_STEP_FILE: &str = "fc_lstm_step.onnx";
/// The step graph's metadata key for the control statistics (a model with controls only).
pub const CONTROLS_METADATA_KEY: &str = "fc4dfs.controls";
/// Every operator the exporter may emit (all in the default ONNX domain).
pub const ALLOWED_OPS: [&str; 21] = [
    "Add",
    "Concat",
    "Cos",
    "Div",
    "Elu",
    "Gather",
    "Gemm",
    "Identity",
    "MatMul",
    "Mul",
    "Pad",
    "ReduceSum",
    "Reshape",
    "Sigmoid",
    "Sin",
    "Softmax",
    "Split",
    "Sub",
    "Tanh",
    "Transpose",
    "Unsqueeze",
];

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum OnnxExportError {
    #[error(transparent)]
    Bundle(#[from] BundleError),
    #[error("{file}: {message}")]
    Weights { file: PathBuf, message: String },
    #[error("cannot export {0}")]
    Unsupported(String),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("reference outputs: {0}")]
    Reference(String),
}

/// One written graph.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportedGraph {
    pub file: String,
    pub bytes: usize,
    pub nodes: usize,
    pub initializers: usize,
    pub ops: BTreeSet<String>,
}

/// The `fc4dfs.controls` metadata entry (JSON) of a step graph conditioned on controls: what an
/// engine needs to build the `controls` input, `(c - mean[profile]) / scale` in `order`, and
/// the `progress` input's timing warp (the mean timing of the profile), with the training
/// range per profile (`profiles` gives the rows of `mean`, `min` and `max`).
pub fn controls_metadata(stats: &ControlStats) -> String {
    let profiles: Vec<&str> = Profile::ALL.iter().map(|p| p.as_str()).collect();
    serde_json::json!({
        "order": CONTROL_NAMES,
        "profiles": profiles,
        "mean": stats.mean,
        "scale": stats.scale,
        "min": stats.min,
        "max": stats.max,
    })
    .to_string()
}

/// A model's metadata: what an engine needs beside the graph (units, normaliser, labels), and
/// the graph's own `extra` entries.
fn metadata(
    bundle: &ModelBundle,
    role: &str,
    extra: Vec<(String, String)>,
) -> Vec<StringStringEntryProto> {
    let norm = &bundle.normalizer;
    let entry = |key: &str, value: String| StringStringEntryProto {
        key: key.to_string(),
        value,
    };
    let labels = serde_json::to_string(&bundle.labels).unwrap_or_default();
    let profiles: Vec<&str> = Profile::ALL.iter().map(|p| p.as_str()).collect();
    let mut entries = vec![
        entry("fc4dfs.graph", role.to_string()),
        entry("fc4dfs.bundle", bundle.manifest.name.clone()),
        entry("fc4dfs.units", bundle.manifest.units.clone()),
        entry(
            "fc4dfs.normalizer.center",
            serde_json::to_string(&norm.center).unwrap_or_default(),
        ),
        entry("fc4dfs.normalizer.scale", norm.scale.to_string()),
        entry("fc4dfs.labels", labels),
        entry(
            "fc4dfs.profiles",
            serde_json::to_string(&profiles).unwrap_or_default(),
        ),
        entry(
            "fc4dfs.vertex_count",
            bundle.topology.template.vertices.len().to_string(),
        ),
        entry(
            "fc4dfs.decoder_variant",
            bundle.decoder_variant_name().into(),
        ),
    ];
    entries.extend(extra.into_iter().map(|(key, value)| entry(&key, value)));
    entries
}

/// The model around a finished graph.
fn model(
    bundle: &ModelBundle,
    role: &str,
    g: GraphBuilder,
    doc: &str,
    extra: Vec<(String, String)>,
) -> ModelProto {
    ModelProto {
        ir_version: IR_VERSION,
        producer_name: "fc4dfs".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: String::new(),
        model_version: 1,
        doc_string: doc.into(),
        graph: Some(g.finish(doc)),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        metadata_props: metadata(bundle, role, extra),
    }
}

/// Export the bundle's encoder, decoder and landmark step into `out` (created if missing).
pub fn export_bundle(
    bundle: &ModelBundle,
    out: &Path,
) -> Result<Vec<ExportedGraph>, OnnxExportError> {
    let manifest_path = bundle.dir.join(MANIFEST_FILE);
    let decoder: DecoderSection = section(&manifest_path, &bundle.manifest, KEY_DECODER)?;
    if decoder.variant == DecoderVariant::Pca {
        return Err(OnnxExportError::Unsupported(
            "the pca decoder (only MIADNet variants are exported)".into(),
        ));
    }
    let config = decoder.config.ok_or_else(|| {
        OnnxExportError::Unsupported(format!(
            "{}: decoder section has no config",
            manifest_path.display()
        ))
    })?;
    let spec: ModelSpec = section(&manifest_path, &bundle.manifest, KEY_FC_LSTM)?;
    let decoder_weights = weights::Weights::load(&bundle.dir.join(MIADNET_FILE))?;
    let lstm_weights = weights::Weights::load(&bundle.dir.join(FC_LSTM_FILE))?;
    let miad = miadnet::MiadGraphs::new(
        &config,
        &bundle.topology,
        &decoder_weights,
        bundle.normalizer,
    )?;
    std::fs::create_dir_all(out).map_err(|source| OnnxExportError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    let step_extra: Vec<(String, String)> = spec
        .config
        .controls
        .as_ref()
        .map(|stats| (CONTROLS_METADATA_KEY.to_string(), controls_metadata(stats)))
        .into_iter()
        .collect();
    let graphs = [
        (
            ENCODER_FILE,
            "encoder",
            miad.encoder()?,
            "MIADNet identity encoder: once per neutral mesh",
            Vec::new(),
        ),
        (
            DECODER_FILE,
            "decoder",
            miad.decoder()?,
            "MIADNet decoder: landmark displacements of a batch of frames to vertex displacements",
            Vec::new(),
        ),
        (
            LSTM_STEP_FILE,
            "fc_lstm_step",
            fc_lstm::step_graph(spec.variant, &spec.config, &lstm_weights)?,
            "FC-LSTM landmark generator: one frame, the rollout's state in and out",
            step_extra,
        ),
    ];
    let mut written = Vec::new();
    for (file, role, g, doc, extra) in graphs {
        let ops = g.op_types();
        let model = model(bundle, role, g, doc, extra);
        let graph = model.graph.as_ref();
        let (nodes, initializers) = graph.map_or((0, 0), |g| (g.node.len(), g.initializer.len()));
        let bytes = model.encode_to_vec();
        let path = out.join(file);
        crate::files::write_atomic(&path, &bytes).map_err(|e| OnnxExportError::Io {
            path: path.clone(),
            source: std::io::Error::other(e.to_string()),
        })?;
        tracing::info!(file, bytes = bytes.len(), nodes, "onnx: wrote graph");
        written.push(ExportedGraph {
            file: file.to_string(),
            bytes: bytes.len(),
            nodes,
            initializers,
            ops,
        });
    }
    if config.prior_transfer.is_some() {
        let path = out.join(PRIOR_MOVED_TEMPLATE_FILE);
        let dims = write_prior_moved(bundle, &bundle.topology.template.vertices, &path)?;
        tracing::info!(
            file = PRIOR_MOVED_TEMPLATE_FILE,
            ?dims,
            "onnx: wrote the template's transferred prior directions"
        );
    }
    Ok(written)
}

/// The template's transferred prior directions, beside the graphs (a prior with a transferred
/// share only): the decoder's [`miadnet::PRIOR_MOVED`] inputs for the template.
pub const PRIOR_MOVED_TEMPLATE_FILE: &str = "prior_moved_template.f32";

/// Writes the decoder's [`miadnet::PRIOR_MOVED`] inputs for the neutral `neutral` (bundle units,
/// template vertex order) to `path` as raw little-endian f32, `[K + 1, 3V]` row-major: `K`
/// rows `prior_moved_basis`, then the row `prior_moved_mean`. Returns `[K + 1, 3V]`; refused for
/// a bundle whose prior has no transferred share.
pub fn write_prior_moved(
    bundle: &ModelBundle,
    neutral: &[[f32; 3]],
    path: &Path,
) -> Result<[usize; 2], OnnxExportError> {
    let fail = |m: String| OnnxExportError::Unsupported(m);
    let crate::bundle::model::Decoder::Miad(miad) = &bundle.decoder else {
        return Err(fail("the pca decoder has no prior".into()));
    };
    let prior = miad
        .prior_only()
        .ok_or_else(|| fail("the decoder has no linear prior".into()))?;
    let v = bundle.topology.template.vertices.len();
    if neutral.len() != v {
        return Err(fail(format!(
            "a neutral of {} vertices for the {v}-vertex template (template vertex order)",
            neutral.len()
        )));
    }
    let flat = bundle.normalizer.normalize_flat(neutral);
    let tensor = candle_core::Tensor::from_vec(flat, (1, v, 3), &candle_core::Device::Cpu)
        .map_err(|e| OnnxExportError::Reference(e.to_string()))?;
    let moved = prior
        .moved(&tensor)
        .map_err(|e| OnnxExportError::Reference(e.to_string()))?
        .ok_or_else(|| fail("the decoder's prior has no transferred share".into()))?;
    let dims = moved
        .dims2()
        .map_err(|e| OnnxExportError::Reference(e.to_string()))?;
    let values = moved
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(|e| OnnxExportError::Reference(e.to_string()))?;
    let bytes: Vec<u8> = values.iter().flat_map(|x| x.to_le_bytes()).collect();
    crate::files::write_atomic(path, &bytes).map_err(|e| OnnxExportError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    })?;
    Ok([dims.0, dims.1])
}
