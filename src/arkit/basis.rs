//! The ARKit basis of any neutral: the ICT expression shapes moved onto the neutral by the
//! deformation transfer that ICT-4D uses, arranged as ARKit's 52. The template's rig is built once;
//! a custom neutral's is cached by a hash of its vertices in a small LRU.

use super::names::{ARKIT_COUNT, ARKIT_NAMES, ict_sources};
use super::rig::{ArkitError, ArkitFrame, ArkitRig};
use crate::core::NeutralCache;
use crate::core::{GenerateError, Rig, RigFrame, RigProvider, RigSolver};
use crate::face_model::DeformationTransfer;
use crate::mesh::Mesh;
use std::sync::Arc;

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
    cache: NeutralCache<Arc<ArkitRig>>,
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
            cache: NeutralCache::new(cache_capacity),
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
        self.cache
            .get_or_try_insert(neutral, || self.build_rig(neutral).map(Arc::new))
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

    #[test]
    fn units_convert_to_millimetres() {
        assert_eq!(millimetres_per_unit("cm"), Some(10.0));
        assert_eq!(millimetres_per_unit("m"), Some(1000.0));
        assert_eq!(millimetres_per_unit("inch"), None);
    }
}
