//! How fast one thread reads a buffer another thread has just written, against reading its own
//! write: the cost a decode pays when one frame is split over two threads.
//!
//! `cargo run --release --example cross_core_probe [KB] [ROUNDS]` (default 512 KB, 2000
//! rounds): a buffer the size of a batch-1 level's activations is written, then summed, either
//! on the writing thread or on a second thread that waits for it (the two threads spin, so
//! they run on two cores). Prints the median read time and bandwidth of each.

#[path = "support/probe.rs"]
mod probe;

use std::sync::atomic::{AtomicUsize, Ordering};

use probe::{median, sum};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let kb: usize = args.first().map_or(Ok(512), |a| a.parse())?;
    let rounds: usize = args.get(1).map_or(Ok(2000), |a| a.parse())?;
    let floats = kb * 256;
    let local = local_reads(floats, rounds);
    let cross = cross_thread_reads(floats, rounds)?;
    for (name, us) in [
        ("its own write (same thread)", local),
        ("the other thread's write", cross),
    ] {
        println!(
            "{kb} KB read after {name}: {us:.1} us, {:.1} GB/s (median of {rounds})",
            (floats * 4) as f64 / (us * 1e3)
        );
    }
    Ok(())
}

/// Median microseconds to sum `floats` values just written by the same thread.
fn local_reads(floats: usize, rounds: usize) -> f64 {
    let mut buffer = vec![0f32; floats];
    let mut times = Vec::with_capacity(rounds);
    for round in 0..rounds {
        buffer.fill(round as f32);
        let t = Instant::now();
        std::hint::black_box(sum(&buffer));
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    median(times)
}

/// Median microseconds for a second thread to sum `floats` values the first has just written.
fn cross_thread_reads(floats: usize, rounds: usize) -> anyhow::Result<f64> {
    // the turn: 2r is the writer's in round r, 2r + 1 the reader's
    let turn = AtomicUsize::new(0);
    let mut buffer = vec![0f32; floats];
    let shared = SharedBuffer(buffer.as_mut_ptr(), floats);
    let times = std::thread::scope(|scope| {
        let reader = scope.spawn(|| {
            let mut times = Vec::with_capacity(rounds);
            for round in 0..rounds {
                wait_for(&turn, 2 * round + 1);
                let t = Instant::now();
                // SAFETY: the writer is waiting for the next turn; nothing writes meanwhile
                std::hint::black_box(sum(unsafe { shared.slice() }));
                times.push(t.elapsed().as_secs_f64() * 1e6);
                turn.store(2 * round + 2, Ordering::Release);
            }
            times
        });
        for round in 0..rounds {
            wait_for(&turn, 2 * round);
            // SAFETY: the reader is waiting for this turn to end; nothing else reads or writes
            unsafe { shared.slice_mut() }.fill(round as f32);
            turn.store(2 * round + 1, Ordering::Release);
        }
        reader.join()
    });
    drop(buffer);
    times
        .map(median)
        .map_err(|_| anyhow::anyhow!("the reader thread panicked"))
}

/// A buffer handed between two threads, one at a time (the turn counter orders the accesses).
#[derive(Clone, Copy)]
struct SharedBuffer(*mut f32, usize);

// SAFETY: only one thread touches the buffer at a time, ordered by the turn counter's
// release/acquire pairs
unsafe impl Send for SharedBuffer {}
// SAFETY: as above
unsafe impl Sync for SharedBuffer {}

impl SharedBuffer {
    /// # Safety
    /// No thread writes the buffer meanwhile.
    unsafe fn slice(&self) -> &[f32] {
        // SAFETY: the caller's promise; pointer and length come from a live Vec
        unsafe { std::slice::from_raw_parts(self.0, self.1) }
    }

    /// # Safety
    /// No other thread reads or writes the buffer meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice_mut(&self) -> &mut [f32] {
        // SAFETY: the caller's promise; pointer and length come from a live Vec
        unsafe { std::slice::from_raw_parts_mut(self.0, self.1) }
    }
}

fn wait_for(turn: &AtomicUsize, value: usize) {
    while turn.load(Ordering::Acquire) != value {
        std::hint::spin_loop();
    }
}
