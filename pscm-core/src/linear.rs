//! The linear path beside the state: a predictor of the forecast window from the last `L`
//! (observation, action) pairs and the planned actions, to which the PSCM adds its forecast
//! of what it leaves. It has two forms.
//!
//! **Direct** (ARX's form): one linear map to the whole window,
//!
//! `ô_std = W_linᵀ x_t + W_hᵀ(q_t ⊗ φ_fa(ā_t))`,
//! `x_t = [z(o_{t−L}), z(a_{t−L}), …, z(o_{t−1}), z(a_{t−1}), z(a_t), …, z(a_{t+k−1}), 1]`.
//!
//! **Recursive** (a nonlinear ARX model rolled out): a one-step predictor of the next
//! observation's standardised increment from the last `L` pairs and the action of the step,
//! with random Fourier features of that regressor,
//!
//! `r_j = [z(o_{t+j−L}), z(a_{t+j−L}), …, z(o_{t+j−1}), z(a_{t+j−1}), z(a_{t+j})]`,
//! `z(ô_{t+j}) = z(o_{t+j−1}) + W_1ᵀ[x_j ; 1] + U_rᵀ z_r(x_j)`,
//!
//! `x_j` being `r_j` in the path's [`StepForm`]: as it is, or with each older observation
//! replaced by its difference to the next one;
//! rolled out over the horizon, j = 0..k−1, each forecast `ô_{t+j}` (clamped to the training
//! range) taking the place of the observation in the history of the next (there clamped to
//! the training range widened to the observations the history held; `z_r` the feature map's
//! `D^{−1/2}[cos(V_rᵀs) ; sin(V_rᵀs)]` of its standardised input, `U_r` its `2D × d_o`
//! weights in the map's projection slot). A direct map to the window must learn how k planned
//! actions compound through a nonlinear system from a `k·d_a`-dimensional input; the
//! recursive form learns one step, in `L·(d_o+d_a) + d_a` dimensions, and lets the rollout
//! compound it.
//!
//! **Control-affine** (`affine`): the step is affine in the actions it sees, with
//! coefficients that are functions of the observations alone,
//!
//! `Δz_j = W_1ᵀ[x_j ; 1] + U_0ᵀ z_r(x_j) + Σ_i w_i·U_iᵀ z_r(x_j)`,
//!
//! `w_i` the regressor's actions ([`affine_inputs`]: every pair's but the oldest, and the
//! step's), `z_r` a map that does not read them (their inverse scales 0). A mechanical system
//! is affine in its forces (`M(q)q̈ = τ(a) + h(q, q̇)`), and a step of that shape carries to
//! action sequences the training data did not hold, where a map of the actions jointly
//! extrapolates. The map's projection holds `[U_0, U_1, …, U_m]` side by side (`2D ×
//! (1+m)·d_o`, the map's output `y = [U_0, …]ᵀ z_r`), and `Δz_c = y_c + Σ_i w_i·y_{(1+i)·d_o + c}`
//! plus `W_1`'s part.
//!
//! `z` standardises each coordinate as the feature maps do,
//! `z(o) = (o − offset_o)·inv_scale_o` and `z(a) = (a − offset_a)·inv_scale_a` (the offsets
//! and inverse scales of `φ_o` and `φ_a`). Before the first step the history holds zeros (the
//! training mean). The predictive state's update is unchanged; the history rides in the
//! [`crate::State`], its capacity `H` in the state's type.

use crate::features::{FeatureMapRef, MAX_FEATURE_INPUT};
use crate::model::ModelParts;
use crate::{Dims, Error, ModelRef, Real, Tensor};
use serde::{Deserialize, Serialize};

/// The most lags a linear path may have (far beyond ARX's longest, 20).
#[doc(hidden)]
pub const MAX_LAGS: usize = 256;

/// How the recursive form's one-step map and `W_1` see the history's observations.
///
/// `Differences` is the same information in a form a random-feature map resolves: the
/// consecutive observations of a smooth system are nearly equal, so at the median heuristic's
/// bandwidth the map sees their levels and hardly their difference, the velocity the step
/// turns on (the swimmer, validation h = 10: 0.73 with levels, 0.40 with differences; the
/// collected pendulum, test h = 10: 0.67 and 0.0002).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[doc(hidden)]
pub enum StepForm {
    /// `r_j` as it is: the `L` observations' levels (blob format 5).
    #[default]
    Levels,
    /// The newest observation's level, and in the observation slot of each older pair `p`
    /// the difference to the next one, `z(o_{p+1}) − z(o_p)` (blob format 6).
    Differences,
}

impl StepForm {
    /// The code of the form in a blob (format 6).
    pub const fn code(self) -> u8 {
        match self {
            StepForm::Levels => 0,
            StepForm::Differences => 1,
        }
    }

    /// The form of a blob's code, if it is one.
    pub const fn from_code(code: u8) -> Option<StepForm> {
        match code {
            0 => Some(StepForm::Levels),
            1 => Some(StepForm::Differences),
            _ => None,
        }
    }

    /// The `u8` a blob stores for this form with `affine` (format 6: bit 0 the form, bit 1
    /// the control-affine step).
    pub const fn step_code(self, affine: bool) -> u8 {
        self.code() | ((affine as u8) << 1)
    }

    /// The form and the control-affine flag of a blob's step code, if it is one.
    pub const fn from_step_code(code: u8) -> Option<(StepForm, bool)> {
        match StepForm::from_code(code & 1) {
            Some(form) if code & !3 == 0 => Some((form, code & 2 != 0)),
            _ => None,
        }
    }

    /// Rewrites the regressor `x` (the pairs layout of `r_j`, `L` pairs of `d_o + d_a` then
    /// the step's action) into this form, in place: for `Differences`,
    /// `x[p·(d_o+d_a) + c] ← x[(p+1)·(d_o+d_a) + c] − x[p·(d_o+d_a) + c]` for p = 0..L−2
    /// (oldest first, so each reads a slot not yet rewritten).
    pub fn rewrite<S: Real>(self, d_o: usize, d_a: usize, lags: usize, x: &mut [S]) {
        if self == StepForm::Levels {
            return;
        }
        let pair = d_o + d_a;
        for p in 0..lags.saturating_sub(1) {
            for c in 0..d_o {
                let (at, next) = (p * pair + c, (p + 1) * pair + c);
                if next < x.len() {
                    x[at] = x[next] - x[at];
                }
            }
        }
    }
}

/// The linear path's parameters: its lags `L`, `W_lin` and, for the recursive form, the
/// one-step feature map.
///
/// Direct form: `W_lin` is `(L·(d_o+d_a) + k·d_a + 1) × k·d_o` (rows: the history pairs
/// oldest first, the planned actions, the constant; outputs in standardised units, as
/// `W_h`'s). Recursive form: `W_lin` is `W_1`, `(L·(d_o+d_a) + d_a + 1) × d_o` (rows: the
/// history pairs, the step's action, the constant; outputs the increment of `z(o)`), and the
/// map takes the `L·(d_o+d_a) + d_a` regressors to `d_o` outputs.
#[derive(Clone, Copy, Debug, PartialEq)]
#[doc(hidden)]
pub struct LinearRef<'a> {
    /// Lags `L` (≥ 1).
    pub lags: usize,
    /// `W_lin` (direct) or `W_1` (recursive).
    pub w: Tensor<'a>,
    /// The recursive form's map `r ↦ U_rᵀ z_r(r)`; `None` for the direct form.
    pub recursive: Option<FeatureMapRef<'a>>,
    /// How the recursive form sees the history (the direct form ignores it).
    pub form: StepForm,
    /// Whether the recursive form's step is control-affine (module doc; the direct form
    /// ignores it).
    pub affine: bool,
}

/// Indices in the one-step regressor `r` of the actions a control-affine step multiplies its
/// map by: the action slot of every pair but the oldest (`a_{t+j−L}` acted before the oldest
/// observation was seen), then the step's action `a_{t+j}`; `L·d_a` of them.
pub fn affine_inputs(d_o: usize, d_a: usize, lags: usize) -> impl Iterator<Item = usize> {
    let pair = d_o + d_a;
    (1..lags)
        .flat_map(move |p| (0..d_a).map(move |i| p * pair + d_o + i))
        .chain((0..d_a).map(move |i| lags * pair + i))
}

/// Outputs of a recursive path's map: `d_o`, or `(1 + L·d_a)·d_o` for a control-affine step.
pub const fn step_map_outputs(d_o: usize, d_a: usize, lags: usize, affine: bool) -> usize {
    if affine {
        d_o.saturating_mul(lags.saturating_mul(d_a).saturating_add(1))
    } else {
        d_o
    }
}

/// The standardisations a linear path reads its inputs in and writes its forecast in: the
/// observation and action maps' `z`, and the forecast's units (`obs_mean`, `obs_scale`) and
/// clamp (`obs_min`, `obs_max`), each a `d×1` tensor of the model.
#[derive(Clone, Copy, Debug, PartialEq)]
#[doc(hidden)]
pub struct PathUnits<'a> {
    /// Offset of `z(o)` (`φ_o`'s).
    pub obs_offset: Tensor<'a>,
    /// Inverse scale of `z(o)`.
    pub obs_inv_scale: Tensor<'a>,
    /// Offset of `z(a)` (`φ_a`'s).
    pub act_offset: Tensor<'a>,
    /// Inverse scale of `z(a)`.
    pub act_inv_scale: Tensor<'a>,
    /// Mean of the forecast's standardised units.
    pub obs_mean: Tensor<'a>,
    /// Scale of the forecast's standardised units.
    pub obs_scale: Tensor<'a>,
    /// Lower clamp of an observation (training minimum).
    pub obs_min: Tensor<'a>,
    /// Upper clamp of an observation (training maximum).
    pub obs_max: Tensor<'a>,
}

impl<'a> PathUnits<'a> {
    /// The units of a model's parts.
    pub fn of(m: &ModelParts<'a>) -> Self {
        PathUnits {
            obs_offset: m.obs_map.offset,
            obs_inv_scale: m.obs_map.inv_scale,
            act_offset: m.act_map.offset,
            act_inv_scale: m.act_map.inv_scale,
            obs_mean: m.obs_mean,
            obs_scale: m.obs_scale,
            obs_min: m.obs_min,
            obs_max: m.obs_max,
        }
    }
}

impl LinearRef<'_> {
    /// Rows of `W_lin`: `L·(d_o + d_a)` history, `k·d_a` planned actions, 1 constant.
    pub fn regressor_dim(d: &Dims, lags: usize) -> usize {
        history_len(d, lags)
            .saturating_add(d.k.saturating_mul(d.d_a))
            .saturating_add(1)
    }

    /// Inputs of the recursive form's one-step regressor `r`: `L·(d_o + d_a) + d_a`.
    pub fn step_regressor_dim(d: &Dims, lags: usize) -> usize {
        history_len(d, lags).saturating_add(d.d_a)
    }

    /// Checks the lags and the shape and finiteness of `W_lin` (and of the recursive map,
    /// whose input must fit the feature maps' stack bound).
    pub fn validate(&self, d: &Dims) -> Result<(), Error> {
        if self.lags == 0 || self.lags > MAX_LAGS {
            return Err(Error::Capacity {
                what: "linear path lags (1 to 256)",
                needed: self.lags,
                available: MAX_LAGS,
            });
        }
        match &self.recursive {
            None => self.w.check_shape(
                "w_lin",
                Self::regressor_dim(d, self.lags),
                d.k.saturating_mul(d.d_o),
            ),
            Some(map) => {
                let n = Self::step_regressor_dim(d, self.lags);
                let outputs = step_map_outputs(d.d_o, d.d_a, self.lags, self.affine);
                if outputs > MAX_FEATURE_INPUT {
                    return Err(Error::Capacity {
                        what: "control-affine step outputs ((1 + L·d_a)·d_o)",
                        needed: outputs,
                        available: MAX_FEATURE_INPUT,
                    });
                }
                map.validate("recursive path map", n, outputs)?;
                self.w.check_shape("w_lin", n.saturating_add(1), d.d_o)
            }
        }
    }

    /// `out += ` the path's forecast (standardised units, `k·d_o`) from `history` (the
    /// newest `L` pairs, [`history_len`] elements) and the planned actions `ā_t` (`k·d_a`,
    /// time-major), in the form the path has.
    ///
    /// Cost, direct: `(L·(d_o+d_a) + k·d_a + 1)·k·d_o` multiply-adds. Recursive, per step
    /// of the horizon: the map's (`2n + D·n + 2D·d_o`, `D` cos/sin pairs, n =
    /// `L·(d_o+d_a) + d_a`) and `(n + 1)·d_o` for `W_1`; control-affine, `2D·(1+m)·d_o` for
    /// the map's projection and `m·d_o` more (m = `L·d_a`).
    pub fn add_forecast<S: Real>(
        &self,
        d: &Dims,
        units: &PathUnits<'_>,
        history: &[S],
        future_actions: &[S],
        out: &mut [S],
    ) {
        match &self.recursive {
            None => self.add_direct(d, units, history, future_actions, out),
            Some(map) => self.add_rollout(map, d, units, history, future_actions, out),
        }
    }

    /// The direct form: `out += W_linᵀ x_t`.
    fn add_direct<S: Real>(
        &self,
        d: &Dims,
        units: &PathUnits<'_>,
        history: &[S],
        future_actions: &[S],
        out: &mut [S],
    ) {
        let mut row = 0;
        for &x in history {
            self.w.axpy_row(row, x, out);
            row += 1;
        }
        for (j, &a) in future_actions.iter().enumerate() {
            let i = j % d.d_a.max(1);
            let z = (a - units.act_offset.get(i)) * units.act_inv_scale.get(i);
            self.w.axpy_row(row, z, out);
            row += 1;
        }
        self.w.axpy_row(row, S::ONE, out);
    }

    /// The recursive form: the one-step predictor rolled out over the horizon, each
    /// forecast fed back into a copy of the history (the state's is left alone).
    fn add_rollout<S: Real>(
        &self,
        map: &FeatureMapRef<'_>,
        d: &Dims,
        units: &PathUnits<'_>,
        history: &[S],
        future_actions: &[S],
        out: &mut [S],
    ) {
        let (d_o, d_a) = (d.d_o, d.d_a);
        let pair = d_o + d_a;
        let n_hist = history.len();
        let n = n_hist + d_a;
        // validate() bounds n by the map's input bound; a history shorter than one pair
        // belongs to another model.
        if n > MAX_FEATURE_INPUT || n_hist < pair || d_o > MAX_FEATURE_INPUT {
            return;
        }
        // r = [history ; z(a_{t+j})], rolled forward one pair per step.
        let mut r = [S::ZERO; MAX_FEATURE_INPUT];
        r[..n_hist].copy_from_slice(history);
        // r in the path's form, for the map and W_1 (r itself keeps the levels it rolls).
        let mut x = [S::ZERO; MAX_FEATURE_INPUT];
        let mut g = [S::ZERO; MAX_FEATURE_INPUT];
        let g = &mut g[..d_o];
        // A control-affine step's map output [y_0 ; y_1 ; …] (validate() bounds its length).
        let mut y = [S::ZERO; MAX_FEATURE_INPUT];
        let lags = n_hist / pair;
        let outputs = step_map_outputs(d_o, d_a, lags, self.affine).min(MAX_FEATURE_INPUT);
        let newest = n_hist - pair;
        // The range the history may take: the training range, widened to the observations
        // the history holds (a trajectory that has left the range keeps its dynamics; one
        // inside it, a bounded signal such as cos θ, stays inside).
        let mut lo = [S::ZERO; MAX_FEATURE_INPUT];
        let mut hi = [S::ZERO; MAX_FEATURE_INPUT];
        for c in 0..d_o {
            let (inv, off) = (
                units.obs_inv_scale.get::<S>(c),
                units.obs_offset.get::<S>(c),
            );
            let (mut l, mut h) = (units.obs_min.get::<S>(c), units.obs_max.get::<S>(c));
            for p in 0..n_hist / pair {
                let o = history[p * pair + c] / inv + off;
                if o < l {
                    l = o;
                }
                if o > h {
                    h = o;
                }
            }
            lo[c] = l;
            hi[c] = h;
        }
        for (j, step_out) in out.chunks_exact_mut(d_o).take(d.k).enumerate() {
            let Some(action) = future_actions.get(j * d_a..(j + 1) * d_a) else {
                return;
            };
            for (i, &a) in action.iter().enumerate() {
                r[n_hist + i] = (a - units.act_offset.get(i)) * units.act_inv_scale.get(i);
            }
            // Δz = U_rᵀ z_r(x) + W_1ᵀ[x ; 1], x = r in the path's form.
            let input = match self.form {
                StepForm::Levels => &r[..n],
                StepForm::Differences => {
                    x[..n].copy_from_slice(&r[..n]);
                    self.form.rewrite(d_o, d_a, n_hist / pair, &mut x[..n]);
                    &x[..n]
                }
            };
            if self.affine {
                // Δz_c = y_c + Σ_i w_i·y_{(1+i)·d_o + c}, y = [U_0, U_1, …]ᵀ z_r(x)
                let y = &mut y[..outputs];
                map.apply(input, y);
                g.copy_from_slice(&y[..d_o]);
                let terms = y[d_o..].chunks_exact(d_o);
                for (idx, y_i) in affine_inputs(d_o, d_a, lags).zip(terms) {
                    let w = input[idx];
                    for (gc, &yc) in g.iter_mut().zip(y_i) {
                        *gc += w * yc;
                    }
                }
            } else {
                map.apply(input, g);
            }
            for (row, &v) in input.iter().enumerate() {
                self.w.axpy_row(row, v, g);
            }
            self.w.axpy_row(n, S::ONE, g);
            // ô = clamp(z⁻¹(z(o_{t+j−1}) + Δz)); out += (ô − mean)/scale; g ← z(ô)
            for (c, (y, dz)) in step_out.iter_mut().zip(g.iter_mut()).enumerate() {
                let level = (r[newest + c] + *dz) / units.obs_inv_scale.get::<S>(c)
                    + units.obs_offset.get::<S>(c);
                let o = clamp(level, units.obs_min.get::<S>(c), units.obs_max.get::<S>(c));
                *y += (o - units.obs_mean.get::<S>(c)) / units.obs_scale.get::<S>(c);
                // The history takes the level within its range (above).
                let fed = clamp(level, lo[c], hi[c]);
                *dz = (fed - units.obs_offset.get::<S>(c)) * units.obs_inv_scale.get::<S>(c);
            }
            // The history shifts by one pair and takes [z(ô), z(a_{t+j})].
            r.copy_within(pair..n_hist, 0);
            r.copy_within(n_hist..n, newest + d_o);
            r[newest..newest + d_o].copy_from_slice(g);
        }
    }
}

/// Elements of the history of a linear path with `lags` lags: `lags·(d_o + d_a)`.
#[doc(hidden)]
pub const fn history_len(d: &Dims, lags: usize) -> usize {
    lags.saturating_mul(d.d_o.saturating_add(d.d_a))
}

/// Elements of the history `model` keeps (0 without a linear path).
pub fn model_history_len(model: &ModelRef<'_>) -> usize {
    model
        .parts
        .linear
        .as_ref()
        .map_or(0, |l| history_len(&model.dims(), l.lags))
}

/// `x` clamped to `[lo, hi]` (NaN stays NaN, for the forecast's finiteness check).
fn clamp<S: Real>(x: S, lo: S, hi: S) -> S {
    if x < lo {
        lo
    } else if x > hi {
        hi
    } else {
        x
    }
}

/// Shifts `history` (length [`model_history_len`]) by one pair and appends
/// `[z(obs), z(action)]`: what [`crate::step`] does after an update.
#[doc(hidden)]
pub fn push<S: Real>(model: &ModelRef<'_>, history: &mut [S], action: &[S], obs: &[S]) {
    let d = model.dims();
    let m = &model.parts;
    let pair = d.d_o + d.d_a;
    if history.len() < pair {
        return;
    }
    history.copy_within(pair.., 0);
    let n = history.len();
    let newest = &mut history[n - pair..];
    let (o_slot, a_slot) = newest.split_at_mut(d.d_o);
    for (i, (z, &x)) in o_slot.iter_mut().zip(obs).enumerate() {
        *z = (x - m.obs_map.offset.get(i)) * m.obs_map.inv_scale.get(i);
    }
    for (i, (z, &x)) in a_slot.iter_mut().zip(action).enumerate() {
        *z = (x - m.act_map.offset.get(i)) * m.act_map.inv_scale.get(i);
    }
}

/// `out += ` the linear path's forecast (standardised units) for the history and the planned
/// actions `ā_t` (`k·d_a`, time-major), in its form ([`LinearRef::add_forecast`]); nothing
/// without a linear path.
#[doc(hidden)]
pub fn add_forecast<S: Real>(
    model: &ModelRef<'_>,
    history: &[S],
    future_actions: &[S],
    out: &mut [S],
) {
    let Some(lin) = model.parts.linear.as_ref() else {
        return;
    };
    let units = PathUnits::of(&model.parts);
    lin.add_forecast(&model.dims(), &units, history, future_actions, out);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The recursive form rolls its one-step equation out, feeding each forecast back into
    /// the history: checked against the equation written out in f64 for `d_o = 1, d_a = 1,
    /// L = 2, k = 4`, one frequency, with a clamp that binds (the forecast at the training
    /// range, the history at the training range widened to the history's observations), in
    /// both forms (`Differences`: the oldest observation's slot holds `z(o_{t−1}) − z(o_{t−2})`),
    /// plain and control-affine (`Δz` adds `z(a_{t−1})·U_1ᵀz_r + z(a_t)·U_2ᵀz_r`).
    #[test]
    fn the_recursive_form_rolls_its_one_step_equation_out() {
        for form in [StepForm::Levels, StepForm::Differences] {
            for affine in [false, true] {
                rolls_out(form, affine);
            }
        }
    }

    /// The blob's step code: bit 0 the form, bit 1 the control-affine step, nothing else.
    #[test]
    fn step_codes_round_trip_and_unknown_bits_are_refused() {
        for form in [StepForm::Levels, StepForm::Differences] {
            for affine in [false, true] {
                let code = form.step_code(affine);
                assert_eq!(StepForm::from_step_code(code), Some((form, affine)));
            }
        }
        assert_eq!(StepForm::Differences.step_code(true), 3);
        assert!((4..=255).all(|c| StepForm::from_step_code(c).is_none()));
        assert!(affine_inputs(1, 1, 2).eq([3, 4]));
        assert!(affine_inputs(5, 2, 2).eq([12, 13, 14, 15]));
        assert!(affine_inputs(2, 1, 1).eq([3]));
        assert_eq!(step_map_outputs(5, 2, 2, true), 25);
        assert_eq!(step_map_outputs(5, 2, 2, false), 5);
    }

    fn rolls_out(form: StepForm, affine: bool) {
        let d = Dims {
            d_o: 1,
            d_a: 1,
            k: 4,
            p: 1,
            p_o: 1,
            p_a: 1,
            p_fo: 1,
            p_fa: 1,
            p_xo: 1,
            p_xa: 1,
            p_oo: 1,
        };
        // r = [z(o_{t−2}), z(a_{t−2}), z(o_{t−1}), z(a_{t−1}), z(a_t)]
        let (off_r, inv_r) = ([0.1, -0.2, 0.0, 0.3, 0.05], [1.0, 2.0, 0.5, 1.5, 1.0]);
        let freqs = [0.7, -0.4, 1.1, 0.2, -0.9];
        // Rows cos, sin; columns U_0 (and, control-affine, U_1 of a_{t−1}, U_2 of a_t).
        let u_r = [0.3, 0.2, -0.1, -0.6, 0.15, 0.05];
        let u_plain = [0.3, -0.6];
        let w1 = [0.05, -0.1, 0.9, 0.2, 0.4, 0.01];
        let map = FeatureMapRef {
            offset: Tensor::vector(&off_r),
            inv_scale: Tensor::vector(&inv_r),
            freqs: Tensor::f64(&freqs, 1, 5),
            proj: if affine {
                Tensor::f64(&u_r, 2, 3)
            } else {
                Tensor::f64(&u_plain, 2, 1)
            },
        };
        let lin = LinearRef {
            lags: 2,
            w: Tensor::f64(&w1, 6, 1),
            recursive: Some(map),
            form,
            affine,
        };
        lin.validate(&d).unwrap();
        let (o_off, o_inv, a_off, a_inv) = ([0.2], [2.0], [-0.1], [4.0]);
        let (mean, scale, lo, hi) = ([0.25], [0.5], [-1.0], [0.8]);
        let units = PathUnits {
            obs_offset: Tensor::vector(&o_off),
            obs_inv_scale: Tensor::vector(&o_inv),
            act_offset: Tensor::vector(&a_off),
            act_inv_scale: Tensor::vector(&a_inv),
            obs_mean: Tensor::vector(&mean),
            obs_scale: Tensor::vector(&scale),
            obs_min: Tensor::vector(&lo),
            obs_max: Tensor::vector(&hi),
        };
        let history = [0.3, -0.5, 0.6, 0.2];
        let plan = [0.1, -0.3, 0.25, 0.0];
        let mut out = [1.0; 4];
        lin.add_forecast(&d, &units, &history, &plan, &mut out);

        let mut h = history;
        let mut clamped = 0;
        for (j, &a) in plan.iter().enumerate() {
            let za = (a - a_off[0]) * a_inv[0];
            let first = match form {
                StepForm::Levels => h[0],
                StepForm::Differences => h[2] - h[0],
            };
            let r = [first, h[1], h[2], h[3], za];
            let u: f64 = (0..5)
                .map(|i| (r[i] - off_r[i]) * inv_r[i] * freqs[i])
                .sum();
            let (c0, s0) = if affine {
                (
                    u_r[0] + r[3] * u_r[1] + r[4] * u_r[2],
                    u_r[3] + r[3] * u_r[4] + r[4] * u_r[5],
                )
            } else {
                (u_plain[0], u_plain[1])
            };
            let dz =
                u.cos() * c0 + u.sin() * s0 + (0..5).map(|i| w1[i] * r[i]).sum::<f64>() + w1[5];
            let level = (h[2] + dz) / o_inv[0] + o_off[0];
            let o = level.clamp(lo[0], hi[0]);
            clamped += usize::from(o != level);
            let expected = 1.0 + (o - mean[0]) / scale[0];
            assert!(
                (out[j] - expected).abs() < 1e-12,
                "step {j}: {} {expected}",
                out[j]
            );
            // The history's range: the training range and the history's own observations.
            let seen = history[0] / o_inv[0] + o_off[0];
            let seen2 = history[2] / o_inv[0] + o_off[0];
            let fed = level.clamp(lo[0].min(seen).min(seen2), hi[0].max(seen).max(seen2));
            h = [h[2], h[3], (fed - o_off[0]) * o_inv[0], za];
        }
        assert!(clamped > 0, "the clamp binds somewhere in this rollout");
        // A control-affine map whose projection has the plain step's width is refused.
        if affine {
            let narrow = LinearRef {
                recursive: Some(FeatureMapRef {
                    proj: Tensor::f64(&u_plain, 2, 1),
                    ..map
                }),
                ..lin
            };
            assert!(narrow.validate(&d).is_err());
        }
        // The direct form of the same lags needs another W_lin: refused, naming it.
        let direct = LinearRef {
            recursive: None,
            affine: false,
            ..lin
        };
        assert!(matches!(
            direct.validate(&d),
            Err(Error::Dimension {
                tensor: "w_lin",
                ..
            })
        ));
    }
}
