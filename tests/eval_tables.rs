//! `fc4dfs eval --tables lstm,decoder` end to end on a tiny ICT-4D (8 identities) with a random
//! bundle and two quickly trained ablations: the reports exist, have their JSON shape, and
//! the label-mean baseline and the trained models each get their rows. Needs the face model
//! (skipped with a message without it; a failure when `FC4DFS_REQUIRE_FACE_MODEL=1`).

mod common;

use std::path::Path;

use fc4dfs::bundle::arkit_basis::ARKIT_BASIS_FILE;
use fc4dfs::bundle::model::{Limits, pack, write_random_bundle};
use serde_json::Value;

const TOPOLOGY: &str = "models/default/topology.safetensors";

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn eval_writes_the_lstm_and_decoder_tables() {
    let Some(face_model) = common::face_model_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (data, bundle, reports) = (
        dir.path().join("data"),
        dir.path().join("bundle"),
        dir.path().join("reports"),
    );
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let labels = common::synth_tiny_ict4d(&face_model, &data);
    write_random_bundle(&bundle, Path::new(TOPOLOGY), &labels, 1).unwrap();
    // the shipped ARKit basis, so that Table 1 reports the ARKit fit residual
    std::fs::copy(
        Path::new("models/default").join(ARKIT_BASIS_FILE),
        bundle.join(ARKIT_BASIS_FILE),
    )
    .unwrap();
    pack(&bundle, labels.clone(), Limits::default()).unwrap();
    common::fc4dfs_ok(&[
        "train",
        "lstm",
        "--data",
        &s(&data),
        "--bundle",
        &s(&bundle),
        "--variant",
        "mlp",
        "--temporal-weight",
        "0",
        "--epochs",
        "1",
    ]);
    common::fc4dfs_ok(&[
        "train",
        "decoder",
        "--data",
        &s(&data),
        "--bundle",
        &s(&bundle),
        "--variant",
        "pca",
        "--fold",
        "0",
        "--steps-per-epoch",
        "4",
    ]);
    // an earlier report's row for a variant with no model here is carried over, marked
    std::fs::create_dir_all(&reports).unwrap();
    std::fs::write(
        reports.join("decoder_cv.json"),
        r#"{"rows": [{"variant": "s2d", "fold": 0, "mean": 0.4, "std": 0.1, "sequences": 3, "frames": 9},
                     {"variant": "pca", "fold": 0, "mean": 9.0, "std": 0.1, "sequences": 3, "frames": 9}]}"#,
    )
    .unwrap();
    common::fc4dfs_ok(&[
        "eval",
        "--data",
        &s(&data),
        "--bundle",
        &s(&bundle),
        "--out",
        &s(&reports),
        "--tables",
        "lstm,decoder,e2e",
        "--lstm-lengths",
        "90,20",
        "--lengths",
        "6",
        "--mesh-identities",
        "1",
        "--mesh-lengths",
        "6",
        "--cv-frames",
        "4",
        "--cv-stride",
        "7",
    ]);

    let lstm = read_json(&reports.join("lstm_ablation.json"));
    assert_eq!(lstm["metric"], "E_lm");
    assert_eq!(lstm["unit"], "mm");
    let rows = lstm["rows"].as_array().unwrap();
    for variant in ["label-mean", "mlp", "fc+tl"] {
        for profile in ["return", "hold"] {
            for length in [90, 20] {
                let row = rows
                    .iter()
                    .find(|r| {
                        r["variant"] == variant && r["profile"] == profile && r["length"] == length
                    })
                    .unwrap_or_else(|| panic!("no row {variant} {profile} {length}"));
                let mean = row["mean"].as_f64().unwrap();
                assert!(mean.is_finite() && mean > 0.0, "{row}");
                assert!(row["std"].as_f64().unwrap() >= 0.0);
            }
        }
    }
    let seen =
        |n: u64| rows.iter().find(|r| r["length"] == n).unwrap()["seen_in_training"].as_bool();
    assert_eq!((seen(90), seen(20)), (Some(false), Some(true)));
    assert_provenance(&lstm, 8);
    // the random bundle's fc+tl is untrained: the label-mean baseline must beat it
    let at = |v: &str| {
        rows.iter()
            .find(|r| r["variant"] == v && r["length"] == 20)
            .unwrap()["mean"]
            .as_f64()
            .unwrap()
    };
    assert!(
        at("label-mean") < at("fc+tl"),
        "{} vs {}",
        at("label-mean"),
        at("fc+tl")
    );
    assert!(
        std::fs::read_to_string(reports.join("lstm_ablation.md"))
            .unwrap()
            .contains("| mlp |")
    );
    assert!(
        std::fs::metadata(reports.join("lstm_training.png"))
            .unwrap()
            .len()
            > 1000
    );

    let cv = read_json(&reports.join("decoder_cv.json"));
    assert_eq!(cv["metric"], "E_mesh");
    let cv_rows = cv["rows"].as_array().unwrap();
    assert_eq!(
        cv_rows.len(),
        2,
        "one decoder, one fold, one carried row: {cv_rows:?}"
    );
    assert_eq!(
        (cv_rows[0]["variant"].as_str(), cv_rows[0]["fold"].as_u64()),
        (Some("pca"), Some(0))
    );
    let pca = cv_rows[0]["mean"].as_f64().unwrap();
    assert!(
        pca > 0.0 && pca != 9.0,
        "the fresh pca row replaces the old one"
    );
    assert!(cv_rows[0].get("carried_over_from").is_none());
    assert_eq!(cv_rows[1]["variant"], "s2d");
    assert_eq!(cv_rows[1]["mean"], 0.4);
    assert!(
        cv_rows[1]["carried_over_from"].is_string(),
        "{}",
        cv_rows[1]
    );
    assert_quality(&cv_rows[0]);
    assert_provenance(&cv, 8);

    // Table 1: one test identity's meshes at 6 frames, quality measures on every decoded row
    let e2e = read_json(&reports.join("e2e.json"));
    assert_eq!(e2e["identities"], 1);
    assert_provenance(&e2e, 8);
    let rows = e2e["rows"].as_array().unwrap();
    let decoded: Vec<&serde_json::Value> = rows
        .iter()
        .filter(|r| r["mesh_sequences"].as_u64() > Some(0))
        .collect();
    assert!(
        decoded.len() >= 4,
        "label-mean and fc+tl rows, both profiles: {rows:?}"
    );
    for row in decoded {
        assert_quality(row);
        let mean = row["arkit_residual_mm"].as_f64().unwrap_or(f64::NAN);
        let worst = row["arkit_residual_mm_worst"].as_f64().unwrap_or(f64::NAN);
        assert!(mean.is_finite() && mean >= 0.0 && worst >= mean, "{row}");
        assert!(row["arkit_residual_worst_label"].is_string(), "{row}");
    }
    let gt = rows.iter().find(|r| r["pipeline"] == "gt").unwrap();
    assert!(gt.get("noise_ratio_median").is_none(), "{gt}");
}

/// Every quality field of a row is a finite number, with a per-label breakdown.
fn assert_quality(row: &serde_json::Value) {
    for key in [
        "noise_ratio_median",
        "noise_ratio_max",
        "extra_flips_pp_max",
        "extra_tangles_pp_max",
        "lve_mm",
        "jerk_ratio",
    ] {
        let v = row[key].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite(), "{key} in {row}");
    }
    assert!(row["noise_ratio_max"].as_f64() >= row["noise_ratio_median"].as_f64());
    assert!(!row["per_label"].as_array().unwrap().is_empty(), "{row}");
}

/// A report names the bundle's manifest hash and the dataset's seed and counts.
fn assert_provenance(report: &serde_json::Value, identities: u64) {
    let p = &report["provenance"];
    let sha = p["bundle_manifest_sha256"].as_str().unwrap_or_default();
    assert_eq!(sha.len(), 64, "{p}");
    assert_eq!(p["dataset"]["identities"], identities, "{p}");
    assert!(p["dataset"]["seed"].is_u64(), "{p}");
    assert!(p["dataset"]["sequences"].as_u64() > Some(0), "{p}");
    assert!(p.get("git_commit").is_some(), "{p}");
}
