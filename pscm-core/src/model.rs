//! [`ModelRef`]: a checked view of every parameter of a PSCM (docs/algorithm.md §2–6).
//!
//! Parameters are [`Tensor`]s, so the host points them at `f64` memory and a device at the
//! bytes of a blob in flash. [`ModelRef::new`] checks every shape once; the filter trusts them.

use crate::bilinear::BilinearRef;
use crate::linear::LinearRef;
use crate::policy::PolicyRef;
use crate::{Error, FeatureMapRef, Real, Storage, Tensor};

/// The dimensions of a model. All matrices are row-major, shaped `input × output`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Observation dimension `d_o`.
    pub d_o: usize,
    /// Action dimension `d_a`.
    pub d_a: usize,
    /// Forecast horizon `k` (future window length).
    pub k: usize,
    /// State dimension `p`.
    pub p: usize,
    /// Observation feature dimension `p_o`.
    pub p_o: usize,
    /// Action feature dimension `p_a`.
    pub p_a: usize,
    /// Future-observation feature dimension `p_fo`.
    pub p_fo: usize,
    /// Future-action feature dimension `p_fa`.
    pub p_fa: usize,
    /// Extended future observation feature dimension `p_ξo`.
    pub p_xo: usize,
    /// Extended future action feature dimension `p_ξa`.
    pub p_xa: usize,
    /// Observation covariance feature dimension `p_oo`.
    pub p_oo: usize,
}

const fn m(a: usize, b: usize) -> usize {
    a.saturating_mul(b)
}

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

impl Dims {
    /// Every dimension with its name, in the blob's order
    /// (`d_o, d_a, k, p, p_o, p_a, p_fo, p_fa, p_ξo, p_ξa, p_oo`).
    pub const fn named(&self) -> [(&'static str, usize); 11] {
        [
            ("d_o", self.d_o),
            ("d_a", self.d_a),
            ("k", self.k),
            ("p", self.p),
            ("p_o", self.p_o),
            ("p_a", self.p_a),
            ("p_fo", self.p_fo),
            ("p_fa", self.p_fa),
            ("p_xo", self.p_xo),
            ("p_xa", self.p_xa),
            ("p_oo", self.p_oo),
        ]
    }

    /// The largest of the feature and state dimensions (vectors of this length live in a
    /// [`crate::State`]).
    pub const fn max_vector(&self) -> usize {
        max(
            max(max(self.p, self.p_o), max(self.p_a, self.p_fo)),
            max(max(self.p_fa, self.p_xo), max(self.p_xa, self.p_oo)),
        )
    }

    /// The three matrix regions of the step's scratch (docs/algorithm.md §5), reused as the step
    /// goes: R1 holds C_ξ, then C_oo, then A; R2 holds B, then G; R3 holds C.
    pub const fn step_regions(&self) -> [usize; 3] {
        [
            max(
                max(m(self.p_xo, self.p_xa), m(self.p_o, self.p_o)),
                m(self.p_fo, self.p_xo),
            ),
            max(m(self.p_xa, self.p_fa), m(self.p_o, self.p_o)),
            m(self.p_xo, self.p_fa),
        ]
    }

    /// Scratch elements one [`crate::step()`] needs: the three regions plus φa, φo, c, v,
    /// one row of A·C and q'.
    pub const fn step_scratch(&self) -> usize {
        let [r1, r2, r3] = self.step_regions();
        let vectors = self.p_a + self.p_o + self.p_oo + self.p_o + self.p_fa + self.p;
        r1.saturating_add(r2)
            .saturating_add(r3)
            .saturating_add(vectors)
    }
}

/// Every parameter tensor of a model; turn it into a [`ModelRef`] with `ModelRef::new`.
///
/// The writer's side (the `host` feature): the trainer builds it, a firmware gets a
/// [`ModelRef`] from a blob.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelParts<'a> {
    /// The dimensions.
    pub dims: Dims,
    /// Kernel-Bayes-rule regulariser λ of the filter's solve (§5 step 4).
    pub lambda: f64,
    /// Optional bound on ‖q‖: a state leaving the ball is scaled back onto it.
    pub state_norm_clamp: Option<f64>,
    /// The model filters observation increments `Δo_t` and forecasts increments (see
    /// [`crate::increments`]); `obs_*` then describe the increments.
    pub increments: bool,
    /// `φ_o`: observation features (`d_o → p_o`).
    pub obs_map: FeatureMapRef<'a>,
    /// `φ_a`: action features (`d_a → p_a`).
    pub act_map: FeatureMapRef<'a>,
    /// `φ_fa`: future-action-window features (`k·d_a → p_fa`).
    pub fut_act_map: FeatureMapRef<'a>,
    /// `W_ex`: `p × (p_ξo·p_ξa)`, state → extended state.
    pub w_ex: Tensor<'a>,
    /// `W_oo`: `p × (p_oo·p_a)`, state → immediate observation-covariance operator.
    pub w_oo: Tensor<'a>,
    /// `U_ξa`: `(p_a·p_fa) × p_ξa`.
    pub u_xa: Tensor<'a>,
    /// `U_oo`: `(p_o·p_o) × p_oo`.
    pub u_oo: Tensor<'a>,
    /// `U_ξo`: `(p_fo·p_o) × p_ξo`.
    pub u_xo: Tensor<'a>,
    /// `U_st`: `(p_fo·p_fa) × p`, the state projection.
    pub u_st: Tensor<'a>,
    /// `W_h`: `(p·p_fa) × (k·d_o)`, the horizon predictor (outputs in standardised units);
    /// a Q15 `W_h` is its transpose, one row an output (BLOB.md "q15", flag bit 5).
    pub w_h: Tensor<'a>,
    /// Initial state `q_0` (`p×1`).
    pub q0: Tensor<'a>,
    /// Observation standardisation mean (`d_o×1`): forecasts are `ô·obs_scale + obs_mean`.
    pub obs_mean: Tensor<'a>,
    /// Observation standardisation scale (`d_o×1`).
    pub obs_scale: Tensor<'a>,
    /// Lower clamp of forecasts, per coordinate (`d_o×1`; training minimum).
    pub obs_min: Tensor<'a>,
    /// Upper clamp of forecasts, per coordinate (`d_o×1`; training maximum).
    pub obs_max: Tensor<'a>,
    /// The linear path beside the state ([`crate::linear`]): forecasts add `W_linᵀ x_t` of
    /// the last `L` (observation, action) pairs and the planned actions; `None` for a PSCM
    /// alone.
    pub linear: Option<LinearRef<'a>>,
    /// The reactive policy over the state, for an agent (docs/algorithm.md §9); `None` for a
    /// forecasting model.
    pub policy: Option<PolicyRef<'a>>,
    /// The bilinear filter ([`crate::bilinear`]) in place of kernel Bayes rule: the model
    /// then has no kernel-Bayes-rule tensors (`p_fo = p_ξo = p_ξa = p_oo = 0`, those tensors
    /// empty); `None` for the kernel-Bayes-rule filter.
    pub bilinear: Option<BilinearRef<'a>>,
}

/// A validated model: every tensor has the shape and storage its dimensions need.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelRef<'a> {
    pub(crate) parts: ModelParts<'a>,
}

impl<'a> ModelRef<'a> {
    /// Checks every shape and storage length (sizes in checked arithmetic), that every stored
    /// float is finite, λ > 0 and a positive clamp, once; errors name the tensor.
    #[cfg(feature = "host")]
    pub fn new(parts: ModelParts<'a>) -> Result<Self, Error> {
        Self::validated(parts)
    }

    /// [`ModelRef::new`]'s checks, for the blob reader.
    pub(crate) fn validated(parts: ModelParts<'a>) -> Result<Self, Error> {
        let d = parts.dims;
        // The bilinear filter's model has none of the dimensions only kernel Bayes rule uses
        // (p_fo, p_ξo, p_ξa, p_oo: [`BilinearRef::validate`] holds them 0).
        let kbr_only = |name: &str| matches!(name, "p_fo" | "p_xo" | "p_xa" | "p_oo");
        let bilinear = parts.bilinear.is_some();
        if let Some(&(name, _)) = d
            .named()
            .iter()
            .find(|(name, v)| *v == 0 && !(bilinear && kbr_only(name)))
        {
            return Err(Error::ZeroDimension { name });
        }
        if let Some(b) = &parts.bilinear {
            b.validate(&d)?;
        }
        let mul = |a: usize, b: usize, what| crate::linalg::product(a, b, what);
        parts.obs_map.validate("obs_map", d.d_o, d.p_o)?;
        parts.act_map.validate("act_map", d.d_a, d.p_a)?;
        parts
            .fut_act_map
            .validate("fut_act_map", mul(d.k, d.d_a, "k·d_a")?, d.p_fa)?;
        // W_h is `p·p_fa × k·d_o`, in a q15 blob its transpose (flag bit 5: each output a row).
        let (w_h_rows, w_h_cols) = (mul(d.p, d.p_fa, "w_h")?, mul(d.k, d.d_o, "w_h")?);
        let (w_h_rows, w_h_cols) = match parts.w_h.storage {
            Storage::Q15 { .. } => (w_h_cols, w_h_rows),
            _ => (w_h_rows, w_h_cols),
        };
        let tensors: [(&'static str, &Tensor<'a>, usize, usize); 12] = [
            ("w_ex", &parts.w_ex, d.p, mul(d.p_xo, d.p_xa, "w_ex")?),
            ("w_oo", &parts.w_oo, d.p, mul(d.p_oo, d.p_a, "w_oo")?),
            ("u_xa", &parts.u_xa, mul(d.p_a, d.p_fa, "u_xa")?, d.p_xa),
            ("u_oo", &parts.u_oo, mul(d.p_o, d.p_o, "u_oo")?, d.p_oo),
            ("u_xo", &parts.u_xo, mul(d.p_fo, d.p_o, "u_xo")?, d.p_xo),
            ("u_st", &parts.u_st, mul(d.p_fo, d.p_fa, "u_st")?, d.p),
            ("w_h", &parts.w_h, w_h_rows, w_h_cols),
            ("q0", &parts.q0, d.p, 1),
            ("obs_mean", &parts.obs_mean, d.d_o, 1),
            ("obs_scale", &parts.obs_scale, d.d_o, 1),
            ("obs_min", &parts.obs_min, d.d_o, 1),
            ("obs_max", &parts.obs_max, d.d_o, 1),
        ];
        for (name, t, rows, cols) in tensors {
            t.check_shape(name, rows, cols)?;
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(parts.lambda) {
            return Err(Error::InvalidParameter { name: "lambda" });
        }
        if parts.state_norm_clamp.is_some_and(|c| !positive(c)) {
            return Err(Error::InvalidParameter {
                name: "state_norm_clamp",
            });
        }
        if let Some(linear) = &parts.linear {
            linear.validate(&d)?;
        }
        if let Some(policy) = &parts.policy {
            policy.validate(&d)?;
        }
        Ok(ModelRef { parts })
    }

    /// The dimensions.
    pub fn dims(&self) -> Dims {
        self.parts.dims
    }

    /// Scratch elements one [`crate::step()`] of this model needs (the `W` of its
    /// [`crate::State`]): [`Dims::step_scratch`] for the kernel-Bayes-rule filter, φa, φo and
    /// the bilinear filter's vectors for that one.
    pub fn step_scratch(&self) -> usize {
        let d = self.parts.dims;
        match &self.parts.bilinear {
            None => d.step_scratch(),
            Some(b) => (d.p_a + d.p_o).saturating_add(b.update_scratch(&d)),
        }
    }

    /// The bilinear filter, if the model has that one ([`crate::bilinear`]).
    pub fn bilinear(&self) -> Option<&BilinearRef<'a>> {
        self.parts.bilinear.as_ref()
    }

    /// A model of observation increments: [`step`](crate::step) takes `o_t − o_{t−1}` and
    /// forecasts are increments, which [`crate::increments::integrate`] sums onto the last
    /// observation (the blob header's flag bit 3).
    pub fn increments(&self) -> bool {
        self.parts.increments
    }

    /// The training range [min, max] of observation coordinate `i` (forecasts are clamped to
    /// it; a firmware's sensor checks can use it too); `None` past `d_o`.
    pub fn observation_range<S: Real>(&self, i: usize) -> Option<(S, S)> {
        (i < self.parts.dims.d_o).then(|| (self.parts.obs_min.get(i), self.parts.obs_max.get(i)))
    }

    /// The blob carries a policy (an agent's blob): [`act`](crate::act) needs one.
    pub fn has_policy(&self) -> bool {
        self.parts.policy.is_some()
    }

    /// The feature maps φ_a, φ_o and φ_fa, for a firmware that times them on their own (the
    /// QEMU conformance firmware's per-phase counts); `step` and `forecast` apply them.
    #[doc(hidden)]
    pub fn feature_maps(&self) -> [&FeatureMapRef<'a>; 3] {
        let m = &self.parts;
        [&m.act_map, &m.obs_map, &m.fut_act_map]
    }

    /// The validated parameters (the `host` feature: the trainer's and tests' view).
    #[cfg(feature = "host")]
    pub fn parts(&self) -> &ModelParts<'a> {
        &self.parts
    }

    /// Bytes of every stored tensor (flash on a device; 0 for regenerated frequencies), the
    /// linear path's and the policy's included.
    pub fn stored_bytes(&self) -> usize {
        let m = &self.parts;
        let maps = [&m.obs_map, &m.act_map, &m.fut_act_map];
        let map_bytes: usize = maps
            .iter()
            .map(|f| {
                f.offset.stored_bytes()
                    + f.inv_scale.stored_bytes()
                    + f.freqs.stored_bytes()
                    + f.proj.stored_bytes()
            })
            .sum();
        map_bytes
            + [
                m.w_ex,
                m.w_oo,
                m.u_xa,
                m.u_oo,
                m.u_xo,
                m.u_st,
                m.w_h,
                m.q0,
                m.obs_mean,
                m.obs_scale,
                m.obs_min,
                m.obs_max,
            ]
            .iter()
            .map(|t| t.stored_bytes())
            .sum::<usize>()
            + m.linear.as_ref().map_or(0, |l| {
                l.w.stored_bytes()
                    + l.recursive.as_ref().map_or(0, |f| {
                        f.offset.stored_bytes()
                            + f.inv_scale.stored_bytes()
                            + f.freqs.stored_bytes()
                            + f.proj.stored_bytes()
                    })
            })
            + m.policy.as_ref().map_or(0, PolicyRef::stored_bytes)
            + m.bilinear.as_ref().map_or(0, BilinearRef::stored_bytes)
    }
}
