//! Times the few-row products of a frozen decoder both ways: row-major through `wide_matmul`
//! and as column panels through `panel_matmul`, on the shipped bundle's shapes (the linear
//! prior's two `[100, 20118]` direction matrices, the landmark MLP's `[3456, 256]` output
//! layer; each also as f16 panels) at 1, 2, 4, 8 and 32 rows, alternating the two so that load drifts hit both alike.
//! Each call starts after a pass over 64 MB, so that its matrices stream from memory as they
//! do in a decode (whose levels evict them); `PANEL_BENCH_WARM=1` times back-to-back calls.
//!
//! `cargo run --release --example panel_bench [ROUNDS]` (rayon's pool: `RAYON_NUM_THREADS`).

use std::time::Instant;

use candle_core::{Device, Tensor};
use fc4dfs::nn::ops::{Panels, Precision, Term, panel_matmul, wide_matmul};

/// Mean milliseconds of `f` over `reps` calls; with `evict`, each call timed alone after a
/// pass over that buffer (untimed), so that the matrices come from memory, as in a decode, not
/// from the last call's cache.
fn time_ms(
    reps: usize,
    evict: Option<&[f32]>,
    mut f: impl FnMut() -> anyhow::Result<Tensor>,
) -> anyhow::Result<f64> {
    let mut total = 0.0;
    for _ in 0..reps {
        if let Some(buffer) = evict {
            std::hint::black_box(buffer.iter().sum::<f32>());
        }
        let start = Instant::now();
        std::hint::black_box(f()?);
        total += start.elapsed().as_secs_f64();
    }
    Ok(total * 1e3 / reps as f64)
}

fn main() -> anyhow::Result<()> {
    let rounds: usize = std::env::args().nth(1).map_or(Ok(2), |r| r.parse())?;
    // `PANEL_BENCH_WARM=1`: back-to-back calls, the matrices left in cache
    let evict = match std::env::var_os("PANEL_BENCH_WARM") {
        Some(_) => None,
        None => Some(vec![1f32; 16 << 20]),
    };
    let evict = evict.as_deref();
    let dev = Device::Cpu;
    let (k, n) = (100, 20118);
    let (b1, b2) = (
        Tensor::randn(0f32, 1.0, (k, n), &dev)?,
        Tensor::randn(0f32, 1.0, (k, n), &dev)?,
    );
    let mean = Tensor::randn(0f32, 1.0, (1, n), &dev)?;
    let (p1, p2) = (Panels::from_rows(&b1)?, Panels::from_rows(&b2)?);
    let (h1, h2) = (
        Panels::from_rows_as(&b1, Precision::F16)?,
        Panels::from_rows_as(&b2, Precision::F16)?,
    );
    let (hidden, out) = (256, 3456);
    let w = Tensor::randn(0f32, 1.0, (out, hidden), &dev)?;
    let bias = Tensor::randn(0f32, 1.0, out, &dev)?;
    let pw = Panels::from_linear_weight(&w)?;
    let hw = Panels::from_linear_weight_as(&w, Precision::F16)?;
    println!("rows  prior wide/panels/f16 panels ms   mlp-out wide/panels/f16 panels ms");
    for t in [1usize, 2, 4, 8, 32] {
        let c = Tensor::randn(0f32, 1.0, (t, k), &dev)?;
        let h = Tensor::randn(0f32, 1.0, (t, hidden), &dev)?;
        let reps = 200 / t + 20;
        for _ in 0..rounds {
            let prior_wide = time_ms(reps, evict, || {
                let terms = [Term::rows(&c, &b1), Term::rows(&c, &b2)];
                Ok(wide_matmul(&terms, &[(1.0, &mean)])?)
            })?;
            let prior_panels = time_ms(reps, evict, || {
                Ok(panel_matmul(&[(&c, &p1), (&c, &p2)], &[(1.0, &mean)])?)
            })?;
            let prior_half = time_ms(reps, evict, || {
                Ok(panel_matmul(&[(&c, &h1), (&c, &h2)], &[(1.0, &mean)])?)
            })?;
            let mlp_wide = time_ms(reps, evict, || {
                Ok(wide_matmul(&[Term::linear(&h, &w)], &[(1.0, &bias)])?)
            })?;
            let mlp_panels = time_ms(reps, evict, || {
                Ok(panel_matmul(&[(&h, &pw)], &[(1.0, &bias)])?)
            })?;
            let mlp_half = time_ms(reps, evict, || {
                Ok(panel_matmul(&[(&h, &hw)], &[(1.0, &bias)])?)
            })?;
            println!(
                "{t:>4}  {prior_wide:>6.3} / {prior_panels:>6.3} / {prior_half:>6.3}        {mlp_wide:>6.3} / {mlp_panels:>6.3} / {mlp_half:>6.3}"
            );
        }
    }
    Ok(())
}
