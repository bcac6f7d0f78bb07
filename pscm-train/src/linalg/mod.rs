//! Host dense algebra on [`Rows`]: randomised SVD (Halko, Martinsson, Tropp 2011) and ridge
//! regression, both streaming over row chunks and built on faer. [`rows`] holds the streamed
//! matrix itself; this file, the algorithms over it.

pub mod rows;

use crate::linalg::rows::Rows;
use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Errors of the host algebra.
#[derive(Debug, thiserror::Error)]
pub enum LinalgError {
    /// A regularised normal matrix was not positive definite.
    #[error("{what}: the regularised normal matrix is not positive definite (increase λ)")]
    NotPositiveDefinite {
        /// Which regression.
        what: String,
    },
    /// An eigendecomposition did not converge.
    #[error("{what}: eigendecomposition failed")]
    Eigen {
        /// Which decomposition.
        what: String,
    },
}

/// Settings of the randomised SVD.
#[derive(Clone, Copy, Debug)]
pub struct RsvdConfig {
    /// Extra sketch columns beyond the rank (20 in the paper's code).
    pub oversample: usize,
    /// Power iterations (2 in the paper's code).
    pub power_iters: usize,
}

/// Orthonormal basis of the columns of `y` (thin Q of a QR factorisation).
fn orthonormal(y: &Mat<f64>) -> Mat<f64> {
    y.qr().compute_thin_Q()
}

/// Top-`rank` eigenvectors (descending eigenvalues) of the symmetric `g`.
pub(crate) fn top_eigenvectors(
    g: &Mat<f64>,
    rank: usize,
    what: &str,
) -> Result<Mat<f64>, LinalgError> {
    let evd = g
        .self_adjoint_eigen(Side::Lower)
        .map_err(|_| LinalgError::Eigen {
            what: what.to_string(),
        })?;
    let s = evd.S().column_vector();
    let u = evd.U();
    let mut order: Vec<usize> = (0..s.nrows()).collect();
    order.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
    Ok(Mat::from_fn(g.nrows(), rank, |i, j| u[(i, order[j])]))
}

/// Gram matrix `XᵀX = Σ_chunks XᵀX` of the rows (chunk sums added in chunk order).
pub fn gram(x: &Rows<'_>) -> Mat<f64> {
    let mut g = Mat::<f64>::zeros(x.dim, x.dim);
    x.map_chunks(|_, c| c.transpose() * c, |_, part| g += part);
    g
}

/// The sums of the normal equations of `Y ≈ X·W`: `(XᵀX, XᵀY)`, chunk sums added in chunk
/// order.
pub fn normal_equations(x: &Rows<'_>, y: &Rows<'_>) -> (Mat<f64>, Mat<f64>) {
    let mut g = Mat::<f64>::zeros(x.dim, x.dim);
    let mut r = Mat::<f64>::zeros(x.dim, y.dim);
    x.zip_map_chunks(
        y,
        |_, cx, cy| (cx.transpose() * cx, cx.transpose() * cy),
        |_, (dg, dr)| {
            g += dg;
            r += dr;
        },
    );
    (g, r)
}

/// The top-`rank` left singular vectors of the `dim×N` matrix whose columns are the rows of
/// `x` (uncentred), as a `dim×rank` matrix `U` (so `φ = Uᵀx`).
///
/// Randomised range finder: `Y = A·Ω` (Ω Gaussian N×l, l = rank + oversampling), `power_iters`
/// times `Y ← A·Aᵀ·orth(Y)`, then the eigenvectors `E` of `B·Bᵀ = Qᵀ·A·Aᵀ·Q` give `U = Q·E`.
/// When `dim ≤ l` the exact eigenvectors of `A·Aᵀ` are returned instead. `rank` is capped at `dim`.
pub fn left_singular_vectors(
    x: &Rows<'_>,
    rank: usize,
    cfg: RsvdConfig,
    seed: u64,
    what: &str,
) -> Result<Mat<f64>, LinalgError> {
    Ok(range_finder(x, rank, cfg, seed, what, false)?.0)
}

/// [`left_singular_vectors`] `U` and the projected rows `X·U` (`N×rank`) together.
///
/// The last pass of the range finder computes `T = X·Q` chunk by chunk for `B·Bᵀ = TᵀT`; kept
/// (`N×l` doubles, the order of the `N×rank` result), it gives `X·U = X·Q·E = T·E` without
/// another pass over `x` — a pass that, for random features, recomputes every sine and
/// cosine. `T·E` and `X·(Q·E)` agree to rounding.
pub fn project_on_left_singular_vectors(
    x: &Rows<'_>,
    rank: usize,
    cfg: RsvdConfig,
    seed: u64,
    what: &str,
) -> Result<(Mat<f64>, Mat<f64>), LinalgError> {
    let (u, projected) = range_finder(x, rank, cfg, seed, what, true)?;
    let projected = projected.unwrap_or_else(|| x.times(u.as_ref()));
    Ok((u, projected))
}

/// The randomised range finder of [`left_singular_vectors`]; with `project`, also `X·U` from
/// the last pass ([`project_on_left_singular_vectors`]; `None` when `U` is exact, `dim ≤ l`).
fn range_finder(
    x: &Rows<'_>,
    rank: usize,
    cfg: RsvdConfig,
    seed: u64,
    what: &str,
    project: bool,
) -> Result<(Mat<f64>, Option<Mat<f64>>), LinalgError> {
    let rank = rank.min(x.dim);
    let l = rank + cfg.oversample;
    if x.dim <= l {
        return Ok((top_eigenvectors(&gram(x), rank, what)?, None));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Y = A·Ω = Σ_n x_n ω_nᵀ
    // (Ω is drawn chunk by chunk in chunk order, whatever thread multiplies it.)
    let mut y = Mat::<f64>::zeros(x.dim, l);
    x.map_chunks_with(
        |_, count| Mat::<f64>::from_fn(count, l, |_, _| StandardNormal.sample(&mut rng)),
        |_, c, omega| c.transpose() * &omega,
        |_, part| y += part,
    );
    let mut q = orthonormal(&y);
    for _ in 0..cfg.power_iters {
        // Y = A·Aᵀ·Q = Σ_chunks Xᵀ(X·Q)
        let mut y = Mat::<f64>::zeros(x.dim, l);
        x.map_chunks(
            |_, c| {
                let t = c * &q;
                c.transpose() * &t
            },
            |_, part| y += part,
        );
        q = orthonormal(&y);
    }
    // B·Bᵀ = Σ_chunks TᵀT, T = X·Q (kept with `project`)
    let mut bbt = Mat::<f64>::zeros(l, l);
    let mut t_all = project.then(|| Mat::<f64>::zeros(x.len, l));
    x.map_chunks(
        |_, c| {
            let t = c * &q;
            (t.transpose() * &t, t)
        },
        |start, (part, t)| {
            bbt += part;
            if let Some(all) = t_all.as_mut() {
                all.as_mut().subrows_mut(start, t.nrows()).copy_from(&t);
            }
        },
    );
    let e = top_eigenvectors(&bbt, rank, what)?;
    Ok((&q * &e, t_all.map(|t| &t * &e)))
}

/// Ridge regression without intercept, `W = (XᵀX + λI)⁻¹XᵀY` (λ not scaled by N), as a
/// `dim(x)×dim(y)` matrix so that `ŷ = Wᵀx`.
pub fn ridge(x: &Rows<'_>, y: &Rows<'_>, lambda: f64, what: &str) -> Result<Mat<f64>, LinalgError> {
    assert_eq!(x.len, y.len, "ridge `{what}`: row counts differ");
    let (g, r) = normal_equations(x, y);
    solve_ridge(g, r, lambda, what)
}

/// `(G + λI)⁻¹·R` by Cholesky.
pub fn solve_ridge(
    mut g: Mat<f64>,
    r: Mat<f64>,
    lambda: f64,
    what: &str,
) -> Result<Mat<f64>, LinalgError> {
    for i in 0..g.nrows() {
        g[(i, i)] += lambda;
    }
    let llt = g
        .llt(Side::Lower)
        .map_err(|_| LinalgError::NotPositiveDefinite {
            what: what.to_string(),
        })?;
    Ok(llt.solve(&r))
}

/// The sums of a ridge regression `Y ≈ X·W`, kept in whichever form is smaller, for solving at
/// several λ: the primal `(XᵀX + λI)⁻¹XᵀY` (a `dim×dim` system) or, with fewer rows than
/// columns, the dual `Xᵀ(XXᵀ + λI)⁻¹Y` (an `N×N` system; the same `W` for every λ > 0 by
/// the push-through identity, to rounding). With N rows of `dim` columns the primal costs
/// `N·dim²` to build and `dim³/3` per λ; the dual `N²·dim` and `N³/3` — for the recursive
/// path on the paper's data (N ≈ 1,900 rows, dim ≈ 4,000) a tenth of the work.
pub enum RidgeSystem {
    /// `XᵀX` and `XᵀY`.
    Primal {
        /// `XᵀX`.
        g: Mat<f64>,
        /// `XᵀY`.
        b: Mat<f64>,
    },
    /// `X`, `XXᵀ` and `Y`.
    Dual {
        /// The rows, stored (`N×dim`).
        x: Mat<f64>,
        /// `XXᵀ` (`N×N`).
        k: Mat<f64>,
        /// The targets (`N×m`).
        y: Mat<f64>,
    },
}

impl RidgeSystem {
    /// The system of `Y ≈ X·W` in the smaller form (dual when `N < dim`). Its sums are
    /// combined in chunk order, so the same bits on any number of threads.
    pub fn build(x: &Rows<'_>, y: &Rows<'_>) -> Self {
        assert_eq!(x.len, y.len, "ridge system: row counts differ");
        if x.len >= x.dim {
            let (g, b) = normal_equations(x, y);
            return RidgeSystem::Primal { g, b };
        }
        let x = x.collect();
        let y = y.collect();
        // XXᵀ by blocks of rows: K[block, :] = X_block·Xᵀ.
        let mut k = Mat::<f64>::zeros(x.nrows(), x.nrows());
        let xt = x.transpose();
        Rows::of(&x).map_chunks(
            |_, c| c * xt,
            |start, part| k.as_mut().subrows_mut(start, part.nrows()).copy_from(&part),
        );
        RidgeSystem::Dual { x, k, y }
    }

    /// `W` at `lambda` (λ not scaled by N), by Cholesky.
    pub fn solve(&self, lambda: f64, what: &str) -> Result<Mat<f64>, LinalgError> {
        match self {
            RidgeSystem::Primal { g, b } => solve_ridge(g.clone(), b.clone(), lambda, what),
            RidgeSystem::Dual { x, k, y } => {
                let alpha = solve_ridge(k.clone(), y.clone(), lambda, what)?;
                Ok(x.transpose() * alpha)
            }
        }
    }
}

/// `Wᵀx` for one sample.
pub fn apply_t(w: MatRef<'_, f64>, x: &[f64], out: &mut [f64]) {
    out.iter_mut().for_each(|o| *o = 0.0);
    for (i, &xi) in x.iter().enumerate() {
        if xi != 0.0 {
            for (j, o) in out.iter_mut().enumerate() {
                *o += xi * w[(i, j)];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::rows::Rows;

    #[test]
    fn rsvd_matches_exact_subspace_on_low_rank_data() {
        // A rank-3 matrix of 500 samples in 60 dimensions plus tiny noise.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let basis = Mat::<f64>::from_fn(60, 3, |_, _| StandardNormal.sample(&mut rng));
        let coef = Mat::<f64>::from_fn(500, 3, |_, _| StandardNormal.sample(&mut rng));
        let x = Mat::<f64>::from_fn(500, 60, |i, j| {
            (0..3).map(|r| coef[(i, r)] * basis[(j, r)]).sum::<f64>()
                + 1e-9 * ((i * 7 + j) % 5) as f64
        });
        let rows = Rows::of(&x);
        let u = left_singular_vectors(
            &rows,
            3,
            RsvdConfig {
                oversample: 5,
                power_iters: 2,
            },
            3,
            "test",
        )
        .unwrap();
        // Projection onto span(U) must reproduce every sample.
        let proj = &x * &u * u.transpose();
        let err = (&proj - &x).norm_l2() / x.norm_l2();
        assert!(err < 1e-8, "relative residual {err}");
        // The projection from the last pass is X·U to rounding, on any thread count.
        let cfg = RsvdConfig {
            oversample: 5,
            power_iters: 2,
        };
        let (u2, xu) = project_on_left_singular_vectors(&rows, 3, cfg, 3, "test").unwrap();
        assert_eq!(u2, u);
        let direct = &x * &u;
        assert!((&xu - &direct).norm_l2() < 1e-12 * direct.norm_l2());
        let xu3 = crate::parallel::with_jobs(3, || {
            project_on_left_singular_vectors(&rows, 3, cfg, 3, "test")
                .unwrap()
                .1
        });
        assert_eq!(xu3, xu);
        // Orthonormal columns.
        let utu = u.transpose() * &u;
        for i in 0..3 {
            for j in 0..3 {
                assert!((utu[(i, j)] - if i == j { 1.0 } else { 0.0 }).abs() < 1e-10);
            }
        }
    }

    /// The dual form (fewer rows than columns) gives the primal's solution to rounding, at
    /// every λ, and the same bits on any number of threads.
    #[test]
    fn the_dual_ridge_system_solves_the_primal_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let x = Mat::<f64>::from_fn(300, 520, |_, _| StandardNormal.sample(&mut rng));
        let y = Mat::<f64>::from_fn(300, 2, |_, _| StandardNormal.sample(&mut rng));
        let dual = RidgeSystem::build(&Rows::of(&x), &Rows::of(&y));
        assert!(matches!(dual, RidgeSystem::Dual { .. }));
        let (g, b) = normal_equations(&Rows::of(&x), &Rows::of(&y));
        for lambda in [1e-3, 1.0, 30.0] {
            let primal = solve_ridge(g.clone(), b.clone(), lambda, "t").unwrap();
            let w = dual.solve(lambda, "t").unwrap();
            let err = (&w - &primal).norm_l2() / primal.norm_l2();
            assert!(err < 1e-9, "λ = {lambda}: {err}");
        }
        let three = crate::parallel::with_jobs(3, || {
            RidgeSystem::build(&Rows::of(&x), &Rows::of(&y))
                .solve(1.0, "t")
                .unwrap()
        });
        assert_eq!(three, dual.solve(1.0, "t").unwrap());
        // More rows than columns: the primal form.
        let tall = Mat::<f64>::from_fn(600, 520, |i, j| ((i * 31 + j * 7) % 11) as f64);
        let tall_y = Mat::<f64>::from_fn(600, 2, |i, _| i as f64);
        assert!(matches!(
            RidgeSystem::build(&Rows::of(&tall), &Rows::of(&tall_y)),
            RidgeSystem::Primal { .. }
        ));
    }

    #[test]
    fn ridge_recovers_linear_map() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let x = Mat::<f64>::from_fn(700, 4, |_, _| StandardNormal.sample(&mut rng));
        let w = Mat::<f64>::from_fn(4, 2, |i, j| (i as f64) - (j as f64) * 0.5);
        let y = &x * &w;
        let what = ridge(&Rows::of(&x), &Rows::of(&y), 1e-9, "test").unwrap();
        assert!((&what - &w).norm_l2() < 1e-8);
    }
}
