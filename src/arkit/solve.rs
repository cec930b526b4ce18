//! The bounded least-squares solve behind the ARKit curves: minimise `1/2 w^T G w - b^T w` over
//! `w` in `[0, 1]^n` for a symmetric positive definite `G` (the rig's Gram matrix plus its ridge),
//! by a primal active-set method. Each step factors only the block of the free weights (at most
//! 52 x 52, usually far smaller), and a warm start from the previous frame's active set usually
//! ends the search in one or two steps; see `docs/formats.md` (ARKit curves).
//!
//! No crate fits: the general QP and conic solvers on crates.io (clarabel, osqp) rebuild their
//! own factorisations per problem and are made for thousands of variables, where this problem
//! has 52 and reuses one Gram matrix for every frame.

/// Which bound a weight sits at, or free.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Lower,
    Upper,
    Free,
    /// Held at 0 whatever the gradient (a shape without offsets, e.g. `tongueOut`).
    Pinned,
}

/// A box-constrained quadratic problem's fixed part: `G` (row-major `n x n`, symmetric positive
/// definite on the unpinned weights) and which weights are pinned at 0.
#[derive(Debug, Clone)]
pub struct BoxQp {
    n: usize,
    gram: Vec<f64>,
    pinned: Vec<bool>,
    /// Gradient entries below this are zero (scaled to `G`'s diagonal).
    tolerance: f64,
}

/// One solve's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSolution {
    pub weights: Vec<f64>,
    /// Active-set steps taken.
    pub steps: usize,
    /// False when the step limit was reached (the weights are then feasible but not optimal).
    pub converged: bool,
}

/// Why a problem could not be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QpError {
    #[error("bounded solve: the matrix has {len} entries, not {n} x {n}")]
    Shape { len: usize, n: usize },
    #[error("bounded solve: the matrix holds NaN or infinite values")]
    NotFinite,
    #[error("bounded solve: the matrix is not positive definite on the free weights")]
    NotPositiveDefinite,
}

impl BoxQp {
    /// `gram` row-major `n x n`; `pinned[j]` holds weight `j` at 0.
    pub fn new(n: usize, gram: Vec<f64>, pinned: Vec<bool>) -> Result<Self, QpError> {
        if gram.len() != n * n || pinned.len() != n {
            return Err(QpError::Shape { len: gram.len(), n });
        }
        if gram.iter().any(|x| !x.is_finite()) {
            return Err(QpError::NotFinite);
        }
        let free: Vec<usize> = (0..n).filter(|&j| !pinned[j]).collect();
        if cholesky(&submatrix(&gram, n, &free), free.len()).is_none() {
            return Err(QpError::NotPositiveDefinite);
        }
        let mean_diag =
            free.iter().map(|&j| gram[j * n + j]).sum::<f64>() / free.len().max(1) as f64;
        Ok(Self {
            n,
            gram,
            pinned,
            tolerance: 1e-11 * mean_diag.max(f64::MIN_POSITIVE),
        })
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn gram(&self) -> &[f64] {
        &self.gram
    }

    /// The minimiser for the linear term `b`, started from `warm` (clamped into the box) when given.
    pub fn solve(&self, b: &[f64], warm: Option<&[f64]>) -> BoxSolution {
        let n = self.n;
        let (mut w, mut state) = self.start(warm);
        let max_steps = 4 * n + 20;
        for step in 1..=max_steps {
            let free: Vec<usize> = (0..n).filter(|&j| state[j] == State::Free).collect();
            if !free.is_empty() {
                let Some(z) = self.face_minimiser(b, &w, &free) else {
                    // Cannot happen for a positive definite G; stay feasible and stop.
                    return BoxSolution {
                        weights: w,
                        steps: step,
                        converged: false,
                    };
                };
                if let Some(alpha) = step_to_bounds(&w, &z, &free) {
                    for (k, &j) in free.iter().enumerate() {
                        w[j] += alpha.0 * (z[k] - w[j]);
                    }
                    for &(j, upper) in &alpha.1 {
                        w[j] = if upper { 1.0 } else { 0.0 };
                        state[j] = if upper { State::Upper } else { State::Lower };
                    }
                    continue;
                }
                for (k, &j) in free.iter().enumerate() {
                    w[j] = z[k];
                }
            }
            match self.most_violating(b, &w, &state) {
                Some(j) => state[j] = State::Free,
                None => {
                    return BoxSolution {
                        weights: w,
                        steps: step,
                        converged: true,
                    };
                }
            }
        }
        BoxSolution {
            weights: w,
            steps: max_steps,
            converged: false,
        }
    }

    fn start(&self, warm: Option<&[f64]>) -> (Vec<f64>, Vec<State>) {
        let n = self.n;
        let mut w = vec![0.0; n];
        let mut state = vec![State::Lower; n];
        for j in 0..n {
            if self.pinned[j] {
                state[j] = State::Pinned;
                continue;
            }
            let x = warm
                .and_then(|v| v.get(j))
                .copied()
                .filter(|x| x.is_finite())
                .unwrap_or(0.0);
            (w[j], state[j]) = if x <= 0.0 {
                (0.0, State::Lower)
            } else if x >= 1.0 {
                (1.0, State::Upper)
            } else {
                (x, State::Free)
            };
        }
        (w, state)
    }

    /// The free weights' minimiser with the others held where they are.
    fn face_minimiser(&self, b: &[f64], w: &[f64], free: &[usize]) -> Option<Vec<f64>> {
        let n = self.n;
        let mut rhs: Vec<f64> = free
            .iter()
            .map(|&i| {
                let row = &self.gram[i * n..(i + 1) * n];
                let held: f64 = (0..n)
                    .filter(|j| !free.contains(j))
                    .map(|j| row[j] * w[j])
                    .sum();
                b[i] - held
            })
            .collect();
        let factor = cholesky(&submatrix(&self.gram, n, free), free.len())?;
        cholesky_solve(&factor, free.len(), &mut rhs);
        Some(rhs)
    }

    /// The held weight whose gradient most wants it to move into the box, if any.
    fn most_violating(&self, b: &[f64], w: &[f64], state: &[State]) -> Option<usize> {
        let n = self.n;
        let mut best: Option<(usize, f64)> = None;
        for j in 0..n {
            let grad: f64 = self.gram[j * n..(j + 1) * n]
                .iter()
                .zip(w)
                .map(|(g, x)| g * x)
                .sum::<f64>()
                - b[j];
            let violation = match state[j] {
                State::Lower => -grad,
                State::Upper => grad,
                State::Free | State::Pinned => continue,
            };
            if violation > self.tolerance && best.is_none_or(|(_, v)| violation > v) {
                best = Some((j, violation));
            }
        }
        best.map(|(j, _)| j)
    }
}

/// The longest step `alpha < 1` from `w` toward `z` that stays in the box, and the weights that
/// it puts on a bound (`true`: the upper one); `None` when `z` itself is inside.
#[allow(clippy::type_complexity)]
fn step_to_bounds(w: &[f64], z: &[f64], free: &[usize]) -> Option<(f64, Vec<(usize, bool)>)> {
    let mut alpha = 1.0f64;
    let mut hits: Vec<(usize, bool, f64)> = Vec::new();
    for (k, &j) in free.iter().enumerate() {
        let (limit, upper) = if z[k] < 0.0 {
            (w[j] / (w[j] - z[k]), false)
        } else if z[k] > 1.0 {
            ((1.0 - w[j]) / (z[k] - w[j]), true)
        } else {
            continue;
        };
        let limit = limit.clamp(0.0, 1.0);
        hits.push((j, upper, limit));
        alpha = alpha.min(limit);
    }
    if hits.is_empty() {
        return None;
    }
    let blocking = hits
        .into_iter()
        .filter(|&(_, _, limit)| limit <= alpha + 1e-14)
        .map(|(j, upper, _)| (j, upper))
        .collect();
    Some((alpha, blocking))
}

fn submatrix(gram: &[f64], n: usize, idx: &[usize]) -> Vec<f64> {
    let m = idx.len();
    let mut out = vec![0.0; m * m];
    for (r, &i) in idx.iter().enumerate() {
        for (c, &j) in idx.iter().enumerate() {
            out[r * m + c] = gram[i * n + j];
        }
    }
    out
}

/// Lower Cholesky factor (row-major `m x m`) of a symmetric matrix; `None` if not positive definite.
pub fn cholesky(a: &[f64], m: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; m * m];
    for i in 0..m {
        for j in 0..=i {
            let dot: f64 = (0..j).map(|k| l[i * m + k] * l[j * m + k]).sum();
            let v = a[i * m + j] - dot;
            if i == j {
                if v.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                    return None;
                }
                l[i * m + i] = v.sqrt();
            } else {
                l[i * m + j] = v / l[j * m + j];
            }
        }
    }
    Some(l)
}

/// Solve `L L^T x = rhs` in place.
pub fn cholesky_solve(l: &[f64], m: usize, rhs: &mut [f64]) {
    for i in 0..m {
        let dot: f64 = (0..i).map(|k| l[i * m + k] * rhs[k]).sum();
        rhs[i] = (rhs[i] - dot) / l[i * m + i];
    }
    for i in (0..m).rev() {
        let dot: f64 = (i + 1..m).map(|k| l[k * m + i] * rhs[k]).sum();
        rhs[i] = (rhs[i] - dot) / l[i * m + i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn objective(g: &[f64], b: &[f64], w: &[f64]) -> f64 {
        let n = b.len();
        let mut f = 0.0;
        for i in 0..n {
            for j in 0..n {
                f += 0.5 * w[i] * g[i * n + j] * w[j];
            }
            f -= b[i] * w[i];
        }
        f
    }

    /// Every assignment of each weight to {0, 1, free}: the best feasible face minimiser.
    fn brute_force(g: &[f64], b: &[f64], pinned: &[bool]) -> Vec<f64> {
        let n = b.len();
        let mut best: Option<(f64, Vec<f64>)> = None;
        for code in 0..3usize.pow(n as u32) {
            let mut digits = code;
            let mut w = vec![0.0; n];
            let mut free = Vec::new();
            for (j, wj) in w.iter_mut().enumerate() {
                match digits % 3 {
                    0 => {}
                    1 => *wj = 1.0,
                    _ => free.push(j),
                }
                digits /= 3;
            }
            if free.iter().any(|&j| pinned[j]) || (0..n).any(|j| pinned[j] && w[j] != 0.0) {
                continue;
            }
            if !free.is_empty() {
                let m = free.len();
                let mut rhs: Vec<f64> = free
                    .iter()
                    .map(|&i| {
                        b[i] - (0..n)
                            .filter(|j| !free.contains(j))
                            .map(|j| g[i * n + j] * w[j])
                            .sum::<f64>()
                    })
                    .collect();
                let l = cholesky(&submatrix(g, n, &free), m).unwrap();
                cholesky_solve(&l, m, &mut rhs);
                if rhs.iter().any(|&x| !(-1e-12..=1.0 + 1e-12).contains(&x)) {
                    continue;
                }
                for (k, &j) in free.iter().enumerate() {
                    w[j] = rhs[k];
                }
            }
            let f = objective(g, b, &w);
            if best.as_ref().is_none_or(|(bf, _)| f < *bf) {
                best = Some((f, w));
            }
        }
        best.unwrap().1
    }

    /// A random positive definite `B^T B` with correlated columns, and a `b` whose optimum
    /// mixes free weights and both bounds.
    fn problem(rng: &mut rand_chacha::ChaCha8Rng, n: usize) -> (Vec<f64>, Vec<f64>) {
        let rows = n + 3;
        let basis: Vec<f64> = (0..rows * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut g = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                g[i * n + j] = (0..rows).map(|r| basis[r * n + i] * basis[r * n + j]).sum();
            }
            g[i * n + i] += 1e-3;
        }
        let target: Vec<f64> = (0..n).map(|_| rng.random_range(-0.8..1.8)).collect();
        let b: Vec<f64> = (0..n)
            .map(|i| {
                (0..n).map(|j| g[i * n + j] * target[j]).sum::<f64>() + rng.random_range(-0.2..0.2)
            })
            .collect();
        (g, b)
    }

    #[test]
    fn matches_brute_force_on_small_problems() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for trial in 0..300 {
            let n = 1 + trial % 6;
            let (g, b) = problem(&mut rng, n);
            let pinned: Vec<bool> = (0..n).map(|j| trial % 5 == 0 && j == 0).collect();
            let qp = BoxQp::new(n, g.clone(), pinned.clone()).unwrap();
            let expected = brute_force(&g, &b, &pinned);
            let warm: Vec<f64> = (0..n).map(|_| rng.random_range(-0.5..1.5)).collect();
            for start in [None, Some(warm.as_slice())] {
                let got = qp.solve(&b, start);
                assert!(got.converged, "trial {trial}");
                for (j, (g, e)) in got.weights.iter().zip(&expected).enumerate() {
                    assert!(
                        (g - e).abs() < 1e-8,
                        "trial {trial} weight {j}: {g} vs brute force {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn interior_optimum_is_the_plain_solution_and_pins_hold() {
        let g = vec![2.0, 0.5, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 1.0];
        let b = vec![1.2, 0.65, 5.0];
        let qp = BoxQp::new(3, g, vec![false, false, true]).unwrap();
        let s = qp.solve(&b, None);
        assert!((s.weights[0] - 0.5).abs() < 1e-12 && (s.weights[1] - 0.4).abs() < 1e-12);
        assert_eq!(s.weights[2], 0.0);
    }

    #[test]
    fn bad_matrices_are_refused() {
        assert!(matches!(
            BoxQp::new(2, vec![1.0; 3], vec![false; 2]),
            Err(QpError::Shape { .. })
        ));
        assert_eq!(
            BoxQp::new(2, vec![1.0, 2.0, 2.0, 1.0], vec![false; 2]).unwrap_err(),
            QpError::NotPositiveDefinite
        );
        assert_eq!(
            BoxQp::new(1, vec![f64::NAN], vec![false]).unwrap_err(),
            QpError::NotFinite
        );
    }
}
