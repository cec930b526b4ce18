//! Diagnostic: the least-squares blend weight of a transferred prior on training identities.
//!
//! `cargo run --release --example transfer_blend -- BUNDLE [EVERY]`: the decoder of `BUNDLE`
//! (a `miad-lp` with `prior_transfer`), data `data/ict4d`; with `p` the plain map and `T` the
//! transferred one on each identity's own neutral, `beta* = <D - p, T - p> / |T - p|^2` over
//! 9 frames of every sequence of every `EVERY`-th training identity (default 5).
use std::path::Path;

use candle_core::{Device, Tensor};
use fc4dfs::bundle::model::{Decoder, ModelBundle};
use fc4dfs::data::{Dataset, Split};
use fc4dfs::nn::decoders::MeshDecoder;
use fc4dfs::nn::decoders::miadnet::LinearPrior;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args.next().unwrap_or_else(|| "models/default".into());
    let every: usize = args.next().unwrap_or_else(|| "5".into()).parse()?;
    let ds = Dataset::open(Path::new("data/ict4d"))?;
    let bundle = ModelBundle::load(Path::new(&dir))?;
    let Decoder::Miad(model) = &bundle.decoder else {
        anyhow::bail!("not a miad decoder");
    };
    let prior = model
        .prior_only()
        .ok_or_else(|| anyhow::anyhow!("no prior"))?;
    let beta = f64::from(
        model
            .config()
            .prior_transfer
            .ok_or_else(|| anyhow::anyhow!("no transfer"))?
            .blend,
    );
    let w =
        candle_core::safetensors::load(Path::new(&dir).join("miadnet.safetensors"), &Device::Cpu)?;
    let get = |n: &str| -> anyhow::Result<Tensor> {
        Ok(w.get(n)
            .ok_or_else(|| anyhow::anyhow!("no {n}"))?
            .to_dtype(candle_core::DType::F32)?)
    };
    let plain = LinearPrior::from_parts(
        [
            get("prior.lm_mean")?,
            get("prior.coef")?,
            get("prior.basis")?,
            get("prior.mesh_mean")?,
        ],
        None,
    )?;
    let norm = bundle.normalizer;
    // the cost of a new face: carrying the map's directions onto it (what encode adds)
    let mut ms = Vec::new();
    for id in 0..5 {
        let n = ds.neutral(id)?;
        let t = Tensor::from_vec(norm.normalize_flat(&n), (1, n.len(), 3), &Device::Cpu)?;
        let started = std::time::Instant::now();
        prior.moved(&t)?;
        ms.push(started.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    println!(
        "carrying the transferred map onto a new face: {:.0} ms (median of 5 faces)",
        ms[2]
    );
    let (mut num, mut den) = (0f64, 0f64);
    let mut last = None;
    for s in ds.split(Split::Train) {
        let id = ds.sequences()[s].identity;
        if id % every != 0 {
            continue;
        }
        if let Some(prev) = last.filter(|&p| p != id) {
            ds.clear_cache(prev);
        }
        last = Some(id);
        let smp = ds.sample(s, 10)?;
        let dev = Device::Cpu;
        let n0 = Tensor::from_vec(
            norm.normalize_flat(&smp.neutral),
            (1, smp.neutral.len(), 3),
            &dev,
        )?;
        let l0 = norm.normalize_flat(&smp.landmarks[0]);
        let lm0 = Tensor::from_vec(l0.clone(), (68, 3), &dev)?;
        let x: Vec<f32> = smp.landmarks[1..]
            .iter()
            .flat_map(|l| {
                norm.normalize_flat(l)
                    .into_iter()
                    .zip(l0.clone())
                    .map(|(a, b)| a - b)
            })
            .collect();
        let x = Tensor::from_vec(x, (9, 68, 3), &dev)?;
        let blended = prior.decode(&prior.encode(&n0)?, &x, &lm0)?;
        let p = plain.decode(&plain.encode(&n0)?, &x, &lm0)?;
        let t = ((&blended - (&p * (1.0 - beta))?)? / beta)?;
        let d: Vec<f32> = smp.frames[1..]
            .iter()
            .flat_map(|f| {
                f.iter()
                    .zip(&smp.neutral)
                    .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]) / norm.scale))
            })
            .collect();
        let d = Tensor::from_vec(d, p.dims(), &dev)?;
        let (r, g) = ((&d - &p)?, (&t - &p)?);
        num += f64::from((&r * &g)?.sum_all()?.to_scalar::<f32>()?);
        den += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
    }
    println!(
        "least-squares blend on training identities (every {every}th): beta* = {:.3}",
        num / den
    );
    Ok(())
}
