//! Local refinement by back-propagation through time (ALGORITHM.md §7).
//!
//! Two-stage regression is consistent but statistically inefficient; it initialises a local
//! optimisation of the k-step forecast loss over the training trajectories,
//!
//! `L = (1/N) Σ_t Σ_{h,c} w_h·s_c²·(W_hᵀ(q_t⊗ψa_t) − ō_t)_{h,c}²`, s_c = obs_scale_c (raw
//! units), w_h = h^α / mean_h(h^α) (α = `horizon_weight_power`, 0: every horizon alike),
//!
//! where q_t runs the filter of §5 from q_0, with respect to W_ex, W_oo, W_h and q_0. The
//! gradient is exact reverse mode through every step, the regularised solve included
//! (`d(G⁻¹) = −G⁻¹·dG·G⁻¹`). The forward pass here keeps every intermediate of the core's step
//! on a tape; a test holds it equal to `pscm_core::step`.

use crate::data::Trajectory;
use crate::fit::model::Model;
use pscm_core::linalg::{cholesky_in_place, cholesky_solve_in_place};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::ops::ControlFlow;

use crate::fit::config::RefineConfig;
use crate::optim::{Schedule, Stepper, Verdict, clip_scale, global_norm};

/// `w_h = h^α / mean_h(h^α)` for h = 1..k.
pub fn horizon_weights(k: usize, power: f64) -> Vec<f64> {
    let raw: Vec<f64> = (1..=k).map(|h| (h as f64).powf(power)).collect();
    let mean = raw.iter().sum::<f64>() / k.max(1) as f64;
    raw.iter().map(|w| w / mean).collect()
}

/// The refined parameter blocks, flattened.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// `W_ex` (`p × p_ξo·p_ξa`).
    pub w_ex: Vec<f64>,
    /// `W_oo` (`p × p_oo·p_a`).
    pub w_oo: Vec<f64>,
    /// `W_h` (`p·p_fa × k·d_o`).
    pub w_h: Vec<f64>,
    /// `q_0` (`p`).
    pub q0: Vec<f64>,
}

impl Params {
    /// The blocks of a model.
    pub fn of(m: &Model) -> Params {
        Params {
            w_ex: m.w_ex.clone(),
            w_oo: m.w_oo.clone(),
            w_h: m.w_h.clone(),
            q0: m.q0.clone(),
        }
    }

    /// Zeros in the shapes of these parameters (a gradient to accumulate into).
    pub fn zeros_like(&self) -> Params {
        Params {
            w_ex: vec![0.0; self.w_ex.len()],
            w_oo: vec![0.0; self.w_oo.len()],
            w_h: vec![0.0; self.w_h.len()],
            q0: vec![0.0; self.q0.len()],
        }
    }

    /// The blocks in a fixed order (for optimisers and norms).
    pub fn blocks_mut(&mut self) -> [&mut Vec<f64>; 4] {
        [&mut self.w_ex, &mut self.w_oo, &mut self.w_h, &mut self.q0]
    }

    /// The blocks in a fixed order.
    pub fn blocks(&self) -> [&Vec<f64>; 4] {
        [&self.w_ex, &self.w_oo, &self.w_h, &self.q0]
    }

    /// Writes the blocks into a model.
    pub fn store(&self, m: &mut Model) {
        m.w_ex.clone_from(&self.w_ex);
        m.w_oo.clone_from(&self.w_oo);
        m.w_h.clone_from(&self.w_h);
        m.q0.clone_from(&self.q0);
    }
}

/// One trajectory, featurised once: the fixed inputs of every step and loss term.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    len: usize,
    /// φ_a(a_t), `T×p_a`.
    phi_a: Vec<f64>,
    /// φ_o(o_t), `T×p_o`.
    phi_o: Vec<f64>,
    /// ψa_t = φ_fa(ā_t) for t + k ≤ T, `T×p_fa` (zero beyond).
    psi_a: Vec<f64>,
    /// ō_t in standardised units, `T×k·d_o` (zero beyond).
    target: Vec<f64>,
}

impl Sequence {
    /// Featurises a trajectory with the model's (fixed) feature maps.
    pub fn new(m: &Model, t: &Trajectory) -> Sequence {
        Self::with_filter_features(m, t, None)
    }

    /// [`Sequence::new`] given the features the model's filter already took along `t`,
    /// `φ_a(a_t)` (`T×p_a`) and `φ_o(o_t)` (`T×p_o`), as a recording filter keeps them:
    /// only ψa and the targets are computed. Features of other lengths than `t`'s are not
    /// these, and are computed afresh.
    pub fn with_features(m: &Model, t: &Trajectory, phi_a: Vec<f64>, phi_o: Vec<f64>) -> Sequence {
        Self::with_filter_features(m, t, Some((phi_a, phi_o)))
    }

    /// The filter's features φ_a(a_t), φ_o(o_t), row-major.
    pub fn filter_features(&self) -> (&[f64], &[f64]) {
        (&self.phi_a, &self.phi_o)
    }

    fn with_filter_features(
        m: &Model,
        t: &Trajectory,
        features: Option<(Vec<f64>, Vec<f64>)>,
    ) -> Sequence {
        let d = m.dims;
        let len = t.len(d.d_o);
        let core = m.as_core().expect("a trained model is consistent");
        let parts = core.parts();
        let given = features.filter(|(a, o)| a.len() == len * d.p_a && o.len() == len * d.p_o);
        let computed = given.is_none();
        let (phi_a, phi_o) =
            given.unwrap_or_else(|| (vec![0.0; len * d.p_a], vec![0.0; len * d.p_o]));
        let mut s = Sequence {
            len,
            phi_a,
            phi_o,
            psi_a: vec![0.0; len * d.p_fa],
            target: vec![0.0; len * d.k * d.d_o],
        };
        for i in 0..len {
            if computed {
                parts.act_map.apply(
                    &t.act[i * d.d_a..(i + 1) * d.d_a],
                    &mut s.phi_a[i * d.p_a..(i + 1) * d.p_a],
                );
                parts.obs_map.apply(
                    &t.obs[i * d.d_o..(i + 1) * d.d_o],
                    &mut s.phi_o[i * d.p_o..(i + 1) * d.p_o],
                );
            }
            if i + d.k <= len {
                parts.fut_act_map.apply(
                    &t.act[i * d.d_a..(i + d.k) * d.d_a],
                    &mut s.psi_a[i * d.p_fa..(i + 1) * d.p_fa],
                );
                for h in 0..d.k {
                    for c in 0..d.d_o {
                        s.target[(i * d.k + h) * d.d_o + c] =
                            (t.obs[(i + h) * d.d_o + c] - m.obs_mean[c]) / m.obs_scale[c];
                    }
                }
            }
        }
        s
    }
}

/// The fixed (not refined) tensors of the filter and the loss weights.
struct Fixed<'a> {
    d: crate::fit::model::DimsRecord,
    u_xa: &'a [f64],
    u_oo: &'a [f64],
    u_xo: &'a [f64],
    u_st: &'a [f64],
    lambda: f64,
    /// Loss weight of each output `(h, c)`: w_h·s_c².
    weight: Vec<f64>,
    /// The model forecasts increments: the loss is on their running sums (the observations).
    integrate: bool,
}

impl<'a> Fixed<'a> {
    fn of(m: &'a Model, cfg: &RefineConfig) -> Fixed<'a> {
        let (k, d_o) = (m.dims.k, m.dims.d_o);
        let wh = horizon_weights(k, cfg.horizon_weight_power);
        Fixed {
            d: m.dims,
            u_xa: &m.u_xa,
            u_oo: &m.u_oo,
            u_xo: &m.u_xo,
            u_st: &m.u_st,
            lambda: m.config.lambda_filter,
            weight: (0..k * d_o)
                .map(|i| wh[i / d_o] * m.obs_scale[i % d_o].powi(2))
                .collect(),
            integrate: m.config.increments,
        }
    }
}

/// The intermediates of one filter step (the tape of reverse mode).
#[derive(Clone, Default)]
struct Tape {
    q: Vec<f64>,
    c_xi: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    c_oo: Vec<f64>,
    chol: Vec<f64>,
    v: Vec<f64>,
    a: Vec<f64>,
}

/// `v` as `n` zeros, reusing its allocation.
fn zeroed(v: &mut Vec<f64>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// One step of the filter (ALGORITHM.md §5) keeping its intermediates; returns q_{t+1}.
#[cfg(test)]
fn forward_step(
    f: &Fixed<'_>,
    p: &Params,
    q: &[f64],
    phi_a: &[f64],
    phi_o: &[f64],
    tape: &mut Tape,
) -> Result<Vec<f64>, pscm_core::Error> {
    let mut q_next = Vec::new();
    forward_step_into(f, p, q, phi_a, phi_o, tape, &mut Vec::new(), &mut q_next)?;
    Ok(q_next)
}

/// [`forward_step`] into buffers the caller keeps (`c_vec` is scratch), so a sweep over a
/// batch allocates nothing per step: q_{t+1} into `q_next`.
#[allow(clippy::too_many_arguments)]
fn forward_step_into(
    f: &Fixed<'_>,
    p: &Params,
    q: &[f64],
    phi_a: &[f64],
    phi_o: &[f64],
    tape: &mut Tape,
    c_vec: &mut Vec<f64>,
    q_next: &mut Vec<f64>,
) -> Result<(), pscm_core::Error> {
    let d = f.d;
    tape.q.clear();
    tape.q.extend_from_slice(q);
    // 1. C_ξ = mat(W_exᵀq)
    let n_ex = d.p_xo * d.p_xa;
    zeroed(&mut tape.c_xi, n_ex);
    for (s, &qs) in q.iter().enumerate() {
        for (x, &w) in tape.c_xi.iter_mut().zip(&p.w_ex[s * n_ex..(s + 1) * n_ex]) {
            *x += qs * w;
        }
    }
    // 2. B[e, j] = Σ_i φa_i·U_ξa[(i, j), e];  C = C_ξ·B
    zeroed(&mut tape.b, d.p_xa * d.p_fa);
    for i in 0..d.p_a {
        for j in 0..d.p_fa {
            let row = &f.u_xa[(i * d.p_fa + j) * d.p_xa..(i * d.p_fa + j + 1) * d.p_xa];
            for e in 0..d.p_xa {
                tape.b[e * d.p_fa + j] += phi_a[i] * row[e];
            }
        }
    }
    zeroed(&mut tape.c, d.p_xo * d.p_fa);
    for r in 0..d.p_xo {
        for e in 0..d.p_xa {
            let w = tape.c_xi[r * d.p_xa + e];
            for j in 0..d.p_fa {
                tape.c[r * d.p_fa + j] += w * tape.b[e * d.p_fa + j];
            }
        }
    }
    // 3. c_r = Σ_s q_s·(W_oo[s, (r, :)]·φa);  C_oo = mat(U_oo·c)
    let n_oo = d.p_oo * d.p_a;
    zeroed(c_vec, d.p_oo);
    for (s, &qs) in q.iter().enumerate() {
        let row = &p.w_oo[s * n_oo..(s + 1) * n_oo];
        for r in 0..d.p_oo {
            let dot: f64 = (0..d.p_a).map(|i| row[r * d.p_a + i] * phi_a[i]).sum();
            c_vec[r] += qs * dot;
        }
    }
    let n = d.p_o;
    zeroed(&mut tape.c_oo, n * n);
    for (jl, x) in tape.c_oo.iter_mut().enumerate() {
        *x = (0..d.p_oo)
            .map(|r| f.u_oo[jl * d.p_oo + r] * c_vec[r])
            .sum();
    }
    // 4. v = (C_ooᵀC_oo + λI)⁻¹·C_ooᵀφo
    let (g, v, c_oo) = (&mut tape.chol, &mut tape.v, &tape.c_oo);
    zeroed(g, n * n);
    zeroed(v, n);
    for i in 0..n {
        for j in 0..=i {
            let mut acc: f64 = (0..n).map(|r| c_oo[r * n + i] * c_oo[r * n + j]).sum();
            if i == j {
                acc += f.lambda;
            }
            g[i * n + j] = acc;
            g[j * n + i] = acc;
        }
        v[i] = (0..n).map(|r| c_oo[r * n + i] * phi_o[r]).sum();
    }
    cholesky_in_place(g, n)?;
    cholesky_solve_in_place(g, n, v)?;
    // 5. A[i, m] = Σ_j v_j·U_ξo[(i, j), m]
    zeroed(&mut tape.a, d.p_fo * d.p_xo);
    for i in 0..d.p_fo {
        for j in 0..d.p_o {
            let row = &f.u_xo[(i * d.p_o + j) * d.p_xo..(i * d.p_o + j + 1) * d.p_xo];
            for m in 0..d.p_xo {
                tape.a[i * d.p_xo + m] += tape.v[j] * row[m];
            }
        }
    }
    // 6. q' = U_stᵀ vec(A·C)
    zeroed(q_next, d.p);
    for i in 0..d.p_fo {
        for j in 0..d.p_fa {
            let ac: f64 = (0..d.p_xo)
                .map(|m| tape.a[i * d.p_xo + m] * tape.c[m * d.p_fa + j])
                .sum();
            let row = &f.u_st[(i * d.p_fa + j) * d.p..(i * d.p_fa + j + 1) * d.p];
            for s in 0..d.p {
                q_next[s] += ac * row[s];
            }
        }
    }
    Ok(())
}

/// The buffers of one reverse step, kept across the steps of a sweep.
#[derive(Default)]
struct Reverse {
    g_ac: Vec<f64>,
    g_a: Vec<f64>,
    g_c: Vec<f64>,
    g_r: Vec<f64>,
    g_coo: Vec<f64>,
    g_cvec: Vec<f64>,
    g_cxi: Vec<f64>,
}

/// Reverse of [`forward_step`]: given ∂L/∂q_{t+1}, accumulates ∂L/∂W_ex, ∂L/∂W_oo into `grad`
/// and writes ∂L/∂q_t (the part through this step) into `g_q`.
#[allow(clippy::too_many_arguments)]
fn backward_step(
    f: &Fixed<'_>,
    p: &Params,
    tape: &Tape,
    phi_a: &[f64],
    phi_o: &[f64],
    g_next: &[f64],
    grad: &mut Params,
    work: &mut Reverse,
    g_q: &mut Vec<f64>,
) -> Result<(), pscm_core::Error> {
    let d = f.d;
    let n = d.p_o;
    let Reverse {
        g_ac,
        g_a,
        g_c,
        g_r,
        g_coo,
        g_cvec,
        g_cxi,
    } = work;
    // 6. gAC[i, j] = U_st[(i, j), :]·g;  gA = gAC·Cᵀ;  gC = Aᵀ·gAC
    zeroed(g_ac, d.p_fo * d.p_fa);
    for (ij, x) in g_ac.iter_mut().enumerate() {
        *x = (0..d.p).map(|s| f.u_st[ij * d.p + s] * g_next[s]).sum();
    }
    zeroed(g_a, d.p_fo * d.p_xo);
    zeroed(g_c, d.p_xo * d.p_fa);
    for i in 0..d.p_fo {
        for m in 0..d.p_xo {
            let mut acc = 0.0;
            for j in 0..d.p_fa {
                acc += g_ac[i * d.p_fa + j] * tape.c[m * d.p_fa + j];
                g_c[m * d.p_fa + j] += tape.a[i * d.p_xo + m] * g_ac[i * d.p_fa + j];
            }
            g_a[i * d.p_xo + m] = acc;
        }
    }
    // 5. gv_j = Σ_{i,m} gA[i, m]·U_ξo[(i, j), m]
    zeroed(g_r, n);
    for i in 0..d.p_fo {
        for j in 0..n {
            let row = &f.u_xo[(i * n + j) * d.p_xo..(i * n + j + 1) * d.p_xo];
            g_r[j] += (0..d.p_xo)
                .map(|m| g_a[i * d.p_xo + m] * row[m])
                .sum::<f64>();
        }
    }
    // 4. v = G⁻¹r: gr = G⁻¹gv; gG = −gr·vᵀ;  r = C_ooᵀφo: gC_oo += φo·grᵀ;
    //    G = C_ooᵀC_oo + λI: gC_oo += C_oo·(gG + gGᵀ)
    cholesky_solve_in_place(&tape.chol, n, g_r)?;
    zeroed(g_coo, n * n);
    for j in 0..n {
        for l in 0..n {
            let mut acc = phi_o[j] * g_r[l];
            for m in 0..n {
                // (gG + gGᵀ)[l, m] = −(gr_l·v_m + gr_m·v_l)
                acc -= tape.c_oo[j * n + m] * (g_r[l] * tape.v[m] + g_r[m] * tape.v[l]);
            }
            g_coo[j * n + l] = acc;
        }
    }
    // 3. gc_r = Σ_jl U_oo[jl, r]·gC_oo[jl];  gM[r, i] = gc_r·φa_i;  M = mat(W_ooᵀq)
    zeroed(g_cvec, d.p_oo);
    for (jl, &gx) in g_coo.iter().enumerate() {
        for r in 0..d.p_oo {
            g_cvec[r] += f.u_oo[jl * d.p_oo + r] * gx;
        }
    }
    let n_oo = d.p_oo * d.p_a;
    zeroed(g_q, d.p);
    for s in 0..d.p {
        let (qs, row) = (tape.q[s], &p.w_oo[s * n_oo..(s + 1) * n_oo]);
        let grow = &mut grad.w_oo[s * n_oo..(s + 1) * n_oo];
        let mut acc = 0.0;
        for r in 0..d.p_oo {
            for i in 0..d.p_a {
                let gm = g_cvec[r] * phi_a[i];
                grow[r * d.p_a + i] += qs * gm;
                acc += row[r * d.p_a + i] * gm;
            }
        }
        g_q[s] += acc;
    }
    // 2. gC_ξ = gC·Bᵀ;  1. C_ξ = mat(W_exᵀq): gW_ex += q⊗gC_ξ, gq += W_ex·gC_ξ
    zeroed(g_cxi, d.p_xo * d.p_xa);
    for m in 0..d.p_xo {
        for e in 0..d.p_xa {
            g_cxi[m * d.p_xa + e] = (0..d.p_fa)
                .map(|j| g_c[m * d.p_fa + j] * tape.b[e * d.p_fa + j])
                .sum();
        }
    }
    let n_ex = d.p_xo * d.p_xa;
    for s in 0..d.p {
        let (qs, row) = (tape.q[s], &p.w_ex[s * n_ex..(s + 1) * n_ex]);
        let grow = &mut grad.w_ex[s * n_ex..(s + 1) * n_ex];
        let mut acc = 0.0;
        for (idx, &gx) in g_cxi.iter().enumerate() {
            grow[idx] += qs * gx;
            acc += row[idx] * gx;
        }
        g_q[s] += acc;
    }
    Ok(())
}

/// Loss over `seqs` (mean over all loss windows) and, if `grad` is given, its gradient.
///
/// `bptt > 0` truncates back-propagation to windows of that many steps.
pub fn loss_and_grad(
    m: &Model,
    p: &Params,
    seqs: &[&Sequence],
    cfg: &RefineConfig,
    grad: Option<&mut Params>,
) -> Result<f64, pscm_core::Error> {
    loss_and_grad_with_state_adjoint(m, p, seqs, cfg, grad, None)
}

/// [`loss_and_grad`] for `L + L_x`, where `L_x` is a loss of the filter's states whose
/// derivative the caller gives: `state_adjoint[i][t·p..(t+1)·p]` = ∂L_x/∂q_t along
/// sequence `i` (q_t the state after t updates, q_0 = the model's q_0, the state a policy
/// acts on at step t). The reverse sweep adds it to ∂L/∂q_t, so the gradient of `L_x`
/// through the filter's recursion (into W_ex, W_oo and q_0) comes with the prediction
/// loss's. The returned value is `L` alone (`L_x` is the caller's).
pub fn loss_and_grad_with_state_adjoint(
    m: &Model,
    p: &Params,
    seqs: &[&Sequence],
    cfg: &RefineConfig,
    mut grad: Option<&mut Params>,
    state_adjoint: Option<&[&[f64]]>,
) -> Result<f64, pscm_core::Error> {
    let f = Fixed::of(m, cfg);
    let d = f.d;
    let (k, p_fa, n_out) = (d.k, d.p_fa, d.k * d.d_o);
    let windows: usize = seqs
        .iter()
        .map(|s| (cfg.burn_in..=s.len.saturating_sub(k)).count())
        .sum();
    let scale = 1.0 / windows.max(1) as f64;
    let mut total = 0.0;
    // Buffers of the sweeps, kept across steps and sequences: a batch allocates per
    // sequence at most (the tapes grow to the longest sequence).
    let mut tapes: Vec<Tape> = Vec::new();
    let (mut c_vec, mut next) = (Vec::new(), Vec::new());
    let mut reverse = Reverse::default();
    let (mut g_q, mut g_prev) = (Vec::new(), Vec::new());
    let (mut y, mut cum) = (vec![0.0; n_out], vec![0.0; n_out]);
    // ∂L/∂ŷ_t, row t, where step t has a loss window.
    let (mut g_yhat, mut has_window): (Vec<f64>, Vec<bool>) = (Vec::new(), Vec::new());
    for (index, s) in seqs.iter().enumerate() {
        let adjoint = state_adjoint.and_then(|a| a.get(index).copied());
        let mut q = p.q0.clone();
        zeroed(&mut g_yhat, s.len * n_out);
        has_window.clear();
        has_window.resize(s.len, false);
        let keep = grad.is_some();
        if tapes.len() < if keep { s.len } else { 1 } {
            tapes.resize_with(if keep { s.len } else { 1 }, Tape::default);
        }
        for t in 0..s.len {
            if t >= cfg.burn_in && t + k <= s.len {
                // ŷ = W_hᵀ(q ⊗ ψa_t)
                let psi = &s.psi_a[t * p_fa..(t + 1) * p_fa];
                y.iter_mut().for_each(|v| *v = 0.0);
                for (si, &qs) in q.iter().enumerate() {
                    for (j, &pa) in psi.iter().enumerate() {
                        let x = qs * pa;
                        let row = &p.w_h[(si * p_fa + j) * n_out..(si * p_fa + j + 1) * n_out];
                        for c in 0..n_out {
                            y[c] += x * row[c];
                        }
                    }
                }
                let target = &s.target[t * n_out..(t + 1) * n_out];
                let gy = &mut g_yhat[t * n_out..(t + 1) * n_out];
                if f.integrate {
                    // Forecasts of increments: the observation error at horizon h is
                    // s_c·E_{h,c}, E_{h,c} = Σ_{j≤h} (ŷ_{j,c} − Δō_{j,c}) (standardised units);
                    // L += Σ w_{h,c}·E_{h,c}², ∂L/∂ŷ_{j,c} = Σ_{h≥j} 2·w_{h,c}·E_{h,c}.
                    let d_o = d.d_o;
                    cum.iter_mut().for_each(|v| *v = 0.0);
                    for c in 0..n_out {
                        let before = if c >= d_o { cum[c - d_o] } else { 0.0 };
                        cum[c] = before + y[c] - target[c];
                        total += scale * f.weight[c] * cum[c] * cum[c];
                    }
                    for c in (0..n_out).rev() {
                        let after = if c + d_o < n_out { gy[c + d_o] } else { 0.0 };
                        gy[c] = after + 2.0 * scale * f.weight[c] * cum[c];
                    }
                } else {
                    for c in 0..n_out {
                        let e = y[c] - target[c];
                        let w = f.weight[c];
                        total += scale * w * e * e;
                        gy[c] = 2.0 * scale * w * e;
                    }
                }
                has_window[t] = true;
            }
            let tape = &mut tapes[if keep { t } else { 0 }];
            forward_step_into(
                &f,
                p,
                &q,
                &s.phi_a[t * d.p_a..(t + 1) * d.p_a],
                &s.phi_o[t * d.p_o..(t + 1) * d.p_o],
                tape,
                &mut c_vec,
                &mut next,
            )?;
            std::mem::swap(&mut q, &mut next);
            if q.iter().any(|x| !x.is_finite()) {
                return Err(pscm_core::Error::Diverged);
            }
        }
        let Some(g) = grad.as_deref_mut() else {
            continue;
        };
        // Reverse sweep: gq holds ∂L/∂q_t, t from T−1 down to 0.
        zeroed(&mut g_q, d.p);
        for t in (0..s.len).rev() {
            // q_{t+1} = f(q_t): the incoming g_q is ∂L/∂q_{t+1}.
            let phi_a = &s.phi_a[t * d.p_a..(t + 1) * d.p_a];
            let phi_o = &s.phi_o[t * d.p_o..(t + 1) * d.p_o];
            backward_step(
                &f,
                p,
                &tapes[t],
                phi_a,
                phi_o,
                &g_q,
                g,
                &mut reverse,
                &mut g_prev,
            )?;
            // Loss term at t (uses q_t).
            if has_window[t] {
                let gy = &g_yhat[t * n_out..(t + 1) * n_out];
                let q_t = &tapes[t].q;
                let psi = &s.psi_a[t * p_fa..(t + 1) * p_fa];
                for (si, &qs) in q_t.iter().enumerate() {
                    for (j, &pa) in psi.iter().enumerate() {
                        let base = (si * p_fa + j) * n_out;
                        let mut acc = 0.0;
                        for c in 0..n_out {
                            g.w_h[base + c] += qs * pa * gy[c];
                            acc += p.w_h[base + c] * gy[c];
                        }
                        g_prev[si] += pa * acc;
                    }
                }
            }
            // The caller's ∂L_x/∂q_t.
            if let Some(row) = adjoint.and_then(|a| a.get(t * d.p..(t + 1) * d.p)) {
                for (g, &x) in g_prev.iter_mut().zip(row) {
                    *g += x;
                }
            }
            if cfg.bptt > 0 && t % cfg.bptt == 0 && t > 0 {
                g_prev.iter_mut().for_each(|x| *x = 0.0);
            }
            std::mem::swap(&mut g_q, &mut g_prev);
        }
        for (gq0, &x) in g.q0.iter_mut().zip(&g_q) {
            *gq0 += x;
        }
    }
    Ok(total)
}

/// One row of the learning curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Epoch (0 = before refinement).
    pub iteration: usize,
    /// Training loss (mean squared error per window, summed over horizons, raw units).
    pub train_loss: f64,
    /// Validation loss (same), if validation trajectories were given.
    pub val_loss: Option<f64>,
    /// Step size in force.
    pub learning_rate: f64,
}

/// What a refinement did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineReport {
    /// One point per epoch.
    pub curve: Vec<CurvePoint>,
    /// Epoch whose weights were kept.
    pub best_iteration: usize,
    /// Wall time of the refinement.
    pub seconds: f64,
}

/// Refines `model` in place by BPTT on `train`, early-stopping on `val` (on the training loss
/// when `val` is empty). `progress(iteration, train_loss, val_loss)` after every epoch; when it
/// answers `Break` (a deadline), the refinement ends there with the best weights so far.
pub fn refine(
    model: &mut Model,
    train: &[&Trajectory],
    val: &[&Trajectory],
    cfg: &RefineConfig,
    progress: &dyn Fn(usize, f64, Option<f64>) -> ControlFlow<()>,
) -> Result<RefineReport, pscm_core::Error> {
    let mut run = RefineRun::new(model, train, val, cfg)?;
    run.run_to(cfg.iterations, progress);
    run.params_best().store(model);
    Ok(run.report())
}

/// A refinement in progress, resumable epoch by epoch: [`RefineRun::run_to`] `n` and then `m`
/// epochs is, bit for bit, one run of `m` (nothing in an epoch depends on the epoch budget),
/// so `tune`'s longer rungs continue its shorter ones.
pub struct RefineRun {
    model: Model,
    cfg: RefineConfig,
    train: Vec<Sequence>,
    val: Vec<Sequence>,
    params: Params,
    best: Params,
    best_score: f64,
    best_iteration: usize,
    schedule: Schedule,
    stepper: Stepper,
    rng: ChaCha8Rng,
    order: Vec<usize>,
    curve: Vec<CurvePoint>,
    /// The schedule ended the refinement (too many halvings without improvement).
    stopped: bool,
    seconds: f64,
}

impl RefineRun {
    /// Featurises the trajectories and scores the starting weights (epoch 0).
    pub fn new(
        model: &Model,
        train: &[&Trajectory],
        val: &[&Trajectory],
        cfg: &RefineConfig,
    ) -> Result<RefineRun, pscm_core::Error> {
        if model.config.state_norm_clamp.is_some() {
            // The exact gradient below follows the filter without the core's state-norm clamp.
            return Err(pscm_core::Error::InvalidParameter {
                name: "state_norm_clamp (refinement does not model the clamp of the state norm)",
            });
        }
        let start = std::time::Instant::now();
        // A model of increments is refined on increments (its targets are Δō).
        let d_o = model.dims.d_o;
        let view =
            |t: &&Trajectory| Sequence::new(model, &t.filter_input(d_o, model.config.increments));
        let params = Params::of(model);
        let n_params: usize = params.blocks().iter().map(|b| b.len()).sum();
        let mut run = RefineRun {
            model: model.clone(),
            cfg: cfg.clone(),
            train: train.iter().map(view).collect(),
            val: val.iter().map(view).collect(),
            best: params.clone(),
            params,
            best_score: f64::INFINITY,
            best_iteration: 0,
            schedule: Schedule::new(cfg.learning_rate, cfg.patience, cfg.max_halvings),
            stepper: Stepper::new(cfg.optimizer, n_params),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            order: (0..train.len()).collect(),
            curve: Vec::new(),
            stopped: false,
            seconds: 0.0,
        };
        let (tr0, va0) = run.eval()?;
        run.curve.push(CurvePoint {
            iteration: 0,
            train_loss: tr0,
            val_loss: va0,
            learning_rate: cfg.learning_rate,
        });
        run.best_score = va0.unwrap_or(tr0);
        run.seconds = start.elapsed().as_secs_f64();
        Ok(run)
    }

    /// Training and validation loss of the current weights.
    fn eval(&self) -> Result<(f64, Option<f64>), pscm_core::Error> {
        fn refs(s: &[Sequence]) -> Vec<&Sequence> {
            s.iter().collect()
        }
        let tr = loss_and_grad(
            &self.model,
            &self.params,
            &refs(&self.train),
            &self.cfg,
            None,
        )?;
        let va = if self.val.is_empty() {
            None
        } else {
            Some(loss_and_grad(
                &self.model,
                &self.params,
                &refs(&self.val),
                &self.cfg,
                None,
            )?)
        };
        Ok((tr, va))
    }

    /// Runs epochs until `epochs` have run in all, the schedule stops, or `progress` answers
    /// `Break`.
    pub fn run_to(
        &mut self,
        epochs: usize,
        progress: &dyn Fn(usize, f64, Option<f64>) -> ControlFlow<()>,
    ) {
        let start = std::time::Instant::now();
        let cfg = self.cfg.clone();
        let batch = if cfg.batch == 0 {
            self.order.len()
        } else {
            cfg.batch.min(self.order.len())
        };
        while !self.stopped && self.epochs_run() < epochs {
            let iteration = self.epochs_run() + 1;
            self.order.shuffle(&mut self.rng);
            for chunk in self.order.chunks(batch.max(1)) {
                let seqs: Vec<&Sequence> = chunk.iter().map(|&i| &self.train[i]).collect();
                let mut g = self.params.zeros_like();
                if loss_and_grad(&self.model, &self.params, &seqs, &cfg, Some(&mut g)).is_err() {
                    // A step that diverges is rejected like a bad epoch below.
                    continue;
                }
                if !cfg.learn_q0 {
                    g.q0.iter_mut().for_each(|x| *x = 0.0);
                }
                let clip = clip_scale(global_norm(g.blocks().map(|b| &b[..])), cfg.clip_norm);
                // Decay the weight matrices, not the initial state (block 3).
                let decay = self.schedule.lr * cfg.weight_decay;
                let grads = g.blocks().map(|b| &b[..]);
                let mut blocks = self.params.blocks_mut().map(|b| &mut b[..]);
                self.stepper.step(
                    &mut blocks,
                    &grads,
                    self.schedule.lr,
                    clip,
                    &[decay, decay, decay, 0.0],
                );
            }
            let (tr, va) = match self.eval() {
                Ok(x) => x,
                // A diverged filter scores infinitely badly: the best weights come back below.
                Err(_) => (
                    f64::INFINITY,
                    (!self.val.is_empty()).then_some(f64::INFINITY),
                ),
            };
            self.curve.push(CurvePoint {
                iteration,
                train_loss: tr,
                val_loss: va,
                learning_rate: self.schedule.lr,
            });
            let flow = progress(iteration, tr, va);
            let s = va.unwrap_or(tr);
            if s.is_finite() && s < self.best_score {
                (self.best, self.best_score, self.best_iteration) =
                    (self.params.clone(), s, iteration);
                self.schedule.improved();
            } else {
                let verdict = self.schedule.stale(!s.is_finite());
                if verdict != Verdict::Continue {
                    // Worse than the best for too long: restore the best weights (and halve
                    // the step).
                    self.params = self.best.clone();
                    self.stepper.reset();
                }
                self.stopped = verdict == Verdict::Stop;
            }
            if flow.is_break() {
                break;
            }
        }
        self.seconds += start.elapsed().as_secs_f64();
    }

    /// Epochs run so far.
    pub fn epochs_run(&self) -> usize {
        self.curve.len() - 1
    }

    /// The schedule ended the refinement: more epochs would change nothing.
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    fn params_best(&self) -> &Params {
        &self.best
    }

    /// The model with the best weights so far, its `config.refine` the settings with
    /// `iterations` = the epochs run (what `train` needs to give this model again).
    pub fn model(&self) -> Model {
        let mut m = self.model.clone();
        self.best.store(&mut m);
        m.config.refine = Some(RefineConfig {
            iterations: self.epochs_run(),
            ..self.cfg.clone()
        });
        m
    }

    /// The learning curve, the epoch kept and the seconds spent.
    pub fn report(&self) -> RefineReport {
        RefineReport {
            curve: self.curve.clone(),
            best_iteration: self.best_iteration,
            seconds: self.seconds,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synth::{SynthConfig, generate};
    use crate::fit::config::Config;
    use rand::Rng;

    /// A small trained model with its weights perturbed at random (so nothing is at an
    /// optimum or symmetric), and its featurised training sequences.
    fn small(seed: u64) -> (Model, Vec<Trajectory>) {
        let ds = generate(&SynthConfig {
            trajectories: 3,
            steps: 40,
            seed,
            ..Default::default()
        });
        let cfg = Config {
            num_freqs: 16,
            p: 3,
            past: 4,
            horizon: 3,
            seed,
            // Seed 7 models increments (the loss on their running sums).
            increments: seed == 6,
            ..Config::default()
        };
        let refs: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let mut m = crate::fit::two_stage::fit(&refs, 1, 1, &cfg, &|_| {}).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        for block in [&mut m.w_ex, &mut m.w_oo, &mut m.w_h, &mut m.q0] {
            for w in block.iter_mut() {
                *w *= 1.0 + 0.1 * rng.random_range(-1.0..1.0);
            }
        }
        (m, ds.trajectories)
    }

    #[test]
    fn tape_forward_equals_the_core_step() {
        let (m, trajs) = small(1);
        let f = Fixed::of(&m, &RefineConfig::default());
        let p = Params::of(&m);
        let core = m.as_core().unwrap();
        let seq = Sequence::new(&m, &trajs[0]);
        let mut q = p.q0.clone();
        let mut state: Box<pscm_core::HostState> =
            Box::new(pscm_core::HostState::initial(&core).unwrap());
        let d = m.dims;
        let mut worst = 0.0f64;
        for t in 0..seq.len {
            let mut tape = Tape::default();
            q = forward_step(
                &f,
                &p,
                &q,
                &seq.phi_a[t * d.p_a..(t + 1) * d.p_a],
                &seq.phi_o[t * d.p_o..(t + 1) * d.p_o],
                &mut tape,
            )
            .unwrap();
            pscm_core::step(
                &core,
                &mut *state,
                &trajs[0].act[t..t + 1],
                &trajs[0].obs[t..t + 1],
            )
            .unwrap();
            for (a, b) in q.iter().zip(state.as_slice()) {
                worst = worst.max((a - b).abs() / b.abs().max(1e-3));
            }
        }
        assert!(
            worst < 1e-10,
            "tape forward differs from the core by {worst}"
        );
    }

    #[test]
    fn horizon_weights_have_mean_one_and_follow_the_power() {
        assert_eq!(horizon_weights(4, 0.0), vec![1.0; 4]);
        let w = horizon_weights(10, 1.0);
        assert!((w.iter().sum::<f64>() - 10.0).abs() < 1e-12);
        assert!((w[9] / w[0] - 10.0).abs() < 1e-12);
    }

    /// Central finite differences against the analytic gradient, per parameter block.
    #[test]
    fn gradient_matches_finite_differences_per_block() {
        // Seed 3 also weighs the horizons (α = 1.5); seed 7 is a model of increments.
        for (seed, power) in [(2, 0.0), (3, 1.5), (6, 0.5)] {
            let (m, trajs) = small(seed);
            let seqs: Vec<Sequence> = trajs
                .iter()
                .map(|t| Sequence::new(&m, &t.filter_input(1, m.config.increments)))
                .collect();
            let refs: Vec<&Sequence> = seqs.iter().collect();
            let cfg = RefineConfig {
                // From t = 0 on, so that q_0's gradient is large enough to check.
                burn_in: if m.config.increments { 0 } else { 2 },
                horizon_weight_power: power,
                ..RefineConfig::default()
            };
            let p = Params::of(&m);
            let mut g = p.zeros_like();
            loss_and_grad(&m, &p, &refs, &cfg, Some(&mut g)).unwrap();
            let names = ["W_ex", "W_oo", "W_h", "q0"];
            for b in 0..4 {
                let n = p.blocks()[b].len();
                let (mut diff2, mut norm2) = (0.0, 0.0);
                for i in 0..n {
                    let h = 1e-5 * p.blocks()[b][i].abs().max(1e-2);
                    let mut plus = p.clone();
                    plus.blocks_mut()[b][i] += h;
                    let mut minus = p.clone();
                    minus.blocks_mut()[b][i] -= h;
                    let fd = (loss_and_grad(&m, &plus, &refs, &cfg, None).unwrap()
                        - loss_and_grad(&m, &minus, &refs, &cfg, None).unwrap())
                        / (2.0 * h);
                    diff2 += (fd - g.blocks()[b][i]).powi(2);
                    norm2 += fd * fd;
                }
                let rel = (diff2 / norm2).sqrt();
                eprintln!(
                    "gradient check seed {seed} {}: relative error {rel:.2e} (|g| {:.2e})",
                    names[b],
                    norm2.sqrt()
                );
                assert!(
                    rel < 1e-6,
                    "seed {seed} {}: relative error {rel:e}",
                    names[b]
                );
            }
        }
    }

    /// A loss of the states, L_x = Σ_t c_t·q_t, given to the reverse sweep as ∂L_x/∂q_t = c_t:
    /// the gradient of L + L_x against central finite differences of L + L_x, per block.
    #[test]
    fn a_state_adjoint_adds_the_gradient_of_a_loss_of_the_states() {
        let (m, trajs) = small(2);
        let d = m.dims;
        let seqs: Vec<Sequence> = trajs.iter().map(|t| Sequence::new(&m, t)).collect();
        let refs: Vec<&Sequence> = seqs.iter().collect();
        let cfg = RefineConfig {
            burn_in: 2,
            ..RefineConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(41);
        let weights: Vec<Vec<f64>> = seqs
            .iter()
            .map(|s| {
                (0..s.len * d.p)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect()
            })
            .collect();
        let adjoint: Vec<&[f64]> = weights.iter().map(|w| w.as_slice()).collect();
        // L_x(params): the states by the tape's forward step.
        let state_loss = |p: &Params| -> f64 {
            let f = Fixed::of(&m, &cfg);
            let mut total = 0.0;
            for (s, c) in seqs.iter().zip(&weights) {
                let mut q = p.q0.clone();
                for t in 0..s.len {
                    total += q.iter().zip(&c[t * d.p..]).map(|(a, b)| a * b).sum::<f64>();
                    q = forward_step(
                        &f,
                        p,
                        &q,
                        &s.phi_a[t * d.p_a..(t + 1) * d.p_a],
                        &s.phi_o[t * d.p_o..(t + 1) * d.p_o],
                        &mut Tape::default(),
                    )
                    .unwrap();
                }
            }
            total
        };
        let total = |p: &Params| loss_and_grad(&m, p, &refs, &cfg, None).unwrap() + state_loss(p);
        let p = Params::of(&m);
        let mut g = p.zeros_like();
        let l = loss_and_grad_with_state_adjoint(&m, &p, &refs, &cfg, Some(&mut g), Some(&adjoint))
            .unwrap();
        assert_eq!(l, loss_and_grad(&m, &p, &refs, &cfg, None).unwrap());
        for (b, name) in ["W_ex", "W_oo", "W_h", "q0"].iter().enumerate() {
            let (mut diff2, mut norm2) = (0.0, 0.0);
            for i in 0..p.blocks()[b].len() {
                let h = 1e-5 * p.blocks()[b][i].abs().max(1e-2);
                let mut plus = p.clone();
                plus.blocks_mut()[b][i] += h;
                let mut minus = p.clone();
                minus.blocks_mut()[b][i] -= h;
                let fd = (total(&plus) - total(&minus)) / (2.0 * h);
                diff2 += (fd - g.blocks()[b][i]).powi(2);
                norm2 += fd * fd;
            }
            let rel = (diff2 / norm2).sqrt();
            assert!(rel < 1e-6, "{name}: relative error {rel:e}");
        }
    }

    /// The refinement lowers the validation loss and returns the best weights it saw.
    #[test]
    fn refine_keeps_the_best_validation_weights() {
        let (mut m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let cfg = RefineConfig {
            iterations: 15,
            learning_rate: 3e-3,
            burn_in: 2,
            ..RefineConfig::default()
        };
        let before = m.clone();
        let rep = refine(&mut m, &train, &val, &cfg, &|_, _, _| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let best = rep
            .curve
            .iter()
            .filter_map(|c| c.val_loss)
            .fold(f64::INFINITY, f64::min);
        let val_seqs: Vec<Sequence> = val.iter().map(|t| Sequence::new(&m, t)).collect();
        let refs: Vec<&Sequence> = val_seqs.iter().collect();
        let now = loss_and_grad(&m, &Params::of(&m), &refs, &cfg, None).unwrap();
        assert!(
            (now - best).abs() <= 1e-12 * best,
            "kept weights score {now}, best seen {best}"
        );
        assert!(
            best < rep.curve[0].val_loss.unwrap(),
            "no improvement: {:?}",
            rep.curve
        );
        // Only the refined blocks change; W_h is not re-fitted and the projections stay.
        assert_ne!(m.w_h, before.w_h);
        assert_eq!(m.u_st, before.u_st);
        assert_eq!(m.obs_map, before.obs_map);
    }

    /// A `Break` from the progress callback (tune's deadline) ends the refinement after that
    /// epoch; up to there it is the uninterrupted refinement, epoch for epoch.
    #[test]
    fn a_break_ends_the_refinement_after_that_epoch() {
        let (m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let cfg = RefineConfig {
            iterations: 15,
            learning_rate: 3e-3,
            burn_in: 2,
            ..RefineConfig::default()
        };
        let (mut full, mut cut) = (m.clone(), m);
        let all = refine(&mut full, &train, &val, &cfg, &|_, _, _| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let stop_at = |i: usize, _: f64, _: Option<f64>| {
            if i == 4 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        };
        let part = refine(&mut cut, &train, &val, &cfg, &stop_at).unwrap();
        assert_eq!(part.curve.len(), 5);
        assert_eq!(part.curve[..], all.curve[..5]);
    }

    /// 5 epochs, then on to 12, is one run of 12, bit for bit (`tune`'s rungs rely on it).
    #[test]
    fn a_resumed_refinement_is_the_uninterrupted_one() {
        let (m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let cfg = RefineConfig {
            iterations: 12,
            learning_rate: 3e-3,
            batch: 1,
            burn_in: 2,
            ..RefineConfig::default()
        };
        let go = |_: usize, _: f64, _: Option<f64>| ControlFlow::Continue(());
        let mut resumed = RefineRun::new(&m, &train, &val, &cfg).unwrap();
        resumed.run_to(5, &go);
        assert_eq!(resumed.epochs_run(), 5);
        resumed.run_to(12, &go);
        let mut whole = m.clone();
        let rep = refine(&mut whole, &train, &val, &cfg, &go).unwrap();
        assert_eq!(resumed.report().curve, rep.curve);
        let mut model = resumed.model();
        assert_eq!(model.config.refine.as_ref().unwrap().iterations, 12);
        model.config.refine = whole.config.refine.clone();
        assert_eq!(model, whole);
    }

    #[test]
    fn truncated_bptt_and_frozen_q0() {
        let (m, trajs) = small(4);
        let seqs: Vec<Sequence> = trajs.iter().map(|t| Sequence::new(&m, t)).collect();
        let refs: Vec<&Sequence> = seqs.iter().collect();
        let p = Params::of(&m);
        let full = RefineConfig {
            burn_in: 2,
            ..RefineConfig::default()
        };
        let cut = RefineConfig {
            bptt: 5,
            ..full.clone()
        };
        let (mut g_full, mut g_cut) = (p.zeros_like(), p.zeros_like());
        let l1 = loss_and_grad(&m, &p, &refs, &full, Some(&mut g_full)).unwrap();
        let l2 = loss_and_grad(&m, &p, &refs, &cut, Some(&mut g_cut)).unwrap();
        assert_eq!(l1, l2, "truncation changes the gradient, not the loss");
        assert_ne!(g_full.w_ex, g_cut.w_ex);
        // Gradient into q0 must stop at the first window boundary.
        assert!(
            g_cut.q0.iter().map(|x| x.abs()).sum::<f64>()
                < g_full.q0.iter().map(|x| x.abs()).sum::<f64>()
        );
    }
}
