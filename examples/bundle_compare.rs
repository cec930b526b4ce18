//! Diagnostic: two bundles (e.g. one and its `bundle pack --weights-dtype f16` copy) on the same test sequences: E_mesh of each and how far apart their meshes are.
//!
//! `cargo run --release --example bundle_compare -- BUNDLE_A BUNDLE_B DATA [IDENTITIES] [FRAMES]`
//!
//! Over every sequence (each label, both profiles) of the first IDENTITIES (default 5) test
//! identities at FRAMES (default 30) frames, two pipelines per bundle: `gt-lm` decodes the
//! ground-truth landmarks (the decoder alone), `fc+tl` decodes the bundle's own FC-LSTM rollout
//! from the test `lm_0` (Table 1's `fc+tl/<decoder>` row). E_mesh is the mean per-vertex error
//! against the ground-truth meshes over frames 1.. in mm, as `fc4dfs eval` computes it; the
//! differences are between the two bundles' meshes of the same sequence.
//!
//! `SETTINGS_A` / `SETTINGS_B` (a comma list of `prior=f16|f32` and `mlp=f16|f32`) set how
//! that side's frozen decoder stores the prior's directions and the MLP's output layer
//! (`MiadNet::with_prior_precision`, `with_mlp_precision`): the same bundle twice with
//! `SETTINGS_A=prior=f32,mlp=f32` measures what the default f16 panels change.
use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};
use fc4dfs::bundle::model::ModelBundle;
use fc4dfs::data::{Dataset, Split};
use fc4dfs::eval::e2e::decode_meshes;
use fc4dfs::eval::metrics::{MeanStd, accumulate_point_errors, mm_per_unit};

#[path = "support/panel_settings.rs"]
mod panel_settings;
use panel_settings::with_settings;

type Meshes = Vec<Vec<[f32; 3]>>;

/// One bundle's two pipelines on one sequence.
fn run(
    b: &ModelBundle,
    neutral: &[[f32; 3]],
    gt_lms: &[Vec<[f32; 3]>],
    label: usize,
    profile: usize,
) -> anyhow::Result<(Meshes, Meshes, Meshes)> {
    let gt = decode_meshes(b.decoder.as_dyn(), &b.normalizer, neutral, gt_lms)?;
    let n = gt_lms.len();
    let norm = &b.normalizer;
    let t = Tensor::from_vec(
        norm.normalize_flat(&gt_lms[0]),
        (1, gt_lms[0].len(), 3),
        &Device::Cpu,
    )?;
    let lms: Meshes = b
        .landmarks
        .rollout(&t, &[label as u32], &[profile as u32], n, 30.0)?
        .squeeze(0)?
        .to_vec3::<f32>()?
        .into_iter()
        .map(|f| {
            f.into_iter()
                .map(|p| norm.denormalize([p[0], p[1], p[2]]))
                .collect()
        })
        .collect();
    let e2e = decode_meshes(b.decoder.as_dyn(), norm, neutral, &lms)?;
    Ok((gt, e2e, lms))
}

#[derive(Default)]
struct Diff {
    max_abs_mm: f32,
    max_dist_mm: f32,
    mean_dist: MeanStd,
}

impl Diff {
    fn push(&mut self, a: &Meshes, b: &Meshes, mm: f32) {
        for (fa, fb) in a.iter().zip(b).skip(1) {
            for (p, q) in fa.iter().zip(fb) {
                let mut d2 = 0.0f32;
                for k in 0..3 {
                    let d = (p[k] - q[k]).abs() * mm;
                    self.max_abs_mm = self.max_abs_mm.max(d);
                    d2 += d * d;
                }
                self.max_dist_mm = self.max_dist_mm.max(d2.sqrt());
                self.mean_dist.push(f64::from(d2.sqrt()));
            }
        }
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "bundle_compare BUNDLE_A BUNDLE_B DATA [IDENTITIES] [FRAMES]";
    let a_dir = PathBuf::from(args.next().ok_or_else(|| anyhow::anyhow!(usage))?);
    let b_dir = PathBuf::from(args.next().ok_or_else(|| anyhow::anyhow!(usage))?);
    let data = PathBuf::from(args.next().ok_or_else(|| anyhow::anyhow!(usage))?);
    let identities: usize = args.next().unwrap_or_else(|| "5".into()).parse()?;
    let frames: usize = args.next().unwrap_or_else(|| "30".into()).parse()?;
    let ds = Dataset::open(&data)?;
    let a = with_settings(ModelBundle::load(&a_dir)?, "SETTINGS_A")?;
    let b = with_settings(ModelBundle::load(&b_dir)?, "SETTINGS_B")?;
    let mm = mm_per_unit(&a.manifest.units).ok_or_else(|| anyhow::anyhow!("unknown units"))?;
    let test = ds.split(Split::Test);
    let mut ids: Vec<usize> = test.iter().map(|&s| ds.sequences()[s].identity).collect();
    ids.sort_unstable();
    ids.dedup();
    ids.truncate(identities);
    let started = Instant::now();
    // [gt-lm, fc+tl] x [a, b]
    let mut e_mesh: [[MeanStd; 2]; 2] = Default::default();
    let mut e_lm: [MeanStd; 2] = Default::default();
    let mut diff: [Diff; 2] = Default::default();
    let mut lm_diff = Diff::default();
    let mut sequences = 0;
    for &seq in &test {
        let info = ds.sequences()[seq];
        if ids.binary_search(&info.identity).is_err() {
            continue;
        }
        let gt_lms = ds.sample_landmarks(seq, frames)?;
        let gt = ds.sample(seq, frames)?.frames;
        let neutral = ds.neutral(info.identity)?;
        let profile = info.profile.index();
        let ra = run(&a, &neutral, &gt_lms, info.label, profile)?;
        let rb = run(&b, &neutral, &gt_lms, info.label, profile)?;
        for (i, r) in [&ra, &rb].into_iter().enumerate() {
            for (g, t) in r.0.iter().zip(&gt).skip(1) {
                accumulate_point_errors(&mut e_mesh[0][i], g, t, mm);
            }
            for (g, t) in r.1.iter().zip(&gt).skip(1) {
                accumulate_point_errors(&mut e_mesh[1][i], g, t, mm);
            }
            for (g, t) in r.2.iter().zip(&gt_lms).skip(1) {
                accumulate_point_errors(&mut e_lm[i], g, t, mm);
            }
        }
        diff[0].push(&ra.0, &rb.0, mm);
        diff[1].push(&ra.1, &rb.1, mm);
        lm_diff.push(&ra.2, &rb.2, mm);
        sequences += 1;
    }
    println!(
        "A = {}, B = {}; {sequences} test sequences of {} identities at {frames} frames, {:.0} s",
        a_dir.display(),
        b_dir.display(),
        ids.len(),
        started.elapsed().as_secs_f64()
    );
    for (p, name) in ["gt-lm (decoder alone)", "fc+tl (end to end)"]
        .iter()
        .enumerate()
    {
        let (ea, eb) = (e_mesh[p][0].mean(), e_mesh[p][1].mean());
        println!(
            "{name}: E_mesh A {ea:.5} mm, B {eb:.5} mm, B - A {:+.5} mm; |A - B| per vertex mean {:.5} mm, max {:.5} mm, max abs coordinate {:.5} mm",
            eb - ea,
            diff[p].mean_dist.mean(),
            diff[p].max_dist_mm,
            diff[p].max_abs_mm
        );
    }
    println!(
        "fc+tl landmarks: E_lm A {:.5} mm, B {:.5} mm; |A - B| max {:.5} mm",
        e_lm[0].mean(),
        e_lm[1].mean(),
        lm_diff.max_dist_mm
    );
    Ok(())
}
