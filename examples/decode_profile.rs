//! The shipped bundle's decode at several batch sizes, for profiling (`perf record`).
//!
//! `cargo run --release --example decode_profile [BUNDLE] [BATCH SECONDS]`: with a batch and a
//! duration it loops that batch's decode; without, it prints ms/frame at batches 1 to 16.
//! A duration `#N` makes exactly N calls (for instruction counts under callgrind).
//! `FC4DFS_THAWED=1` decodes with the training path (no slot-first up-sampling) to compare;
//! `FC4DFS_PRIOR_ONLY=1` decodes with a `miad-lp`'s linear prior alone.

use std::time::Instant;

use candle_core::{Device, Tensor};
use fc4dfs::pipeline::BundleGenerator;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args.first().map_or("models/default", String::as_str);
    let mut bundle = fc4dfs::bundle::model::ModelBundle::load(std::path::Path::new(dir))?;
    if let fc4dfs::bundle::model::Decoder::Miad(m) = &mut bundle.decoder {
        m.set_frozen(std::env::var_os("FC4DFS_THAWED").is_none());
        eprintln!(
            "frozen {}: {} FLOP/frame",
            m.is_frozen(),
            m.decode_flops_per_frame()
        );
    }
    let generator = BundleGenerator::new(bundle)?;
    let bundle = generator.bundle();
    let template = &bundle.topology.template.vertices;
    let lm = fc4dfs::mesh::gather_points(template, &bundle.topology.landmarks);
    let norm = &bundle.normalizer;
    let lm0 = Tensor::from_vec(norm.normalize_flat(&lm), (lm.len(), 3), &Device::Cpu)?;
    let features = generator.identity_features(template)?;
    // `FC4DFS_PRIOR_ONLY=1`: a miad-lp's linear prior alone (its share of the decode)
    let prior = match &bundle.decoder {
        fc4dfs::bundle::model::Decoder::Miad(m)
            if std::env::var_os("FC4DFS_PRIOR_ONLY").is_some() =>
        {
            m.prior_only()
        }
        _ => None,
    };
    let decoder: &dyn fc4dfs::nn::decoders::MeshDecoder = match prior {
        Some(p) => p,
        None => bundle.decoder.as_dyn(),
    };
    let delta = |b: usize| Tensor::randn(0f32, 0.02, (b, lm.len(), 3), &Device::Cpu);
    if let (Some(b), Some(secs)) = (args.get(1), args.get(2)) {
        // `#N`: exactly N calls (instruction counts under callgrind), else seconds
        let b: usize = b.parse()?;
        let (secs, max_calls) = match secs.strip_prefix('#') {
            Some(n) => (f64::INFINITY, n.parse()?),
            None => (secs.parse()?, usize::MAX),
        };
        let d = delta(b)?;
        let t = Instant::now();
        let mut calls = 0;
        while t.elapsed().as_secs_f64() < secs && calls < max_calls {
            std::hint::black_box(decoder.decode(&features, &d, &lm0)?);
            calls += 1;
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / (calls * b) as f64;
        eprintln!("batch {b}: {calls} calls, {ms:.3} ms/frame");
        return Ok(());
    }
    for b in [1, 2, 4, 8, 16] {
        let d = delta(b)?;
        decoder.decode(&features, &d, &lm0)?;
        let mut times: Vec<f64> = (0..15)
            .map(|_| {
                let t = Instant::now();
                let _ = std::hint::black_box(decoder.decode(&features, &d, &lm0));
                t.elapsed().as_secs_f64() * 1e3 / b as f64
            })
            .collect();
        times.sort_by(f64::total_cmp);
        eprintln!("batch {b:>2}: {:.3} ms/frame (median of 15)", times[7]);
    }
    Ok(())
}
