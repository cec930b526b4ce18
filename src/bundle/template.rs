//! `template build`: a bundle's topology file and manifest from the face model.

use super::arkit_basis::{ARKIT_BASIS_FILE, ArkitBasisError, ArkitBasisFile};
use super::manifest::{
    MANIFEST_FORMAT_VERSION, Manifest, ManifestError, TopologySection, sha256_file,
};
use super::topology::{HierarchyConfig, Topology, TopologyError};
use crate::face_model::FaceModel;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File name of the topology inside a bundle.
pub const TOPOLOGY_FILE: &str = "topology.safetensors";
/// File name of the manifest inside a bundle.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The ICT landmark used as the spiral reference: 30, the nose tip.
pub const DEFAULT_REFERENCE_LANDMARK: usize = 30;

/// Template-building failures.
#[derive(Debug, thiserror::Error)]
pub enum TemplateError {
    #[error("reference landmark {index} does not exist ({count} landmarks)")]
    NoSuchLandmark { index: usize, count: usize },
    #[error("cannot create bundle directory {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Topology(#[from] TopologyError),
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    ArkitBasis(#[from] ArkitBasisError),
}

/// What `template build` writes.
#[derive(Debug, Clone)]
pub struct TemplateOptions {
    pub name: String,
    pub reference_landmark: usize,
    pub config: HierarchyConfig,
}

impl Default for TemplateOptions {
    fn default() -> Self {
        Self {
            name: "default".to_string(),
            reference_landmark: DEFAULT_REFERENCE_LANDMARK,
            config: HierarchyConfig::default(),
        }
    }
}

/// Build the topology of `model` (cropped to its region).
pub fn build_topology(
    model: &FaceModel,
    opts: &TemplateOptions,
) -> Result<Topology, TemplateError> {
    let reference =
        *model
            .landmarks
            .get(opts.reference_landmark)
            .ok_or(TemplateError::NoSuchLandmark {
                index: opts.reference_landmark,
                count: model.landmarks.len(),
            })?;
    Ok(Topology::build(
        model.neutral.clone(),
        model.landmarks.clone(),
        reference,
        &opts.config,
    )?)
}

/// Write `out/topology.safetensors` and `out/manifest.json`. An existing valid
/// manifest is updated (its other sections and files are kept); otherwise a
/// new one is written. Returns the manifest.
pub fn write_template_bundle(
    model: &FaceModel,
    topo: &Topology,
    out: &Path,
    opts: &TemplateOptions,
) -> Result<Manifest, TemplateError> {
    std::fs::create_dir_all(out).map_err(|source| TemplateError::CreateDir {
        path: out.to_path_buf(),
        source,
    })?;
    let topo_path = out.join(TOPOLOGY_FILE);
    topo.save(&topo_path)?;
    let basis_path = out.join(ARKIT_BASIS_FILE);
    ArkitBasisFile::from_model(model).save(&basis_path, &model_source(model))?;
    let manifest_path = out.join(MANIFEST_FILE);
    let mut manifest = if manifest_path.exists() {
        Manifest::load(&manifest_path)?
    } else {
        new_manifest(model, topo, opts)
    };
    update_manifest(&mut manifest, model, topo, opts)?;
    let old = manifest.files.get(TOPOLOGY_FILE).cloned();
    manifest.record_file(out, TOPOLOGY_FILE)?;
    manifest.record_file(out, ARKIT_BASIS_FILE)?;
    if old.is_some()
        && old != manifest.files.get(TOPOLOGY_FILE).cloned()
        && manifest.files.len() > 2
    {
        tracing::warn!("the topology changed: networks trained on the old one must be retrained");
    }
    manifest.save(&manifest_path)?;
    Ok(manifest)
}

/// Where the ARKit basis came from: the face model's file name and region.
fn model_source(model: &FaceModel) -> String {
    let name = model
        .path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!("{name}, region {}", model.region.as_str())
}

fn new_manifest(model: &FaceModel, topo: &Topology, opts: &TemplateOptions) -> Manifest {
    Manifest {
        format_version: MANIFEST_FORMAT_VERSION,
        name: opts.name.clone(),
        units: model.units.clone(),
        vertex_count: topo.template.vertices.len(),
        landmark_count: topo.landmarks.len(),
        labels: None,
        topology: TopologySection::describe(topo, TOPOLOGY_FILE, model.region.as_str()),
        files: BTreeMap::new(),
        weights_dtype: Default::default(),
        extra: BTreeMap::new(),
    }
}

fn update_manifest(
    m: &mut Manifest,
    model: &FaceModel,
    topo: &Topology,
    opts: &TemplateOptions,
) -> Result<(), TemplateError> {
    m.name = opts.name.clone();
    m.units = model.units.clone();
    m.vertex_count = topo.template.vertices.len();
    m.landmark_count = topo.landmarks.len();
    let mut section = TopologySection::describe(topo, TOPOLOGY_FILE, model.region.as_str());
    section.reference_landmark = Some(opts.reference_landmark);
    let file_name = model
        .path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut source = BTreeMap::new();
    source.insert("face_model".to_string(), file_name);
    source.insert("face_model_sha256".to_string(), sha256_file(&model.path)?);
    source.insert("region".to_string(), model.region.as_str().to_string());
    section.source = Some(source);
    m.topology = section;
    Ok(())
}

#[cfg(test)]
mod tests {
    //! Tests on the real ICT face (skipped when it is absent, unless
    //! `FC4DFS_REQUIRE_FACE_MODEL=1`). One build is shared by all assertions.

    use super::*;
    use crate::bundle::topology::{HierarchyConfig, decimation_chain};
    use crate::face_model::Region;
    use crate::mesh::decimate::{DEGENERATE_QUALITY, quality, tri_normal};
    use crate::mesh::sampling::UpSampling;
    use crate::mesh::topology::{edge_face_counts, one_rings};
    use std::sync::OnceLock;

    fn face() -> Option<&'static (FaceModel, Topology)> {
        static BUILT: OnceLock<Option<(FaceModel, Topology)>> = OnceLock::new();
        BUILT
            .get_or_init(|| {
                let p = crate::face_model_path();
                if !p.exists() {
                    if std::env::var("FC4DFS_REQUIRE_FACE_MODEL").as_deref() == Ok("1") {
                        panic!("face model required but missing at {}", p.display());
                    }
                    eprintln!(
                        "skipping: face model not found at {} (set FC4DFS_FACE_MODEL)",
                        p.display()
                    );
                    return None;
                }
                let model = FaceModel::load(&p, Region::Narrow).expect("face model loads");
                let topo =
                    build_topology(&model, &TemplateOptions::default()).expect("topology builds");
                Some((model, topo))
            })
            .as_ref()
    }

    fn unit(a: [f64; 3]) -> [f64; 3] {
        let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        if l > 0.0 { a.map(|x| x / l) } else { a }
    }

    #[test]
    fn level_sizes_are_quartered() {
        let Some((model, topo)) = face() else { return };
        // Landmark 30 (Multi-PIE, 0-based) is the nose tip: the most frontal landmark.
        assert_eq!(topo.reference_vertex, model.landmarks[30]);
        let z = |v: u32| topo.template.vertices[v as usize][2];
        assert!(
            model
                .landmarks
                .iter()
                .all(|&l| z(l) <= z(topo.reference_vertex))
        );
        let counts: Vec<usize> = topo.levels.iter().map(|l| l.vertex_count).collect();
        assert_eq!(counts, vec![6706, 1677, 420, 105, 27]);
        for (k, &c) in counts.iter().enumerate() {
            let ideal = 6706.0 / 4f64.powi(k as i32);
            assert!(
                (c as f64 - ideal).abs() <= 0.1 * ideal,
                "level {k}: {c} vs {ideal}"
            );
        }
        let lens: Vec<usize> = topo.levels.iter().map(|l| l.spiral_len).collect();
        assert_eq!(lens, vec![15, 14, 9, 9, 7]);
    }

    #[test]
    fn coarse_levels_are_manifold_without_flips_or_degenerate_triangles() {
        let Some((_, topo)) = face() else { return };
        // Every coarse face descends from one template face (collapses only move
        // its corners); it must still face the same way as that template face.
        let chain = decimation_chain(&topo.template, &HierarchyConfig::default()).unwrap();
        let template_normal = |f: u32| {
            let t = topo.template.faces[f as usize]
                .map(|v| topo.template.vertices[v as usize].map(f64::from));
            unit(tri_normal(t))
        };
        for (i, level) in topo.levels.iter().enumerate().skip(1) {
            let d = &chain[i - 1];
            assert_eq!(
                d.mesh.faces, level.faces,
                "level {i} differs from a rebuild"
            );
            let mesh = topo.level_mesh(i);
            for (fi, f) in mesh.faces.iter().enumerate() {
                let t = f.map(|v| mesh.vertices[v as usize].map(f64::from));
                assert!(
                    quality(t) > DEGENERATE_QUALITY,
                    "level {i} face {fi} is degenerate"
                );
                let n = unit(tri_normal(t));
                let r = template_normal(d.face_origin[fi]);
                let dot = n[0] * r[0] + n[1] * r[1] + n[2] * r[2];
                assert!(dot > 0.0, "level {i} face {fi} is flipped (dot {dot})");
            }
            for ((a, b), count) in edge_face_counts(&level.faces) {
                assert!(count <= 2, "level {i}: edge {a}-{b} in {count} faces");
            }
            for (v, r) in one_rings(level.vertex_count, &level.faces)
                .iter()
                .enumerate()
            {
                assert!(
                    r.manifold && r.ring.len() >= 2,
                    "level {i}: vertex {v} not a manifold fan"
                );
            }
            // The face keeps its topology: a disc with three holes (eyes, mouth).
            let e = edge_face_counts(&level.faces).len() as i64;
            assert_eq!(
                level.vertex_count as i64 - e + level.faces.len() as i64,
                -2,
                "level {i} Euler characteristic"
            );
        }
    }

    #[test]
    fn up_sampling_reproduces_each_finer_level() {
        let Some((_, topo)) = face() else { return };
        let diag = topo.template.bbox_diagonal() as f64;
        for (i, t) in topo.transitions.iter().enumerate() {
            let fine = topo.level_vertices(i);
            let coarse = topo.level_vertices(i + 1);
            let up = UpSampling {
                ids: t.up_ids.clone(),
                weights: t.up_weights.clone(),
            };
            let back = up.apply(&coarse);
            let mean = fine
                .iter()
                .zip(&back)
                .map(|(a, b)| {
                    (0..3)
                        .map(|k| f64::from(a[k] - b[k]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .sum::<f64>()
                / fine.len() as f64;
            eprintln!(
                "level {i} -> {}: mean up-sampling error {:.4} ({:.3}% of diagonal)",
                i + 1,
                mean,
                100.0 * mean / diag
            );
            // The coarsest step (105 -> 27 vertices, 20 of them on the outline,
            // eye and mouth holes) cannot follow the face within 1%.
            let bound = if i + 2 == topo.levels.len() {
                0.02
            } else {
                0.01
            };
            assert!(
                mean < bound * diag,
                "level {i}: mean error {mean} vs diagonal {diag}"
            );
            for (j, &k) in t.down.iter().enumerate() {
                assert_eq!(
                    back[k as usize], coarse[j],
                    "kept vertex {k} must map to itself"
                );
            }
            for w in &t.up_weights {
                assert!(w.iter().all(|&x| (-1e-5..=1.0 + 1e-5).contains(&x)));
            }
        }
    }

    #[test]
    fn spirals_are_well_formed() {
        let Some((_, topo)) = face() else { return };
        let refs = topo.level_references();
        for (i, level) in topo.levels.iter().enumerate() {
            let rings = one_rings(level.vertex_count, &level.faces);
            let n = level.vertex_count as u32;
            let mut padded = 0;
            for (v, ring) in rings.iter().enumerate() {
                let s = topo.spiral(i, v).unwrap();
                assert_eq!(s.len(), level.spiral_len);
                assert_eq!(
                    s[0] as usize, v,
                    "level {i} spiral {v} does not start at its vertex"
                );
                assert!(
                    s.iter().all(|&x| x <= n),
                    "level {i} spiral {v} holds an invalid id"
                );
                assert!(
                    ring.ring.contains(&s[1]),
                    "level {i} spiral {v}: {} is not a neighbour",
                    s[1]
                );
                let real: Vec<u32> = s.iter().copied().filter(|&x| x < n).collect();
                let mut u = real.clone();
                u.sort_unstable();
                u.dedup();
                assert_eq!(u.len(), real.len(), "level {i} spiral {v} repeats a vertex");
                padded += usize::from(real.len() < s.len());
            }
            assert!(refs[i] < n);
            eprintln!(
                "level {i}: {padded} padded spirals of {}",
                level.vertex_count
            );
        }
    }

    #[test]
    fn output_is_deterministic_and_loads_back() {
        let Some((model, topo)) = face() else { return };
        let again = build_topology(model, &TemplateOptions::default()).unwrap();
        assert_eq!(again.to_bytes().unwrap(), topo.to_bytes().unwrap());
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let opts = TemplateOptions::default();
        let ma = write_template_bundle(model, topo, a.path(), &opts).unwrap();
        write_template_bundle(model, &again, b.path(), &opts).unwrap();
        for f in [TOPOLOGY_FILE, MANIFEST_FILE] {
            assert_eq!(
                std::fs::read(a.path().join(f)).unwrap(),
                std::fs::read(b.path().join(f)).unwrap(),
                "{f} differs between two builds"
            );
        }
        // Re-running into an existing bundle keeps the manifest byte for byte.
        let before = std::fs::read(a.path().join(MANIFEST_FILE)).unwrap();
        write_template_bundle(model, topo, a.path(), &opts).unwrap();
        assert_eq!(std::fs::read(a.path().join(MANIFEST_FILE)).unwrap(), before);
        let loaded = Topology::load(&a.path().join(TOPOLOGY_FILE)).unwrap();
        assert_eq!(&loaded, topo);
        let m = Manifest::load(&a.path().join(MANIFEST_FILE)).unwrap();
        assert_eq!(m, ma);
        assert_eq!(m.vertex_count, 6706);
        assert_eq!(
            m.topology.level_vertex_counts,
            vec![6706, 1677, 420, 105, 27]
        );
        assert_eq!(m.topology.reference_vertex, model.landmarks[30]);
        assert_eq!(m.topology.reference_landmark, Some(30));
        m.verify_files(a.path()).unwrap();
    }

    #[test]
    fn shipped_topology_is_current() {
        let Some((_, topo)) = face() else { return };
        let dir = Path::new("models/default");
        let Ok(shipped) = std::fs::read(dir.join(TOPOLOGY_FILE)) else {
            eprintln!("skipping: no shipped topology in {}", dir.display());
            return;
        };
        assert!(
            shipped == topo.to_bytes().unwrap(),
            "models/default/topology.safetensors is stale: rerun `fc4dfs template build --out models/default`"
        );
        let m = Manifest::load(&dir.join(MANIFEST_FILE)).unwrap();
        assert_eq!(m.files[TOPOLOGY_FILE], crate::bundle::sha256_hex(&shipped));
    }
}
