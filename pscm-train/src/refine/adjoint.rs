//! The reverse sweep: the loss over a batch of sequences and its exact gradient by
//! back-propagation through time, step by step through the regularised solve
//! (`d(G⁻¹) = −G⁻¹·dG·G⁻¹`), with an optional adjoint of the states from the caller (the
//! policy's loss in RPSP). Checked against central finite differences.

use super::tape::{Fixed, MapView, Params, Sequence, Tape, forward_step_into, zeroed};
use crate::fit::config::RefineConfig;
use crate::fit::model::Model;
use crate::parallel;
use pscm_core::linalg::cholesky_solve_in_place;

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
    /// ∂L/∂B (`p_ξa × p_fa`), for the refinement of the projections.
    g_b: Vec<f64>,
    /// ∂L/∂φa_t and ∂L/∂φo_t of the step (the projections' and maps' refinement).
    g_phi_a: Vec<f64>,
    g_phi_o: Vec<f64>,
}

/// Reverse of [`forward_step`]: given ∂L/∂q_{t+1}, accumulates ∂L/∂W_ex, ∂L/∂W_oo into `grad`
/// and writes ∂L/∂q_t (the part through this step) into `g_q`. When `grad` refines the
/// projections ([`Params::refines_filter`]), also accumulates ∂L/∂U_st, ∂L/∂U_ξo, ∂L/∂U_oo,
/// ∂L/∂U_ξa and ∂L/∂log λ, and writes ∂L/∂φa_t, ∂L/∂φo_t into `work.g_phi_a`, `work.g_phi_o`.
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
    if let Some((rank, radius)) = f.bilinear {
        bilinear_backward(rank, radius, p, tape, phi_a, phi_o, g_next, grad, work, g_q);
        return Ok(());
    }
    let n = d.p_o;
    let full = grad.refines_filter();
    let Reverse {
        g_ac,
        g_a,
        g_c,
        g_r,
        g_coo,
        g_cvec,
        g_cxi,
        g_b,
        g_phi_a,
        g_phi_o,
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
    if full {
        // q' = U_stᵀ vec(A·C): ∂L/∂U_st[(i, j), s] += (A·C)[i, j]·g_s
        for i in 0..d.p_fo {
            for j in 0..d.p_fa {
                let ac: f64 = (0..d.p_xo)
                    .map(|m| tape.a[i * d.p_xo + m] * tape.c[m * d.p_fa + j])
                    .sum();
                let row = &mut grad.u_st[(i * d.p_fa + j) * d.p..(i * d.p_fa + j + 1) * d.p];
                for (gw, &gs) in row.iter_mut().zip(g_next) {
                    *gw += ac * gs;
                }
            }
        }
        // A[i, m] = Σ_j v_j·U_ξo[(i, j), m]: ∂L/∂U_ξo[(i, j), m] += v_j·gA[i, m]
        for i in 0..d.p_fo {
            for j in 0..n {
                let vj = tape.v[j];
                let row = &mut grad.u_xo[(i * n + j) * d.p_xo..(i * n + j + 1) * d.p_xo];
                for (gw, &ga) in row.iter_mut().zip(&g_a[i * d.p_xo..(i + 1) * d.p_xo]) {
                    *gw += vj * ga;
                }
            }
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
    if full {
        // dv = −G⁻¹·v·dλ: ∂L/∂λ = −grᵀv, and λ = e^ℓ: ∂L/∂ℓ = λ·∂L/∂λ
        let g_lambda: f64 = -(0..n).map(|i| g_r[i] * tape.v[i]).sum::<f64>();
        grad.log_lambda[0] += f.lambda * g_lambda;
        // r = C_ooᵀφo: ∂L/∂φo_j = Σ_l C_oo[j, l]·gr_l
        zeroed(g_phi_o, n);
        for (j, x) in g_phi_o.iter_mut().enumerate() {
            *x = (0..n).map(|l| tape.c_oo[j * n + l] * g_r[l]).sum();
        }
    }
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
    if full {
        // C_oo = mat(U_oo·c): ∂L/∂U_oo[jl, r] += gC_oo[jl]·c_r
        for (jl, &gx) in g_coo.iter().enumerate() {
            let row = &mut grad.u_oo[jl * d.p_oo..(jl + 1) * d.p_oo];
            for (gw, &cr) in row.iter_mut().zip(&tape.c_vec) {
                *gw += gx * cr;
            }
        }
        // c_r = Σ_{s,i} q_s·W_oo[s, (r, i)]·φa_i: ∂L/∂φa_i += Σ_{s,r} gc_r·q_s·W_oo[s, (r, i)]
        zeroed(g_phi_a, d.p_a);
        for s in 0..d.p {
            let (qs, row) = (tape.q[s], &p.w_oo[s * n_oo..(s + 1) * n_oo]);
            for r in 0..d.p_oo {
                let f = g_cvec[r] * qs;
                for i in 0..d.p_a {
                    g_phi_a[i] += f * row[r * d.p_a + i];
                }
            }
        }
    }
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
    if full {
        // C = C_ξ·B: gB[e, j] = Σ_m C_ξ[m, e]·gC[m, j]; B[e, j] = Σ_i φa_i·U_ξa[(i, j), e]:
        // ∂L/∂U_ξa[(i, j), e] += φa_i·gB[e, j], ∂L/∂φa_i += Σ_{j,e} gB[e, j]·U_ξa[(i, j), e]
        zeroed(g_b, d.p_xa * d.p_fa);
        for m in 0..d.p_xo {
            for e in 0..d.p_xa {
                let w = tape.c_xi[m * d.p_xa + e];
                for j in 0..d.p_fa {
                    g_b[e * d.p_fa + j] += w * g_c[m * d.p_fa + j];
                }
            }
        }
        for i in 0..d.p_a {
            for j in 0..d.p_fa {
                let at = (i * d.p_fa + j) * d.p_xa;
                let row = &f.u_xa[at..at + d.p_xa];
                let grow = &mut grad.u_xa[at..at + d.p_xa];
                let mut acc = 0.0;
                for e in 0..d.p_xa {
                    let gb = g_b[e * d.p_fa + j];
                    grow[e] += phi_a[i] * gb;
                    acc += gb * row[e];
                }
                g_phi_a[i] += acc;
            }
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

/// Reverse of the bilinear filter's step (docs/algorithm.md §5b): given `g = ∂L/∂q'`,
/// `q' = ρ·v/‖v‖` gives `∂L/∂v = (ρ/‖v‖)·(g − u·(uᵀg))`, `u = v/‖v‖`; `v = U_outᵀz` gives
/// `∂L/∂z = U_out·∂L/∂v` and `∂L/∂U_out += z·(∂L/∂v)ᵀ`; `z = α ⊙ β ⊙ γ` (α = U_qᵀq,
/// β = U_oᵀφo, γ = U_aᵀφa) gives `∂L/∂α = ∂L/∂z ⊙ β ⊙ γ` (and so on), each factor's
/// `∂L/∂U += x·(∂L/∂·)ᵀ` and `∂L/∂q = U_q·∂L/∂α` into `g_q`; with the projections refined,
/// `∂L/∂φo = U_o·∂L/∂β` and `∂L/∂φa = U_a·∂L/∂γ` into `work`.
#[allow(clippy::too_many_arguments)]
fn bilinear_backward(
    rank: usize,
    radius: f64,
    p: &Params,
    tape: &Tape,
    phi_a: &[f64],
    phi_o: &[f64],
    g_next: &[f64],
    grad: &mut Params,
    work: &mut Reverse,
    g_q: &mut Vec<f64>,
) {
    let n_p = g_next.len();
    let v = &tape.bl_v;
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let ug: f64 = v.iter().zip(g_next).map(|(a, b)| a * b).sum::<f64>() / norm;
    let g_v: Vec<f64> = v
        .iter()
        .zip(g_next)
        .map(|(&vi, &gi)| radius / norm * (gi - vi / norm * ug))
        .collect();
    let (al, be, ga) = (&tape.bl_q, &tape.bl_o, &tape.bl_a);
    let mut g_z = vec![0.0; rank];
    for r in 0..rank {
        let row = &p.bl_out[r * n_p..(r + 1) * n_p];
        g_z[r] = row.iter().zip(&g_v).map(|(w, g)| w * g).sum();
        let z = tape.bl_z[r];
        for (gw, &g) in grad.bl_out[r * n_p..(r + 1) * n_p].iter_mut().zip(&g_v) {
            *gw += z * g;
        }
    }
    let g_al: Vec<f64> = (0..rank).map(|r| g_z[r] * be[r] * ga[r]).collect();
    let g_be: Vec<f64> = (0..rank).map(|r| g_z[r] * al[r] * ga[r]).collect();
    let g_ga: Vec<f64> = (0..rank).map(|r| g_z[r] * al[r] * be[r]).collect();
    // For a factor U (rows x): ∂L/∂U[s, :] += x_s·g, and ∂L/∂x_s = U[s, :]·g into `into`.
    let factor = |u: &[f64], x: &[f64], g: &[f64], gu: &mut [f64], into: &mut Vec<f64>| {
        into.clear();
        for (s, &xs) in x.iter().enumerate() {
            let (row, grow) = (
                &u[s * rank..(s + 1) * rank],
                &mut gu[s * rank..(s + 1) * rank],
            );
            let mut acc = 0.0;
            for r in 0..rank {
                grow[r] += xs * g[r];
                acc += row[r] * g[r];
            }
            into.push(acc);
        }
    };
    factor(&p.bl_q, &tape.q, &g_al, &mut grad.bl_q, g_q);
    factor(&p.bl_o, phi_o, &g_be, &mut grad.bl_o, &mut work.g_phi_o);
    factor(&p.bl_a, phi_a, &g_ga, &mut grad.bl_a, &mut work.g_phi_a);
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
    let f = Fixed::with(m, cfg, Some(p));
    let (k, n_out) = (f.d.k, f.d.k * f.d.d_o);
    let windows: usize = seqs
        .iter()
        .map(|s| (cfg.burn_in..=s.len.saturating_sub(k)).count())
        .sum();
    let batch = Batch {
        // A refinement of the maps recomputes the features from the standardised inputs.
        maps: MapView::of(m, p),
        full: p.refines_filter(),
        // Regressors of the linear path per step (0 without one).
        n_lin: p.w_lin.len() / n_out.max(1),
        scale: 1.0 / windows.max(1) as f64,
        f,
        p,
        cfg,
    };
    // One sequence per piece, its loss and gradient added in sequence order: the same bits
    // on any number of threads.
    let shape = grad.as_deref().map(Params::zeros_like);
    let mut total = 0.0;
    let mut failed = None;
    parallel::ordered(
        seqs.len(),
        |_| (),
        |sweep: &mut Sweep, i, ()| {
            let mut g_i = shape.as_ref().map(Params::zeros_like);
            let adjoint = state_adjoint.and_then(|a| a.get(i).copied());
            let loss = batch.sequence(seqs[i], adjoint, sweep, g_i.as_mut());
            loss.map(|l| (l, g_i))
        },
        |_, result| match result {
            _ if failed.is_some() => {}
            Ok((loss, g_i)) => {
                total += loss;
                if let (Some(g), Some(g_i)) = (grad.as_deref_mut(), g_i) {
                    g.add(&g_i);
                }
            }
            Err(e) => failed = Some(e),
        },
    );
    match failed {
        Some(e) => Err(e),
        None => Ok(total),
    }
}

/// What the sweeps of one sequence reuse, kept across sequences by a worker: it allocates
/// per sequence at most (the tapes grow to the longest sequence).
#[derive(Default)]
struct Sweep {
    feat_a: Vec<f64>,
    feat_o: Vec<f64>,
    feat_psi: Vec<f64>,
    g_psi: Vec<f64>,
    tapes: Vec<Tape>,
    c_vec: Vec<f64>,
    next: Vec<f64>,
    reverse: Reverse,
    g_q: Vec<f64>,
    g_prev: Vec<f64>,
    y: Vec<f64>,
    cum: Vec<f64>,
    /// ∂L/∂ŷ_t, row t, where step t has a loss window.
    g_yhat: Vec<f64>,
    has_window: Vec<bool>,
}

/// What every sequence of a batch shares.
struct Batch<'a> {
    f: Fixed<'a>,
    p: &'a Params,
    cfg: &'a RefineConfig,
    maps: [MapView<'a>; 3],
    /// The projections and maps are refined: the features are recomputed.
    full: bool,
    /// Regressors of the linear path per step.
    n_lin: usize,
    /// 1 / (the batch's loss windows): the loss is their mean.
    scale: f64,
}

impl Batch<'_> {
    /// Sequence `s`'s share of the batch's loss, and its gradient added into `grad`;
    /// `adjoint` is the caller's ∂L_x/∂q_t along it.
    fn sequence(
        &self,
        s: &Sequence,
        adjoint: Option<&[f64]>,
        sweep: &mut Sweep,
        grad: Option<&mut Params>,
    ) -> Result<f64, pscm_core::Error> {
        let (f, p, cfg, maps, full) = (&self.f, self.p, self.cfg, self.maps, self.full);
        let (n_lin, scale) = (self.n_lin, self.scale);
        let d = f.d;
        let (k, p_fa, n_out) = (d.k, d.p_fa, d.k * d.d_o);
        let Sweep {
            feat_a,
            feat_o,
            feat_psi,
            g_psi,
            tapes,
            c_vec,
            next,
            reverse,
            g_q,
            g_prev,
            y,
            cum,
            g_yhat,
            has_window,
        } = sweep;
        zeroed(g_psi, p_fa);
        zeroed(y, n_out);
        zeroed(cum, n_out);
        let mut total = 0.0;
        if full {
            zeroed(feat_a, s.len * d.p_a);
            zeroed(feat_o, s.len * d.p_o);
            zeroed(feat_psi, s.len * p_fa);
            let n_fa = d.k * d.d_a;
            for t in 0..s.len {
                let [mo, ma, mf] = maps;
                ma.forward(
                    &s.s_a[t * d.d_a..(t + 1) * d.d_a],
                    &mut feat_a[t * d.p_a..(t + 1) * d.p_a],
                );
                mo.forward(
                    &s.s_o[t * d.d_o..(t + 1) * d.d_o],
                    &mut feat_o[t * d.p_o..(t + 1) * d.p_o],
                );
                if t + k <= s.len {
                    mf.forward(
                        &s.s_fa[t * n_fa..(t + 1) * n_fa],
                        &mut feat_psi[t * p_fa..(t + 1) * p_fa],
                    );
                }
            }
        }
        let (phi_a_all, phi_o_all, psi_all): (&[f64], &[f64], &[f64]) = if full {
            (feat_a, feat_o, feat_psi)
        } else {
            (&s.phi_a, &s.phi_o, &s.psi_a)
        };
        let mut q = p.q0.clone();
        zeroed(g_yhat, s.len * n_out);
        has_window.clear();
        has_window.resize(s.len, false);
        let keep = grad.is_some();
        if tapes.len() < if keep { s.len } else { 1 } {
            tapes.resize_with(if keep { s.len } else { 1 }, Tape::default);
        }
        for t in 0..s.len {
            if t >= cfg.burn_in && t + k <= s.len {
                // ŷ = W_hᵀ(q ⊗ ψa_t)
                let psi = &psi_all[t * p_fa..(t + 1) * p_fa];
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
                // ŷ += W_linᵀ x_t, the linear path's part
                let x_lin = &s.lin_x[t * n_lin..(t + 1) * n_lin];
                for (r, &x) in x_lin.iter().enumerate() {
                    let row = &p.w_lin[r * n_out..(r + 1) * n_out];
                    for c in 0..n_out {
                        y[c] += x * row[c];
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
                f,
                p,
                &q,
                &phi_a_all[t * d.p_a..(t + 1) * d.p_a],
                &phi_o_all[t * d.p_o..(t + 1) * d.p_o],
                tape,
                c_vec,
                next,
            )?;
            std::mem::swap(&mut q, next);
            if q.iter().any(|x| !x.is_finite()) {
                return Err(pscm_core::Error::Diverged);
            }
        }
        let Some(g) = grad else {
            return Ok(total);
        };
        // Reverse sweep: gq holds ∂L/∂q_t, t from T−1 down to 0.
        zeroed(g_q, d.p);
        for t in (0..s.len).rev() {
            // q_{t+1} = f(q_t): the incoming g_q is ∂L/∂q_{t+1}.
            let phi_a = &phi_a_all[t * d.p_a..(t + 1) * d.p_a];
            let phi_o = &phi_o_all[t * d.p_o..(t + 1) * d.p_o];
            backward_step(f, p, &tapes[t], phi_a, phi_o, g_q, g, reverse, g_prev)?;
            // Loss term at t (uses q_t).
            if has_window[t] {
                let gy = &g_yhat[t * n_out..(t + 1) * n_out];
                let q_t = &tapes[t].q;
                let psi = &psi_all[t * p_fa..(t + 1) * p_fa];
                g_psi.iter_mut().for_each(|x| *x = 0.0);
                for (si, &qs) in q_t.iter().enumerate() {
                    for (j, &pa) in psi.iter().enumerate() {
                        let base = (si * p_fa + j) * n_out;
                        let mut acc = 0.0;
                        for c in 0..n_out {
                            g.w_h[base + c] += qs * pa * gy[c];
                            acc += p.w_h[base + c] * gy[c];
                        }
                        g_prev[si] += pa * acc;
                        // ŷ = W_hᵀ(q⊗ψa): ∂L/∂ψa_j = Σ_s q_s·W_h[(s, j), :]·gy
                        g_psi[j] += qs * acc;
                    }
                }
                if full {
                    let n_fa = d.k * d.d_a;
                    let [_, _, mf] = maps;
                    mf.backward(
                        &s.s_fa[t * n_fa..(t + 1) * n_fa],
                        g_psi,
                        &mut g.fa_freqs,
                        &mut g.fa_proj,
                    );
                }
                // ∂L/∂W_lin[r, :] += x_r·∂L/∂ŷ
                let x_lin = &s.lin_x[t * n_lin..(t + 1) * n_lin];
                for (r, &x) in x_lin.iter().enumerate() {
                    for (gw, &gc) in g.w_lin[r * n_out..(r + 1) * n_out].iter_mut().zip(gy) {
                        *gw += x * gc;
                    }
                }
            }
            if full {
                // The filter's features of step t: ∂L/∂φa_t, ∂L/∂φo_t into their maps.
                let [mo, ma, _] = maps;
                ma.backward(
                    &s.s_a[t * d.d_a..(t + 1) * d.d_a],
                    &reverse.g_phi_a,
                    &mut g.act_freqs,
                    &mut g.act_proj,
                );
                mo.backward(
                    &s.s_o[t * d.d_o..(t + 1) * d.d_o],
                    &reverse.g_phi_o,
                    &mut g.obs_freqs,
                    &mut g.obs_proj,
                );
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
            std::mem::swap(g_q, g_prev);
        }
        for (gq0, &x) in g.q0.iter_mut().zip(g_q.iter()) {
            *gq0 += x;
        }
        Ok(total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::refine::fixture::small;
    use crate::refine::tape::{BLOCK_NAMES, forward_step};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Central finite differences against the analytic gradient, per parameter block.
    #[test]
    fn gradient_matches_finite_differences_per_block() {
        // Seed 3 also weighs the horizons (α = 1.5); seed 6 is a model of increments, seed 8
        // has a linear path; the scope `all` checks every projection, λ and frequency too.
        use crate::fit::config::RefineScope;
        for (seed, power, scope) in [
            (2, 0.0, RefineScope::Weights),
            (3, 1.5, RefineScope::Weights),
            (6, 0.5, RefineScope::Weights),
            (8, 0.0, RefineScope::Weights),
            (2, 0.0, RefineScope::All),
            (6, 0.5, RefineScope::All),
            (8, 0.0, RefineScope::All),
            (9, 0.0, RefineScope::Filter),
            (10, 0.0, RefineScope::Weights),
            (10, 0.5, RefineScope::Filter),
            (10, 0.0, RefineScope::All),
        ] {
            let (m, trajs) = small(seed);
            let seqs: Vec<Sequence> = trajs
                .iter()
                .map(|t| Sequence::new(&m, &t.filter_input(1, m.config.increments)))
                .collect();
            let refs: Vec<&Sequence> = seqs.iter().collect();
            let cfg = RefineConfig {
                // From t = 0 on, so that q_0's gradient is large enough to check.
                burn_in: if m.config.increments || m.linear.is_some() {
                    0
                } else {
                    2
                },
                horizon_weight_power: power,
                ..RefineConfig::default()
            };
            let p = Params::of_scope(&m, scope);
            // The linear path leaves the other blocks gradients of 1e-4…1e-3, where differences
            // of step 1e-5 round off to 1e-5 relative (measured: the error falls as the step
            // grows to 1e-3): the larger step there.
            let step = if seed >= 8 { 1e-3 } else { 1e-5 };
            let mut g = p.zeros_like();
            loss_and_grad(&m, &p, &refs, &cfg, Some(&mut g)).unwrap();
            assert_eq!(seed == 8, !p.w_lin.is_empty());
            assert_eq!(seed == 10, !p.bl_out.is_empty());
            assert_eq!(scope == RefineScope::All, !p.fa_freqs.is_empty());
            for (b, name) in BLOCK_NAMES.iter().enumerate() {
                let n = p.blocks()[b].len();
                if n == 0 {
                    continue;
                }
                let (mut diff2, mut norm2) = (0.0, 0.0);
                for i in 0..n {
                    let h = step * p.blocks()[b][i].abs().max(1e-2);
                    let at = |delta: f64| {
                        let mut q = p.clone();
                        q.blocks_mut()[b][i] += delta;
                        loss_and_grad(&m, &q, &refs, &cfg, None).unwrap()
                    };
                    // Fourth-order central differences: truncation O(h⁴) lets the larger
                    // step keep round-off down.
                    let fd = (8.0 * (at(h) - at(-h)) - (at(2.0 * h) - at(-2.0 * h))) / (12.0 * h);
                    diff2 += (fd - g.blocks()[b][i]).powi(2);
                    norm2 += fd * fd;
                }
                let rel = (diff2 / norm2).sqrt();
                eprintln!(
                    "gradient check seed {seed} {scope:?} {name}: relative error {rel:.2e} (|g| {:.2e})",
                    norm2.sqrt()
                );
                assert!(
                    rel < 1e-6,
                    "seed {seed} {scope:?} {name}: relative error {rel:e}"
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
}
