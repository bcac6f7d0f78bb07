//! The forward pass of the refinement's loss: the refined parameters ([`Params`]), a
//! trajectory as the filter sees it ([`Sequence`]), the tensors held fixed, and one filter
//! step (ALGORITHM.md §5) that keeps every intermediate on a tape for the reverse sweep.
//! A test holds it equal to `pscm_core::step`.

use crate::data::Trajectory;
use crate::fit::config::RefineConfig;
use crate::fit::model::Model;
use pscm_core::linalg::{cholesky_in_place, cholesky_solve_in_place};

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
    pub(super) len: usize,
    /// φ_a(a_t), `T×p_a`.
    pub(super) phi_a: Vec<f64>,
    /// φ_o(o_t), `T×p_o`.
    pub(super) phi_o: Vec<f64>,
    /// ψa_t = φ_fa(ā_t) for t + k ≤ T, `T×p_fa` (zero beyond).
    pub(super) psi_a: Vec<f64>,
    /// ō_t in standardised units, `T×k·d_o` (zero beyond).
    pub(super) target: Vec<f64>,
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
pub(super) struct Fixed<'a> {
    pub(super) d: crate::fit::model::DimsRecord,
    pub(super) u_xa: &'a [f64],
    pub(super) u_oo: &'a [f64],
    pub(super) u_xo: &'a [f64],
    pub(super) u_st: &'a [f64],
    pub(super) lambda: f64,
    /// Loss weight of each output `(h, c)`: w_h·s_c².
    pub(super) weight: Vec<f64>,
    /// The model forecasts increments: the loss is on their running sums (the observations).
    pub(super) integrate: bool,
}

impl<'a> Fixed<'a> {
    pub(super) fn of(m: &'a Model, cfg: &RefineConfig) -> Fixed<'a> {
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
pub(super) struct Tape {
    pub(super) q: Vec<f64>,
    pub(super) c_xi: Vec<f64>,
    pub(super) b: Vec<f64>,
    pub(super) c: Vec<f64>,
    pub(super) c_oo: Vec<f64>,
    pub(super) chol: Vec<f64>,
    pub(super) v: Vec<f64>,
    pub(super) a: Vec<f64>,
}

/// `v` as `n` zeros, reusing its allocation.
pub(super) fn zeroed(v: &mut Vec<f64>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// One step of the filter (ALGORITHM.md §5) keeping its intermediates; returns q_{t+1}.
#[cfg(test)]
pub(super) fn forward_step(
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
pub(super) fn forward_step_into(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::refine::fixture::small;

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
}
