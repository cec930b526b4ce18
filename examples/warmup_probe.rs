//! How fast a small dense product runs right after other kinds of work: whether the core's
//! 256-bit vector unit, idle for a while, slows the first kernel that needs it.
//!
//! `cargo run --release --example warmup_probe [ROUNDS]` (default 300): level 4's product at
//! batch 1 (`27 x 1792` by `1792 x 128`, `gemm` on this thread), timed right after 2 ms of:
//! nothing (back to back), integer work, 256-bit FMAs on registers, 128-bit float adds over a
//! 64 KB buffer, or a sleep. None of them touches the product's operands, so the caches hold
//! them alike; the median of each.

use std::time::{Duration, Instant};

#[path = "support/probe.rs"]
mod probe;

use probe::median;

/// Level 4's decoder conv at batch 1: rows, inner size, output columns.
const SHAPE: (usize, usize, usize) = (27, 1792, 128);

/// How long each kind of work runs before a timed product.
const PAUSE: Duration = Duration::from_millis(2);

fn main() -> anyhow::Result<()> {
    let rounds: usize = std::env::args().nth(1).map_or(Ok(300), |r| r.parse())?;
    let (m, k, n) = SHAPE;
    let (a, b) = (vec![0.5f32; m * k], vec![0.25f32; k * n]);
    let mut c = vec![0f32; m * n];
    let small = vec![1f32; 16 << 10];
    let kinds: [(&str, &dyn Fn()); 5] = [
        ("back to back", &|| {}),
        ("integer work", &|| integer_work(PAUSE)),
        ("256-bit FMAs", &|| fma_work(PAUSE)),
        ("128-bit adds", &|| narrow_adds(&small, PAUSE)),
        ("a sleep", &|| std::thread::sleep(PAUSE)),
    ];
    println!("{m} x {k} x {n} product, ms (median of {rounds}), after 2 ms of:");
    for (name, pause) in kinds {
        let times = (0..rounds)
            .map(|_| {
                pause();
                let t = Instant::now();
                product(&a, &b, &mut c, SHAPE);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        println!("{name:>14}: {:.3}", median(times));
    }
    Ok(())
}

/// `c = a @ b`, row-major, one thread (the call the decoder's few-row levels make).
fn product(a: &[f32], b: &[f32], c: &mut [f32], (m, k, n): (usize, usize, usize)) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    // SAFETY: every index is (i * rs + j * cs) within the three buffers, checked above
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Integer multiply-adds on one register for `d`.
fn integer_work(d: Duration) {
    let t = Instant::now();
    let mut x = 1u64;
    while t.elapsed() < d {
        for _ in 0..1000 {
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        }
    }
    std::hint::black_box(x);
}

/// 256-bit fused multiply-adds on registers for `d` (scalar adds without AVX2 and FMA).
fn fma_work(d: Duration) {
    let t = Instant::now();
    while t.elapsed() < d {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA (detected)
            std::hint::black_box(unsafe { fma_block(1000) });
            continue;
        }
        integer_work(d);
    }
}

/// `n` rounds of ten independent 256-bit FMAs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_block(n: usize) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_set1_ps(1.0); 10];
    let (m, a) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    for _ in 0..n {
        for x in acc.iter_mut() {
            *x = _mm256_fmadd_ps(*x, m, a);
        }
    }
    let mut lanes = [0f32; 8];
    let sum = acc
        .iter()
        .fold(_mm256_setzero_ps(), |s, &x| _mm256_add_ps(s, x));
    // SAFETY: `lanes` holds the eight values stored
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
    lanes[0]
}

/// Sums of a 64 KB buffer (in cache) in the build's baseline vectors, 128-bit, for `d`.
fn narrow_adds(values: &[f32], d: Duration) {
    let t = Instant::now();
    while t.elapsed() < d {
        std::hint::black_box(probe::sum(values));
    }
}
