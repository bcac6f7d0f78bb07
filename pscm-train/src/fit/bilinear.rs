//! The bilinear filter's start from the two-stage solution (docs/algorithm.md §5b): its
//! factors fitted to the stage-1 states by alternating least squares, then the horizon
//! predictor refitted on the states the filter itself produces.
//!
//! The two-stage fit gives a consistent estimate `q̂_t` of the predictive state of every
//! training window. The bilinear filter ([`pscm_core::bilinear`]) is fitted to carry one
//! window's state to the next's,
//!
//! `min Σ_t ‖q̂_{t+1} − U_outᵀ((U_qᵀq̂_t) ⊙ (U_oᵀφo_t) ⊙ (U_aᵀφa_t))‖² + λ·Σ‖U‖²`,
//!
//! each factor in turn with the others fixed, a ridge regression in closed form: for a
//! factor `Θ` (`n × R`) of input `u_t` with the other two's product `g_t` and `U_out` fixed,
//! the prediction `U_outᵀ(g_t ⊙ Θᵀu_t)` is linear in `Θ`, and its normal matrix is
//! `N[(s,r),(s',r')] = M[r,r']·Σ_t u_s·g_r·u_s'·g_r'` with `M = U_out·U_outᵀ`: the Gram of the
//! rows `u_t ⊗ g_t` weighted entrywise by M, the right side `Σ_t u_t ⊗ (g_t ⊙ U_out·q̂_{t+1})`.
//! `U_out` is the ridge of `q̂_{t+1}` on `z_t`. The radius ρ is the mean of `‖q̂_t‖`. The
//! factors start as Gaussian draws of the seed, each column scaled to unit RMS output over
//! the data. Alternating least squares lowers the objective at every solve but is not free
//! of local optima; the refinement (BPTT through the filter, [`crate::refine`]) moves every
//! factor from here.

use crate::data::Trajectory;
use crate::fit::model::{Bilinear, Model};
use crate::linalg::rows::{Rows, kron_into, row_of};
use crate::linalg::{LinalgError, gram, ridge, solve_ridge};
use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// What can go wrong in the bilinear filter's fit, in words.
#[derive(Debug, thiserror::Error)]
pub enum BilinearError {
    /// A regression failed.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// Something of the fit is missing or not finite.
    #[error("{what}")]
    Failed {
        /// What, in words.
        what: &'static str,
    },
}

/// Sweeps of alternating least squares over the four factors.
pub const ALS_SWEEPS: usize = 8;

/// Default rank: twice the state dimension.
pub fn default_rank(p: usize) -> usize {
    2 * p
}

/// The stage-1 quantities the fit reads: states and the filter's features of every window,
/// row-aligned, and which rows are their trajectory's last (no successor).
pub struct Inputs<'a> {
    /// `q̂_t` (`N × p`).
    pub q: &'a Mat<f64>,
    /// `φ_o(o_t)` (`N × p_o`).
    pub phi_o: &'a Mat<f64>,
    /// `φ_a(a_t)` (`N × p_a`).
    pub phi_a: &'a Mat<f64>,
    /// Rows whose next row is not the same trajectory's next step, ascending.
    pub last: &'a [usize],
}

/// The rows `rows` of `x`, in that order.
fn gather(x: &Mat<f64>, rows: &[usize]) -> Mat<f64> {
    Mat::from_fn(rows.len(), x.ncols(), |i, j| x[(rows[i], j)])
}

/// `y_t = Θᵀx_t` for every row.
fn apply(x: &Mat<f64>, theta: &Mat<f64>) -> Mat<f64> {
    x * theta
}

/// Scales each column of `theta` so that `x·theta` has unit RMS over the rows.
fn unit_rms(x: &Mat<f64>, theta: &mut Mat<f64>) {
    let y = apply(x, theta);
    let n = y.nrows().max(1) as f64;
    for r in 0..theta.ncols() {
        let rms = ((0..y.nrows()).map(|t| y[(t, r)].powi(2)).sum::<f64>() / n).sqrt();
        if rms > 0.0 && rms.is_finite() {
            for s in 0..theta.nrows() {
                theta[(s, r)] /= rms;
            }
        }
    }
}

/// The least-squares factor `Θ` (`n × R`) of inputs `u` (`N × n`), given the other two
/// factors' product `g` (`N × R`), `U_out` (`R × p`) and the targets `y` (`N × p`).
fn solve_factor(
    u: &Mat<f64>,
    g: &Mat<f64>,
    u_out: &Mat<f64>,
    y: &Mat<f64>,
    lambda: f64,
    what: &str,
) -> Result<Mat<f64>, BilinearError> {
    let (n, r, len) = (u.ncols(), g.ncols(), u.nrows());
    // K = Σ_t (u_t ⊗ g_t)(u_t ⊗ g_t)ᵀ, then N = K ∘ (1 ⊗ M), M = U_out·U_outᵀ
    let rows = Rows::from_fn(n * r, len, |t, out| {
        kron_into(&row_of(u, t), &row_of(g, t), out)
    });
    let mut k = gram(&rows);
    let m = u_out * u_out.transpose();
    for i in 0..n * r {
        for j in 0..n * r {
            k[(i, j)] *= m[(i % r, j % r)];
        }
    }
    // b = Σ_t u_t ⊗ (g_t ⊙ U_out·y_t)
    let w = y * u_out.transpose();
    let mut b = Mat::<f64>::zeros(n * r, 1);
    for t in 0..len {
        for s in 0..n {
            let us = u[(t, s)];
            for c in 0..r {
                b[(s * r + c, 0)] += us * g[(t, c)] * w[(t, c)];
            }
        }
    }
    let theta = solve_ridge(k, b, lambda, what)?;
    Ok(Mat::from_fn(n, r, |s, c| theta[(s * r + c, 0)]))
}

/// The entrywise product of two `N × R` matrices.
fn hadamard(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] * b[(i, j)])
}

/// The factors and radius of a rank-`rank` bilinear filter fitted to the stage-1 states
/// by [`ALS_SWEEPS`] sweeps of alternating least squares (the module's equations), every
/// draw from `seed`.
pub fn fit(x: &Inputs<'_>, rank: usize, lambda: f64, seed: u64) -> Result<Bilinear, BilinearError> {
    let n = x.q.nrows();
    let p = x.q.ncols();
    let mut is_last = vec![false; n];
    for &r in x.last {
        if let Some(v) = is_last.get_mut(r) {
            *v = true;
        }
    }
    let from: Vec<usize> = (0..n).filter(|&r| !is_last[r] && r + 1 < n).collect();
    let to: Vec<usize> = from.iter().map(|r| r + 1).collect();
    if from.is_empty() {
        return Err(BilinearError::Failed {
            what: "the bilinear filter needs two consecutive training windows in one trajectory, and the data has none (longer trajectories, or a smaller --past or --horizon)",
        });
    }
    let q = gather(x.q, &from);
    let o = gather(x.phi_o, &from);
    let a = gather(x.phi_a, &from);
    let y = gather(x.q, &to);
    let radius = (0..n)
        .map(|t| (0..p).map(|j| x.q[(t, j)].powi(2)).sum::<f64>().sqrt())
        .sum::<f64>()
        / n as f64;

    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb111_ea00);
    let mut draw = |rows: usize| -> Mat<f64> {
        Mat::from_fn(rows, rank, |_, _| StandardNormal.sample(&mut rng))
    };
    let (mut u_q, mut u_o, mut u_a) = (draw(p), draw(o.ncols()), draw(a.ncols()));
    unit_rms(&q, &mut u_q);
    unit_rms(&o, &mut u_o);
    unit_rms(&a, &mut u_a);
    let out_of =
        |u_q: &Mat<f64>, u_o: &Mat<f64>, u_a: &Mat<f64>| -> Result<Mat<f64>, BilinearError> {
            let z = hadamard(&hadamard(&apply(&q, u_q), &apply(&o, u_o)), &apply(&a, u_a));
            Ok(ridge(
                &Rows::of(&z),
                &Rows::of(&y),
                lambda,
                "bilinear U_out",
            )?)
        };
    let mut u_out = out_of(&u_q, &u_o, &u_a)?;
    for _ in 0..ALS_SWEEPS {
        let g = hadamard(&apply(&o, &u_o), &apply(&a, &u_a));
        u_q = solve_factor(&q, &g, &u_out, &y, lambda, "bilinear U_q")?;
        let g = hadamard(&apply(&q, &u_q), &apply(&a, &u_a));
        u_o = solve_factor(&o, &g, &u_out, &y, lambda, "bilinear U_o")?;
        let g = hadamard(&apply(&q, &u_q), &apply(&o, &u_o));
        u_a = solve_factor(&a, &g, &u_out, &y, lambda, "bilinear U_a")?;
        u_out = out_of(&u_q, &u_o, &u_a)?;
    }
    let flat = |m: &Mat<f64>| crate::linalg::rows::row_major(m);
    let b = Bilinear {
        rank,
        u_q: flat(&u_q),
        u_o: flat(&u_o),
        u_a: flat(&u_a),
        u_out: flat(&u_out),
        radius,
    };
    for (what, v) in [
        (
            "the bilinear filter's U_q is not finite (the data or λ give an ill-posed regression: raise --lambda)",
            &b.u_q,
        ),
        (
            "the bilinear filter's U_o is not finite (the data or λ give an ill-posed regression: raise --lambda)",
            &b.u_o,
        ),
        (
            "the bilinear filter's U_a is not finite (the data or λ give an ill-posed regression: raise --lambda)",
            &b.u_a,
        ),
        (
            "the bilinear filter's U_out is not finite (the data or λ give an ill-posed regression: raise --lambda)",
            &b.u_out,
        ),
    ] {
        if v.iter().any(|x| !x.is_finite()) {
            return Err(BilinearError::Failed { what });
        }
    }
    if !(radius.is_finite() && radius > 0.0) {
        return Err(BilinearError::Failed {
            what: "the bilinear filter's radius is not positive: the stage-1 states are all zero",
        });
    }
    Ok(b)
}

/// The states `model`'s filter (the core's, in f64) reaches at every window `(i, t)` of
/// `index` along `train` (trajectory `i` filtered from `q_0` through its steps `0..t`), as
/// an `N × p` matrix: what the horizon predictor of a filter that is not the stage-1
/// estimate is fitted on.
pub fn filtered_states(
    model: &Model,
    train: &[&Trajectory],
    index: &[(usize, usize)],
) -> Result<Mat<f64>, BilinearError> {
    let core = model.as_core().map_err(|_| BilinearError::Failed {
        what: "the fitted bilinear model is not one the core accepts (a non-finite tensor)",
    })?;
    let d = model.dims;
    let mut out = Mat::<f64>::zeros(index.len(), d.p);
    let mut row = 0;
    for (i, traj) in train.iter().enumerate() {
        let mut state =
            Box::new(
                pscm_core::HostState::initial(&core).map_err(|_| BilinearError::Failed {
                    what: "the fitted bilinear model's q_0 does not fit the host state",
                })?,
            );
        let len = traj.len(d.d_o);
        for t in 0..len {
            while row < index.len() && index[row] == (i, t) {
                for (j, &v) in state.as_slice().iter().enumerate() {
                    out[(row, j)] = v;
                }
                row += 1;
            }
            if row >= index.len() || index[row].0 != i {
                break;
            }
            pscm_core::step(
                &core,
                &mut *state,
                &traj.act[t * d.d_a..(t + 1) * d.d_a],
                &traj.obs[t * d.d_o..(t + 1) * d.d_o],
            )
            .map_err(|_| BilinearError::Failed {
                what: "the bilinear filter diverged on the training data (a state of norm 0 or not finite): try --filter kbr or another --bilinear-rank",
            })?;
        }
    }
    if row != index.len() {
        return Err(BilinearError::Failed {
            what: "the bilinear filter's states: the training windows are not in trajectory order (an internal error)",
        });
    }
    Ok(out)
}
