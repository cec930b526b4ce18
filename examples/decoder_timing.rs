//! Timing of the SpiralConv paths, the MIADNet decode and a decoder training step on a synthetic 6.7k-vertex hierarchy.
//!
//! `cargo run --release --example decoder_timing` prints one line per measurement (medians).
//! `decoder_timing decode N` / `decoder_timing train` loop one workload for profiling.

use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use fc4dfs::nn::decoders::MeshDecoder;
use fc4dfs::nn::decoders::miadnet::{MiadConfig, MiadNet, Variant};
use fc4dfs::nn::spiral_conv::{MeshHierarchy, SpiralConv};
use fc4dfs::train::adam::Adam;
use fc4dfs::train::decoder::{DecoderLoss, FrameBatch, LossConfig, new_adam, train_step};

/// CPU time of this process so far (all threads), from `/proc/self/task/*/schedstat`, in ms.
fn cpu_ms() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    tasks
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .sum::<f64>()
        / 1e6
}

thread_local! {
    /// CPU ms per run of the last `median_ms` call.
    static LAST_CPU_MS: std::cell::Cell<f64> = const { std::cell::Cell::new(f64::NAN) };
}

/// Median wall time in ms of `runs` runs (after a warm-up); the mean CPU time per run is
/// left in [`last_cpu_ms`].
fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let cpu0 = cpu_ms();
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    LAST_CPU_MS.with(|c| c.set((cpu_ms() - cpu0) / runs as f64));
    times.sort_by(|a, b| a.total_cmp(b));
    times[runs / 2]
}

fn last_cpu_ms() -> f64 {
    LAST_CPU_MS.with(|c| c.get())
}

/// Candle's f32 matmul throughput on a 2048^3 product (median of 3).
fn matmul_gflops() -> anyhow::Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (2048, 2048), &Device::Cpu)?;
    let b = Tensor::randn(0f32, 1.0, (2048, 2048), &Device::Cpu)?;
    let ms = median_ms(3, || {
        a.matmul(&b).unwrap();
    });
    Ok(2.0 * 2048f64.powi(3) / (ms * 1e6))
}

/// SpiralConv 32 -> 16 at level 0, batch 16 (the fused kernel; the unfused evaluation orders
/// exist only in the tests of `nn::spiral_conv`).
fn spiral_conv_timings(hierarchy: &MeshHierarchy) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let (batch, v) = (16, hierarchy.level(0).vertex_count());
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
    let conv = SpiralConv::new(vb, hierarchy.level(0).clone(), 32, 16, true)?;
    let x = Var::randn(0f32, 1.0, (batch, v, 32), &dev)?;
    let g = Tensor::randn(0f32, 1.0, (batch, v, 16), &dev)?;
    let fwd = median_ms(7, || {
        conv.forward(x.as_tensor()).unwrap();
    });
    let fwd_cpu = last_cpu_ms();
    let both = median_ms(7, || {
        let y = conv.forward(x.as_tensor()).unwrap();
        (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
    });
    let both_cpu = last_cpu_ms();
    let b = batch as f64;
    println!(
        "spiral_conv 32->16 V={v} B={batch} Fused: forward {:.3} ms/frame (cpu {:.3}), forward+backward {:.3} ms/frame (cpu {:.3}) ({:.1} GFLOP/s fwd)",
        fwd / b,
        fwd_cpu / b,
        both / b,
        both_cpu / b,
        conv.flops_per_frame() as f64 * b / (fwd * 1e6)
    );
    Ok(())
}

struct Workload {
    model: MiadNet,
    vars: VarMap,
    neutral: Tensor,
    lm0: Tensor,
}

impl Workload {
    fn new(
        config: MiadConfig,
        hierarchy: Arc<MeshHierarchy>,
        positions: &[[f32; 3]],
    ) -> anyhow::Result<Self> {
        let (model, vars) = MiadNet::fresh(config, hierarchy)?;
        let neutral: Vec<f32> = positions.iter().flatten().copied().collect();
        let neutral = Tensor::from_vec(neutral, (positions.len(), 3), &Device::Cpu)?;
        let lm0 = Tensor::randn(0f32, 1.0, (68, 3), &Device::Cpu)?;
        Ok(Self {
            model,
            vars,
            neutral,
            lm0,
        })
    }

    fn decode_ms(&self, frames: usize, runs: usize) -> anyhow::Result<f64> {
        let features = self.model.encode(&self.neutral)?;
        let delta = Tensor::randn(0f32, 0.1, (frames, 68, 3), &Device::Cpu)?;
        Ok(median_ms(runs, || {
            self.model.decode(&features, &delta, &self.lm0).unwrap();
        }))
    }

    fn train_setup(&self, frames: usize) -> anyhow::Result<(FrameBatch, DecoderLoss, Adam)> {
        let v = self.model.vertex_count();
        let batch = FrameBatch {
            neutral: self.neutral.reshape((1, v, 3))?,
            lm0: self.lm0.clone(),
            delta_lm: Tensor::randn(0f32, 0.1, (frames, 68, 3), &Device::Cpu)?,
            target_disp: Tensor::randn(0f32, 0.1, (frames, v, 3), &Device::Cpu)?,
        };
        let loss = DecoderLoss::new(&vec![1.0; v], LossConfig::default())?;
        let opt = new_adam(&self.vars, 1e-3)?;
        Ok((batch, loss, opt))
    }

    fn train_ms(&self, frames: usize, runs: usize) -> anyhow::Result<f64> {
        let (batch, loss, mut opt) = self.train_setup(frames)?;
        Ok(median_ms(runs, || {
            train_step(&self.model, &mut opt, &loss, &batch).unwrap();
        }))
    }

    fn report(&self, label: &str) -> anyhow::Result<()> {
        let flops = self.model.decode_flops_per_frame() as f64;
        let features = self.model.encode(&self.neutral)?;
        let encode = median_ms(5, || {
            self.model.encode(&self.neutral).unwrap();
        });
        drop(features);
        println!(
            "{label}: encode {encode:.2} ms/sequence, decoder {:.1} MFLOP/frame",
            flops / 1e6
        );
        for frames in [1usize, 8, 32] {
            let ms = self.decode_ms(frames, 7)?;
            println!(
                "{label}: decode batch {frames}: {:.3} ms/frame (cpu {:.3}) ({:.1} GFLOP/s)",
                ms / frames as f64,
                last_cpu_ms() / frames as f64,
                flops * frames as f64 / (ms * 1e6)
            );
        }
        let ms = self.train_ms(16, 5)?;
        println!(
            "{label}: training step batch 16: {:.2} ms/frame (cpu {:.2}) ({ms:.1} ms/step)",
            ms / 16.0,
            last_cpu_ms() / 16.0
        );
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let (hierarchy, positions) = MeshHierarchy::grid(82, 82, &[15, 14, 9, 9, 7])?;
    let hierarchy = Arc::new(hierarchy);
    let miad = MiadConfig::for_variant(Variant::Miad);
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("decode") => {
            let frames = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(8);
            let w = Workload::new(miad, hierarchy, &positions)?;
            let start = Instant::now();
            while start.elapsed().as_secs() < 20 {
                w.decode_ms(frames, 1)?;
            }
            return Ok(());
        }
        Some("train") => {
            let w = Workload::new(miad, hierarchy, &positions)?;
            let (batch, loss, mut opt) = w.train_setup(16)?;
            let start = Instant::now();
            while start.elapsed().as_secs() < 30 {
                train_step(&w.model, &mut opt, &loss, &batch)?;
            }
            return Ok(());
        }
        _ => {}
    }
    println!(
        "levels {:?}, spiral lengths [15,14,9,9,7], rayon threads {}",
        hierarchy.vertex_counts(),
        rayon::current_num_threads()
    );
    println!(
        "candle f32 matmul 2048^3: {:.1} GFLOP/s (the machine's state during this run)",
        matmul_gflops()?
    );
    spiral_conv_timings(&hierarchy)?;
    Workload::new(miad.clone(), hierarchy.clone(), &positions)?.report("miad")?;
    let small_attention = MiadConfig {
        attention_max_vertices: 128,
        ..miad
    };
    Workload::new(small_attention, hierarchy.clone(), &positions)?
        .report("miad (attention only at <= 128 vertices)")?;
    Workload::new(MiadConfig::for_variant(Variant::S2d), hierarchy, &positions)?.report("s2d")?;
    println!(
        "candle f32 matmul 2048^3 after the run: {:.1} GFLOP/s",
        matmul_gflops()?
    );
    Ok(())
}
