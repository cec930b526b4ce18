//! `train decoder --prior-transfer-blend` end to end on a tiny ICT-4D (8 identities): the
//! decoder's spec records the blend, its transferred map lives on the bundle's template (carried
//! onto the template itself it is the stored map times the blend), another face bends it, and a
//! blend outside [0, 1] or beside a PCA prior is refused. Needs the face model (skipped with a
//! message without it; a failure when `FC4DFS_REQUIRE_FACE_MODEL=1`).

mod common;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use fc4dfs::bundle::model::{
    Decoder, DecoderSection, Limits, ModelBundle, load_decoder_file, pack, write_random_bundle,
};

const TOPOLOGY: &str = "models/default/topology.safetensors";

#[test]
fn a_transferred_prior_is_fitted_stored_on_the_template_and_bends_to_another_face() {
    let Some(face_model) = common::face_model_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (data, bundle_dir) = (dir.path().join("data"), dir.path().join("bundle"));
    let labels = common::synth_tiny_ict4d(&face_model, &data);
    write_random_bundle(&bundle_dir, Path::new(TOPOLOGY), &labels, 1).unwrap();
    pack(&bundle_dir, labels, Limits::default()).unwrap();
    let weights = dir.path().join("dec_transfer.safetensors");
    let train = |extra: &[&str]| {
        let mut args = vec![
            "train",
            "decoder",
            "--data",
            data.to_str().unwrap(),
            "--bundle",
            bundle_dir.to_str().unwrap(),
            "--variant",
            "miad-lp",
            "--fold",
            "0",
            "--prior-components",
            "4",
            "--prior-batches",
            "3",
            "--frames-per-batch",
            "4",
            "--epochs",
            "1",
            "--steps-per-epoch",
            "1",
            "--out",
            weights.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        common::fc4dfs_output(&args)
    };
    let out = train(&["--prior-transfer-blend", "0.5"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let section: DecoderSection =
        serde_json::from_str(&std::fs::read_to_string(weights.with_extension("json")).unwrap())
            .unwrap();
    let transfer = section.config.as_ref().unwrap().prior_transfer.unwrap();
    let bundle = ModelBundle::load(&bundle_dir).unwrap();
    assert_eq!(transfer.blend, 0.5);
    assert_eq!(transfer.faces, bundle.topology.template.faces.len());
    let Decoder::Miad(model) = load_decoder_file(&weights, &section, &bundle.topology).unwrap()
    else {
        panic!("a miad-lp decoder");
    };
    let prior = model.prior_only().unwrap();
    let dev = Device::Cpu;
    let template = &bundle.topology.template.vertices;
    let face = |points: &[[f32; 3]]| {
        Tensor::from_vec(
            bundle.normalizer.normalize_flat(points),
            (1, points.len(), 3),
            &dev,
        )
        .unwrap()
    };
    // on the template, the transfer gives back the stored map (the generic face is the template)
    let moved = prior.moved(&face(template)).unwrap().unwrap();
    let file = candle_core::safetensors::load(&weights, &dev).unwrap();
    let f32s = |n: &str| file[n].to_dtype(DType::F32).unwrap();
    let stored = Tensor::cat(&[f32s("prior.t_basis"), f32s("prior.t_mesh_mean")], 0).unwrap();
    assert_eq!(moved.dims(), &[5, 3 * template.len()]);
    let scale = stored
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(scale > 0.0, "a fitted map is not zero");
    let err = common::max_abs_diff(&moved, &(stored * 0.5).unwrap());
    assert!(err < 1e-4 * scale, "{err} of {scale}");
    // the stored template is the bundle's, normalised
    let stored_template = f32s("prior.t_template");
    assert!(common::max_abs_diff(&stored_template, &face(template).squeeze(0).unwrap()) < 1e-6);
    // a wider face bends the map
    let wide: Vec<[f32; 3]> = template.iter().map(|p| [1.2 * p[0], p[1], p[2]]).collect();
    let bent = prior.moved(&face(&wide)).unwrap().unwrap();
    assert!(common::max_abs_diff(&bent, &moved) > 1e-3 * scale);

    // refused: a blend beyond 1, a transfer beside a PCA prior
    for extra in [
        &["--prior-transfer-blend", "1.5"][..],
        &["--prior-transfer-blend", "0.5", "--prior", "pca"][..],
    ] {
        let out = train(extra);
        assert!(!out.status.success(), "{extra:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--prior-transfer-blend"), "{extra:?}: {err}");
    }
}
