//! Frozen matrices stored as column panels, and the few-row products that stream them (the
//! linear prior's direction matrices and the landmark MLP's output layer at inference).
//!
//! Multiplied by a frame or a few, a `[K, N]` matrix is read once from memory and little else
//! is done with it: the product runs as fast as the matrix streams in. Row-major, a block of
//! output columns reads `K` short runs far apart (the prior's: 2 KB runs 80 KB apart), which
//! the hardware prefetchers follow badly. As panels of [`PANEL`] columns, each panel's
//! `[K, PANEL]` values contiguous and the panels in column order, a block of output columns is
//! one sequential run. The panels are made once: when a frozen model makes its inference
//! operands, or when a frozen model encodes a neutral.
//!
//! Every output value is its bias plus the products in term and `k` order, one fused
//! multiply-add at a time, however many rows are computed together: a frame's result does not
//! depend on the frames decoded beside it, nor on the thread count. A frozen decoder multiplies
//! every frame count from its panels, so a frame's values do not depend on the chunk it is
//! decoded in either.
//!
//! Panels hold f32 values or, made with [`Precision::F16`], IEEE half-precision ones, which
//! stream in half the bytes and widen to f32 exactly before each multiply-add: the products
//! and sums stay f32, only the stored matrix is rounded (to 11 significant bits).

use std::sync::Arc;

use candle_core::{Device, Result, Tensor};
use half::f16;
use rayon::prelude::*;

use super::rows_side_by_side;

/// Columns per panel: one frame's sums of a whole panel fit in eight 8-lane registers.
pub const PANEL: usize = 64;
/// Panels per task: 512 output columns (a 100-row block of the prior's directions is 200 KB).
const PANELS_PER_TASK: usize = 8;
/// Most rows computed together: each panel vector loaded serves up to six frames (six rows
/// of sixteen columns are twelve 8-lane sums, the most that leave registers for the operands).
const ROW_GROUP: usize = 6;
/// A cache line, in bytes: the panels start on one.
const LINE_BYTES: usize = 64;

/// How [`Panels`] store their values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// The values as they are.
    F32,
    /// Rounded to IEEE half precision (relative error at most 2^-11): half the bytes to
    /// stream; the products are still summed in f32.
    F16,
}

impl Precision {
    /// `f32` or `f16`, as [`std::str::FromStr`] reads it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    /// `f32` or `f16`.
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            other => Err(format!("unknown precision {other:?} (expected f32 or f16)")),
        }
    }
}

/// A `[K, N]` matrix as panels of [`PANEL`] columns (the last one zero-padded), each panel
/// `[K, PANEL]` row-major and contiguous, starting on a cache line. Cheap to clone.
#[derive(Clone)]
pub struct Panels {
    data: Arc<Store>,
    start: usize,
    k: usize,
    n: usize,
}

/// The panels' values, with [`LINE_BYTES`] of slack so that they can start on a line.
enum Store {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

/// One panel's `[K, PANEL]` values.
#[derive(Clone, Copy)]
enum Panel<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
}

impl std::fmt::Debug for Panels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Panels")
            .field("k", &self.k)
            .field("n", &self.n)
            .field("precision", &self.precision())
            .finish()
    }
}

impl Panels {
    /// A row-major `[K, N]` matrix (any layout; it is read as its logical values).
    pub fn from_rows(m: &Tensor) -> Result<Self> {
        Self::from_rows_as(m, Precision::F32)
    }

    /// [`Self::from_rows`], the values stored in `precision`. A value too large for it (an f16
    /// above 65,504) is an error, not an infinity.
    pub fn from_rows_as(m: &Tensor, precision: Precision) -> Result<Self> {
        let (k, n) = m.dims2()?;
        let values = m.flatten_all()?.to_vec1::<f32>()?;
        Self::build(k, n, precision, |row, col| values[row * n + col])
    }

    /// A linear layer's weight `W [N, K]` as the panels of `W^T [K, N]`.
    pub fn from_linear_weight(w: &Tensor) -> Result<Self> {
        Self::from_linear_weight_as(w, Precision::F32)
    }

    /// [`Self::from_linear_weight`], the values stored in `precision`.
    pub fn from_linear_weight_as(w: &Tensor, precision: Precision) -> Result<Self> {
        let (n, k) = w.dims2()?;
        let values = w.flatten_all()?.to_vec1::<f32>()?;
        Self::build(k, n, precision, |row, col| values[col * k + row])
    }

    fn build(
        k: usize,
        n: usize,
        precision: Precision,
        value: impl Fn(usize, usize) -> f32,
    ) -> Result<Self> {
        let laid = match precision {
            Precision::F32 => laid_out(k, n, &value, Some).map(|(d, s)| (Store::F32(d), s)),
            Precision::F16 => laid_out(k, n, &value, |v| {
                let h = f16::from_f32(v);
                (h.is_finite() || !v.is_finite()).then_some(h)
            })
            .map(|(d, s)| (Store::F16(d), s)),
        };
        let Some((data, start)) = laid else {
            candle_core::bail!("panels: a value of the [{k}, {n}] matrix overflows {precision:?}");
        };
        Ok(Self {
            data: Arc::new(data),
            start,
            k,
            n,
        })
    }

    /// `(K, N)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    /// How the values are stored.
    pub fn precision(&self) -> Precision {
        match *self.data {
            Store::F32(_) => Precision::F32,
            Store::F16(_) => Precision::F16,
        }
    }

    /// The bytes of the panels' values (what a product streams).
    pub fn bytes(&self) -> usize {
        let size = match self.precision() {
            Precision::F32 => 4,
            Precision::F16 => 2,
        };
        self.count() * self.k * PANEL * size
    }

    fn count(&self) -> usize {
        self.n.div_ceil(PANEL)
    }

    /// Panel `p`'s `[K, PANEL]` values.
    fn panel(&self, p: usize) -> Panel<'_> {
        let len = self.k * PANEL;
        let range = self.start + p * len..self.start + (p + 1) * len;
        match &*self.data {
            Store::F32(d) => Panel::F32(&d[range]),
            Store::F16(d) => Panel::F16(&d[range]),
        }
    }
}

/// The values `value(row, col)` of a `[K, N]` matrix converted by `convert` and laid out as
/// panels in a buffer with a line of slack, and the offset at which the first panel starts on
/// a line; `None` when `convert` refused a value.
fn laid_out<E: Copy + Default>(
    k: usize,
    n: usize,
    value: impl Fn(usize, usize) -> f32,
    convert: impl Fn(f32) -> Option<E>,
) -> Option<(Vec<E>, usize)> {
    let count = n.div_ceil(PANEL);
    let line = LINE_BYTES / std::mem::size_of::<E>();
    let mut data = vec![E::default(); count * k * PANEL + line];
    let start = data.as_ptr().align_offset(LINE_BYTES).min(line);
    for p in 0..count {
        let panel = &mut data[start + p * k * PANEL..start + (p + 1) * k * PANEL];
        let columns = PANEL.min(n - p * PANEL);
        for (row, out) in panel.chunks_exact_mut(PANEL).enumerate() {
            for (c, o) in out[..columns].iter_mut().enumerate() {
                *o = convert(value(row, p * PANEL + c))?;
            }
        }
    }
    Some((data, start))
}

/// `sum_i lhs_i @ M_i + sum_j scale_j * bias_j` as a `[T, N]` tensor: each `lhs_i [T, K_i]`
/// with its matrix `M_i [K_i, N]` as [`Panels`], each bias `[N]` or `[1, N]`. Computed per
/// block of output columns across the threads; no gradient.
pub fn panel_matmul(terms: &[(&Tensor, &Panels)], biases: &[(f32, &Tensor)]) -> Result<Tensor> {
    let Some((first, m0)) = terms.first() else {
        candle_core::bail!("panel matmul: no terms");
    };
    let rows = first.dims2()?.0;
    let n = m0.n;
    for (lhs, m) in terms {
        let (t, k) = lhs.dims2()?;
        if t != rows || m.dims() != (k, n) {
            candle_core::bail!(
                "panel matmul: {:?} @ panels {:?} does not give [{rows}, {n}]",
                lhs.dims(),
                m.dims()
            );
        }
    }
    super::check_bias_widths("panel matmul", biases.iter().map(|(_, b)| *b), n)?;
    let lhs: Vec<Tensor> = terms
        .iter()
        .map(|(l, _)| l.contiguous())
        .collect::<Result<_>>()?;
    let bias: Vec<Tensor> = biases
        .iter()
        .map(|(_, b)| b.contiguous())
        .collect::<Result<_>>()?;
    let guards: Vec<_> = lhs
        .iter()
        .chain(&bias)
        .map(|t| t.storage_and_layout())
        .collect();
    let slices: Vec<&[f32]> = guards
        .iter()
        .map(|(s, l)| super::storage_f32("panel matmul", s, l))
        .collect::<Result<_>>()?;
    let (lhs_data, bias_data) = slices.split_at(terms.len());
    let products: Vec<Product> = terms
        .iter()
        .zip(lhs_data)
        .map(|((_, m), &lhs)| Product { lhs, panels: m })
        .collect();
    let scaled: Vec<(f32, &[f32])> = biases
        .iter()
        .zip(bias_data)
        .map(|((s, _), &d)| (*s, d))
        .collect();
    let kernel = Kernel::detect();
    let count = m0.count();
    let blocks: Vec<Vec<f32>> = (0..count.div_ceil(PANELS_PER_TASK))
        .into_par_iter()
        .map(|task| {
            let p0 = task * PANELS_PER_TASK;
            let panels = p0..(p0 + PANELS_PER_TASK).min(count);
            task_block(kernel, &products, &scaled, rows, n, panels)
        })
        .collect();
    Tensor::from_vec(rows_side_by_side(&blocks, rows), (rows, n), &Device::Cpu)
}

/// One term of a [`panel_matmul`]: its left-hand rows `[T, K]` and its panels.
struct Product<'a> {
    lhs: &'a [f32],
    panels: &'a Panels,
}

/// The instruction set the panel products run in, detected once per call.
#[derive(Debug, Clone, Copy)]
enum Kernel {
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    Scalar,
}

impl Kernel {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
            && is_x86_feature_detected!("f16c")
        {
            return Self::Avx2Fma;
        }
        Self::Scalar
    }

    /// `sums[r] += lhs[r] @ panel` for each of up to [`ROW_GROUP`] rows.
    fn accumulate(self, sums: &mut [[f32; PANEL]], lhs: &[&[f32]], panel: Panel) {
        match (self, panel) {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX2, FMA and F16C (detected)
            (Self::Avx2Fma, Panel::F32(p)) => unsafe { avx2::rows(sums, lhs, p) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above
            (Self::Avx2Fma, Panel::F16(p)) => unsafe { avx2::rows(sums, lhs, p) },
            (Self::Scalar, Panel::F32(p)) => scalar_rows(sums, lhs, p),
            (Self::Scalar, Panel::F16(p)) => scalar_rows(sums, lhs, p),
        }
    }
}

/// A stored panel value, widened to f32 exactly.
trait Element: Copy {
    fn widen(self) -> f32;
}

impl Element for f32 {
    fn widen(self) -> f32 {
        self
    }
}

impl Element for f16 {
    fn widen(self) -> f32 {
        self.to_f32()
    }
}

/// The products without vector instructions: the kernels' fused multiply-adds in their order.
fn scalar_rows<E: Element>(sums: &mut [[f32; PANEL]], lhs: &[&[f32]], panel: &[E]) {
    for (s, l) in sums.iter_mut().zip(lhs) {
        for (m, &x) in panel.chunks_exact(PANEL).zip(*l) {
            for (s, &m) in s.iter_mut().zip(m) {
                *s = x.mul_add(m.widen(), *s);
            }
        }
    }
}

/// Row groups of at most [`ROW_GROUP`] rows, as even as they can be (8 rows: 4 and 4).
fn row_groups(rows: usize) -> impl Iterator<Item = std::ops::Range<usize>> {
    let count = rows.div_ceil(ROW_GROUP).max(1);
    (0..count).map(move |g| g * rows / count..(g + 1) * rows / count)
}

/// Output columns of `panels` for every row, `[rows, width]`.
fn task_block(
    kernel: Kernel,
    products: &[Product],
    biases: &[(f32, &[f32])],
    rows: usize,
    n: usize,
    panels: std::ops::Range<usize>,
) -> Vec<f32> {
    let first_col = panels.start * PANEL;
    let width = (panels.end * PANEL).min(n) - first_col;
    let mut out = vec![0f32; rows * width];
    for p in panels {
        let col0 = p * PANEL;
        let columns = PANEL.min(n - col0);
        let bias = panel_bias(biases, col0, columns);
        for group in row_groups(rows) {
            let mut sums = [bias; ROW_GROUP];
            let sums = &mut sums[..group.len()];
            for product in products {
                let k = product.panels.k;
                let lhs: Vec<&[f32]> = group
                    .clone()
                    .map(|r| &product.lhs[r * k..(r + 1) * k])
                    .collect();
                kernel.accumulate(sums, &lhs, product.panels.panel(p));
            }
            for (r, s) in group.zip(sums.iter()) {
                let at = r * width + col0 - first_col;
                out[at..at + columns].copy_from_slice(&s[..columns]);
            }
        }
    }
    out
}

/// The biases' sum over a panel's columns (zero past the matrix's last column).
fn panel_bias(biases: &[(f32, &[f32])], col0: usize, columns: usize) -> [f32; PANEL] {
    let mut bias = [0f32; PANEL];
    for (scale, b) in biases {
        for (o, &v) in bias.iter_mut().zip(&b[col0..col0 + columns]) {
            *o += scale * v;
        }
    }
    bias
}

/// The panel products in AVX2 with FMA (and F16C to widen half-precision panels): the same
/// fused multiply-adds, in the same order, as the scalar kernel.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use half::f16;

    use super::{Element, LINE_BYTES, PANEL};

    /// Panel rows ahead of the one multiplied whose lines are prefetched.
    const AHEAD: usize = 16;

    /// A stored panel value that loads as eight f32 lanes.
    pub(super) trait Lanes: Element {
        /// Eight values from `p` (unaligned), widened to f32.
        ///
        /// # Safety
        /// `p..p + 8` must be readable and the CPU must have AVX2 and F16C.
        unsafe fn load8(p: *const Self) -> __m256;
    }

    impl Lanes for f32 {
        #[inline(always)]
        unsafe fn load8(p: *const Self) -> __m256 {
            // SAFETY: the caller's contract
            unsafe { _mm256_loadu_ps(p) }
        }
    }

    impl Lanes for f16 {
        #[inline(always)]
        unsafe fn load8(p: *const Self) -> __m256 {
            // SAFETY: the caller's contract; eight f16 are the 16 bytes loaded
            unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p.cast())) }
        }
    }

    /// `sums[r] += lhs[r] @ panel` for each row (one to six rows; more go one at a time).
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) fn rows<E: Lanes>(sums: &mut [[f32; PANEL]], lhs: &[&[f32]], panel: &[E]) {
        match lhs.len().min(sums.len()) {
            1 => one_row(&mut sums[0], lhs[0], panel),
            2 => strips::<E, 2>(sums, lhs, panel),
            3 => strips::<E, 3>(sums, lhs, panel),
            4 => strips::<E, 4>(sums, lhs, panel),
            5 => strips::<E, 5>(sums, lhs, panel),
            6 => strips::<E, 6>(sums, lhs, panel),
            _ => {
                for (s, l) in sums.iter_mut().zip(lhs) {
                    one_row(s, l, panel);
                }
            }
        }
    }

    /// `sums += lhs @ panel` for one row, its 64 sums in eight registers.
    #[target_feature(enable = "avx2,fma,f16c")]
    fn one_row<E: Lanes>(sums: &mut [f32; PANEL], lhs: &[f32], panel: &[E]) {
        let k = lhs.len().min(panel.len() / PANEL);
        let s = sums.as_mut_ptr();
        // SAFETY: every read is of `panel[kk * PANEL..(kk + 1) * PANEL]` or `lhs[kk]` with
        // `kk < k`, or of `sums`; prefetches of addresses past the panel do not fault
        unsafe {
            let mut acc: [__m256; 8] = std::array::from_fn(|v| _mm256_loadu_ps(s.add(8 * v)));
            for kk in 0..k {
                let row = panel.as_ptr().add(kk * PANEL);
                prefetch_row(row.wrapping_add(AHEAD * PANEL));
                let x = _mm256_set1_ps(*lhs.get_unchecked(kk));
                for (v, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(x, E::load8(row.add(8 * v)), *a);
                }
            }
            for (v, a) in acc.iter().enumerate() {
                _mm256_storeu_ps(s.add(8 * v), *a);
            }
        }
    }

    /// `sums[r] += lhs[r] @ panel` for the first `R` rows (`sums` and `lhs` hold at least
    /// `R`), 16 columns at a time: `2R` registers of sums, each panel vector loaded once for
    /// the `R` rows. The first strip prefetches whole panel rows ahead and every strip a
    /// quarter of the next panel (the panels lie in column order, each `K * PANEL` long).
    #[target_feature(enable = "avx2,fma,f16c")]
    fn strips<E: Lanes, const R: usize>(sums: &mut [[f32; PANEL]], lhs: &[&[f32]], panel: &[E]) {
        let (sums, lhs) = (&mut sums[..R], &lhs[..R]);
        let k = lhs
            .iter()
            .map(|l| l.len())
            .fold(panel.len() / PANEL, usize::min);
        let x: [*const f32; R] = std::array::from_fn(|r| lhs[r].as_ptr());
        for col in (0..PANEL).step_by(16) {
            // SAFETY: as in `one_row`, with `col + 16 <= PANEL` and `r < R`
            unsafe {
                let mut acc: [[__m256; 2]; R] = std::array::from_fn(|r| {
                    let s = sums[r].as_ptr().add(col);
                    [_mm256_loadu_ps(s), _mm256_loadu_ps(s.add(8))]
                });
                for kk in 0..k {
                    let row = panel.as_ptr().add(kk * PANEL + col);
                    if col == 0 {
                        prefetch_row(row.wrapping_add(AHEAD * PANEL));
                    }
                    // a quarter of the next panel per strip, so that memory keeps streaming
                    // while the later strips compute from cache
                    let next = row.wrapping_add(k * PANEL);
                    _mm_prefetch::<_MM_HINT_T1>(next.cast());
                    let (m0, m1) = (E::load8(row), E::load8(row.add(8)));
                    for (a, x) in acc.iter_mut().zip(&x) {
                        let x = _mm256_set1_ps(*x.add(kk));
                        a[0] = _mm256_fmadd_ps(x, m0, a[0]);
                        a[1] = _mm256_fmadd_ps(x, m1, a[1]);
                    }
                }
                for (a, s) in acc.iter().zip(sums.iter_mut()) {
                    let s = s.as_mut_ptr().add(col);
                    _mm256_storeu_ps(s, a[0]);
                    _mm256_storeu_ps(s.add(8), a[1]);
                }
            }
        }
    }

    /// Asks for the lines of one panel row (four of f32 values, two of f16).
    #[inline(always)]
    fn prefetch_row<E>(row: *const E) {
        let bytes = PANEL * std::mem::size_of::<E>();
        for line in 0..bytes / LINE_BYTES {
            // SAFETY: a prefetch never faults, whatever the address
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(row.cast::<i8>().wrapping_add(LINE_BYTES * line))
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::{pool, values};

    fn randn(shape: (usize, usize)) -> Tensor {
        Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap()
    }

    /// `sum lhs_i @ m_i + sum s_j b_j` in f64, `[T * N]`.
    fn reference(terms: &[(&Tensor, &Tensor)], biases: &[(f32, &Tensor)]) -> Vec<f64> {
        let (t, n) = (terms[0].0.dim(0).unwrap(), terms[0].1.dim(1).unwrap());
        let mut out = vec![0f64; t * n];
        for (s, b) in biases {
            let b = values(b);
            for (i, o) in out.iter_mut().enumerate() {
                *o += f64::from(*s) * f64::from(b[i % n]);
            }
        }
        for (lhs, m) in terms {
            let (k, lhs, m) = (lhs.dim(1).unwrap(), values(lhs), values(m));
            for (i, o) in out.iter_mut().enumerate() {
                let (r, j) = (i / n, i % n);
                *o += (0..k)
                    .map(|kk| f64::from(lhs[r * k + kk]) * f64::from(m[kk * n + j]))
                    .sum::<f64>();
            }
        }
        out
    }

    fn worst(got: &Tensor, want: &[f64]) -> f64 {
        values(got)
            .iter()
            .zip(want)
            .map(|(&g, &w)| (f64::from(g) - w).abs())
            .fold(0.0, f64::max)
    }

    /// Panel `p`'s values widened to f32.
    fn panel_values(m: &Panels, p: usize) -> Vec<f32> {
        match m.panel(p) {
            Panel::F32(v) => v.to_vec(),
            Panel::F16(v) => v.iter().map(|h| h.to_f32()).collect(),
        }
    }

    /// `m` with every value rounded to f16 and back.
    fn rounded(m: &Tensor) -> Tensor {
        m.to_dtype(candle_core::DType::F16)
            .unwrap()
            .to_dtype(candle_core::DType::F32)
            .unwrap()
    }

    #[test]
    fn panels_hold_the_matrix_by_columns_padded_with_zeros() {
        let m = randn((3, 70));
        for precision in [Precision::F32, Precision::F16] {
            let p = Panels::from_rows_as(&m, precision).unwrap();
            assert_eq!((p.dims(), p.count()), ((3, 70), 2));
            assert_eq!(p.precision(), precision);
            // f16 panels hold each value rounded to the nearest half
            let want = match precision {
                Precision::F32 => m.to_vec2::<f32>().unwrap(),
                Precision::F16 => rounded(&m).to_vec2::<f32>().unwrap(),
            };
            let panels = [panel_values(&p, 0), panel_values(&p, 1)];
            for (row, values) in want.iter().enumerate() {
                for (col, &v) in values.iter().enumerate() {
                    assert_eq!(panels[col / PANEL][row * PANEL + col % PANEL], v);
                }
                // past the last column
                assert!(
                    panels[1][row * PANEL + 6..(row + 1) * PANEL]
                        .iter()
                        .all(|&v| v == 0.0)
                );
            }
            let start = match p.panel(0) {
                Panel::F32(v) => v.as_ptr().align_offset(64),
                Panel::F16(v) => v.as_ptr().align_offset(64),
            };
            assert_eq!(start, 0, "{precision:?} panels start on a line");
        }
        let (full, half) = (
            Panels::from_rows(&m).unwrap(),
            Panels::from_rows_as(&m, Precision::F16).unwrap(),
        );
        assert_eq!(
            (full.bytes(), half.bytes()),
            (2 * 3 * 64 * 4, 2 * 3 * 64 * 2)
        );
        // a linear weight [N, K] is held as its transpose
        let w = randn((70, 3));
        let from_weight = Panels::from_linear_weight(&w).unwrap();
        let from_transpose = Panels::from_rows(&w.t().unwrap()).unwrap();
        assert_eq!(from_weight.dims(), (3, 70));
        assert_eq!(
            panel_values(&from_weight, 1),
            panel_values(&from_transpose, 1)
        );
        let half_weight = Panels::from_linear_weight_as(&w, Precision::F16).unwrap();
        let half_transpose = Panels::from_rows_as(&w.t().unwrap(), Precision::F16).unwrap();
        assert_eq!(
            panel_values(&half_weight, 1),
            panel_values(&half_transpose, 1)
        );
    }

    #[test]
    fn sums_of_products_and_biases_match_a_double_precision_reference() {
        // widths that end mid-panel and span several tasks, odd depths, 1 to 13 rows (every
        // group size of the kernels)
        let shapes = [
            (1, 7, 5, 70),
            (2, 3, 4, 129),
            (3, 100, 2, 1100),
            (4, 1, 9, 64),
            (5, 16, 16, 200),
            (6, 40, 1, 513),
            (9, 33, 17, 650),
            (13, 20, 3, 90),
        ];
        for (t, k1, k2, n) in shapes {
            let (l1, m1, l2, m2) = (
                randn((t, k1)),
                randn((k1, n)),
                randn((t, k2)),
                randn((k2, n)),
            );
            let (b1, b2) = (randn((1, n)), randn((1, n)).flatten_all().unwrap());
            let (p1, p2) = (
                Panels::from_rows(&m1).unwrap(),
                Panels::from_rows(&m2).unwrap(),
            );
            let got = panel_matmul(&[(&l1, &p1), (&l2, &p2)], &[(0.5, &b1), (-2.0, &b2)]).unwrap();
            assert_eq!(got.dims(), &[t, n]);
            let want = reference(&[(&l1, &m1), (&l2, &m2)], &[(0.5, &b1), (-2.0, &b2)]);
            let tolerance = 1e-5 * (k1 + k2) as f64;
            assert!(
                worst(&got, &want) < tolerance,
                "{t}x{k1}+{k2}x{n}: {}",
                worst(&got, &want)
            );
        }
    }

    #[test]
    fn a_rows_result_does_not_depend_on_the_rows_beside_it_or_the_threads() {
        let (lhs, m, b) = (randn((9, 100)), randn((100, 300)), randn((1, 300)));
        for precision in [Precision::F32, Precision::F16] {
            let p = Panels::from_rows_as(&m, precision).unwrap();
            let all = values(&panel_matmul(&[(&lhs, &p)], &[(1.0, &b)]).unwrap());
            for r in 0..9 {
                let row = lhs.narrow(0, r, 1).unwrap();
                let alone = values(&panel_matmul(&[(&row, &p)], &[(1.0, &b)]).unwrap());
                assert_eq!(alone, all[r * 300..(r + 1) * 300], "{precision:?} row {r}");
            }
            for threads in [1, 3] {
                let pooled =
                    pool(threads).install(|| panel_matmul(&[(&lhs, &p)], &[(1.0, &b)]).unwrap());
                assert_eq!(values(&pooled), all, "{precision:?} {threads} threads");
            }
        }
    }

    #[test]
    fn row_groups_cover_every_row_once_in_even_groups() {
        for rows in 1..=40 {
            let groups: Vec<_> = row_groups(rows).collect();
            let sizes: Vec<usize> = groups.iter().map(|g| g.len()).collect();
            assert_eq!(groups.first().map(|g| g.start), Some(0), "{rows}");
            assert_eq!(groups.last().map(|g| g.end), Some(rows), "{rows}");
            assert!(groups.windows(2).all(|w| w[0].end == w[1].start), "{rows}");
            assert_eq!(groups.len(), rows.div_ceil(ROW_GROUP), "{rows}");
            let (lo, hi) = (sizes.iter().min(), sizes.iter().max());
            assert!(hi <= Some(&ROW_GROUP) && hi.zip(lo).is_some_and(|(h, l)| h - l <= 1));
        }
        let eight: Vec<_> = row_groups(8).collect();
        assert_eq!(eight, [0..4, 4..8]);
    }

    #[test]
    fn the_vector_kernel_gives_the_scalar_kernels_bits() {
        // the same fused multiply-adds in the same order: not merely close, identical (f16
        // panels widened exactly, by F16C or by `half`)
        let (k, n) = (37, 200);
        let (lhs, matrix) = (randn((7, k)), randn((k, n)));
        let lhs_values = values(&lhs);
        let bias = values(&randn((1, n)));
        let biases = [(0.5, &bias[..])];
        for precision in [Precision::F32, Precision::F16] {
            let m = Panels::from_rows_as(&matrix, precision).unwrap();
            let products = [Product {
                lhs: &lhs_values,
                panels: &m,
            }];
            let block =
                |kernel, rows| task_block(kernel, &products, &biases, rows, n, 0..m.count());
            let scalar = block(Kernel::Scalar, 7);
            assert_eq!(
                scalar,
                block(Kernel::detect(), 7),
                "{precision:?} {:?}",
                Kernel::detect()
            );
            for rows in 1..=7 {
                let part = block(Kernel::detect(), rows);
                assert_eq!(part, scalar[..rows * n], "{precision:?} {rows} rows");
            }
        }
    }

    #[test]
    fn f16_panels_multiply_the_rounded_matrix_in_f32() {
        // the products of the f16-rounded matrix, summed in f32 (as tight as the f32 panels
        // against the same reference), and within the rounding's bound of the exact matrix
        for (t, k, n) in [(1, 100, 1100), (3, 37, 200), (8, 16, 513), (13, 5, 70)] {
            let (lhs, m, b) = (randn((t, k)), randn((k, n)), randn((1, n)));
            let half = Panels::from_rows_as(&m, Precision::F16).unwrap();
            let got = panel_matmul(&[(&lhs, &half)], &[(1.0, &b)]).unwrap();
            let want = reference(&[(&lhs, &rounded(&m))], &[(1.0, &b)]);
            assert!(worst(&got, &want) < 1e-5 * k as f64, "{t}x{k}x{n}");
            let exact = reference(&[(&lhs, &m)], &[(1.0, &b)]);
            // |x| |m| 2^-11 summed over k bounds each output's rounding error
            let (lhs_abs, m_abs) = (values(&lhs.abs().unwrap()), values(&m.abs().unwrap()));
            for (i, (&g, &e)) in values(&got).iter().zip(&exact).enumerate() {
                let (r, j) = (i / n, i % n);
                let bound: f64 = (0..k)
                    .map(|kk| f64::from(lhs_abs[r * k + kk]) * f64::from(m_abs[kk * n + j]))
                    .sum::<f64>()
                    * 2f64.powi(-11)
                    + 1e-5 * k as f64;
                assert!((f64::from(g) - e).abs() <= bound, "{t}x{k}x{n} at {i}");
            }
        }
    }

    #[test]
    fn a_value_too_large_for_f16_is_an_error_not_an_infinity() {
        let big = Tensor::new(&[[1.0f32, 70000.0], [0.5, -2.0]], &Device::Cpu).unwrap();
        let err = Panels::from_rows_as(&big, Precision::F16).unwrap_err();
        assert!(err.to_string().contains("overflows F16"), "{err}");
        assert!(Panels::from_rows(&big).is_ok());
        let fits = Tensor::new(&[[1.0f32, 65000.0]], &Device::Cpu).unwrap();
        assert!(Panels::from_rows_as(&fits, Precision::F16).is_ok());
    }

    #[test]
    fn precisions_parse_by_name() {
        assert_eq!("f16".parse(), Ok(Precision::F16));
        assert_eq!("f32".parse(), Ok(Precision::F32));
        assert!("bf16".parse::<Precision>().is_err());
    }

    #[test]
    fn misfits_are_errors() {
        let p = Panels::from_rows(&randn((4, 10))).unwrap();
        let q = Panels::from_rows(&randn((4, 11))).unwrap();
        let (x, b) = (randn((2, 4)), randn((1, 10)));
        assert!(panel_matmul(&[], &[]).is_err());
        assert!(panel_matmul(&[(&randn((2, 5)), &p)], &[]).is_err(), "depth");
        assert!(panel_matmul(&[(&x, &p), (&x, &q)], &[]).is_err(), "widths");
        assert!(
            panel_matmul(&[(&x, &p), (&randn((3, 4)), &p)], &[]).is_err(),
            "rows"
        );
        assert!(
            panel_matmul(&[(&x, &p)], &[(1.0, &randn((1, 9)))]).is_err(),
            "bias"
        );
        let f64_lhs = x.to_dtype(candle_core::DType::F64).unwrap();
        assert!(panel_matmul(&[(&f64_lhs, &p)], &[]).is_err(), "dtype");
        assert!(panel_matmul(&[(&x, &p)], &[(1.0, &b)]).is_ok());
    }
}
