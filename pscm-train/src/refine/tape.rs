//! The forward pass of the refinement's loss: the refined parameters ([`Params`]), a
//! trajectory as the filter sees it ([`Sequence`]), the tensors held fixed, and one filter
//! step (docs/algorithm.md §5) that keeps every intermediate on a tape for the reverse sweep.
//! A test holds it equal to `pscm_core::step`.

use crate::data::Trajectory;
use crate::fit::config::{RefineConfig, RefineScope};
use crate::fit::linear::{Shape as LinearShape, Standardise, regressors};
use crate::fit::model::Model;
use pscm_core::linalg::{cholesky_in_place, cholesky_solve_in_place};

/// `w_h = h^α / mean_h(h^α)` for h = 1..k.
pub fn horizon_weights(k: usize, power: f64) -> Vec<f64> {
    let raw: Vec<f64> = (1..=k).map(|h| (h as f64).powf(power)).collect();
    let mean = raw.iter().sum::<f64>() / k.max(1) as f64;
    raw.iter().map(|w| w / mean).collect()
}

/// The refined parameter blocks, flattened. The blocks a scope leaves alone are empty
/// (`W_lin` without a linear path; the projections, λ and frequencies under
/// [`RefineScope::Weights`]; the frequencies under [`RefineScope::Filter`]).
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
    /// `W_lin` of the linear path (`L·(d_o+d_a) + k·d_a + 1 × k·d_o`; empty without one).
    pub w_lin: Vec<f64>,
    /// `U_ξa` (`p_a·p_fa × p_ξa`).
    pub u_xa: Vec<f64>,
    /// `U_oo` (`p_o² × p_oo`).
    pub u_oo: Vec<f64>,
    /// `U_ξo` (`p_fo·p_o × p_ξo`).
    pub u_xo: Vec<f64>,
    /// `U_st` (`p_fo·p_fa × p`).
    pub u_st: Vec<f64>,
    /// `[log λ]`, the filter's kernel-Bayes-rule regulariser.
    pub log_lambda: Vec<f64>,
    /// Projection of φ_o (`2D × p_o`).
    pub obs_proj: Vec<f64>,
    /// Projection of φ_a (`2D × p_a`).
    pub act_proj: Vec<f64>,
    /// Projection of φ_fa (`2D × p_fa`).
    pub fa_proj: Vec<f64>,
    /// Frequencies of φ_o (`D × d_o`, divided by σ).
    pub obs_freqs: Vec<f64>,
    /// Frequencies of φ_a (`D × d_a`).
    pub act_freqs: Vec<f64>,
    /// Frequencies of φ_fa (`D × k·d_a`).
    pub fa_freqs: Vec<f64>,
    /// The bilinear filter's `U_q` (`p × R`; empty for kernel Bayes rule), refined in every
    /// scope as W_ex is.
    pub bl_q: Vec<f64>,
    /// The bilinear filter's `U_o` (`p_o × R`).
    pub bl_o: Vec<f64>,
    /// The bilinear filter's `U_a` (`p_a × R`).
    pub bl_a: Vec<f64>,
    /// The bilinear filter's `U_out` (`R × p`).
    pub bl_out: Vec<f64>,
}

/// Names of the blocks of [`Params::blocks`], in order.
pub const BLOCK_NAMES: [&str; BLOCKS] = [
    "W_ex",
    "W_oo",
    "W_h",
    "q0",
    "W_lin",
    "U_xa",
    "U_oo",
    "U_xo",
    "U_st",
    "log_lambda",
    "obs_proj",
    "act_proj",
    "fa_proj",
    "obs_freqs",
    "act_freqs",
    "fa_freqs",
    "bilinear_U_q",
    "bilinear_U_o",
    "bilinear_U_a",
    "bilinear_U_out",
];

/// Number of parameter blocks.
pub const BLOCKS: usize = 20;

/// Whether each block of [`Params::blocks`] is a weight matrix, which weight decay shrinks
/// (not q_0, λ or the frequencies).
pub const DECAYED: [bool; BLOCKS] = [
    true, true, true, false, true, true, true, true, true, false, true, true, true, false, false,
    false, true, true, true, true,
];

impl Params {
    /// The blocks of a model that [`RefineScope::Weights`] refines.
    pub fn of(m: &Model) -> Params {
        Params::of_scope(m, RefineScope::Weights)
    }

    /// The blocks of a model that `scope` refines (the others empty).
    pub fn of_scope(m: &Model, scope: RefineScope) -> Params {
        let filter = scope != RefineScope::Weights;
        let all = scope == RefineScope::All;
        let take = |v: &Vec<f64>, on: bool| if on { v.clone() } else { Vec::new() };
        let bl = m.bilinear.as_ref();
        let factor = |f: fn(&crate::fit::model::Bilinear) -> &Vec<f64>| {
            bl.map_or(Vec::new(), |b| f(b).clone())
        };
        Params {
            w_ex: m.w_ex.clone(),
            w_oo: m.w_oo.clone(),
            w_h: m.w_h.clone(),
            q0: m.q0.clone(),
            // The recursive form's weights stay as fitted: its rollout is a fixed part of
            // each window's forecast ([`Sequence::of`] takes it off the targets).
            w_lin: m
                .linear
                .as_ref()
                .filter(|l| l.recursive.is_none())
                .map_or(Vec::new(), |l| l.w.clone()),
            u_xa: take(&m.u_xa, filter),
            u_oo: take(&m.u_oo, filter),
            u_xo: take(&m.u_xo, filter),
            u_st: take(&m.u_st, filter),
            // The bilinear filter has no kernel-Bayes-rule regulariser.
            log_lambda: if filter && bl.is_none() {
                vec![m.lambda_filter().ln()]
            } else {
                Vec::new()
            },
            obs_proj: take(&m.obs_map.proj, filter),
            act_proj: take(&m.act_map.proj, filter),
            fa_proj: take(&m.fut_act_map.proj, filter),
            obs_freqs: take(&m.obs_map.freqs, all),
            act_freqs: take(&m.act_map.freqs, all),
            fa_freqs: take(&m.fut_act_map.freqs, all),
            bl_q: factor(|b| &b.u_q),
            bl_o: factor(|b| &b.u_o),
            bl_a: factor(|b| &b.u_a),
            bl_out: factor(|b| &b.u_out),
        }
    }

    /// Zeros in the shapes of these parameters (a gradient to accumulate into).
    pub fn zeros_like(&self) -> Params {
        let z = |v: &Vec<f64>| vec![0.0; v.len()];
        Params {
            w_ex: z(&self.w_ex),
            w_oo: z(&self.w_oo),
            w_h: z(&self.w_h),
            q0: z(&self.q0),
            w_lin: z(&self.w_lin),
            u_xa: z(&self.u_xa),
            u_oo: z(&self.u_oo),
            u_xo: z(&self.u_xo),
            u_st: z(&self.u_st),
            log_lambda: z(&self.log_lambda),
            obs_proj: z(&self.obs_proj),
            act_proj: z(&self.act_proj),
            fa_proj: z(&self.fa_proj),
            obs_freqs: z(&self.obs_freqs),
            act_freqs: z(&self.act_freqs),
            fa_freqs: z(&self.fa_freqs),
            bl_q: z(&self.bl_q),
            bl_o: z(&self.bl_o),
            bl_a: z(&self.bl_a),
            bl_out: z(&self.bl_out),
        }
    }

    /// `self += other`, block by block (two gradients of the same shape).
    pub fn add(&mut self, other: &Params) {
        for (a, b) in self.blocks_mut().into_iter().zip(other.blocks()) {
            a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
        }
    }

    /// The blocks in a fixed order (for optimisers and norms; names in [`BLOCK_NAMES`]).
    pub fn blocks_mut(&mut self) -> [&mut Vec<f64>; BLOCKS] {
        [
            &mut self.w_ex,
            &mut self.w_oo,
            &mut self.w_h,
            &mut self.q0,
            &mut self.w_lin,
            &mut self.u_xa,
            &mut self.u_oo,
            &mut self.u_xo,
            &mut self.u_st,
            &mut self.log_lambda,
            &mut self.obs_proj,
            &mut self.act_proj,
            &mut self.fa_proj,
            &mut self.obs_freqs,
            &mut self.act_freqs,
            &mut self.fa_freqs,
            &mut self.bl_q,
            &mut self.bl_o,
            &mut self.bl_a,
            &mut self.bl_out,
        ]
    }

    /// The blocks in a fixed order.
    pub fn blocks(&self) -> [&Vec<f64>; BLOCKS] {
        [
            &self.w_ex,
            &self.w_oo,
            &self.w_h,
            &self.q0,
            &self.w_lin,
            &self.u_xa,
            &self.u_oo,
            &self.u_xo,
            &self.u_st,
            &self.log_lambda,
            &self.obs_proj,
            &self.act_proj,
            &self.fa_proj,
            &self.obs_freqs,
            &self.act_freqs,
            &self.fa_freqs,
            &self.bl_q,
            &self.bl_o,
            &self.bl_a,
            &self.bl_out,
        ]
    }

    /// The projections, λ and the maps' projections are refined ([`RefineScope::Filter`]
    /// or wider): the features change with the parameters.
    pub fn refines_filter(&self) -> bool {
        !self.obs_proj.is_empty()
    }

    /// Writes the blocks into a model (the empty ones leave the model's tensors as they
    /// are; refined frequencies are marked so that `model.json` keeps them).
    pub fn store(&self, m: &mut Model) {
        m.w_ex.clone_from(&self.w_ex);
        m.w_oo.clone_from(&self.w_oo);
        m.w_h.clone_from(&self.w_h);
        m.q0.clone_from(&self.q0);
        if let Some(l) = m.linear.as_mut().filter(|l| l.recursive.is_none()) {
            l.w.clone_from(&self.w_lin);
        }
        let put = |to: &mut Vec<f64>, from: &Vec<f64>| {
            if !from.is_empty() {
                to.clone_from(from);
            }
        };
        put(&mut m.u_xa, &self.u_xa);
        put(&mut m.u_oo, &self.u_oo);
        put(&mut m.u_xo, &self.u_xo);
        put(&mut m.u_st, &self.u_st);
        put(&mut m.obs_map.proj, &self.obs_proj);
        put(&mut m.act_map.proj, &self.act_proj);
        put(&mut m.fut_act_map.proj, &self.fa_proj);
        if let Some(&l) = self.log_lambda.first() {
            m.refined_lambda_filter = Some(l.exp());
        }
        if let Some(b) = m.bilinear.as_mut() {
            put(&mut b.u_q, &self.bl_q);
            put(&mut b.u_o, &self.bl_o);
            put(&mut b.u_a, &self.bl_a);
            put(&mut b.u_out, &self.bl_out);
        }
        for (map, freqs) in [
            (&mut m.obs_map, &self.obs_freqs),
            (&mut m.act_map, &self.act_freqs),
            (&mut m.fut_act_map, &self.fa_freqs),
        ] {
            if !freqs.is_empty() {
                map.set_trained_freqs(freqs.clone());
            }
        }
    }
}

/// One feature map as a refinement sees it: its frequencies and projection, the model's or
/// the refined ones.
#[derive(Clone, Copy)]
pub(super) struct MapView<'a> {
    /// `D × d`, divided by σ.
    pub(super) freqs: &'a [f64],
    /// `2D × p`.
    pub(super) proj: &'a [f64],
    /// Input dimension d.
    pub(super) d: usize,
    /// Output dimension p.
    pub(super) p: usize,
}

impl<'a> MapView<'a> {
    /// The model's maps φ_o, φ_a, φ_fa with the refined blocks of `p` where it has them.
    pub(super) fn of(m: &'a Model, p: &'a Params) -> [MapView<'a>; 3] {
        let pick = |own: &'a Vec<f64>, refined: &'a Vec<f64>| -> &'a [f64] {
            if refined.is_empty() { own } else { refined }
        };
        let d = m.dims;
        [
            MapView {
                freqs: pick(&m.obs_map.freqs, &p.obs_freqs),
                proj: pick(&m.obs_map.proj, &p.obs_proj),
                d: d.d_o,
                p: d.p_o,
            },
            MapView {
                freqs: pick(&m.act_map.freqs, &p.act_freqs),
                proj: pick(&m.act_map.proj, &p.act_proj),
                d: d.d_a,
                p: d.p_a,
            },
            MapView {
                freqs: pick(&m.fut_act_map.freqs, &p.fa_freqs),
                proj: pick(&m.fut_act_map.proj, &p.fa_proj),
                d: d.k * d.d_a,
                p: d.p_fa,
            },
        ]
    }

    fn num_freqs(&self) -> usize {
        self.freqs.len() / self.d.max(1)
    }

    /// `(sin u_j, cos u_j)` of every frequency, `u_j = ω_jᵀs`, in [`crate::fit::trig`]'s
    /// blocks.
    fn sin_cos(&self, s: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let u: Vec<f64> = self
            .freqs
            .chunks_exact(self.d.max(1))
            .map(|row| row.iter().zip(s).fold(0.0, |acc, (&w, &x)| acc + x * w))
            .collect();
        let (mut sin, mut cos) = (vec![0.0; u.len()], vec![0.0; u.len()]);
        crate::fit::trig::scaled_sin_cos(&u, 1.0, &mut sin, &mut cos);
        (sin, cos)
    }

    /// `out = φ(s) = D^{−1/2}·Σ_j (cos(u_j)·U[j, :] + sin(u_j)·U[D+j, :])`, `u_j = ω_jᵀs`,
    /// for a standardised input `s` (the core's map, in the same order of operations).
    pub(super) fn forward(&self, s: &[f64], out: &mut [f64]) {
        let nf = self.num_freqs();
        let r = 1.0 / (nf as f64).sqrt();
        out.iter_mut().for_each(|x| *x = 0.0);
        let (sines, cosines) = self.sin_cos(s);
        for j in 0..nf {
            let (a, b) = (cosines[j] * r, sines[j] * r);
            let uc = &self.proj[j * self.p..(j + 1) * self.p];
            let us = &self.proj[(nf + j) * self.p..(nf + j + 1) * self.p];
            for (o, (&wc, &ws)) in out.iter_mut().zip(uc.iter().zip(us)) {
                *o += a * wc;
                *o += b * ws;
            }
        }
    }

    /// Reverse of [`MapView::forward`] at `s` given `g = ∂L/∂φ`: `∂L/∂U[j, :] +=
    /// D^{−1/2}·(cos u_j, sin u_j)·g` into `g_proj`, and, when `g_freqs` is not empty,
    /// `∂L/∂ω_j += D^{−1/2}·(−sin u_j·U[j, :]·g + cos u_j·U[D+j, :]·g)·s`.
    pub(super) fn backward(&self, s: &[f64], g: &[f64], g_freqs: &mut [f64], g_proj: &mut [f64]) {
        let nf = self.num_freqs();
        let r = 1.0 / (nf as f64).sqrt();
        let (sines, cosines) = self.sin_cos(s);
        for j in 0..nf {
            let (sin, cos) = (sines[j], cosines[j]);
            let (a, b) = (cos * r, sin * r);
            let (gc, gs) = g_proj.split_at_mut(nf * self.p);
            for (c, &gi) in g.iter().enumerate() {
                gc[j * self.p + c] += a * gi;
                gs[j * self.p + c] += b * gi;
            }
            if !g_freqs.is_empty() {
                let uc = &self.proj[j * self.p..(j + 1) * self.p];
                let us = &self.proj[(nf + j) * self.p..(nf + j + 1) * self.p];
                let (dc, ds) = uc
                    .iter()
                    .zip(us)
                    .zip(g)
                    .fold((0.0, 0.0), |(x, y), ((&wc, &ws), &gi)| {
                        (x + wc * gi, y + ws * gi)
                    });
                let gu = r * (-sin * dc + cos * ds);
                for (gw, &x) in g_freqs[j * self.d..(j + 1) * self.d].iter_mut().zip(s) {
                    *gw += gu * x;
                }
            }
        }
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
    /// The linear path's regressors x_t for t + k ≤ T, `T×n_lin` (zero beyond; empty
    /// without a linear path).
    pub(super) lin_x: Vec<f64>,
    /// The maps' standardised inputs z(a_t) (`T×d_a`), z(o_t) (`T×d_o`) and z(ā_t)
    /// (`T×k·d_a`, zero beyond t + k ≤ T): what a refinement of the maps recomputes the
    /// features from.
    pub(super) s_a: Vec<f64>,
    pub(super) s_o: Vec<f64>,
    pub(super) s_fa: Vec<f64>,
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
        let lin_shape = m
            .linear
            .as_ref()
            .filter(|l| l.recursive.is_none())
            .map(|l| LinearShape {
                d_o: d.d_o,
                d_a: d.d_a,
                k: d.k,
                lags: l.lags,
            });
        let n_lin = lin_shape.map_or(0, |s| s.dim());
        let mut s = Sequence {
            len,
            phi_a,
            phi_o,
            psi_a: vec![0.0; len * d.p_fa],
            target: vec![0.0; len * d.k * d.d_o],
            lin_x: vec![0.0; len * n_lin],
            s_a: vec![0.0; len * d.d_a],
            s_o: vec![0.0; len * d.d_o],
            s_fa: vec![0.0; len * d.k * d.d_a],
        };
        let standardise = |map: &crate::fit::features::FeatureMap, x: &[f64], out: &mut [f64]| {
            for (i, (o, &v)) in out.iter_mut().zip(x).enumerate() {
                *o = (v - map.offset[i]) * map.inv_scale[i];
            }
        };
        let z = Standardise {
            obs: &m.obs_map,
            act: &m.act_map,
        };
        for i in 0..len {
            standardise(
                &m.act_map,
                &t.act[i * d.d_a..(i + 1) * d.d_a],
                &mut s.s_a[i * d.d_a..(i + 1) * d.d_a],
            );
            standardise(
                &m.obs_map,
                &t.obs[i * d.d_o..(i + 1) * d.d_o],
                &mut s.s_o[i * d.d_o..(i + 1) * d.d_o],
            );
            if i + d.k <= len {
                let n = d.k * d.d_a;
                standardise(
                    &m.fut_act_map,
                    &t.act[i * d.d_a..(i + d.k) * d.d_a],
                    &mut s.s_fa[i * n..(i + 1) * n],
                );
            }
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
                if let Some(shape) = lin_shape {
                    regressors(shape, z, t, i, &mut s.lin_x[i * n_lin..(i + 1) * n_lin]);
                }
                // A recursive path's rollout is fixed: the state fits what it leaves.
                if let Some(lin) = parts.linear.as_ref().filter(|l| l.recursive.is_some()) {
                    let n_out = d.k * d.d_o;
                    let lags = lin.lags;
                    let shape = LinearShape {
                        d_o: d.d_o,
                        d_a: d.d_a,
                        k: d.k,
                        lags,
                    };
                    let mut x = vec![0.0; shape.dim()];
                    regressors(shape, z, t, i, &mut x);
                    let mut path = vec![0.0; n_out];
                    pscm_core::linear::add_forecast(
                        &core,
                        &x[..lags * (d.d_o + d.d_a)],
                        &t.act[i * d.d_a..(i + d.k) * d.d_a],
                        &mut path,
                    );
                    for (y, v) in s.target[i * n_out..(i + 1) * n_out].iter_mut().zip(&path) {
                        *y -= v;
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
    /// The bilinear filter's rank and radius ρ (`None`: kernel Bayes rule).
    pub(super) bilinear: Option<(usize, f64)>,
}

impl<'a> Fixed<'a> {
    /// The model's tensors.
    #[cfg(test)]
    pub(super) fn of(m: &'a Model, cfg: &RefineConfig) -> Fixed<'a> {
        Self::with(m, cfg, None)
    }

    /// The model's tensors, the refined ones of `p` in their place where it has them.
    pub(super) fn with(m: &'a Model, cfg: &RefineConfig, p: Option<&'a Params>) -> Fixed<'a> {
        let (k, d_o) = (m.dims.k, m.dims.d_o);
        let wh = horizon_weights(k, cfg.horizon_weight_power);
        let pick = |own: &'a Vec<f64>, refined: Option<&'a Vec<f64>>| -> &'a [f64] {
            match refined {
                Some(r) if !r.is_empty() => r,
                _ => own,
            }
        };
        let lambda = match p.and_then(|p| p.log_lambda.first()) {
            Some(l) => l.exp(),
            None => m.lambda_filter(),
        };
        Fixed {
            d: m.dims,
            u_xa: pick(&m.u_xa, p.map(|p| &p.u_xa)),
            u_oo: pick(&m.u_oo, p.map(|p| &p.u_oo)),
            u_xo: pick(&m.u_xo, p.map(|p| &p.u_xo)),
            u_st: pick(&m.u_st, p.map(|p| &p.u_st)),
            lambda,
            weight: (0..k * d_o)
                .map(|i| wh[i / d_o] * m.obs_scale[i % d_o].powi(2))
                .collect(),
            integrate: m.config.increments,
            bilinear: m.bilinear.as_ref().map(|b| (b.rank, b.radius)),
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
    /// c = mat(W_ooᵀq)·φa (`p_oo`).
    pub(super) c_vec: Vec<f64>,
    pub(super) chol: Vec<f64>,
    pub(super) v: Vec<f64>,
    pub(super) a: Vec<f64>,
    /// The bilinear filter's `U_qᵀq`, `U_oᵀφo`, `U_aᵀφa`, their product z (R each) and
    /// `v = U_outᵀz` (p, before the normalisation).
    pub(super) bl_q: Vec<f64>,
    pub(super) bl_o: Vec<f64>,
    pub(super) bl_a: Vec<f64>,
    pub(super) bl_z: Vec<f64>,
    pub(super) bl_v: Vec<f64>,
}

/// `out = Uᵀx` for a row-major `U` of `x.len()` rows and `out.len()` columns, the sum over
/// the rows in order (the core's `axpy_rows`).
fn transposed_times(u: &[f64], x: &[f64], out: &mut Vec<f64>, cols: usize) {
    zeroed(out, cols);
    for (s, &xs) in x.iter().enumerate() {
        for (o, &w) in out.iter_mut().zip(&u[s * cols..(s + 1) * cols]) {
            *o += xs * w;
        }
    }
}

/// The bilinear filter's step (docs/algorithm.md §5b) keeping its intermediates:
/// `q' = ρ·v/‖v‖`, `v = U_outᵀ((U_qᵀq) ⊙ (U_oᵀφo) ⊙ (U_aᵀφa))`, in the core's order.
fn bilinear_step_into(
    (rank, radius): (usize, f64),
    p: &Params,
    q: &[f64],
    phi_a: &[f64],
    phi_o: &[f64],
    tape: &mut Tape,
    q_next: &mut Vec<f64>,
) -> Result<(), pscm_core::Error> {
    transposed_times(&p.bl_q, q, &mut tape.bl_q, rank);
    transposed_times(&p.bl_o, phi_o, &mut tape.bl_o, rank);
    transposed_times(&p.bl_a, phi_a, &mut tape.bl_a, rank);
    tape.bl_z.clear();
    tape.bl_z
        .extend((0..rank).map(|r| tape.bl_q[r] * tape.bl_o[r] * tape.bl_a[r]));
    let n_p = q.len();
    transposed_times(&p.bl_out, &tape.bl_z, &mut tape.bl_v, n_p);
    let norm = tape.bl_v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return Err(pscm_core::Error::Diverged);
    }
    let f = radius / norm;
    q_next.clear();
    q_next.extend(tape.bl_v.iter().map(|x| x * f));
    Ok(())
}

/// `v` as `n` zeros, reusing its allocation.
pub(super) fn zeroed(v: &mut Vec<f64>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// One step of the filter (docs/algorithm.md §5) keeping its intermediates; returns q_{t+1}.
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
    if let Some(bl) = f.bilinear {
        return bilinear_step_into(bl, p, q, phi_a, phi_o, tape, q_next);
    }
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
    tape.c_vec.clear();
    tape.c_vec.extend_from_slice(c_vec);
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
        // Seed 10: the bilinear filter.
        for seed in [1, 10] {
            tape_forward_equals_the_core_step_of(seed);
        }
    }

    fn tape_forward_equals_the_core_step_of(seed: u64) {
        let (m, trajs) = small(seed);
        assert_eq!(seed == 10, m.bilinear.is_some());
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
