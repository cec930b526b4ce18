//! The shipped bundle's decode at several batch sizes, for profiling (`perf record`).
//!
//! `cargo run --release --example decode_profile [BUNDLE] [BATCH SECONDS]`: with a batch and a
//! duration it loops that batch's decode; without, it prints ms/frame at batches 1 to 16 and
//! each one's time per frame over batch 8's, from interleaved rounds (a robust b1/b8 figure).
//! A duration `#N` makes exactly N calls (for instruction counts under callgrind).
//! `FC4DFS_THAWED=1` decodes with the training path (no slot-first up-sampling) to compare;
//! `FC4DFS_PRIOR_ONLY=1` decodes with a `miad-lp`'s linear prior alone; `FC4DFS_MATMUL=1` runs a
//! 2048^3 matmul after each timed call and prints the decode's effective rate (the layers' maths
//! as written) as a share of the matmul's, as `fc4dfs bench` does in `interleaved`;
//! `FC4DFS_PRIOR_F32=1` stores the frozen prior's directions as f32 panels (the default is
//! f16: `MiadNet::with_prior_precision`), to compare the two;
//! `FC4DFS_PANELS_F32=1` keeps the streamed matrices' panels f32 (the default is f16:
//! `MiadNet::with_prior_precision`, `with_mlp_precision`);
//! `FC4DFS_EVICT_MB=N` reads an `N` MB buffer before each timed call of a looped batch (the
//! call then finds its weights out of the cache, as after other work);
//! `FC4DFS_SPANS=1` prints the mean wall time per call of the decode's parts (its `decode.*`
//! trace spans: the MLP, each level, the attention, the output conv, the prior).

#[path = "support/probe.rs"]
mod probe;

use std::time::Instant;

use candle_core::{Device, Tensor};
use fc4dfs::pipeline::BundleGenerator;
use probe::{median, sum};

/// The fc4dfs binary's allocator, so the profile sees its buffers' alignment.
#[global_allocator]
static ALLOCATOR: fc4dfs::alloc::LineAligned = fc4dfs::alloc::LineAligned;

fn main() -> anyhow::Result<()> {
    let spans = std::env::var_os("FC4DFS_SPANS").map(|_| span_times::install());
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args.first().map_or("models/default", String::as_str);
    let mut bundle = fc4dfs::bundle::model::ModelBundle::load(std::path::Path::new(dir))?;
    let mut dense_flops = 0;
    if std::env::var_os("FC4DFS_PANELS_F32").is_some() {
        bundle = bundle.with_decode_precision(fc4dfs::nn::ops::Precision::F32);
    } else if std::env::var_os("FC4DFS_PRIOR_F32").is_some()
        && let fc4dfs::bundle::model::Decoder::Miad(m) = &bundle.decoder
    {
        let m = m
            .clone()
            .with_prior_precision(fc4dfs::nn::ops::Precision::F32);
        bundle.decoder = fc4dfs::bundle::model::Decoder::Miad(m);
    }
    if let fc4dfs::bundle::model::Decoder::Miad(m) = &mut bundle.decoder {
        m.set_frozen(std::env::var_os("FC4DFS_THAWED").is_none());
        dense_flops = m.dense_decode_flops_per_frame();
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
        // `FC4DFS_MATMUL=1`: a 2048^3 matmul after each call, timed apart (the roofline)
        let matmul = std::env::var_os("FC4DFS_MATMUL").is_some();
        let (a, mut decode_s, mut matmul_s) = (
            Tensor::randn(0f32, 1.0, (2048, 2048), &Device::Cpu)?,
            0.0,
            0.0,
        );
        let evict: Vec<f32> = vec![1.0; evict_floats()];
        while t.elapsed().as_secs_f64() < secs && calls < max_calls {
            std::hint::black_box(sum(&evict));
            let c = Instant::now();
            std::hint::black_box(decoder.decode(&features, &d, &lm0)?);
            decode_s += c.elapsed().as_secs_f64();
            calls += 1;
            if matmul {
                let m = Instant::now();
                std::hint::black_box(a.matmul(&a)?);
                matmul_s += m.elapsed().as_secs_f64();
            }
        }
        let ms = decode_s * 1e3 / (calls * b) as f64;
        eprintln!("batch {b}: {calls} calls, {ms:.3} ms/frame");
        if let Some(spans) = &spans {
            span_times::print(spans, calls);
        }
        if matmul {
            let mm = 2.0 * 2048f64.powi(3) * calls as f64 / matmul_s / 1e9;
            let dense = dense_flops as f64 / (ms * 1e6);
            eprintln!(
                "matmul {mm:.1} GFLOP/s, decode {dense:.1} dense GFLOP/s: {:.1}%",
                100.0 * dense / mm
            );
        }
        return Ok(());
    }
    // rounds of one block per batch size, interleaved so that the machine's drift hits every
    // size alike; each size's ratio to batch 8 is taken within a round
    let batches = [1, 2, 4, 8, 16];
    let inputs: Vec<Tensor> = batches
        .iter()
        .map(|&b| delta(b))
        .collect::<Result<_, _>>()?;
    for d in &inputs {
        decoder.decode(&features, d, &lm0)?;
    }
    let rounds = 15;
    let mut ms = vec![Vec::new(); batches.len()];
    for _ in 0..rounds {
        for (i, (&b, d)) in batches.iter().zip(&inputs).enumerate() {
            let calls = 16 / b + 2;
            let t = Instant::now();
            for _ in 0..calls {
                std::hint::black_box(decoder.decode(&features, d, &lm0)?);
            }
            ms[i].push(t.elapsed().as_secs_f64() * 1e3 / (calls * b) as f64);
        }
    }
    let eight = batches.iter().position(|&b| b == 8).unwrap_or(0);
    for (i, b) in batches.iter().enumerate() {
        let ratios = ms[i].iter().zip(&ms[eight]).map(|(a, e)| a / e).collect();
        eprintln!(
            "batch {b:>2}: {:.3} ms/frame, {:.3}x batch 8's (medians of {rounds} interleaved rounds)",
            median(ms[i].clone()),
            median(ratios)
        );
    }
    Ok(())
}

/// `FC4DFS_EVICT_MB`: floats read between timed calls (evicts the cache).
fn evict_floats() -> usize {
    std::env::var("FC4DFS_EVICT_MB")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .map_or(0, |mb| mb << 18)
}

/// A tracing layer that sums the wall time of the decode's `decode.*` spans by name (and level).
mod span_times {
    use std::collections::BTreeMap;
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    use tracing::span::{Attributes, Id};
    use tracing::{Subscriber, field::Field, field::Visit};
    use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
    use tracing_subscriber::registry::LookupSpan;

    pub type Totals = Arc<Mutex<BTreeMap<String, Duration>>>;

    struct Key(String);
    struct Started(Instant);

    struct SpanTimes(Totals);

    struct LevelField(Option<u64>);

    impl Visit for LevelField {
        fn record_u64(&mut self, field: &Field, value: u64) {
            if field.name() == "level" {
                self.0 = Some(value);
            }
        }
        fn record_i64(&mut self, field: &Field, value: i64) {
            self.record_u64(field, value as u64);
        }
        fn record_debug(&mut self, _: &Field, _: &dyn std::fmt::Debug) {}
    }

    impl<S: Subscriber + for<'a> LookupSpan<'a>> Layer<S> for SpanTimes {
        fn on_new_span(&self, attrs: &Attributes<'_>, id: &Id, ctx: Context<'_, S>) {
            let mut level = LevelField(None);
            attrs.record(&mut level);
            let name = attrs.metadata().name();
            let key = match level.0 {
                Some(l) => format!("{name} {l}"),
                None => name.to_string(),
            };
            if let Some(span) = ctx.span(id) {
                span.extensions_mut().insert(Key(key));
            }
        }
        fn on_enter(&self, id: &Id, ctx: Context<'_, S>) {
            if let Some(span) = ctx.span(id) {
                span.extensions_mut().insert(Started(Instant::now()));
            }
        }
        fn on_exit(&self, id: &Id, ctx: Context<'_, S>) {
            let Some(span) = ctx.span(id) else { return };
            let ext = span.extensions();
            if let (Some(Key(key)), Some(Started(t))) = (ext.get::<Key>(), ext.get::<Started>()) {
                let mut totals = self.0.lock().unwrap_or_else(|e| e.into_inner());
                *totals.entry(key.clone()).or_default() += t.elapsed();
            }
        }
    }

    /// Installs the layer (trace level for the decoder's spans only) and returns its totals.
    pub fn install() -> Totals {
        let totals = Totals::default();
        let filter = tracing_subscriber::filter::Targets::new()
            .with_target("fc4dfs::nn::decoders", tracing::Level::TRACE);
        let subscriber =
            tracing_subscriber::registry().with(SpanTimes(totals.clone()).with_filter(filter));
        let _ = tracing::subscriber::set_global_default(subscriber);
        totals
    }

    /// Prints each span's mean ms per call over `calls` decode calls.
    pub fn print(totals: &Totals, calls: usize) {
        let totals = totals.lock().unwrap_or_else(|e| e.into_inner());
        for (key, d) in totals.iter() {
            eprintln!(
                "  {key:<18} {:.3} ms/call",
                d.as_secs_f64() * 1e3 / calls.max(1) as f64
            );
        }
    }
}
