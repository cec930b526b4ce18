//! Tests of the decimation.

use super::*;
use crate::mesh::topology::{boundary_vertices, one_rings};

/// `n x n` grid over [0, n-1]^2 with a gentle bump, faces counter-clockwise from +z.
fn bumpy_grid(n: u32) -> Mesh {
    let c = (n - 1) as f32 / 2.0;
    crate::mesh::test_surface(n as usize, |x, y| {
        let r2 = ((x as f32 - c).powi(2) + (y as f32 - c).powi(2)) / (c * c);
        [x as f32, y as f32, 2.0 * (-2.0 * r2).exp()]
    })
}

/// Every vertex a manifold fan, every directed edge used once, no repeated vertex in a face.
fn assert_manifold(m: &Mesh) {
    let mut directed: Vec<(u32, u32)> = m
        .faces
        .iter()
        .flat_map(|f| (0..3).map(move |k| (f[k], f[(k + 1) % 3])))
        .collect();
    directed.sort_unstable();
    assert!(
        directed.windows(2).all(|w| w[0] != w[1]),
        "a directed edge is used twice"
    );
    for f in &m.faces {
        assert!(f[0] != f[1] && f[1] != f[2] && f[0] != f[2]);
    }
    for (i, r) in one_rings(m.vertices.len(), &m.faces).iter().enumerate() {
        assert!(
            r.manifold && !r.ring.is_empty(),
            "vertex {i} is not a manifold fan"
        );
    }
}

#[test]
fn quadric_error_is_squared_plane_distance() {
    let q = Quadric::plane([0.0, 0.0, 1.0], -2.0, 3.0);
    assert!((q.eval([5.0, -1.0, 2.0])).abs() < 1e-12);
    assert!((q.eval([0.0, 0.0, 4.0]) - 12.0).abs() < 1e-12);
    let s = q.sum(&Quadric::plane([1.0, 0.0, 0.0], 0.0, 1.0));
    assert!((s.eval([1.0, 0.0, 4.0]) - 13.0).abs() < 1e-12);
}

#[test]
fn grid_decimates_to_exact_count_without_flips() {
    let m = bumpy_grid(20);
    let target = quarter(m.vertices.len());
    let d = decimate(&m, target, &DecimateOptions::default()).unwrap();
    assert_eq!(d.kept.len(), 100);
    assert_eq!(d.mesh.vertices.len(), 100);
    assert!(d.kept.windows(2).all(|w| w[0] < w[1]));
    for (j, &i) in d.kept.iter().enumerate() {
        assert_eq!(d.mesh.vertices[j], m.vertices[i as usize]);
    }
    assert_manifold(&d.mesh);
    // Euler characteristic of a disc is kept: V - E + F = 1.
    let e = crate::mesh::topology::edge_face_counts(&d.mesh.faces).len() as i64;
    assert_eq!(
        d.mesh.vertices.len() as i64 - e + d.mesh.faces.len() as i64,
        1
    );
    for f in &d.mesh.faces {
        let t = f.map(|i| d.mesh.vertices[i as usize].map(f64::from));
        let n = tri_normal(t);
        assert!(n[2] > 0.0, "face {f:?} faces down");
        assert!(quality(t) > DEGENERATE_QUALITY);
    }
}

#[test]
fn boundary_stays_on_the_boundary_and_corners_stay() {
    let m = bumpy_grid(20);
    let d = decimate(&m, 60, &DecimateOptions::default()).unwrap();
    for c in [0u32, 19, 380, 399] {
        assert!(d.kept.contains(&c), "corner {c} was collapsed");
    }
    let on_square = |p: [f32; 3]| p[0] == 0.0 || p[1] == 0.0 || p[0] == 19.0 || p[1] == 19.0;
    let b = boundary_vertices(d.mesh.vertices.len(), &d.mesh.faces);
    for (j, p) in d.mesh.vertices.iter().enumerate() {
        assert_eq!(b[j], on_square(*p), "coarse vertex {j} at {p:?}");
    }
}

/// Mean distance of `fine` points to the surface of `d.mesh` through U.
fn up_error(fine: &Mesh, d: &Decimation) -> f64 {
    let up = crate::mesh::sampling::up_sampling(&fine.vertices, &d.kept, &d.mesh).unwrap();
    let back = up.apply(&d.mesh.vertices);
    let dist = |a: &[f32; 3], b: &[f32; 3]| {
        (0..3)
            .map(|k| f64::from(a[k] - b[k]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    fine.vertices
        .iter()
        .zip(&back)
        .map(|(a, b)| dist(a, b))
        .sum::<f64>()
        / back.len() as f64
}

#[test]
fn refinement_lowers_the_up_sampling_error() {
    let m = bumpy_grid(24);
    let plain = DecimateOptions {
        refine_passes: 0,
        ..DecimateOptions::default()
    };
    let a = decimate(&m, 36, &plain).unwrap();
    let b = decimate(&m, 36, &DecimateOptions::default()).unwrap();
    let (ea, eb) = (up_error(&m, &a), up_error(&m, &b));
    assert!(eb < ea, "refined {eb} vs plain {ea}");
    assert_manifold(&b.mesh);
    for f in &b.mesh.faces {
        assert!(tri_normal(f.map(|i| b.mesh.vertices[i as usize].map(f64::from)))[2] > 0.0);
    }
}

#[test]
fn levels_are_nested_and_faces_know_their_origin() {
    let m = bumpy_grid(20);
    let levels = decimate_levels(&m, &[100, 25], &DecimateOptions::default()).unwrap();
    assert_eq!(levels[0].mesh.vertices.len(), 100);
    assert_eq!(levels[1].mesh.vertices.len(), 25);
    for (j, &k) in levels[1].kept.iter().enumerate() {
        assert_eq!(
            levels[1].mesh.vertices[j],
            levels[0].mesh.vertices[k as usize]
        );
    }
    for d in &levels {
        assert_eq!(d.face_origin.len(), d.mesh.faces.len());
        assert!(d.face_origin.iter().all(|&f| (f as usize) < m.faces.len()));
    }
    assert!(matches!(
        decimate_levels(&m, &[100, 200], &DecimateOptions::default()),
        Err(DecimateError::BadTarget { .. })
    ));
}

#[test]
fn decimation_is_deterministic() {
    let m = bumpy_grid(16);
    let a = decimate(&m, 64, &DecimateOptions::default()).unwrap();
    let b = decimate(&m, 64, &DecimateOptions::default()).unwrap();
    assert_eq!(a, b);
}

#[test]
fn bad_input_is_refused() {
    let m = Mesh::new(vec![[0.0; 3]; 3], vec![[0, 1, 3]]);
    assert!(matches!(
        decimate(&m, 2, &DecimateOptions::default()),
        Err(DecimateError::FaceOutOfRange { vertex: 3, .. })
    ));
    let m = bumpy_grid(4);
    assert!(matches!(
        decimate(&m, 0, &DecimateOptions::default()),
        Err(DecimateError::BadTarget { .. })
    ));
    // A single triangle cannot lose a vertex without vanishing.
    let tri = Mesh::new(
        vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        vec![[0, 1, 2]],
    );
    assert!(matches!(
        decimate(&tri, 2, &DecimateOptions::default()),
        Err(DecimateError::Stalled {
            reached: 3,
            target: 2
        })
    ));
}
