//! Tests of the decoder trainer.

use super::*;
use crate::nn::decoders::miadnet::{MiadConfig, Variant};
use crate::nn::spiral_conv::MeshHierarchy;
use crate::nn::test_support::var_values;
use candle_core::DType;
use std::path::Path;
use std::sync::Arc;

const LMS: usize = 5;

fn hierarchy() -> (Arc<MeshHierarchy>, Vec<[f32; 3]>) {
    let (h, pos) = MeshHierarchy::grid(10, 8, &[9, 7, 5]).unwrap();
    (Arc::new(h), pos)
}

fn config(variant: Variant) -> MiadConfig {
    MiadConfig {
        variant,
        landmark_count: LMS,
        encoder_filters: vec![3, 4, 8],
        decoder_filters: vec![8, 8, 4],
        mlp_hidden: 16,
        attention_max_vertices: 40,
        lambda_init: 0.5,
        ..MiadConfig::default()
    }
}

/// Sequences whose displacement is a smooth bump scaled by the landmark motion.
fn source(pos: &[[f32; 3]], sequences: usize, frames: usize) -> InMemorySource {
    let lm_ids = [11usize, 24, 35, 52, 67];
    let seqs = (0..sequences)
        .map(|s| {
            let neutral: Vec<[f32; 3]> = pos
                .iter()
                .map(|p| [p[0], p[1], 0.05 * s as f32 * p[0]])
                .collect();
            let lm0: Vec<[f32; 3]> = lm_ids.iter().map(|&i| neutral[i]).collect();
            let mut meshes = Vec::new();
            let mut lms = Vec::new();
            for t in 0..frames {
                let a = (t as f32 / frames as f32 * 3.0).sin() * (1.0 + 0.2 * s as f32);
                let mesh: Vec<[f32; 3]> = neutral
                    .iter()
                    .map(|p| {
                        [
                            p[0],
                            p[1],
                            p[2] + a * 0.3 * (-(p[0] - 0.5).powi(2) * 8.0).exp(),
                        ]
                    })
                    .collect();
                lms.push(lm_ids.iter().map(|&i| mesh[i]).collect());
                meshes.push(mesh);
            }
            FrameBatch::from_meshes(&neutral, &lm0, &meshes, &lms).unwrap()
        })
        .collect();
    InMemorySource::new(seqs)
}

#[test]
fn displacement_scales_are_the_rms_and_refuse_still_data() {
    let neutral = vec![[0.0f32; 3]; 4];
    let lm0 = vec![[0.0f32; 3]; 2];
    let frame = |d: f32, l: f32| {
        FrameBatch::from_meshes(
            &neutral,
            &lm0,
            &[vec![[d, -d, d]; 4]],
            &[vec![[l, l, -l]; 2]],
        )
        .unwrap()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut src = InMemorySource::new(vec![frame(3.0, 2.0)]);
    let (input, output) = displacement_scales(&mut src, &mut rng, 3, 1, None).unwrap();
    assert!((input - 2.0).abs() < 1e-6 && (output - 3.0).abs() < 1e-6);
    let mut still = InMemorySource::new(vec![frame(0.0, 0.0)]);
    assert!(displacement_scales(&mut still, &mut rng, 2, 1, None).is_err());
}

#[test]
fn weights_favour_vertices_near_inner_landmarks() {
    let verts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
    let mut lms = vec![[100.0f32, 0.0, 0.0]; 68];
    lms[30] = [0.0, 0.0, 0.0]; // inner
    lms[5] = [10.0, 0.0, 0.0]; // jaw line: ignored
    let w = vertex_loss_weights(&verts, &lms, 0.1);
    assert!(w[0] > w[1] && w[1] > w[2]);
    assert!((w.iter().sum::<f32>() / 3.0 - 1.0).abs() < 1e-5);
    // the farthest vertex keeps the floor share: floor / mean(raw)
    let raw_mean = (1.0 + (0.1 + 0.9 * 0.9) + 0.1) / 3.0;
    assert!((w[2] - 0.1 / raw_mean).abs() < 1e-5);
}

#[test]
fn loss_is_zero_for_perfect_prediction_and_weights_errors() {
    let loss = DecoderLoss::new(
        &[2.0, 0.0],
        LossConfig {
            weight_floor: 0.1,
            displacement_weight: 0.5,
            laplacian_weight: 0.0,
        },
    )
    .unwrap();
    let target = Tensor::zeros((1, 2, 3), DType::F32, &Device::Cpu).unwrap();
    let (l, _, _) = loss.compute(&target, &target).unwrap();
    assert_eq!(l.to_scalar::<f32>().unwrap(), 0.0);
    // an error of 1 on vertex 0, x: weighted = 2/6, plain = 1/6
    let pred = Tensor::from_slice(&[1f32, 0., 0., 0., 0., 0.], (1, 2, 3), &Device::Cpu).unwrap();
    let (l, w, p) = loss.compute(&pred, &target).unwrap();
    assert!((w.to_scalar::<f32>().unwrap() - 2.0 / 6.0).abs() < 1e-6);
    assert!((p.to_scalar::<f32>().unwrap() - 1.0 / 6.0).abs() < 1e-6);
    assert!((l.to_scalar::<f32>().unwrap() - (2.0 / 6.0 + 0.5 / 6.0)).abs() < 1e-6);
    assert!(DecoderLoss::new(&[f32::NAN], LossConfig::default()).is_err());
}

#[test]
fn the_laplacian_term_sees_noise_and_not_smooth_offsets() {
    // a path 0 - 1 - 2: (L x)_0 = x0 - x1, (L x)_1 = x1 - (x0 + x2)/2, (L x)_2 = x2 - x1
    let lap = UniformLaplacian::new(3, &[[0, 1, 1], [1, 2, 2]]);
    let config = LossConfig {
        weight_floor: 0.1,
        displacement_weight: 0.0,
        laplacian_weight: 2.0,
    };
    let loss = DecoderLoss::new(&[1.0; 3], config)
        .unwrap()
        .with_laplacian(&lap)
        .unwrap();
    let dev = Device::Cpu;
    let target = Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap();
    // a constant offset: vertex term 1, Laplacian term 0
    let offset = Tensor::ones((1, 3, 3), DType::F32, &dev).unwrap();
    let (_, parts) = loss.parts(&offset, &target).unwrap();
    assert!((parts.weighted_vertex - 1.0).abs() < 1e-6);
    assert!(parts.laplacian.abs() < 1e-6);
    // a spike of 1 in x on the middle vertex: |L| = (1 + 1 + 1) / 9 values
    let spike =
        Tensor::from_slice(&[0f32, 0., 0., 1., 0., 0., 0., 0., 0.], (1, 3, 3), &dev).unwrap();
    let (total, parts) = loss.parts(&spike, &target).unwrap();
    assert!((parts.laplacian - 3.0 / 9.0).abs() < 1e-6, "{parts:?}");
    let total: f32 = total.to_scalar().unwrap();
    assert!((total - (1.0 / 9.0 + 2.0 * 3.0 / 9.0)).abs() < 1e-6);
    // the term's gradient reaches the prediction
    let var = candle_core::Var::from_tensor(&spike).unwrap();
    let (t, _, _) = loss.compute(var.as_tensor(), &target).unwrap();
    assert!(t.backward().unwrap().get(var.as_tensor()).is_some());
    let wrong = UniformLaplacian::new(4, &[[0, 1, 2]]);
    assert!(
        DecoderLoss::new(&[1.0; 3], config)
            .unwrap()
            .with_laplacian(&wrong)
            .is_err()
    );
    let negative = LossConfig {
        laplacian_weight: -1.0,
        ..config
    };
    assert!(DecoderLoss::new(&[1.0; 3], negative).is_err());
}

#[test]
fn the_cosine_schedule_runs_from_the_lr_to_its_floor() {
    let cfg = DecoderTrainConfig {
        epochs: 4,
        steps_per_epoch: 25,
        learning_rate: 1e-3,
        lr_min_ratio: 0.1,
        lr_schedule: LrSchedule::Cosine,
        ..DecoderTrainConfig::default()
    };
    assert!((cfg.cosine_lr(0) - 1e-3).abs() < 1e-12);
    assert!((cfg.cosine_lr(50) - 0.55e-3).abs() < 1e-12);
    assert!((cfg.cosine_lr(100) - 1e-4).abs() < 1e-12);
    assert!(cfg.cosine_lr(30) < cfg.cosine_lr(29));
}

#[test]
fn a_few_training_steps_lower_the_loss() {
    let (h, pos) = hierarchy();
    let mut src = source(&pos, 3, 12);
    let lm: Vec<[f32; 3]> = src.sequences()[0]
        .lm0
        .to_vec2::<f32>()
        .unwrap()
        .iter()
        .map(|r| [r[0], r[1], r[2]])
        .collect();
    let loss =
        DecoderLoss::new(&vertex_loss_weights(&pos, &lm, 0.1), LossConfig::default()).unwrap();
    for variant in [Variant::Miad, Variant::S2d] {
        let (model, mut vars) = MiadNet::fresh(config(variant), h.clone()).unwrap();
        let eval = |m: &MiadNet, src: &InMemorySource| -> f32 {
            src.sequences()
                .iter()
                .map(|b| evaluate_batch(m, &loss, b).unwrap().total)
                .sum::<f32>()
        };
        let before = eval(&model, &src);
        let cfg = DecoderTrainConfig {
            epochs: 2,
            steps_per_epoch: 15,
            frames_per_batch: 8,
            learning_rate: 3e-3,
            progress: false,
            ..DecoderTrainConfig::default()
        };
        let report = train_decoder(&model, &mut vars, &mut src, &loss, &cfg, None).unwrap();
        let after = eval(&model, &src);
        assert_eq!(report.history.len(), 2);
        assert!(after < 0.7 * before, "{variant}: loss {before} -> {after}");
        assert!((report.history[1].learning_rate - 3e-3 * 0.99).abs() < 1e-12);
    }
}

#[test]
fn checkpoints_resume_exactly_and_record_history() {
    let (h, pos) = hierarchy();
    let mut src = source(&pos, 2, 6);
    let loss = DecoderLoss::new(&vec![1.0; pos.len()], LossConfig::default()).unwrap();
    let (dir_a, dir_b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let init = dir_a.path().join("init.safetensors");
    let cfg2 = DecoderTrainConfig {
        epochs: 2,
        steps_per_epoch: 3,
        frames_per_batch: 4,
        progress: false,
        ..DecoderTrainConfig::default()
    };
    let cfg4 = DecoderTrainConfig {
        epochs: 4,
        ..cfg2.clone()
    };
    // A: four epochs in one go
    let (model_a, mut vars_a) = MiadNet::fresh(config(Variant::Miad), h.clone()).unwrap();
    vars_a.save(&init).unwrap();
    let straight = train_decoder(
        &model_a,
        &mut vars_a,
        &mut src,
        &loss,
        &cfg4,
        Some(dir_a.path()),
    )
    .unwrap();
    assert_eq!(straight.resumed_from_epoch, None);
    let history: Vec<EpochRecord> =
        serde_json::from_str(&std::fs::read_to_string(dir_a.path().join(LOSS_HISTORY)).unwrap())
            .unwrap();
    assert_eq!(history.len(), 4);
    // B: the same start, two epochs, then a "new process" resumes for two more
    let (model_b, mut vars_b) = MiadNet::fresh(config(Variant::Miad), h.clone()).unwrap();
    vars_b.load(&init).unwrap();
    train_decoder(
        &model_b,
        &mut vars_b,
        &mut src,
        &loss,
        &cfg2,
        Some(dir_b.path()),
    )
    .unwrap();
    let (model_c, mut vars_c) = MiadNet::fresh(config(Variant::Miad), h.clone()).unwrap();
    let batch = &src.sequences()[0].clone();
    let state = load_checkpoint(dir_b.path(), &mut vars_c).unwrap().unwrap();
    assert_eq!(state.epochs_done, 2);
    assert_eq!(
        evaluate_batch(&model_c, &loss, batch).unwrap().total,
        evaluate_batch(&model_b, &loss, batch).unwrap().total,
        "weights restored"
    );
    let resumed = train_decoder(
        &model_c,
        &mut vars_c,
        &mut src,
        &loss,
        &cfg4,
        Some(dir_b.path()),
    )
    .unwrap();
    assert_eq!(resumed.resumed_from_epoch, Some(2));
    let epochs: Vec<usize> = resumed.history.iter().map(|r| r.epoch).collect();
    assert_eq!(epochs, vec![0, 1, 2, 3]);
    assert!((resumed.history[2].learning_rate - 1e-3 * 0.99 * 0.99).abs() < 1e-12);
    // same trajectory as the uninterrupted run (weights and Adam moments restored)
    let feats_a = model_a.encode(&batch.neutral).unwrap();
    let feats_c = model_c.encode(&batch.neutral).unwrap();
    let out_a = model_a
        .decode(&feats_a, &batch.delta_lm, &batch.lm0)
        .unwrap();
    let out_c = model_c
        .decode(&feats_c, &batch.delta_lm, &batch.lm0)
        .unwrap();
    let d: f32 = (out_a - out_c)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(d < 1e-6, "resumed run diverged by {d}");
    assert_eq!(straight.history[3].mean_loss, resumed.history[3].mean_loss);
}

/// `epochs` small epochs (2 steps of 4 frames) of the model with variables `vars`, checkpointed
/// in `dir` as the run `run`.
fn train_into(
    (model, vars): (&MiadNet, &mut VarMap),
    src: &mut InMemorySource,
    dir: &Path,
    epochs: usize,
    run: serde_json::Value,
) -> Result<TrainReport> {
    let loss = DecoderLoss::new(&vec![1.0; model.vertex_count()], LossConfig::default())?;
    let cfg = DecoderTrainConfig {
        epochs,
        steps_per_epoch: 2,
        frames_per_batch: 4,
        progress: false,
        run,
        ..DecoderTrainConfig::default()
    };
    train_decoder(model, vars, src, &loss, &cfg, Some(dir))
}

/// The run a checkpoint in `dir` records.
fn recorded_run(dir: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join(CHECKPOINT_STATE)).unwrap();
    serde_json::from_str::<CheckpointState>(&text).unwrap().run
}

#[test]
fn a_checkpoint_resumes_only_into_the_run_that_wrote_it() {
    let (h, pos) = hierarchy();
    let mut src = source(&pos, 2, 6);
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    // an f32 widened to f64, as the network's measured scales are: serde_json reads this one
    // back an ulp away from the value written
    let scale = f64::from(0.049_751_006_f32);
    let run = |seed: u64| serde_json::json!({"prior": {"scale": scale}, "seed": seed});
    let fresh = |seed| MiadNet::fresh_seeded(config(Variant::Miad), h.clone(), seed).unwrap();
    let (model, mut vars) = fresh(1);
    train_into((&model, &mut vars), &mut src, dir, 1, run(0)).unwrap();
    // another run: refused, and its fresh weights are left as they were
    let (other, mut other_vars) = fresh(2);
    let before = var_values(&other_vars);
    let err = train_into((&other, &mut other_vars), &mut src, dir, 2, run(1)).unwrap_err();
    assert!(
        matches!(&err, DecoderTrainError::Checkpoint { message, .. }
            if message.contains("seed") && !message.contains("prior")),
        "{err}"
    );
    assert_eq!(var_values(&other_vars), before);
    // the same run with more epochs resumes (its floats read back from the checkpoint's text)
    let resumed = train_into((&other, &mut other_vars), &mut src, dir, 2, run(0)).unwrap();
    assert_eq!(resumed.resumed_from_epoch, Some(1));
    // a caller that names no run resumes any checkpoint
    let (third, mut third_vars) = fresh(3);
    let any = train_into(
        (&third, &mut third_vars),
        &mut src,
        dir,
        2,
        serde_json::Value::Null,
    );
    assert_eq!(any.unwrap().resumed_from_epoch, Some(2));
}

#[test]
fn a_checkpoint_that_records_no_run_is_resumed_by_a_run_that_names_one() {
    let (h, pos) = hierarchy();
    let mut src = source(&pos, 2, 6);
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let (model, mut vars) = MiadNet::fresh_seeded(config(Variant::Miad), h, 1).unwrap();
    train_into(
        (&model, &mut vars),
        &mut src,
        dir,
        1,
        serde_json::Value::Null,
    )
    .unwrap();
    assert_eq!(recorded_run(dir), None);
    let named = serde_json::json!({"seed": 0});
    let report = train_into((&model, &mut vars), &mut src, dir, 2, named.clone()).unwrap();
    assert_eq!(report.resumed_from_epoch, Some(1));
    // from then on the checkpoint records the run
    assert_eq!(recorded_run(dir), Some(named));
}

#[test]
fn pca_fits_from_a_batch_source() {
    let (_, pos) = hierarchy();
    let mut src = source(&pos, 2, 10);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pca = fit_pca(
        &mut src,
        &mut rng,
        PcaConfig::default(),
        pos.len(),
        LMS,
        4,
        10,
    )
    .unwrap();
    let loss = DecoderLoss::new(&vec![1.0; pos.len()], LossConfig::default()).unwrap();
    // the synthetic displacements are rank one in the landmarks: PCA fits them closely
    for b in src.sequences() {
        assert!(evaluate_batch(&pca, &loss, b).unwrap().total < 1e-3);
    }
}

#[test]
fn bad_batches_are_rejected() {
    let n = [[0f32; 3]; 4];
    assert!(FrameBatch::from_meshes(&n, &n[..2], &[], &[]).is_err());
    assert!(FrameBatch::from_meshes(&n, &n[..2], &[n.to_vec()], &[n.to_vec()]).is_err());
    let ok = FrameBatch::from_meshes(&n, &n[..2], &[n.to_vec()], &[n[..2].to_vec()]).unwrap();
    assert!(ok.check(5, 2).is_err());
    assert!(ok.check(4, 2).is_ok());
}
