//! The ARKit basis of any neutral: the ICT expression shapes moved onto the neutral by the
//! deformation transfer that ICT-4D uses, arranged as ARKit's 52. The template's rig is built once;
//! a custom neutral's is cached by a hash of its vertices in a small LRU.

use super::names::{ARKIT_COUNT, ARKIT_NAMES, ict_sources};
use super::rig::{ArkitError, ArkitFrame, ArkitRig};
use crate::core::{GenerateError, Rig, RigFrame, RigProvider, RigSolver};
use crate::face_model::DeformationTransfer;
use crate::mesh::Mesh;
use sha2::{Digest, Sha256};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// Custom neutrals whose rigs are kept (each about 8 MB for the default template).
pub const DEFAULT_CACHE_CAPACITY: usize = 8;

/// Millimetres per unit of a length unit name (`cm`, `mm`, `m`).
pub fn millimetres_per_unit(units: &str) -> Option<f64> {
    match units {
        "mm" => Some(1.0),
        "cm" => Some(10.0),
        "m" => Some(1000.0),
        _ => None,
    }
}

/// The generic shapes, the transfer onto any neutral of the same topology, and the rigs made so far.
pub struct ArkitBasis {
    transfer: DeformationTransfer,
    /// Per ARKit name: the indices of the generic shapes it sums (empty: no shape).
    sources: Vec<Vec<usize>>,
    mm_per_unit: f64,
    template_vertices: Vec<[f32; 3]>,
    template: Arc<ArkitRig>,
    cache: RigCache,
}

impl std::fmt::Debug for ArkitBasis {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArkitBasis")
            .field("transfer", &self.transfer)
            .field("template", &self.template)
            .finish()
    }
}

impl ArkitBasis {
    /// `generic` is the mesh the ICT `shapes` (named `names`) are offsets from; `template` the
    /// generator's template (same topology), whose rig is built now.
    pub fn new(
        generic: &Mesh,
        names: &[String],
        shapes: &[Vec<[f32; 3]>],
        template: &[[f32; 3]],
        units: &str,
        cache_capacity: usize,
    ) -> Result<Self, ArkitError> {
        let mm_per_unit = millimetres_per_unit(units).ok_or_else(|| ArkitError::Basis {
            path: "units".into(),
            message: format!("unknown length unit `{units}`"),
        })?;
        if names.len() != shapes.len() {
            return Err(ArkitError::ShapeCount {
                count: shapes.len(),
                expected: names.len(),
            });
        }
        let sources: Vec<Vec<usize>> = ARKIT_NAMES.iter().map(|a| ict_sources(a, names)).collect();
        let transfer = DeformationTransfer::new(generic, shapes)?;
        let template_rig = build_rig(&transfer, &sources, template, mm_per_unit)?;
        Ok(Self {
            transfer,
            sources,
            mm_per_unit,
            template_vertices: template.to_vec(),
            template: Arc::new(template_rig),
            cache: RigCache::new(cache_capacity),
        })
    }

    /// The template's rig.
    pub fn template_rig(&self) -> &Arc<ArkitRig> {
        &self.template
    }

    /// The ICT shape names each ARKit shape sums, in ARKit order (for reports and tests).
    pub fn sources(&self) -> &[Vec<usize>] {
        &self.sources
    }

    /// The rig of `neutral`: the template's, a cached one, or a new one (then cached).
    pub fn rig_for(&self, neutral: &[[f32; 3]]) -> Result<Arc<ArkitRig>, ArkitError> {
        if neutral == self.template_vertices.as_slice() {
            return Ok(self.template.clone());
        }
        let key = vertex_hash(neutral);
        if let Some(rig) = self.cache.get(&key) {
            return Ok(rig);
        }
        let rig = Arc::new(self.build_rig(neutral)?);
        self.cache.put(key, rig.clone());
        Ok(rig)
    }

    /// A new rig for `neutral`, uncached (the transfer runs every time).
    pub fn build_rig(&self, neutral: &[[f32; 3]]) -> Result<ArkitRig, ArkitError> {
        build_rig(&self.transfer, &self.sources, neutral, self.mm_per_unit)
    }

    /// Rigs held in the cache now.
    pub fn cached(&self) -> usize {
        self.cache.len()
    }
}

fn build_rig(
    transfer: &DeformationTransfer,
    sources: &[Vec<usize>],
    neutral: &[[f32; 3]],
    mm_per_unit: f64,
) -> Result<ArkitRig, ArkitError> {
    let used: Vec<usize> = sources.iter().flatten().copied().collect();
    let moved = transfer.transfer_shapes(neutral, &used)?;
    let mut moved = moved.into_iter();
    let mut shapes = Vec::with_capacity(ARKIT_COUNT);
    for src in sources {
        let mut sum = vec![[0.0f32; 3]; neutral.len()];
        for _ in src {
            if let Some(shape) = moved.next() {
                for (s, d) in sum.iter_mut().zip(&shape) {
                    for c in 0..3 {
                        s[c] += d[c];
                    }
                }
            }
        }
        shapes.push(sum);
    }
    ArkitRig::new(&shapes, mm_per_unit)
}

/// sha256 of the vertices' little-endian bytes.
fn vertex_hash(vertices: &[[f32; 3]]) -> [u8; 32] {
    let mut h = Sha256::new();
    for v in vertices {
        for x in v {
            h.update(x.to_le_bytes());
        }
    }
    h.finalize().into()
}

/// A least-recently-used map from vertex hashes to rigs, with a size limit.
struct RigCache {
    capacity: usize,
    entries: Mutex<VecDeque<([u8; 32], Arc<ArkitRig>)>>,
}

impl RigCache {
    fn new(capacity: usize) -> Self {
        Self {
            capacity,
            entries: Mutex::new(VecDeque::new()),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<([u8; 32], Arc<ArkitRig>)>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn get(&self, key: &[u8; 32]) -> Option<Arc<ArkitRig>> {
        let mut entries = self.lock();
        let at = entries.iter().position(|(k, _)| k == key)?;
        let entry = entries.remove(at)?;
        let rig = entry.1.clone();
        entries.push_front(entry);
        Some(rig)
    }

    fn put(&self, key: [u8; 32], rig: Arc<ArkitRig>) {
        if self.capacity == 0 {
            return;
        }
        let mut entries = self.lock();
        entries.retain(|(k, _)| *k != key);
        entries.push_front((key, rig));
        entries.truncate(self.capacity);
    }

    fn len(&self) -> usize {
        self.lock().len()
    }
}

fn rig_error(e: ArkitError) -> GenerateError {
    match e {
        ArkitError::Transfer(t) => GenerateError::validation("neutral", t.to_string()),
        other => GenerateError::internal(other),
    }
}

impl RigSolver for ArkitRig {
    fn names(&self) -> &[&'static str] {
        &ARKIT_NAMES
    }

    fn shape(&self, j: usize) -> Vec<[f32; 3]> {
        ArkitRig::shape(self, j)
    }

    fn solve(
        &self,
        displacement: &[[f32; 3]],
        previous: Option<&[f32]>,
    ) -> Result<RigFrame, GenerateError> {
        let ArkitFrame {
            weights,
            residual_mm,
        } = ArkitRig::solve(self, displacement, previous).map_err(rig_error)?;
        Ok(RigFrame {
            weights,
            residual_mm,
        })
    }
}

impl RigProvider for ArkitBasis {
    fn rig(&self) -> Rig {
        Rig::Arkit
    }

    fn names(&self) -> &[&'static str] {
        &ARKIT_NAMES
    }

    fn solver(&self, neutral: Option<&[[f32; 3]]>) -> Result<Arc<dyn RigSolver>, GenerateError> {
        let rig: Arc<dyn RigSolver> = match neutral {
            None => self.template.clone(),
            Some(v) => self.rig_for(v).map_err(rig_error)?,
        };
        Ok(rig)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig() -> Arc<ArkitRig> {
        let shapes: Vec<Vec<[f32; 3]>> = (0..ARKIT_COUNT)
            .map(|j| vec![[j as f32 + 1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
            .collect();
        Arc::new(ArkitRig::new(&shapes, 10.0).unwrap())
    }

    #[test]
    fn cache_keeps_the_most_recent_within_its_limit() {
        let cache = RigCache::new(2);
        let (a, b, c) = (
            vertex_hash(&[[1.0; 3]]),
            vertex_hash(&[[2.0; 3]]),
            vertex_hash(&[[3.0; 3]]),
        );
        assert_ne!(a, b);
        cache.put(a, rig());
        cache.put(b, rig());
        assert!(cache.get(&a).is_some()); // a is now the most recent
        cache.put(c, rig());
        assert_eq!(cache.len(), 2);
        assert!(
            cache.get(&b).is_none(),
            "the least recently used entry goes first"
        );
        assert!(cache.get(&a).is_some() && cache.get(&c).is_some());
        let none = RigCache::new(0);
        none.put(a, rig());
        assert_eq!(none.len(), 0);
    }

    #[test]
    fn units_convert_to_millimetres() {
        assert_eq!(millimetres_per_unit("cm"), Some(10.0));
        assert_eq!(millimetres_per_unit("m"), Some(1000.0));
        assert_eq!(millimetres_per_unit("inch"), None);
    }
}
