//! Tests of the landmark-generator trainer.

use super::*;
use crate::nn::landmarks::fc_lstm::LandmarkGeneratorConfig;

fn tiny_spec(variant: Variant) -> ModelSpec {
    ModelSpec::new(
        variant,
        LandmarkGeneratorConfig {
            n_landmarks: 5,
            n_labels: 3,
            label_dim: 4,
            profile_dim: 2,
            feature_hidden: 16,
            input_dim: 8,
            hidden: 16,
            layers: 1,
            pe_dim: 4,
            freq_dim: 4,
            mlp_hidden: 16,
            ..LandmarkGeneratorConfig::default()
        },
    )
}

fn tiny_train_config() -> LstmTrainConfig {
    LstmTrainConfig {
        epochs: 2,
        batch_size: 4,
        lr: 1e-2,
        min_frames: 4,
        max_frames: 9,
        val_lengths: vec![6],
        ..LstmTrainConfig::default()
    }
}

fn weights(model: &LandmarkModel) -> Vec<f32> {
    model
        .named_vars()
        .into_iter()
        .flat_map(|(_, v)| {
            v.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        })
        .collect()
}

#[test]
fn loss_matches_hand_computation() {
    let dev = Device::Cpu;
    // B = 1, n = 3, L = 1: only x moves.
    let pred = Tensor::new(&[[[[0f32, 0., 0.]], [[1., 0., 0.]], [[3., 0., 0.]]]], &dev).unwrap();
    let target = Tensor::new(&[[[[0f32, 0., 0.]], [[2., 0., 0.]], [[2., 0., 0.]]]], &dev).unwrap();
    // frames 1..2: |1-2| + |3-2| = 2 over 6 values; m: pred (1, 2), target (2, 0): |−1| + |2| = 3.
    let terms = lstm_loss(&pred, &target, 0.3).unwrap();
    assert!((terms.l1_lm - 2.0 / 6.0).abs() < 1e-6);
    assert!((terms.l1_m - 3.0 / 6.0).abs() < 1e-6);
    let total = terms.total.to_scalar::<f32>().unwrap();
    assert!((total - (2.0 / 6.0 + 0.3 * 3.0 / 6.0)).abs() < 1e-6);
    let off = lstm_loss(&pred, &target, 0.0).unwrap();
    assert!((off.total.to_scalar::<f32>().unwrap() - 2.0 / 6.0).abs() < 1e-6);
    assert!(lstm_loss(&pred, &target.narrow(1, 0, 2).unwrap(), 0.3).is_err());
}

#[test]
fn schedule_runs_from_lr_to_its_floor() {
    let cfg = LstmTrainConfig {
        epochs: 10,
        lr: 1e-3,
        lr_final_factor: 0.1,
        ..LstmTrainConfig::default()
    };
    assert!((cfg.lr_at(0) - 1e-3).abs() < 1e-12);
    assert!((cfg.lr_at(10) - 1e-4).abs() < 1e-12);
    assert!((cfg.lr_at(5) - 5.5e-4).abs() < 1e-12);
    assert!(cfg.lr_at(3) > cfg.lr_at(4));
    assert!(
        LstmTrainConfig {
            min_frames: 1,
            ..cfg.clone()
        }
        .validate()
        .is_err()
    );
    assert!(
        LstmTrainConfig {
            batch_size: 0,
            ..cfg
        }
        .validate()
        .is_err()
    );
}

#[test]
fn synthetic_source_is_continuous_and_starts_at_the_neutral() {
    let mut src = SyntheticLandmarks::new(2, 3, 5, 7);
    assert_eq!(src.len(), 12);
    let batch = src.batch(&[0, 1, 11], 7, &Device::Cpu).unwrap();
    assert_eq!(batch.lm.dims(), &[3, 7, 5, 3]);
    assert_eq!(labels_of(&batch), vec![0, 0, 2]);
    assert_eq!(profiles_of(&batch), vec![0, 1, 1]);
    let seq0 = batch.lm.narrow(0, 0, 1).unwrap();
    let first = seq0.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
    let last = seq0.narrow(1, 6, 1).unwrap().flatten_all().unwrap();
    // `return` comes back to the neutral; `hold` (sequence 1) stays displaced.
    let d = (first.clone() - last)
        .unwrap()
        .abs()
        .unwrap()
        .max(0)
        .unwrap();
    assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    let seq1 = batch.lm.narrow(0, 1, 1).unwrap();
    let f1 = seq1.narrow(1, 0, 1).unwrap().flatten_all().unwrap();
    let l1 = seq1.narrow(1, 6, 1).unwrap().flatten_all().unwrap();
    let d1 = (f1 - l1).unwrap().abs().unwrap().max(0).unwrap();
    assert!(d1.to_scalar::<f32>().unwrap() > 0.01);
    assert!(src.batch(&[12], 5, &Device::Cpu).is_err());
    assert!(src.batch(&[0], 1, &Device::Cpu).is_err());
}

#[test]
fn fn_source_normalises_and_checks_shapes() {
    let synth = SyntheticLandmarks::new(1, 2, 5, 2);
    let norm = LandmarkNormalizer {
        center: [1.0, -1.0, 0.5],
        scale: 2.0,
    };
    let sample = |seq: usize, n: usize| -> Result<SampledLandmarks, SampleError> {
        let frames = (0..n)
            .map(|f| synth.landmarks_at(seq, f as f32 / (n - 1) as f32))
            .collect::<Option<Vec<_>>>()
            .ok_or("no such sequence")?;
        Ok(SampledLandmarks {
            frames,
            cond: Condition::pure(seq / 2, 2, Profile::ALL[seq % 2]),
        })
    };
    let mut src = FnSource::new(vec![3, 1], 5, norm, sample);
    assert_eq!(src.len(), 2);
    let batch = src.batch(&[0, 1], 4, &Device::Cpu).unwrap();
    assert_eq!(batch.lm.dims(), &[2, 4, 5, 3]);
    assert_eq!(
        (labels_of(&batch), profiles_of(&batch)),
        (vec![1, 0], vec![1, 1])
    );
    let raw = synth.landmarks_at(3, 1.0 / 3.0).unwrap()[2];
    let got = batch.lm.get(0).unwrap().get(1).unwrap().get(2).unwrap();
    let got = got.to_vec1::<f32>().unwrap();
    for k in 0..3 {
        assert!((got[k] - (raw[k] - norm.center[k]) / 2.0).abs() < 1e-6);
    }
    assert!(
        src.batch(&[2], 4, &Device::Cpu).is_err(),
        "index out of range"
    );
    let mut short = FnSource::new(vec![0], 6, norm, sample);
    let err = short.batch(&[0], 4, &Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("6 landmarks"), "{err}");
    let mut missing = FnSource::new(vec![99], 5, norm, sample);
    let err = missing.batch(&[0], 4, &Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("no such sequence"), "{err}");
}

#[test]
fn a_few_steps_lower_the_loss_for_every_variant() {
    for variant in Variant::ALL {
        let model = LandmarkModel::new(tiny_spec(variant), &Device::Cpu, 1).unwrap();
        let mut data = SyntheticLandmarks::new(2, 3, 5, 3);
        let cfg = LstmTrainConfig {
            epochs: 1,
            ..tiny_train_config()
        };
        let mut trainer = LstmTrainer::new(&model, cfg).unwrap().with_progress(false);
        let before = trainer.evaluate(&mut data, &[6, 12]).unwrap();
        let all: Vec<usize> = (0..data.len()).collect();
        for step in 0..25 {
            let batch = data.batch(&all, 4 + step % 6, &Device::Cpu).unwrap();
            trainer.train_step(&batch).unwrap();
        }
        let after = trainer.evaluate(&mut data, &[6, 12]).unwrap();
        assert!(
            after.loss < 0.7 * before.loss,
            "{variant}: loss {} -> {}",
            before.loss,
            after.loss
        );
    }
}

#[test]
fn resumed_training_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let spec = tiny_spec(Variant::Fc);
    let cfg = tiny_train_config();

    let straight = LandmarkModel::new(spec.clone(), &Device::Cpu, 9).unwrap();
    let mut data = SyntheticLandmarks::new(2, 3, 5, 4);
    let mut val = SyntheticLandmarks::new(1, 3, 5, 5);
    let full = LstmTrainer::new(&straight, cfg.clone())
        .unwrap()
        .with_progress(false)
        .run(&mut data, Some(&mut val))
        .unwrap();
    assert_eq!(full.epochs.len(), 2);
    assert!(full.epochs.iter().all(|e| e.val_loss.is_some()));

    // First epoch, "interrupted"; then a new process resumes from the checkpoint.
    let ckpt = dir.path().join("ckpt");
    let first = LandmarkModel::new(spec.clone(), &Device::Cpu, 9).unwrap();
    let part = LstmTrainer::new(
        &first,
        LstmTrainConfig {
            epochs: 1,
            ..cfg.clone()
        },
    )
    .unwrap()
    .with_progress(false)
    .with_checkpoints(&ckpt, true)
    .unwrap()
    .run(&mut data, Some(&mut val))
    .unwrap();
    assert_eq!(part.epochs.len(), 1);
    for file in [
        "model.safetensors",
        "model.json",
        "optimizer.safetensors",
        "state.json",
        "history.json",
    ] {
        assert!(ckpt.join(file).exists(), "{file}");
    }
    let resumed_model = LandmarkModel::new(spec.clone(), &Device::Cpu, 1234).unwrap();
    let mut trainer = LstmTrainer::new(&resumed_model, cfg.clone())
        .unwrap()
        .with_progress(false)
        .with_checkpoints(&ckpt, true)
        .unwrap();
    assert_eq!(trainer.epochs_done(), 1);
    let resumed = trainer.run(&mut data, Some(&mut val)).unwrap();
    assert_eq!(resumed.epochs.len(), 2);
    assert_eq!(weights(&resumed_model), weights(&straight));
    assert_eq!(resumed.epochs[1].train_loss, full.epochs[1].train_loss);
    let history: TrainHistory = read_json(&ckpt.join("history.json")).unwrap();
    assert_eq!(history.epochs.len(), 2);

    // The same model and data with another seed is another run: refused, and named.
    let reseeded = LstmTrainConfig {
        seed: cfg.seed + 1,
        epochs: 3,
        ..cfg.clone()
    };
    let err = LstmTrainer::new(&resumed_model, reseeded)
        .unwrap()
        .with_checkpoints(&ckpt, true)
        .err()
        .unwrap();
    assert!(
        err.to_string().contains("other seed") && err.to_string().contains("--fresh"),
        "{err}"
    );
    // more epochs and another learning rate resume
    let longer = LstmTrainConfig {
        epochs: 3,
        lr: cfg.lr / 2.0,
        ..cfg.clone()
    };
    let trainer = LstmTrainer::new(&resumed_model, longer)
        .unwrap()
        .with_checkpoints(&ckpt, true)
        .unwrap();
    assert_eq!(trainer.epochs_done(), 2);

    // Another model in the same directory is refused.
    let other = LandmarkModel::new(tiny_spec(Variant::Lstm), &Device::Cpu, 9).unwrap();
    let err = LstmTrainer::new(&other, cfg)
        .unwrap()
        .with_checkpoints(&ckpt, true)
        .err()
        .unwrap();
    assert!(err.to_string().contains("different model"), "{err}");
}

/// The index of each sequence's heaviest label.
fn labels_of(batch: &LmBatch) -> Vec<usize> {
    batch
        .cond
        .iter()
        .map(|c| {
            c.label
                .iter()
                .enumerate()
                .fold(
                    (0, f32::MIN),
                    |best, (i, &w)| if w > best.1 { (i, w) } else { best },
                )
                .0
        })
        .collect()
}

fn profiles_of(batch: &LmBatch) -> Vec<usize> {
    batch.cond.iter().map(|c| c.profile.index()).collect()
}
