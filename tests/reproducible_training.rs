//! README's training commands (`train lstm`, `train classifier`, `train decoder --variant
//! miad-lp` with a transferred prior), small, on a tiny ICT-4D (8 identities): run twice from
//! the same bundle, once on one thread and once on two, they write the same bytes; another
//! `--seed` writes other weights; a rerun with other settings refuses the first run's
//! checkpoint instead of resuming it. Needs the face model (skipped with a message without it;
//! a failure when `FC4DFS_REQUIRE_FACE_MODEL=1`).

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use fc4dfs::bundle::model::{Limits, pack, write_random_bundle};

const TOPOLOGY: &str = "models/default/topology.safetensors";

/// The weights files the three commands write into the bundle.
const WEIGHTS: [&str; 3] = [
    "fc_lstm.safetensors",
    "classifier.safetensors",
    "miadnet.safetensors",
];

/// The small FC-LSTM run (seed 0 always).
const LSTM: &str = "train lstm --variant fc --temporal-weight 0.3 --epochs 1 --seed 0 \
                    --min-frames 2 --max-frames 8 --hidden 16";

/// The small classifier run, before its `--seed`.
const CLASSIFIER: &str = "train classifier --steps 3 --batch 4";

/// The small `miad-lp` run, before its `--epochs` and `--seed`.
const DECODER: &str = "train decoder --variant miad-lp --prior regression \
                       --prior-components 4 --prior-batches 3 --prior-transfer-blend 0.2 \
                       --frames-per-batch 4 --steps-per-epoch 2 --lr-schedule cosine \
                       --laplacian-weight 1";

/// `fc4dfs` with the words of `command`, then `extra`, on `threads` rayon threads: its output,
/// whatever its exit status.
fn fc4dfs_on(threads: usize, command: &str, extra: &[&str]) -> Output {
    let args: Vec<&str> = command
        .split_whitespace()
        .chain(extra.iter().copied())
        .collect();
    let threads = threads.to_string();
    common::fc4dfs_output_env(&args, &[("RAYON_NUM_THREADS", &threads)])
}

/// [`fc4dfs_on`], asserting that the command succeeded.
fn fc4dfs_ok_on(threads: usize, command: &str, extra: &[&str]) {
    let out = fc4dfs_on(threads, command, extra);
    assert!(
        out.status.success(),
        "fc4dfs {command} {extra:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A fresh random bundle at `dir` over the shipped topology.
fn random_bundle(dir: &Path, labels: &[String]) {
    write_random_bundle(dir, Path::new(TOPOLOGY), labels, 1).unwrap();
    pack(dir, labels.to_vec(), Limits::default()).unwrap();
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
    random_bundle(dir, labels);
    let seed = seed.to_string();
    let (d, b) = (data.to_str().unwrap(), dir.to_str().unwrap());
    let paths = ["--data", d, "--bundle", b];
    fc4dfs_ok_on(threads, LSTM, &paths);
    fc4dfs_ok_on(
        threads,
        CLASSIFIER,
        &[&paths[..], &["--seed", &seed]].concat(),
    );
    let decoder = [&paths[..], &["--epochs", "1", "--seed", &seed]].concat();
    fc4dfs_ok_on(threads, DECODER, &decoder);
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

#[test]
fn a_rerun_with_other_settings_refuses_the_checkpoint_and_fresh_starts_over() {
    let Some(face_model) = common::face_model_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (data, bundle) = (dir.path().join("data"), dir.path().join("bundle"));
    let labels = common::synth_tiny_ict4d(&face_model, &data);
    random_bundle(&bundle, &labels);
    let (d, b) = (data.to_str().unwrap(), bundle.to_str().unwrap());
    let run = |epochs: &'static str, seed: &'static str, fresh: bool| {
        let mut extra = vec![
            "--data", d, "--bundle", b, "--epochs", epochs, "--seed", seed,
        ];
        if fresh {
            extra.push("--fresh");
        }
        fc4dfs_on(2, DECODER, &extra)
    };
    let weights = || std::fs::read(bundle.join("miadnet.safetensors")).unwrap();
    assert!(run("1", "0", false).status.success());
    let first = weights();
    // another seed: refused, saying why and what to do; the first run's weights are kept
    let out = run("1", "1", false);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "resumed another run's checkpoint");
    assert!(
        stderr.contains("seed") && stderr.contains("--fresh"),
        "{stderr}"
    );
    assert!(weights() == first);
    // --fresh starts over with the new seed
    assert!(run("1", "1", true).status.success());
    assert!(weights() != first);
    // the same run with more epochs resumes
    assert!(run("2", "1", false).status.success());
    let history = std::fs::read_to_string(bundle.join("miadnet.history.json")).unwrap();
    let history: serde_json::Value = serde_json::from_str(&history).unwrap();
    assert_eq!(history["resumed_from_epoch"], 1, "{history}");
}
