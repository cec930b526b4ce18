//! Neutrals of another topology on the server (`docs/fitting.md`): the `neutral.mesh` forms, the
//! fit run on the inference worker pool (never on tokio's threads), and the LRU of fits keyed by
//! a hash of the mesh and its landmarks, so a client that sends the same character twice pays
//! for one fit.

use super::error::ApiError;
use super::workers::WorkerPool;
use crate::fit::{Fit, FitError, FitModel, FitOptions, InputLimits, MeshFormat};
use crate::mesh::Mesh;
use base64::Engine as _;
use sha2::{Digest, Sha256};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// Fits kept by default.
pub const DEFAULT_FIT_CACHE: usize = 8;

/// `neutral.mesh` as it came: the format and the file's bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshInput {
    pub format: MeshFormat,
    pub bytes: Vec<u8>,
}

/// A request's user mesh, read, with its landmark points and the key of its fit.
#[derive(Debug, Clone)]
pub struct FitRequest {
    pub mesh: Arc<Mesh>,
    pub landmarks: Option<Vec<[f32; 3]>>,
    pub key: [u8; 32],
}

/// `neutral.mesh`: an object with exactly one of `obj` (text), `ply_b64`, `glb_b64`.
pub fn parse_mesh_input(value: &serde_json::Value) -> Result<MeshInput, ApiError> {
    let field = "neutral.mesh";
    let shape = || {
        ApiError::validation(
            field,
            "`neutral.mesh` must be an object with exactly one of `obj`, `ply_b64`, `glb_b64`",
        )
    };
    let object = value
        .as_object()
        .filter(|o| o.len() == 1)
        .ok_or_else(shape)?;
    let (key, text) = object.iter().next().ok_or_else(shape)?;
    let text = text.as_str().ok_or_else(|| {
        ApiError::validation(
            format!("{field}.{key}"),
            format!("`{field}.{key}` must be a string"),
        )
    })?;
    let decode = |name: &str| {
        base64::engine::general_purpose::STANDARD
            .decode(text)
            .map_err(|e| {
                ApiError::validation(format!("{field}.{name}"), format!("invalid base64: {e}"))
            })
    };
    match key.as_str() {
        "obj" => Ok(MeshInput {
            format: MeshFormat::Obj,
            bytes: text.as_bytes().to_vec(),
        }),
        "ply_b64" => Ok(MeshInput {
            format: MeshFormat::Ply,
            bytes: decode("ply_b64")?,
        }),
        "glb_b64" => Ok(MeshInput {
            format: MeshFormat::Glb,
            bytes: decode("glb_b64")?,
        }),
        _ => Err(shape()),
    }
}

/// Read the mesh (within the limits), resolve the landmarks on it, and key the fit.
pub fn read_fit_request(
    input: &MeshInput,
    landmarks: Option<&crate::fit::Landmarks>,
    limits: InputLimits,
    landmark_count: usize,
) -> Result<FitRequest, ApiError> {
    let mesh = crate::fit::read_user_mesh(&input.bytes, input.format, "neutral.mesh", limits)
        .map_err(|e| ApiError::validation("neutral.mesh", e.to_string()))?;
    let landmarks = landmarks
        .map(|l| l.resolve(&mesh, landmark_count))
        .transpose()
        .map_err(|e| ApiError::validation("landmarks", e.to_string()))?;
    let key = fit_key(&mesh, landmarks.as_deref());
    Ok(FitRequest {
        mesh: Arc::new(mesh),
        landmarks,
        key,
    })
}

/// sha256 of the vertices, faces and landmarks (the same character gives the same key whatever
/// file format it came in).
fn fit_key(mesh: &Mesh, landmarks: Option<&[[f32; 3]]>) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update((mesh.vertices.len() as u64).to_le_bytes());
    for v in &mesh.vertices {
        for x in v {
            h.update(x.to_le_bytes());
        }
    }
    for f in &mesh.faces {
        for i in f {
            h.update(i.to_le_bytes());
        }
    }
    if let Some(l) = landmarks {
        h.update(b"landmarks");
        for x in l.iter().flatten() {
            h.update(x.to_le_bytes());
        }
    }
    h.finalize().into()
}

/// The fit model, its options and the LRU of fits.
pub struct Fitting {
    model: Arc<FitModel>,
    options: FitOptions,
    limits: InputLimits,
    cache: FitCache,
    /// Fits run (cache misses that reached a worker).
    runs: std::sync::atomic::AtomicUsize,
}

impl Fitting {
    pub fn new(model: Arc<FitModel>, limits: InputLimits, cache_capacity: usize) -> Self {
        Self {
            model,
            options: FitOptions::default(),
            limits,
            cache: FitCache::new(cache_capacity),
            runs: Default::default(),
        }
    }

    /// Fits run so far (a cached request runs none).
    pub fn runs(&self) -> usize {
        self.runs.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The largest mesh accepted.
    pub fn limits(&self) -> InputLimits {
        self.limits
    }

    pub fn landmark_count(&self) -> usize {
        self.model.landmarks.len()
    }

    /// Fits held in the cache now.
    pub fn cached(&self) -> usize {
        self.cache.len()
    }

    /// The fit of `request`: cached, or run on the worker pool (waiting for a slot) and cached.
    pub async fn fit(&self, pool: &WorkerPool, request: &FitRequest) -> Result<Arc<Fit>, ApiError> {
        if let Some(fit) = self.cache.get(&request.key) {
            tracing::debug!("fit cache hit");
            return Ok(fit);
        }
        self.runs.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let (sender, receiver) = tokio::sync::oneshot::channel();
        let (model, options, req) = (self.model.clone(), self.options, request.clone());
        pool.submit(Box::new(move || {
            let result = crate::fit::fit(&model, &req.mesh, req.landmarks.as_deref(), &options);
            let _ = sender.send(result);
        }))
        .await?;
        let fit = receiver
            .await
            .map_err(|_| ApiError::internal("the fit stopped without a result"))?
            .map_err(fit_error)?;
        tracing::info!(
            residual_mm_mean = fit.report.residual_mm_mean,
            coverage = fit.report.coverage,
            vertices = fit.report.user_vertices,
            "neutral fitted"
        );
        let fit = Arc::new(fit);
        self.cache.put(request.key, fit.clone());
        Ok(fit)
    }
}

fn fit_error(e: FitError) -> ApiError {
    match e {
        FitError::Landmarks(_) => ApiError::validation("landmarks", e.to_string()),
        FitError::BadMesh(_) | FitError::PoorFit { .. } => {
            ApiError::validation("neutral.mesh", e.to_string())
        }
        FitError::Internal(_) => ApiError::internal(e.to_string()),
    }
}

/// A least-recently-used map from mesh hashes to fits, with a size limit.
struct FitCache {
    capacity: usize,
    entries: Mutex<VecDeque<([u8; 32], Arc<Fit>)>>,
}

impl FitCache {
    fn new(capacity: usize) -> Self {
        Self {
            capacity,
            entries: Mutex::new(VecDeque::new()),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<([u8; 32], Arc<Fit>)>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn get(&self, key: &[u8; 32]) -> Option<Arc<Fit>> {
        let mut entries = self.lock();
        let at = entries.iter().position(|(k, _)| k == key)?;
        let entry = entries.remove(at)?;
        let fit = entry.1.clone();
        entries.push_front(entry);
        Some(fit)
    }

    fn put(&self, key: [u8; 32], fit: Arc<Fit>) {
        if self.capacity == 0 {
            return;
        }
        let mut entries = self.lock();
        entries.retain(|(k, _)| *k != key);
        entries.push_front((key, fit));
        entries.truncate(self.capacity);
    }

    fn len(&self) -> usize {
        self.lock().len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn mesh_forms_decode_and_bad_ones_name_their_field() {
        let obj = parse_mesh_input(&json!({"obj": "v 0 0 0\n"})).unwrap();
        assert_eq!(obj.format, MeshFormat::Obj);
        let ply = parse_mesh_input(&json!({"ply_b64": "cGx5"})).unwrap();
        assert_eq!(
            (ply.format, ply.bytes.as_slice()),
            (MeshFormat::Ply, b"ply".as_slice())
        );
        for (value, field) in [
            (json!({"obj": 3}), "neutral.mesh.obj"),
            (json!({"glb_b64": "!!"}), "neutral.mesh.glb_b64"),
            (json!({"stl": "x"}), "neutral.mesh"),
            (json!({"obj": "", "ply_b64": ""}), "neutral.mesh"),
            (json!([1]), "neutral.mesh"),
        ] {
            let err = parse_mesh_input(&value).unwrap_err();
            assert_eq!(err.field.as_deref(), Some(field), "{value}");
        }
    }

    #[test]
    fn the_key_is_the_geometry_not_the_file() {
        let quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
        let input = parse_mesh_input(&json!({"obj": quad})).unwrap();
        let a = read_fit_request(&input, None, InputLimits::default(), 68).unwrap();
        let mesh = crate::mesh::obj::parse_obj(quad, "q").unwrap();
        let ply = crate::mesh::ply::ply_bytes(&mesh, Default::default()).unwrap();
        let input = MeshInput {
            format: MeshFormat::Ply,
            bytes: ply,
        };
        let b = read_fit_request(&input, None, InputLimits::default(), 68).unwrap();
        assert_eq!(a.key, b.key);
        let marks = crate::fit::Landmarks::Vertices(vec![0, 1]);
        let c = read_fit_request(&input, Some(&marks), InputLimits::default(), 2).unwrap();
        assert_ne!(a.key, c.key);
        let err = read_fit_request(&input, Some(&marks), InputLimits::default(), 68).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("landmarks"));
    }
}
