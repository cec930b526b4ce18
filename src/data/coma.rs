//! `data import-coma`: CoMA's layout (`FaceTalk_<id>/<expression>/<expression>.<frame>.ply`)
//! into a dataset that [`Dataset::open`](super::Dataset::open) reads.
//!
//! Subjects are the `FaceTalk_*` folders in name order (identities); each
//! expression folder is one sequence, its frames sorted by frame number and
//! spread evenly over normalised time [0, 1]. A subject's neutral is the first
//! frame of its first sequence (folders in name order). Each sequence is stored
//! as displacements from its own first frame, applied to the subject's neutral,
//! so every sequence starts exactly at the neutral. The profile is `return`
//! when the last frame is back near the neutral (under 35% of the peak mean
//! displacement), else `hold`. Mesh files are read by a caller-supplied reader
//! (the crate's PLY reader in the command line).

use super::Profile;
use super::dataset::{DataError, Dataset, norm};
use super::store::{
    self, Counts, DATASET_FILE, DATASET_FORMAT, DATASET_VERSION, FileHash, MANIFEST_FILE, Manifest,
    MeshSequence, MeshStore, StoredDataset, StoredSource,
};
use super::synth::{apex_statistics, splits_of, write_manifest};
use crate::mesh::Mesh;
use rayon::prelude::*;
use safetensors::Dtype;
use safetensors::tensor::TensorView;
use std::path::{Path, PathBuf};

/// CoMA's 12 expressions, in label-index order (the same first 12 labels as ICT-4D).
pub const COMA_LABELS: [&str; 12] = [
    "bareteeth",
    "cheeks_in",
    "eyebrow",
    "high_smile",
    "lips_back",
    "lips_up",
    "mouth_down",
    "mouth_extreme",
    "mouth_middle",
    "mouth_open",
    "mouth_side",
    "mouth_up",
];

/// A `return` sequence ends below this fraction of its peak mean displacement.
const RETURN_RATIO: f32 = 0.35;

/// What to import.
#[derive(Debug, Clone)]
pub struct ComaImport {
    pub root: PathBuf,
    /// The registration template (CoMA: FLAME topology, 5023 vertices).
    pub template: Mesh,
    /// 68 landmark vertex ids into the template.
    pub landmarks: Vec<u32>,
    pub out: PathBuf,
    /// Factor from the files' units to centimetres (CoMA is in metres: 100).
    pub to_cm: f32,
}

/// One expression folder.
#[derive(Debug, Clone, PartialEq)]
pub struct ComaSequence {
    pub subject: usize,
    pub expression: String,
    /// Frames sorted by frame number.
    pub frames: Vec<PathBuf>,
}

/// The scanned layout.
#[derive(Debug, Clone, PartialEq)]
pub struct ComaLayout {
    pub subjects: Vec<String>,
    pub sequences: Vec<ComaSequence>,
}

/// Scan `root` for `FaceTalk_*/<expression>/<expression>.<frame>.ply`.
pub fn scan_coma(root: &Path) -> Result<ComaLayout, DataError> {
    let subjects: Vec<(String, PathBuf)> = sorted_dirs(root)?
        .into_iter()
        .filter(|(name, _)| name.starts_with("FaceTalk_"))
        .collect();
    if subjects.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no FaceTalk_* subject folders (expected FaceTalk_<id>/<expression>/<expression>.<frame>.ply)",
            root.display()
        )));
    }
    let mut sequences = Vec::new();
    for (s, (name, dir)) in subjects.iter().enumerate() {
        let mut found = 0;
        for (expression, edir) in sorted_dirs(dir)? {
            let frames = sorted_frames(&edir)?;
            if frames.len() < 2 {
                tracing::warn!(dir = %edir.display(), frames = frames.len(), "skipping a sequence with fewer than 2 frames");
                continue;
            }
            found += 1;
            sequences.push(ComaSequence {
                subject: s,
                expression,
                frames,
            });
        }
        if found == 0 {
            return Err(DataError::Invalid(format!(
                "{}: subject {name} has no expression folder with 2 or more .ply frames",
                dir.display()
            )));
        }
    }
    Ok(ComaLayout {
        subjects: subjects.into_iter().map(|(n, _)| n).collect(),
        sequences,
    })
}

/// The labels of an import: CoMA's 12, then any other expression names (sorted).
pub fn coma_labels(layout: &ComaLayout) -> Vec<String> {
    let mut labels: Vec<String> = COMA_LABELS.iter().map(|s| s.to_string()).collect();
    let mut extra: Vec<String> = layout
        .sequences
        .iter()
        .map(|s| s.expression.clone())
        .filter(|e| !labels.contains(e))
        .collect();
    extra.sort();
    extra.dedup();
    if !extra.is_empty() {
        tracing::warn!(?extra, "expressions outside CoMA's 12 become extra labels");
    }
    labels.extend(extra);
    labels
}

/// Import a CoMA tree with `read` as the mesh reader; writes the dataset and its manifest.
pub fn import_coma<F, E>(
    opts: &ComaImport,
    read: F,
    progress: super::synth::Progress<'_>,
) -> Result<Manifest, DataError>
where
    F: Fn(&Path) -> Result<Mesh, E> + Sync,
    E: std::fmt::Display,
{
    let v = opts.template.vertices.len();
    check_template(opts)?;
    let layout = scan_coma(&opts.root)?;
    let labels = coma_labels(&layout);
    let seq_dir = opts.out.join("sequences");
    std::fs::create_dir_all(&seq_dir).map_err(|error| DataError::Write {
        path: seq_dir.clone(),
        error,
    })?;
    let mut neutrals: Vec<Option<Vec<[f32; 3]>>> = vec![None; layout.subjects.len()];
    let mut entries = Vec::with_capacity(layout.sequences.len());
    let mut landmark_tracks: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (index, seq) in layout.sequences.iter().enumerate() {
        let meshes = read_frames(&seq.frames, v, opts.to_cm, &read)?;
        let first = &meshes[0];
        neutrals[seq.subject].get_or_insert_with(|| first.clone());
        let disp: Vec<Vec<[f32; 3]>> = meshes
            .iter()
            .map(|m| {
                m.iter()
                    .zip(first)
                    .map(|(a, b)| std::array::from_fn(|k| a[k] - b[k]))
                    .collect()
            })
            .collect();
        let profile = detect_profile(&disp);
        let file = format!("sequences/seq{index:05}.safetensors");
        write_tensor(
            &opts.out.join(&file),
            "displacements",
            &[disp.len(), v, 3],
            &flatten(&disp),
        )?;
        let lm: Vec<Vec<[f32; 3]>> = disp
            .iter()
            .map(|d| opts.landmarks.iter().map(|&i| d[i as usize]).collect())
            .collect();
        landmark_tracks.push((
            format!("seq{index}"),
            vec![lm.len(), opts.landmarks.len(), 3],
            f32_bytes(&flatten(&lm)),
        ));
        let label = labels
            .iter()
            .position(|l| *l == seq.expression)
            .unwrap_or(0);
        let origin = format!("{}/{}", layout.subjects[seq.subject], seq.expression);
        tracing::debug!(%origin, frames = disp.len(), %profile, "imported");
        entries.push(MeshSequence {
            identity: seq.subject,
            label,
            profile,
            origin,
            frames: disp.len(),
            file,
        });
        progress(index + 1, layout.sequences.len());
    }
    let neutral_flat: Vec<[f32; 3]> = neutrals
        .into_iter()
        .flat_map(Option::unwrap_or_default)
        .collect();
    write_tensor(
        &opts.out.join("neutrals.safetensors"),
        "neutrals",
        &[layout.subjects.len(), v, 3],
        &neutral_flat,
    )?;
    write_landmarks(&opts.out.join("landmarks.safetensors"), &landmark_tracks)?;
    let template = Mesh::new(
        opts.template
            .vertices
            .iter()
            .map(|p| p.map(|x| x * opts.to_cm))
            .collect(),
        opts.template.faces.clone(),
    );
    write_template(
        &opts.out.join("template.safetensors"),
        &template,
        &opts.landmarks,
    )?;
    let stored = StoredDataset {
        format: DATASET_FORMAT.into(),
        format_version: DATASET_VERSION,
        units: "cm".into(),
        labels: labels.clone(),
        source: StoredSource::Meshes(MeshStore {
            template: "template.safetensors".into(),
            neutrals: "neutrals.safetensors".into(),
            landmarks: "landmarks.safetensors".into(),
            subjects: layout.subjects.clone(),
            sequences: entries,
        }),
    };
    let json = serde_json::to_vec(&stored)
        .map_err(|e| DataError::Invalid(format!("cannot encode dataset: {e}")))?;
    store::write_atomic(&opts.out.join(DATASET_FILE), &json)?;
    let dataset = Dataset::open(&opts.out)?;
    let (apex, _) = apex_statistics(&dataset, &|_, _| {})?;
    let files = [
        "dataset.json",
        "template.safetensors",
        "neutrals.safetensors",
        "landmarks.safetensors",
    ]
    .iter()
    .map(|f| {
        store::sha256_file(&opts.out.join(f)).map(|(sha256, bytes)| FileHash {
            file: f.to_string(),
            sha256,
            bytes,
        })
    })
    .collect::<Result<Vec<_>, _>>()?;
    let manifest = Manifest {
        format: "fc4dfs-dataset-manifest".into(),
        format_version: DATASET_VERSION,
        kind: "coma".into(),
        generator: format!(
            "fc4dfs {} data import-coma --root {}",
            env!("CARGO_PKG_VERSION"),
            opts.root.display()
        ),
        seed: None,
        units: stored.units,
        face_model: None,
        recipes: None,
        counts: Counts {
            identities: layout.subjects.len(),
            labels: labels.len(),
            profiles: Profile::ALL.len(),
            sequences_per_label: None,
            sequences: dataset.sequences().len(),
            vertices: v,
            triangles: opts.template.faces.len(),
            landmarks: opts.landmarks.len(),
            expression_shapes: None,
            identity_modes: None,
            varied_sequences: 0,
            mixed_sequences: 0,
        },
        labels,
        profiles: Profile::ALL
            .iter()
            .map(|p| p.as_str().to_string())
            .collect(),
        splits: splits_of(&dataset),
        motion: None,
        motion_varied: None,
        files,
        apex_displacement_mm: apex,
        transfer: None,
    };
    write_manifest(&opts.out, &manifest)?;
    tracing::info!(path = %opts.out.join(MANIFEST_FILE).display(), "wrote manifest");
    Ok(manifest)
}

/// Read landmark vertex ids: a JSON list, or integers separated by spaces,
/// commas or new lines (`#` starts a comment). Exactly 68, each below `vertex_count`.
pub fn read_landmark_ids(path: &Path, vertex_count: usize) -> Result<Vec<u32>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|error| DataError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    let bad = |message: String| DataError::Format {
        path: path.to_path_buf(),
        message,
    };
    let ids: Vec<u32> = if text.trim_start().starts_with('[') {
        serde_json::from_str(&text)
            .map_err(|e| bad(format!("not a JSON list of vertex ids: {e}")))?
    } else {
        text.lines()
            .map(|l| l.split('#').next().unwrap_or(""))
            .flat_map(|l| l.split(|c: char| c == ',' || c.is_whitespace()))
            .filter(|t| !t.is_empty())
            .map(|t| {
                t.parse::<u32>()
                    .map_err(|_| bad(format!("`{t}` is not a vertex id")))
            })
            .collect::<Result<_, _>>()?
    };
    if ids.len() != 68 {
        return Err(bad(format!("{} landmark ids, expected 68", ids.len())));
    }
    if let Some(bad_id) = ids.iter().find(|&&i| i as usize >= vertex_count) {
        return Err(bad(format!(
            "landmark id {bad_id} is outside the {vertex_count}-vertex template"
        )));
    }
    Ok(ids)
}

fn check_template(opts: &ComaImport) -> Result<(), DataError> {
    let v = opts.template.vertices.len();
    if !(opts.to_cm.is_finite() && opts.to_cm > 0.0) {
        return Err(DataError::Invalid(format!(
            "unit factor {} is not a positive number",
            opts.to_cm
        )));
    }
    if v == 0 {
        return Err(DataError::Invalid(
            "the template mesh has no vertices".into(),
        ));
    }
    if opts.landmarks.iter().any(|&i| i as usize >= v) {
        return Err(DataError::Invalid(format!(
            "a landmark id is outside the {v}-vertex template"
        )));
    }
    Ok(())
}

fn read_frames<F, E>(
    frames: &[PathBuf],
    v: usize,
    to_cm: f32,
    read: &F,
) -> Result<Vec<Vec<[f32; 3]>>, DataError>
where
    F: Fn(&Path) -> Result<Mesh, E> + Sync,
    E: std::fmt::Display,
{
    frames
        .par_iter()
        .map(|p| {
            let mesh = read(p).map_err(|e| DataError::Mesh {
                path: p.clone(),
                message: e.to_string(),
            })?;
            if mesh.vertices.len() != v {
                return Err(DataError::Mesh {
                    path: p.clone(),
                    message: format!("{} vertices, the template has {v}", mesh.vertices.len()),
                });
            }
            if !mesh.vertices.iter().flatten().all(|x| x.is_finite()) {
                return Err(DataError::Mesh {
                    path: p.clone(),
                    message: "holds NaN or infinite coordinates".into(),
                });
            }
            Ok(mesh.vertices.iter().map(|p| p.map(|x| x * to_cm)).collect())
        })
        .collect()
}

/// `return` if the sequence ends near its start, else `hold`.
fn detect_profile(disp: &[Vec<[f32; 3]>]) -> Profile {
    let mean = |d: &Vec<[f32; 3]>| d.iter().map(|x| norm(*x)).sum::<f32>() / d.len().max(1) as f32;
    let means: Vec<f32> = disp.iter().map(mean).collect();
    let peak = means.iter().copied().fold(0.0f32, f32::max);
    let last = means.last().copied().unwrap_or(0.0);
    if peak <= 0.0 || last < RETURN_RATIO * peak {
        Profile::Return
    } else {
        Profile::Hold
    }
}

fn sorted_dirs(dir: &Path) -> Result<Vec<(String, PathBuf)>, DataError> {
    let mut out: Vec<(String, PathBuf)> = read_dir(dir)?
        .into_iter()
        .filter(|p| p.is_dir())
        .filter_map(|p| Some((p.file_name()?.to_str()?.to_string(), p)))
        .collect();
    out.sort();
    Ok(out)
}

/// `.ply` files sorted by their frame number (`<name>.<frame>.ply`).
fn sorted_frames(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut frames: Vec<(u64, PathBuf)> = Vec::new();
    for p in read_dir(dir)? {
        let Some(name) = p.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(stem) = name.strip_suffix(".ply") else {
            continue;
        };
        let number = stem.rsplit('.').next().unwrap_or(stem);
        let number = number.trim_start_matches(|c: char| !c.is_ascii_digit());
        let frame: u64 = number.parse().map_err(|_| DataError::Mesh {
            path: p.clone(),
            message: "no frame number (expected <expression>.<frame>.ply)".into(),
        })?;
        frames.push((frame, p));
    }
    frames.sort();
    if let Some(w) = frames.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(DataError::Mesh {
            path: w[1].1.clone(),
            message: format!("frame number {} appears twice", w[1].0),
        });
    }
    Ok(frames.into_iter().map(|(_, p)| p).collect())
}

fn read_dir(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let io = |error| DataError::Io {
        path: dir.to_path_buf(),
        error,
    };
    std::fs::read_dir(dir)
        .map_err(io)?
        .map(|e| e.map(|e| e.path()).map_err(io))
        .collect()
}

fn flatten(frames: &[Vec<[f32; 3]>]) -> Vec<[f32; 3]> {
    frames.iter().flatten().copied().collect()
}

fn f32_bytes(v: &[[f32; 3]]) -> Vec<u8> {
    v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect()
}

fn u32_bytes(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn serialize_to(path: &Path, tensors: Vec<(String, TensorView<'_>)>) -> Result<(), DataError> {
    let bytes = safetensors::serialize(tensors, None)
        .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
    store::write_atomic(path, &bytes)
}

fn view<'a>(
    path: &Path,
    dtype: Dtype,
    shape: Vec<usize>,
    data: &'a [u8],
) -> Result<TensorView<'a>, DataError> {
    TensorView::new(dtype, shape, data)
        .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))
}

fn write_tensor(
    path: &Path,
    name: &str,
    shape: &[usize],
    values: &[[f32; 3]],
) -> Result<(), DataError> {
    let bytes = f32_bytes(values);
    serialize_to(
        path,
        vec![(
            name.to_string(),
            view(path, Dtype::F32, shape.to_vec(), &bytes)?,
        )],
    )
}

fn write_landmarks(path: &Path, tracks: &[(String, Vec<usize>, Vec<u8>)]) -> Result<(), DataError> {
    let views = tracks
        .iter()
        .map(|(name, shape, bytes)| {
            Ok((name.clone(), view(path, Dtype::F32, shape.clone(), bytes)?))
        })
        .collect::<Result<Vec<_>, DataError>>()?;
    serialize_to(path, views)
}

fn write_template(path: &Path, template: &Mesh, landmarks: &[u32]) -> Result<(), DataError> {
    let v = f32_bytes(&template.vertices);
    let faces: Vec<u32> = template.faces.iter().flatten().copied().collect();
    let f = u32_bytes(&faces);
    let l = u32_bytes(landmarks);
    serialize_to(
        path,
        vec![
            (
                "vertices".to_string(),
                view(path, Dtype::F32, vec![template.vertices.len(), 3], &v)?,
            ),
            (
                "faces".to_string(),
                view(path, Dtype::U32, vec![template.faces.len(), 3], &f)?,
            ),
            (
                "landmarks".to_string(),
                view(path, Dtype::U32, vec![landmarks.len()], &l)?,
            ),
        ],
    )
}
