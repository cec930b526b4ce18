//! The any-topology fit on meshes made from the ICT model (an identity's face cut to another
//! region, re-triangulated, shuffled and moved by a random similarity): the fitted surface
//! against the original, the carried-back animation against the template-topology animation of
//! the same identity, with landmarks and without, and the refusals (sphere, cube, upside down).

mod common;

use fc4dfs::core::{GenerateParams, OutputKind, Profile};
use fc4dfs::face_model::{FaceModel, Region};
use fc4dfs::fit::synthetic::{Recipe, SyntheticFace, make};
use fc4dfs::fit::{Fit, FitError, FitModel, FitOptions, Similarity, fit};
use fc4dfs::mesh::Mesh;
use fc4dfs::mesh::sampling::TriangleGrid;
use fc4dfs::pipeline::BundleGenerator;
use std::sync::OnceLock;

struct Models {
    full: FaceModel,
    narrow: FaceModel,
    fit: FitModel,
}

fn models() -> Option<&'static Models> {
    static CELL: OnceLock<Option<Models>> = OnceLock::new();
    CELL.get_or_init(|| {
        let path = common::face_model_or_skip()?;
        let full = FaceModel::load(&path, Region::Full).unwrap();
        let narrow = FaceModel::load(&path, Region::Narrow).unwrap();
        let fit = FitModel::from_face_model(&narrow).unwrap();
        Some(Models { full, narrow, fit })
    })
    .as_ref()
}

fn generator() -> &'static BundleGenerator {
    static GEN: OnceLock<BundleGenerator> = OnceLock::new();
    GEN.get_or_init(|| BundleGenerator::load(std::path::Path::new("models/default")).unwrap())
}

/// Identity `id`'s face on a region of the model.
fn identity_face(model: &FaceModel, id: u64) -> Mesh {
    let c = model.sample_identity(11, id);
    Mesh::new(
        model.identity_neutral(&c).unwrap(),
        model.neutral.faces.clone(),
    )
}

fn recipe(trim_rings: usize, split: usize, seed: u64) -> Recipe {
    Recipe {
        trim_rings,
        split,
        scale: (0.01, 100.0),
        max_yaw_degrees: 30.0,
        translation: 50.0,
        seed,
    }
}

/// The template's 68 landmark points on the made mesh (where they lie on the original).
fn landmarks_of(face: &SyntheticFace, original: &Mesh, ids: &[u32]) -> Vec<[f32; 3]> {
    ids.iter()
        .map(|&i| {
            let p = original.vertices[i as usize].map(f64::from);
            face.truth.apply(p).map(|x| x as f32)
        })
        .collect()
}

/// Distances (mm) of the fitted neutral's vertices to the original surface, in the original's
/// frame and units, sorted.
fn surface_errors(fit: &Fit, truth: &Similarity, original: &Mesh, mm: f64) -> Vec<f64> {
    let grid = TriangleGrid::new(original).unwrap();
    let mut d: Vec<f64> = fit
        .neutral_in_user_frame()
        .iter()
        .map(|p| {
            let q = truth.invert(p.map(f64::from));
            let (t, b) = grid.nearest(q);
            let f = original.faces[t].map(|i| original.vertices[i as usize].map(f64::from));
            let c: [f64; 3] =
                std::array::from_fn(|k| b[0] * f[0][k] + b[1] * f[1][k] + b[2] * f[2][k]);
            ((0..3).map(|k| (q[k] - c[k]).powi(2)).sum::<f64>()).sqrt() * mm
        })
        .collect();
    d.sort_by(f64::total_cmp);
    d
}

fn mean(d: &[f64]) -> f64 {
    d.iter().sum::<f64>() / d.len().max(1) as f64
}

fn p95(sorted: &[f64]) -> f64 {
    sorted[((sorted.len() as f64 * 0.95) as usize).min(sorted.len() - 1)]
}

fn displacements(neutral: &[[f32; 3]]) -> Vec<Vec<[f32; 3]>> {
    let params = GenerateParams {
        label: "mouth_open".into(),
        profile: Profile::Hold,
        frames: 4,
        fps: 30.0,
        neutral: Some(neutral.to_vec()),
        intensity: 1.0,
        output: OutputKind::Displacements,
        include_landmarks: false,
        controls: Default::default(),
    };
    generator()
        .generate_all(&params)
        .unwrap()
        .into_iter()
        .map(|f| f.values)
        .collect()
}

/// Mean distance (mm, original units) between the carried-back animation and the template
/// animation of the true identity interpolated to the user's vertices.
fn carry_error(fit: &Fit, face: &SyntheticFace, truth_neutral: &[[f32; 3]], mm: f64) -> f64 {
    let want = displacements(truth_neutral);
    let got = displacements(&fit.neutral);
    let mut total = 0.0;
    let mut count = 0usize;
    for (w, g) in want.iter().zip(&got).skip(1) {
        let carried = fit.correspondence.carry(g);
        for (u, (ids, weights)) in face.origin.iter().enumerate() {
            // Vertices off the template's region (a full-face cut) have no template animation.
            if ids.iter().any(|&i| i as usize >= w.len()) {
                continue;
            }
            let truth: [f64; 3] = std::array::from_fn(|k| {
                (0..3)
                    .map(|c| f64::from(weights[c]) * f64::from(w[ids[c] as usize][k]))
                    .sum()
            });
            let back = face.truth.invert_direction(carried[u].map(f64::from));
            let back = back.map(|x| x / face.truth.scale);
            total += ((0..3).map(|k| (back[k] - truth[k]).powi(2)).sum::<f64>()).sqrt();
            count += 1;
        }
    }
    total / count.max(1) as f64 * mm
}

fn check_consistency(region: Region, trim: usize, split: usize, seed: u64, with_landmarks: bool) {
    let Some(m) = models() else { return };
    let narrow = identity_face(&m.narrow, seed);
    let original = match region {
        Region::Narrow => narrow.clone(),
        Region::Full => identity_face(&m.full, seed),
    };
    let face = make(&original, &recipe(trim, split, seed));
    let landmarks = with_landmarks.then(|| landmarks_of(&face, &original, &m.fit.landmarks));
    let started = std::time::Instant::now();
    let fit = fit(
        &m.fit,
        &face.mesh,
        landmarks.as_deref(),
        &FitOptions::default(),
    )
    .unwrap();
    let surface = surface_errors(&fit, &face.truth, &original, m.fit.mm_per_unit);
    let carry = carry_error(&fit, &face, &narrow.vertices, m.fit.mm_per_unit);
    eprintln!(
        "{region:?} trim {trim} split {split} seed {seed} landmarks {with_landmarks}: {} vertices, scale {:.3}, surface {:.3} mm mean {:.3} p95, carry {carry:.3} mm, report {:?}, {:.1}s",
        face.mesh.vertices.len(),
        face.truth.scale,
        mean(&surface),
        p95(&surface),
        fit.report,
        started.elapsed().as_secs_f64()
    );
    assert!(mean(&surface) < 0.5, "surface mean {}", mean(&surface));
    assert!(p95(&surface) < 2.0, "surface p95 {}", p95(&surface));
    assert!(carry < 0.3, "carry {carry}");
    assert!((fit.to_user.scale / face.truth.scale - 1.0).abs() < 0.05);
}

#[test]
fn trimmed_narrow_face_split_in_two_fits_without_landmarks() {
    check_consistency(Region::Narrow, 3, 2, 1, false);
}

#[test]
fn full_face_with_ears_and_neck_split_in_two_fits_with_landmarks() {
    check_consistency(Region::Full, 0, 2, 4, true);
}

/// A face mask on a whole head with ears, scalp and neck: the template can slide over the larger
/// surface, which point-to-point similarity steps left about 8 mm off (carry 0.8 mm).
#[test]
fn full_face_with_ears_and_neck_split_in_two_fits_without_landmarks() {
    check_consistency(Region::Full, 0, 2, 4, false);
}

#[test]
fn trimmed_narrow_face_split_in_two_fits_with_landmarks() {
    check_consistency(Region::Narrow, 3, 2, 2, true);
}

fn refused(mesh: &Mesh) -> FitError {
    let m = models().expect("checked by the caller");
    fit(&m.fit, mesh, None, &FitOptions::default()).unwrap_err()
}

fn assert_poor_fit(error: FitError, what: &str) {
    eprintln!("{what}: {error}");
    match &error {
        FitError::PoorFit { hint, .. } => assert!(hint.contains("landmarks"), "{what}: {hint}"),
        other => panic!("{what}: expected a poor-fit refusal, got {other:?}"),
    }
    let text = error.to_string();
    assert!(
        text.contains("residual") && text.contains("coverage"),
        "{text}"
    );
}

/// A UV sphere of `radius` around `centre`.
pub fn sphere(radius: f32, centre: [f32; 3], rings: usize) -> Mesh {
    let mut vertices = Vec::new();
    let seg = 2 * rings;
    for i in 0..=rings {
        let theta = std::f32::consts::PI * i as f32 / rings as f32;
        for j in 0..seg {
            let phi = 2.0 * std::f32::consts::PI * j as f32 / seg as f32;
            vertices.push([
                centre[0] + radius * theta.sin() * phi.cos(),
                centre[1] + radius * theta.cos(),
                centre[2] + radius * theta.sin() * phi.sin(),
            ]);
        }
    }
    let mut faces = Vec::new();
    let id = |i: usize, j: usize| (i * seg + j % seg) as u32;
    for i in 0..rings {
        for j in 0..seg {
            faces.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            faces.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Mesh::new(vertices, faces)
}

/// A cube of side `side`, each face a `n x n` grid.
fn cube(side: f32, n: usize) -> Mesh {
    let mut vertices = Vec::new();
    let mut faces = Vec::new();
    for axis in 0..3 {
        for sign in [-1.0f32, 1.0] {
            let base = vertices.len() as u32;
            for a in 0..=n {
                for b in 0..=n {
                    let (u, v) = (a as f32 / n as f32 - 0.5, b as f32 / n as f32 - 0.5);
                    let mut p = [0.0; 3];
                    p[axis] = 0.5 * sign * side;
                    p[(axis + 1) % 3] = u * side;
                    p[(axis + 2) % 3] = v * side * sign;
                    vertices.push(p);
                }
            }
            let id = |a: usize, b: usize| base + (a * (n + 1) + b) as u32;
            for a in 0..n {
                for b in 0..n {
                    faces.push([id(a, b), id(a + 1, b), id(a + 1, b + 1)]);
                    faces.push([id(a, b), id(a + 1, b + 1), id(a, b + 1)]);
                }
            }
        }
    }
    Mesh::new(vertices, faces)
}

#[test]
fn a_sphere_a_cube_and_an_upside_down_face_are_refused_without_landmarks() {
    let Some(m) = models() else { return };
    let centre = m.narrow.neutral.vertices[m.fit.landmarks[30] as usize];
    assert_poor_fit(refused(&sphere(9.0, centre, 40)), "sphere");
    assert_poor_fit(refused(&cube(16.0, 20)), "cube");
    let narrow = identity_face(&m.narrow, 5);
    let mut flipped = make(&narrow, &recipe(3, 1, 5)).mesh;
    for v in &mut flipped.vertices {
        // Upside down: half a turn about the viewing axis.
        *v = [-v[0], -v[1], v[2]];
    }
    assert_poor_fit(refused(&flipped), "upside-down face");
}

#[test]
fn the_fit_and_generate_commands_answer_in_the_mesh_topology() {
    let Some(m) = models() else { return };
    let narrow = identity_face(&m.narrow, 8);
    let face = make(&narrow, &recipe(3, 1, 8));
    let dir = tempfile::tempdir().unwrap();
    let mesh_path = dir.path().join("user.ply");
    fc4dfs::mesh::write_mesh(&mesh_path, &face.mesh).unwrap();
    let out = dir.path().join("fit");
    let bin = env!("CARGO_BIN_EXE_fc4dfs");
    let status = std::process::Command::new(bin)
        .args(["fit", "--mesh"])
        .arg(&mesh_path)
        .arg("--out")
        .arg(&out)
        .arg("--face-model")
        .arg(fc4dfs::face_model_path())
        .status()
        .unwrap();
    assert!(status.success());
    for name in [
        "fitted.obj",
        "fitted_template.obj",
        "correspondence.json",
        "report.json",
        "distance.png",
    ] {
        assert!(out.join(name).is_file(), "{name}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(
        report["report"]["residual_mm_mean"].as_f64().unwrap() < 0.5,
        "{report}"
    );
    let correspondence: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("correspondence.json")).unwrap())
            .unwrap();
    assert_eq!(
        correspondence["vertices"].as_array().unwrap().len(),
        face.mesh.vertices.len()
    );
    let fitted = fc4dfs::mesh::read_mesh(&out.join("fitted.obj")).unwrap();
    assert_eq!(fitted.faces, m.fit.template.faces);
    let seq = dir.path().join("seq.ndjson");
    let status = std::process::Command::new(bin)
        .args(["generate", "--label", "happy", "--frames", "3", "--neutral"])
        .arg(&mesh_path)
        .arg("--out")
        .arg(&seq)
        .arg("--face-model")
        .arg(fc4dfs::face_model_path())
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&seq).unwrap();
    let header: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(header["vertex_count"], face.mesh.vertices.len());
    let frame: serde_json::Value = serde_json::from_str(text.lines().nth(1).unwrap()).unwrap();
    let first = &frame["values"][0];
    for k in 0..3 {
        let want = f64::from(face.mesh.vertices[0][k]);
        assert!((first[k].as_f64().unwrap() - want).abs() < 1e-4 * (1.0 + want.abs()));
    }
}
