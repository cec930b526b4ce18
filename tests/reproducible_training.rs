//! README's training commands (`train lstm`, `train classifier`, `train decoder --variant
//! miad-lp` with a transferred prior), small, on a tiny ICT-4D (8 identities): run twice from
//! the same bundle, once on one thread and once on two, they write the same bytes; another
//! `--seed` writes other weights. Needs the face model (skipped with a message without it; a
//! failure when `FC4DFS_REQUIRE_FACE_MODEL=1`).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use fc4dfs::bundle::model::{Limits, pack, write_random_bundle};

const TOPOLOGY: &str = "models/default/topology.safetensors";

/// The weights files the three commands write into the bundle.
const WEIGHTS: [&str; 3] = [
    "fc_lstm.safetensors",
    "classifier.safetensors",
    "miadnet.safetensors",
];

/// `fc4dfs args` on `threads` rayon threads, asserting it succeeds.
fn fc4dfs_on(threads: usize, args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args(args)
        .env("FC4DFS_LOG", "warn")
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "fc4dfs {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A fresh random bundle at `dir`, trained by the three commands on `threads` threads with
/// `seed` for the classifier and the decoder; the bytes of its weights files.
fn train_bundle(
    dir: &Path,
    data: &Path,
    labels: &[String],
    threads: usize,
    seed: u64,
) -> Vec<Vec<u8>> {
    write_random_bundle(dir, Path::new(TOPOLOGY), labels, 1).unwrap();
    pack(dir, labels.to_vec(), Limits::default()).unwrap();
    let (d, b, seed) = (
        data.to_str().unwrap(),
        dir.to_str().unwrap(),
        seed.to_string(),
    );
    let common = ["--data", d, "--bundle", b];
    let lstm = [
        "train",
        "lstm",
        "--variant",
        "fc",
        "--temporal-weight",
        "0.3",
        "--epochs",
        "1",
        "--seed",
        "0",
        "--min-frames",
        "2",
        "--max-frames",
        "8",
        "--hidden",
        "16",
    ];
    fc4dfs_on(threads, &[&lstm[..], &common].concat());
    let classifier = [
        "train",
        "classifier",
        "--steps",
        "3",
        "--batch",
        "4",
        "--seed",
        &seed,
    ];
    fc4dfs_on(threads, &[&classifier[..], &common].concat());
    let decoder = [
        "train",
        "decoder",
        "--variant",
        "miad-lp",
        "--prior",
        "regression",
        "--prior-components",
        "4",
        "--prior-batches",
        "3",
        "--prior-transfer-blend",
        "0.2",
        "--frames-per-batch",
        "4",
        "--epochs",
        "1",
        "--steps-per-epoch",
        "2",
        "--lr-schedule",
        "cosine",
        "--laplacian-weight",
        "1",
        "--seed",
        &seed,
    ];
    fc4dfs_on(threads, &[&decoder[..], &common].concat());
    WEIGHTS
        .iter()
        .map(|file| std::fs::read(dir.join(file)).unwrap())
        .collect()
}

#[test]
fn training_gives_the_same_weights_on_any_run_and_thread_count_and_the_seed_changes_them() {
    let Some(face_model) = common::face_model_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let labels = common::synth_tiny_ict4d(&face_model, &data);
    let bundle = |name: &str| -> PathBuf { dir.path().join(name) };
    let one = train_bundle(&bundle("one"), &data, &labels, 1, 0);
    let two = train_bundle(&bundle("two"), &data, &labels, 2, 0);
    for ((file, a), b) in WEIGHTS.iter().zip(&one).zip(&two) {
        assert!(
            a == b,
            "{file}: other bytes on another run and thread count"
        );
    }
    let reseeded = train_bundle(&bundle("reseeded"), &data, &labels, 2, 1);
    // the landmark generator keeps its seed 0; the classifier and the decoder took seed 1
    assert!(one[0] == reseeded[0], "fc_lstm: the same seed, other bytes");
    for (file, (a, b)) in WEIGHTS.iter().zip(one.iter().zip(&reseeded)).skip(1) {
        assert!(a != b, "{file}: --seed 1 wrote the weights of seed 0");
    }
}
