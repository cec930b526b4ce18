//! Two frozen-decoder settings of one bundle timed against each other in one process: blocks of
//! calls alternate between the two, so that the machine's drift hits both alike, and the
//! median of the blocks' time ratios (B over A) is printed per batch size.
//!
//! `cargo run --release --example decode_ab [BUNDLE] [ROUNDS] [BATCHES]` with `DECODE_A` and
//! `DECODE_B` each a comma list of `prior=f16|f32` and `mlp=f16|f32` (unset: the defaults;
//! `MiadNet::with_prior_precision`, `with_mlp_precision`),
//! e.g. `DECODE_A=prior=f32 DECODE_B=prior=f16 decode_ab models/default 12 1,8`.

use std::time::Instant;

use candle_core::{Device, Tensor};
use fc4dfs::bundle::model::ModelBundle;
use fc4dfs::nn::decoders::MeshDecoder;
use fc4dfs::pipeline::BundleGenerator;

#[path = "support/panel_settings.rs"]
mod panel_settings;
use panel_settings::with_settings;

#[global_allocator]
static ALLOCATOR: fc4dfs::alloc::LineAligned = fc4dfs::alloc::LineAligned;

/// Calls per block (the first two of each block untimed: they refill the caches).
const BLOCK: usize = 12;

/// The bundle's generator with the settings of environment variable `var` applied.
fn generator(dir: &std::path::Path, var: &str) -> anyhow::Result<BundleGenerator> {
    Ok(BundleGenerator::new(with_settings(
        ModelBundle::load(dir)?,
        var,
    )?)?)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::Path::new(args.first().map_or("models/default", String::as_str));
    let rounds: usize = args.get(1).map_or(Ok(10), |r| r.parse())?;
    let batches: Vec<usize> = args
        .get(2)
        .map_or("1,8", String::as_str)
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let sides = [generator(dir, "DECODE_A")?, generator(dir, "DECODE_B")?];
    let template = &sides[0].bundle().topology.template.vertices;
    let lm = fc4dfs::mesh::gather_points(template, &sides[0].bundle().topology.landmarks);
    let norm = &sides[0].bundle().normalizer;
    let lm0 = Tensor::from_vec(norm.normalize_flat(&lm), (lm.len(), 3), &Device::Cpu)?;
    let features = [
        sides[0].identity_features(template)?,
        sides[1].identity_features(template)?,
    ];
    for b in batches {
        let d = Tensor::randn(0f32, 0.02, (b, lm.len(), 3), &Device::Cpu)?;
        let (mut ratios, mut ms) = (Vec::new(), [Vec::new(), Vec::new()]);
        for round in 0..rounds {
            let mut block = [0.0; 2];
            // alternate which side goes first
            for side in [round % 2, 1 - round % 2] {
                let decoder: &dyn MeshDecoder = sides[side].bundle().decoder.as_dyn();
                let mut total = 0.0;
                for call in 0..BLOCK {
                    let t = Instant::now();
                    std::hint::black_box(decoder.decode(&features[side], &d, &lm0)?);
                    if call >= 2 {
                        total += t.elapsed().as_secs_f64();
                    }
                }
                block[side] = total * 1e3 / ((BLOCK - 2) * b) as f64;
                ms[side].push(block[side]);
            }
            ratios.push(block[1] / block[0]);
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let below = ratios.iter().filter(|&&r| r < 1.0).count();
        println!(
            "batch {b}: A {:.3} ms/frame, B {:.3} (medians); B/A median {:.3}, range {:.3}-{:.3}, B faster in {below} of {rounds}",
            median(&mut ms[0]),
            median(&mut ms[1]),
            median(&mut ratios.clone()),
            ratios.iter().cloned().fold(f64::INFINITY, f64::min),
            ratios.iter().cloned().fold(0.0, f64::max),
        );
    }
    Ok(())
}
