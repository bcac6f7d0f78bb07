//! The reactive policy on the device (docs/algorithm.md §9): the Gaussian policy RPSP trains over
//! the predictive state, evaluated with no heap and no panic.
//!
//! The policy's input x_t is the state q_t, optionally followed by the last two raw
//! observations `[o_t, o_{t−1}]` (newest first; both are o_0 right after a reset). Then
//!
//! `z = (x − m) ⊙ s⁻¹`, `h = lrelu(W₁ᵀz + b₁)` (slope `leak` below 0), `μ = W₂ᵀh + b₂`,
//!
//! and the action is `clip(μ, a_lo, a_hi)` ([`act`]) or, for exploration with the caller's
//! standard-normal draws n, `clip(μ + e^ℓ ⊙ n, a_lo, a_hi)` ([`act_sampled`]). Like the
//! model's other matrices, W₁ (`n_in × hidden`) and W₂ (`hidden × d_a`) are stored
//! `input × output`, so the products walk rows (`h += z_i·W₁[i, :]`) and a quantised row costs
//! one scale multiply; z is never stored.

use crate::filter::check_input;
use crate::{Dims, Error, ModelRef, Real, State, Tensor};
use serde::{Deserialize, Serialize};

/// Largest hidden layer a policy may have (its activations live on the stack).
pub const MAX_HIDDEN: usize = 64;
/// Largest action dimension a policy may have (μ is built on the stack before it is written).
pub const MAX_ACTIONS: usize = 32;

/// What the policy reads besides the state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum InputLayout {
    /// x_t = q_t.
    State,
    /// x_t = [q_t, o_t, o_{t−1}] (raw observations, newest first).
    StateAndLastTwoObservations,
}

impl InputLayout {
    /// How many past observations follow the state in x_t.
    pub const fn recent_observations(self) -> usize {
        match self {
            InputLayout::State => 0,
            InputLayout::StateAndLastTwoObservations => 2,
        }
    }
}

/// A view of a policy's parameters (the blob's policy section, or host f64 memory).
#[derive(Clone, Copy, Debug, PartialEq)]
#[doc(hidden)]
pub struct PolicyRef<'a> {
    /// What x_t holds.
    pub input: InputLayout,
    /// Slope of the leaky ReLU below 0.
    pub leak: f64,
    /// Input offset m (`n_in×1`).
    pub in_offset: Tensor<'a>,
    /// Input inverse scale s⁻¹ (`n_in×1`).
    pub in_inv_scale: Tensor<'a>,
    /// W₁ (`n_in × hidden`).
    pub w1: Tensor<'a>,
    /// b₁ (`hidden×1`).
    pub b1: Tensor<'a>,
    /// W₂ (`hidden × d_a`).
    pub w2: Tensor<'a>,
    /// b₂ (`d_a×1`).
    pub b2: Tensor<'a>,
    /// Log-std ℓ of the Gaussian (`d_a×1`).
    pub log_std: Tensor<'a>,
    /// Lower action bounds a_lo (`d_a×1`).
    pub act_low: Tensor<'a>,
    /// Upper action bounds a_hi (`d_a×1`).
    pub act_high: Tensor<'a>,
}

impl PolicyRef<'_> {
    /// Length of x_t for a model of dimensions `d`: `p + recent·d_o`.
    pub fn input_dim(&self, d: &Dims) -> usize {
        d.p.saturating_add(self.input.recent_observations().saturating_mul(d.d_o))
    }

    /// Hidden units.
    pub fn hidden(&self) -> usize {
        self.b1.rows
    }

    /// Bytes of every stored tensor.
    pub fn stored_bytes(&self) -> usize {
        self.tensors().iter().map(|(_, t)| t.stored_bytes()).sum()
    }

    fn tensors(&self) -> [(&'static str, Tensor<'_>); 9] {
        [
            ("policy.in_offset", self.in_offset),
            ("policy.in_inv_scale", self.in_inv_scale),
            ("policy.w1", self.w1),
            ("policy.b1", self.b1),
            ("policy.w2", self.w2),
            ("policy.b2", self.b2),
            ("policy.log_std", self.log_std),
            ("policy.act_low", self.act_low),
            ("policy.act_high", self.act_high),
        ]
    }

    /// Checks every shape against the model's dimensions, the capacities, that every stored
    /// float is finite, the input scales positive, `leak` in [0, 1] and a_lo ≤ a_hi.
    pub fn validate(&self, d: &Dims) -> Result<(), Error> {
        let (n_in, hidden) = (self.input_dim(d), self.hidden());
        if hidden == 0 {
            return Err(Error::ZeroDimension {
                name: "policy hidden units",
            });
        }
        for (what, needed, available) in [
            ("policy hidden units", hidden, MAX_HIDDEN),
            ("policy actions", d.d_a, MAX_ACTIONS),
        ] {
            if needed > available {
                return Err(Error::Capacity {
                    what,
                    needed,
                    available,
                });
            }
        }
        let shapes = [
            (n_in, 1),
            (n_in, 1),
            (n_in, hidden),
            (hidden, 1),
            (hidden, d.d_a),
            (d.d_a, 1),
            (d.d_a, 1),
            (d.d_a, 1),
            (d.d_a, 1),
        ];
        for ((name, t), (rows, cols)) in self.tensors().into_iter().zip(shapes) {
            t.check_shape(name, rows, cols)?;
        }
        if !(self.leak.is_finite() && (0.0..=1.0).contains(&self.leak)) {
            return Err(Error::InvalidParameter {
                name: "policy.leak (a slope in [0, 1])",
            });
        }
        if (0..n_in).any(|i| self.in_inv_scale.get::<f64>(i) <= 0.0) {
            return Err(Error::InvalidParameter {
                name: "policy.in_inv_scale",
            });
        }
        if (0..d.d_a).any(|j| self.act_low.get::<f64>(j) > self.act_high.get::<f64>(j)) {
            return Err(Error::InvalidParameter {
                name: "policy action bounds (a_lo above a_hi)",
            });
        }
        Ok(())
    }
}

/// How many values `recent` holds for [`act`] on `model`: `2·d_o` for a policy that reads
/// the last two observations, 0 for one that reads the state only (or for no policy).
pub fn recent_len(model: &ModelRef<'_>) -> usize {
    model
        .parts
        .policy
        .map_or(0, |p| p.input.recent_observations() * model.dims().d_o)
}

/// The policy of `model`, or [`Error::NoPolicy`].
fn policy_of<'m, 'a>(model: &'m ModelRef<'a>) -> Result<&'m PolicyRef<'a>, Error> {
    model.parts.policy.as_ref().ok_or(Error::NoPolicy)
}

/// μ(x_t) into `mu[..d_a]`; errors on bad inputs or a non-finite result.
fn mean<S: Real>(
    model: &ModelRef<'_>,
    pol: &PolicyRef<'_>,
    q: &[S],
    recent: &[S],
    mu: &mut [S; MAX_ACTIONS],
) -> Result<(), Error> {
    let d = model.dims();
    if q.len() != d.p {
        return Err(Error::InputLength {
            input: "state",
            expected: d.p,
            found: q.len(),
        });
    }
    check_input("recent observations", recent, recent_len(model))?;
    let mut h = [S::ZERO; MAX_HIDDEN];
    let h = &mut h[..pol.hidden()];
    // h = b₁ + Σ_i z_i·W₁[i, :],  z_i = (x_i − m_i)·s⁻¹_i
    for (j, hj) in h.iter_mut().enumerate() {
        *hj = pol.b1.get(j);
    }
    for (i, &x) in q.iter().chain(recent).enumerate() {
        let z = (x - pol.in_offset.get::<S>(i)) * pol.in_inv_scale.get::<S>(i);
        pol.w1.axpy_row(i, z, h);
    }
    let leak = S::from_f64(pol.leak);
    for hj in h.iter_mut() {
        if *hj <= S::ZERO {
            *hj = leak * *hj;
        }
    }
    // μ = b₂ + Σ_j h_j·W₂[j, :]
    let mu = &mut mu[..d.d_a];
    for (c, m) in mu.iter_mut().enumerate() {
        *m = pol.b2.get(c);
    }
    for (j, &hj) in h.iter().enumerate() {
        pol.w2.axpy_row(j, hj, mu);
    }
    match mu.iter().position(|m| !m.is_finite()) {
        Some(index) => Err(Error::NonFinite {
            input: "policy mean",
            index,
        }),
        None => Ok(()),
    }
}

/// `clip(v, a_lo, a_hi)` into `action` (length checked by the caller).
fn clip_into<S: Real>(pol: &PolicyRef<'_>, v: &[S], action: &mut [S]) {
    for (j, (a, &x)) in action.iter_mut().zip(v).enumerate() {
        let (lo, hi) = (pol.act_low.get::<S>(j), pol.act_high.get::<S>(j));
        *a = if x < lo {
            lo
        } else if x > hi {
            hi
        } else {
            x
        };
    }
}

fn check_action_len(model: &ModelRef<'_>, action: &[impl Real]) -> Result<(), Error> {
    let d_a = model.dims().d_a;
    if action.len() != d_a {
        return Err(Error::InputLength {
            input: "action output",
            expected: d_a,
            found: action.len(),
        });
    }
    Ok(())
}

/// The deterministic action `clip(μ(x_t), a_lo, a_hi)` of the model's policy at `state`.
///
/// `recent` holds the last observations the policy reads, newest first (`[o_t, o_{t−1}]`,
/// `2·d_o` values, for [`InputLayout::StateAndLastTwoObservations`]; empty for
/// [`InputLayout::State`]). A model without a policy is [`Error::NoPolicy`]; on any error
/// `action` is left as it was.
pub fn act<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &State<S, P, W, H>,
    recent: &[S],
    action: &mut [S],
) -> Result<(), Error> {
    let pol = policy_of(model)?;
    check_action_len(model, action)?;
    let mut mu = [S::ZERO; MAX_ACTIONS];
    mean(model, pol, state.as_slice(), recent, &mut mu)?;
    clip_into(pol, &mu, action);
    Ok(())
}

/// A sampled action `clip(μ(x_t) + e^ℓ ⊙ n, a_lo, a_hi)` with the caller's standard-normal
/// draws `normals` (`d_a`), so exploration on a device is as reproducible as its generator.
/// Errors as [`act`]; `action` is left as it was on any error.
pub fn act_sampled<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &State<S, P, W, H>,
    recent: &[S],
    normals: &[S],
    action: &mut [S],
) -> Result<(), Error> {
    let pol = policy_of(model)?;
    check_action_len(model, action)?;
    check_input("normals", normals, model.dims().d_a)?;
    let mut mu = [S::ZERO; MAX_ACTIONS];
    mean(model, pol, state.as_slice(), recent, &mut mu)?;
    for (j, (m, &n)) in mu.iter_mut().zip(normals).enumerate() {
        // e^ℓ from the stored constant, in f64 through libm: the same bits on every target.
        *m += S::from_f64(libm::exp(pol.log_std.get::<f64>(j))) * n;
    }
    if let Some(index) = mu[..normals.len()].iter().position(|m| !m.is_finite()) {
        return Err(Error::NonFinite {
            input: "sampled action",
            index,
        });
    }
    clip_into(pol, &mu, action);
    Ok(())
}
