//! Tests of the topology file and its building.

use super::*;

/// A bumpy 24x24 grid (576 vertices), faces counter-clockwise from +z.
fn bumpy_grid(n: u32) -> Mesh {
    let c = (n - 1) as f32 / 2.0;
    crate::mesh::test_surface(n as usize, |x, y| {
        let r2 = ((x as f32 - c).powi(2) + (y as f32 - c).powi(2)) / (c * c);
        [x as f32, y as f32, 3.0 * (-2.0 * r2).exp()]
    })
}

fn small_config() -> HierarchyConfig {
    HierarchyConfig {
        spiral_lengths: vec![9, 7, 5],
        spiral_dilations: vec![2, 1, 1],
        ..HierarchyConfig::default()
    }
}

fn small() -> Topology {
    let mesh = bumpy_grid(24);
    Topology::build(mesh, vec![0, 300, 575], 300, &small_config()).unwrap()
}

/// Re-serialise a (possibly broken) topology without validating it.
fn raw_bytes(t: &Topology) -> Vec<u8> {
    serialize(&t.tensors(), &t.metadata()).unwrap()
}

fn expect_tensor_error(t: &Topology, tensor: &str) {
    let Err(err) = Topology::from_bytes(Path::new("bad.safetensors"), &raw_bytes(t)) else {
        panic!("a broken `{tensor}` was accepted");
    };
    match &err {
        TopologyError::Tensor { path, name, .. } => {
            assert_eq!(name, tensor, "{err}");
            assert_eq!(path, Path::new("bad.safetensors"));
        }
        other => panic!("expected a tensor error for `{tensor}`, got {other}"),
    }
    assert!(err.to_string().contains("bad.safetensors") && err.to_string().contains(tensor));
}

#[test]
fn small_hierarchy_has_quartered_levels() {
    let t = small();
    let counts: Vec<usize> = t.levels.iter().map(|l| l.vertex_count).collect();
    assert_eq!(counts, vec![576, 144, 36]);
    assert_eq!(t.transitions.len(), 2);
    for (i, l) in t.levels.iter().enumerate() {
        assert_eq!(l.spirals.len(), l.vertex_count * l.spiral_len, "level {i}");
    }
    t.validate(Path::new("mem")).unwrap();
}

#[test]
fn save_load_round_trip_is_exact_and_deterministic() {
    let t = small();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("topology.safetensors");
    t.save(&p).unwrap();
    let back = Topology::load(&p).unwrap();
    assert_eq!(back, t);
    assert_eq!(std::fs::read(&p).unwrap(), t.to_bytes().unwrap());
    assert_eq!(small().to_bytes().unwrap(), t.to_bytes().unwrap());
    let file_bytes = std::fs::read(&p).unwrap();
    let f = TensorFile::parse(&p, &file_bytes).unwrap();
    assert_eq!(f.metadata()["spiral_lengths"], "[9,7,5]");
    assert_eq!(f.metadata()["spiral_dilations"], "[2,1,1]");
    assert_eq!(f.metadata()["level_vertex_counts"], "[576,144,36]");
}

#[test]
fn corrupt_files_are_refused() {
    let t = small();
    let good = t.to_bytes().unwrap();
    let p = Path::new("bad.safetensors");
    // Truncated data and a garbled header.
    assert!(matches!(
        Topology::from_bytes(p, &good[..good.len() - 10]),
        Err(TopologyError::Format { .. })
    ));
    let mut garbled = good.clone();
    garbled[8] = b'#';
    assert!(matches!(
        Topology::from_bytes(p, &garbled),
        Err(TopologyError::Format { .. })
    ));
    // Out-of-range ids, NaN and unnormalised weights, bad spiral rows.
    let mut b = t.clone();
    b.levels[1].spirals[7] = 145;
    expect_tensor_error(&b, "level1.spirals");
    let mut b = t.clone();
    b.levels[0].spirals[9] = 0; // row 1 must start at vertex 1
    expect_tensor_error(&b, "level0.spirals");
    let mut b = t.clone();
    b.transitions[0].up_ids[3][1] = 144;
    expect_tensor_error(&b, "up0.ids");
    let mut b = t.clone();
    b.transitions[1].up_weights[5][0] = f32::NAN;
    expect_tensor_error(&b, "up1.weights");
    let mut b = t.clone();
    b.transitions[1].up_weights[5] = [0.5, 0.2, 0.2];
    expect_tensor_error(&b, "up1.weights");
    let mut b = t.clone();
    b.transitions[0].down[2] = 576;
    expect_tensor_error(&b, "down0");
    let mut b = t.clone();
    b.transitions[0].down[2] = b.transitions[0].down[3];
    expect_tensor_error(&b, "down0");
    let mut b = t.clone();
    b.landmarks[1] = 9999;
    expect_tensor_error(&b, "landmarks");
    let mut b = t.clone();
    b.levels[2].faces[0][2] = 36;
    expect_tensor_error(&b, "level2.faces");
    let mut b = t.clone();
    b.template.vertices[4][1] = f32::INFINITY;
    expect_tensor_error(&b, "template");
    // A missing tensor.
    let mut tensors = t.tensors();
    tensors.retain(|x| x.name != "up1.ids");
    let bytes = serialize(&tensors, &t.metadata()).unwrap();
    let err = Topology::from_bytes(p, &bytes).unwrap_err();
    assert!(
        matches!(&err, TopologyError::Tensor { name, .. } if name == "up1.ids"),
        "{err}"
    );
    // Wrong format marker.
    let mut meta = t.metadata();
    meta.insert("format".to_string(), "something-else".to_string());
    let bytes = serialize(&t.tensors(), &meta).unwrap();
    assert!(matches!(
        Topology::from_bytes(p, &bytes),
        Err(TopologyError::Format { .. })
    ));
    // A missing file names the path.
    let err = Topology::load(Path::new("/nonexistent/topology.safetensors")).unwrap_err();
    assert!(
        err.to_string()
            .contains("/nonexistent/topology.safetensors")
    );
}

#[test]
fn saving_an_inconsistent_topology_is_refused() {
    let mut t = small();
    t.levels[1].spirals.pop();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.safetensors");
    assert!(matches!(t.save(&p), Err(TopologyError::Tensor { .. })));
    assert!(!p.exists());
}

#[test]
fn reference_is_tracked_to_the_nearest_kept_vertex() {
    let fine = vec![
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [3.0, 0.0, 0.0],
    ];
    assert_eq!(track_reference(&fine, &[0, 2, 3], 2), 1);
    assert_eq!(track_reference(&fine, &[0, 3], 1), 0);
    assert_eq!(track_reference(&fine, &[0, 3], 2), 1);
    let t = small();
    let refs = t.level_references();
    assert_eq!(refs[0], 300);
    for (i, &r) in refs.iter().enumerate() {
        assert!((r as usize) < t.levels[i].vertex_count);
    }
}
