//! How fast this machine re-reads a buffer by its size: the caches a decode's working set fits
//! in, and the memory bandwidth a batch-1 decode's streamed matrices are read at.
//!
//! `cargo run --release --example cache_probe [THREADS]` (default: the available cores): for
//! buffers of 1 to 64 MB, the median bandwidth of summing the same buffer again and again on
//! one thread, then on `THREADS` threads at once, each its own buffer of that size (their total
//! bandwidth). A buffer that fits the caches reads at the cache's speed; past them, at the
//! memory's.

#[path = "support/probe.rs"]
mod probe;

use std::sync::Barrier;
use std::time::Instant;

use probe::{median, sum};

/// Buffer sizes probed, in MB.
const SIZES_MB: [usize; 10] = [1, 2, 4, 6, 8, 10, 12, 16, 24, 64];

/// Bytes summed per size and thread (about 0.1 s at cache speed), at least four passes.
const BYTES_PER_SIZE: usize = 2 << 30;

fn main() -> anyhow::Result<()> {
    let threads: usize = match std::env::args().nth(1) {
        Some(t) => t.parse()?,
        None => std::thread::available_parallelism().map_or(1, usize::from),
    };
    println!("buffer   1 thread   {threads} threads at once (total)");
    for mb in SIZES_MB {
        let one = read_gb_s(mb, 1);
        let all = read_gb_s(mb, threads);
        println!("{mb:>3} MB  {one:>6.1} GB/s  {all:>6.1} GB/s");
    }
    Ok(())
}

/// Total GB/s of `threads` threads each summing its own `mb` MB buffer, passes after the first
/// (which brings it in); each thread's figure is the median of its passes.
fn read_gb_s(mb: usize, threads: usize) -> f64 {
    let floats = mb << 18;
    let passes = (BYTES_PER_SIZE / (mb << 20)).max(4);
    let start = Barrier::new(threads);
    let per_thread: Vec<f64> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let start = &start;
                scope.spawn(move || {
                    let buffer = vec![t as f32 + 1.0; floats];
                    std::hint::black_box(sum(&buffer));
                    start.wait();
                    let times = (0..passes)
                        .map(|_| {
                            let t = Instant::now();
                            std::hint::black_box(sum(&buffer));
                            t.elapsed().as_secs_f64()
                        })
                        .collect();
                    (floats * 4) as f64 / median(times) / 1e9
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(f64::NAN))
            .collect()
    });
    per_thread.iter().sum()
}
