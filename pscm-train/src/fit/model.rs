//! The trained model as the host keeps it: owned tensors, serialised to `model.json`, and
//! viewed by the core as a [`pscm_core::ModelRef`] for filtering and forecasting.

use crate::fit::config::Config;
use crate::fit::features::FeatureMap;
use pscm_core::ModelParts;
use pscm_core::bilinear::BilinearRef;
use pscm_core::linear::{LinearRef, StepForm};
use pscm_core::{Dims, ModelRef, Tensor};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Version of the `model.json` layout.
pub const MODEL_FORMAT: u32 = 1;

/// Serialisable mirror of [`pscm_core::Dims`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct DimsRecord {
    pub d_o: usize,
    pub d_a: usize,
    pub k: usize,
    pub p: usize,
    pub p_o: usize,
    pub p_a: usize,
    pub p_fo: usize,
    pub p_fa: usize,
    pub p_xo: usize,
    pub p_xa: usize,
    pub p_oo: usize,
}

impl From<DimsRecord> for Dims {
    fn from(d: DimsRecord) -> Dims {
        Dims {
            d_o: d.d_o,
            d_a: d.d_a,
            k: d.k,
            p: d.p,
            p_o: d.p_o,
            p_a: d.p_a,
            p_fo: d.p_fo,
            p_fa: d.p_fa,
            p_xo: d.p_xo,
            p_xa: d.p_xa,
            p_oo: d.p_oo,
        }
    }
}

/// A trained PSCM (docs/algorithm.md §2–6). Matrices are row-major `input × output`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// [`MODEL_FORMAT`].
    pub format: u32,
    /// The settings it was trained with.
    pub config: Config,
    /// Dimensions.
    pub dims: DimsRecord,
    /// `φ_o`.
    pub obs_map: FeatureMap,
    /// `φ_a`.
    pub act_map: FeatureMap,
    /// `φ_fa`.
    pub fut_act_map: FeatureMap,
    /// `W_ex` (`p × p_ξo·p_ξa`).
    pub w_ex: Vec<f64>,
    /// `W_oo` (`p × p_oo·p_a`).
    pub w_oo: Vec<f64>,
    /// `U_ξa` (`p_a·p_fa × p_ξa`).
    pub u_xa: Vec<f64>,
    /// `U_oo` (`p_o² × p_oo`).
    pub u_oo: Vec<f64>,
    /// `U_ξo` (`p_fo·p_o × p_ξo`).
    pub u_xo: Vec<f64>,
    /// `U_st` (`p_fo·p_fa × p`).
    pub u_st: Vec<f64>,
    /// `W_h = W_h1·W_dec` (`p·p_fa × k·d_o`).
    pub w_h: Vec<f64>,
    /// `q_0`.
    pub q0: Vec<f64>,
    /// Observation mean (standardisation).
    pub obs_mean: Vec<f64>,
    /// Observation scale (standardisation).
    pub obs_scale: Vec<f64>,
    /// Training minimum per observation coordinate (forecast clamp).
    pub obs_min: Vec<f64>,
    /// Training maximum per observation coordinate (forecast clamp).
    pub obs_max: Vec<f64>,
    /// Training range of the observations themselves, `(min, max)` per coordinate, for a
    /// model of increments (whose `obs_min`/`obs_max` describe Δo): the evaluation protocol
    /// clamps the summed forecasts into it. Absent for other models, where it is
    /// `obs_min`/`obs_max`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level_range: Option<(Vec<f64>, Vec<f64>)>,
    /// The linear path beside the state ([`pscm_core::linear`]), if the model has one
    /// (omitted from `model.json` otherwise, so other models keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear: Option<LinearPath>,
    /// The filter's regulariser λ as a refinement of scope `filter` or `all` left it (the
    /// configured `lambda_filter` otherwise; omitted from `model.json` then).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refined_lambda_filter: Option<f64>,
    /// The bilinear filter ([`pscm_core::bilinear`]) in place of kernel Bayes rule (whose
    /// tensors are then empty); omitted from `model.json` for the kernel-Bayes-rule filter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bilinear: Option<Bilinear>,
}

/// The bilinear filter of a model: `q_{t+1} = ρ·v/‖v‖`,
/// `v = U_outᵀ((U_qᵀq_t) ⊙ (U_oᵀφ_o(o_t)) ⊙ (U_aᵀφ_a(a_t)))` ([`pscm_core::bilinear`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bilinear {
    /// Rank R.
    pub rank: usize,
    /// `U_q` (`p × R`), row-major.
    pub u_q: Vec<f64>,
    /// `U_o` (`p_o × R`).
    pub u_o: Vec<f64>,
    /// `U_a` (`p_a × R`).
    pub u_a: Vec<f64>,
    /// `U_out` (`R × p`).
    pub u_out: Vec<f64>,
    /// Radius ρ.
    pub radius: f64,
}

/// The linear path of a model: `ô_std += W_linᵀ x_t` of the last `lags` standardised
/// (observation, action) pairs, the standardised planned actions and a constant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearPath {
    /// Lags `L`.
    pub lags: usize,
    /// `W_lin` (direct: `L·(d_o+d_a) + k·d_a + 1 × k·d_o`; recursive: `W_1`,
    /// `L·(d_o+d_a) + d_a + 1 × d_o`), row-major.
    pub w: Vec<f64>,
    /// The recursive form's map (its projection `U_r`, `2D × d_o`), absent for the direct
    /// form (and then omitted from `model.json`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recursive: Option<FeatureMap>,
    /// How the recursive form sees the history (`levels` when omitted, as before it could be
    /// chosen).
    #[serde(default, skip_serializing_if = "is_levels")]
    pub form: StepForm,
    /// Whether the recursive form's step is control-affine ([`pscm_core::linear`]; false when
    /// omitted, as before it could be chosen).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub affine: bool,
    /// The ridge λ the recursive form was fitted with (chosen or given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recursive_lambda: Option<f64>,
    /// The history noise σ the recursive form was fitted with (chosen or given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recursive_noise: Option<f64>,
    /// The bandwidth multiple the recursive form was fitted with (chosen or given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recursive_bandwidth: Option<f64>,
    /// What the refinement through the rollout did (absent when it did not run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recursive_refined: Option<crate::fit::recursive::rollout::Refined>,
}

fn is_levels(f: &StepForm) -> bool {
    *f == StepForm::Levels
}

/// Failure to read or use a model file.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// I/O.
    #[error("{path}: cannot read")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not a valid model file.
    #[error("{path}: not a pscm model: {message}")]
    Parse {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
    /// Tensors inconsistent with the dimensions.
    #[error("{path}: inconsistent model")]
    Core {
        /// The file.
        path: String,
        /// The core's check.
        source: pscm_core::Error,
    },
}

/// A row-major matrix of `rows` rows over `v`.
fn matrix(v: &[f64], rows: usize) -> Tensor<'_> {
    Tensor::f64(v, rows, v.len() / rows.max(1))
}

impl Model {
    /// The core's checked view (the f64 reference filter runs on it).
    pub fn as_core(&self) -> Result<ModelRef<'_>, pscm_core::Error> {
        let d = self.dims;
        ModelRef::new(ModelParts {
            dims: d.into(),
            lambda: self.lambda_filter(),
            state_norm_clamp: self.config.state_norm_clamp,
            increments: self.config.increments,
            obs_map: self.obs_map.as_core(),
            act_map: self.act_map.as_core(),
            fut_act_map: self.fut_act_map.as_core(),
            w_ex: matrix(&self.w_ex, d.p),
            w_oo: matrix(&self.w_oo, d.p),
            u_xa: matrix(&self.u_xa, d.p_a * d.p_fa),
            u_oo: matrix(&self.u_oo, d.p_o * d.p_o),
            u_xo: matrix(&self.u_xo, d.p_fo * d.p_o),
            // (p_fo·p_fa) × p: empty, and still p columns, for the bilinear filter (p_fo = 0).
            u_st: Tensor::f64(&self.u_st, d.p_fo * d.p_fa, d.p),
            w_h: matrix(&self.w_h, d.p * d.p_fa),
            q0: Tensor::vector(&self.q0),
            obs_mean: Tensor::vector(&self.obs_mean),
            obs_scale: Tensor::vector(&self.obs_scale),
            obs_min: Tensor::vector(&self.obs_min),
            obs_max: Tensor::vector(&self.obs_max),
            linear: self.linear.as_ref().map(|l| {
                let cols = if l.recursive.is_some() {
                    d.d_o // W_1: the map carries a control-affine step's wider output
                } else {
                    d.k * d.d_o
                };
                LinearRef {
                    lags: l.lags,
                    w: matrix(&l.w, l.w.len() / cols.max(1)),
                    recursive: l.recursive.as_ref().map(FeatureMap::as_core),
                    form: l.form,
                    affine: l.affine,
                }
            }),
            policy: None,
            bilinear: self.bilinear.as_ref().map(|b| BilinearRef {
                rank: b.rank,
                u_q: matrix(&b.u_q, d.p),
                u_o: matrix(&b.u_o, d.p_o),
                u_a: matrix(&b.u_a, d.p_a),
                u_out: matrix(&b.u_out, b.rank),
                radius: b.radius,
            }),
        })
    }

    /// The filter's kernel-Bayes-rule regulariser λ: the refined one, or the configured.
    pub fn lambda_filter(&self) -> f64 {
        self.refined_lambda_filter
            .unwrap_or(self.config.lambda_filter)
    }

    /// Some frequencies are not the core's i.i.d. draws from the seed — refined
    /// ([`crate::fit::config::RefineScope::All`]) or orthogonal — so a device cannot
    /// regenerate them: the blob must store them.
    pub fn has_trained_freqs(&self) -> bool {
        [&self.obs_map, &self.act_map, &self.fut_act_map]
            .iter()
            .any(|m| m.trained_freqs.is_some() || m.orthogonal)
    }

    /// Training range `(min, max)` of the observations per coordinate: the clamp of the
    /// evaluation protocol (docs/algorithm.md §8), in the units forecasts are scored in.
    pub fn observation_range(&self) -> (&[f64], &[f64]) {
        match &self.level_range {
            Some((lo, hi)) => (lo, hi),
            None => (&self.obs_min, &self.obs_max),
        }
    }

    /// JSON text of the model (floats round-trip exactly).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a model always serialises")
    }

    /// Reads `model.json`, regenerates the frequencies and checks every tensor.
    pub fn load(path: &Path) -> Result<Model, ModelError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: p.clone(),
            source,
        })?;
        let mut m: Model = serde_json::from_str(&text).map_err(|e| ModelError::Parse {
            path: p.clone(),
            message: e.to_string(),
        })?;
        if m.format != MODEL_FORMAT {
            return Err(ModelError::Parse {
                path: p,
                message: format!("format {} (this build reads {MODEL_FORMAT})", m.format),
            });
        }
        for map in [&mut m.obs_map, &mut m.act_map, &mut m.fut_act_map] {
            map.regenerate();
        }
        if let Some(map) = m.linear.as_mut().and_then(|l| l.recursive.as_mut()) {
            map.regenerate();
        }
        let d_o = m.dims.d_o;
        if let Some(l) = m.refined_lambda_filter {
            if !(l > 0.0 && l.is_finite()) {
                return Err(ModelError::Parse {
                    path: p,
                    message: format!(
                        "`refined_lambda_filter` = {l}: must be a positive finite number"
                    ),
                });
            }
        }
        for map in [&m.obs_map, &m.act_map, &m.fut_act_map] {
            let expected = map.num_freqs * map.input_dim();
            if let Some(f) = map.trained_freqs.as_ref().filter(|f| f.len() != expected) {
                return Err(ModelError::Parse {
                    path: p,
                    message: format!(
                        "`trained_freqs` of the stream-{} map has {} values, expected D·d = {expected}",
                        map.stream,
                        f.len()
                    ),
                });
            }
        }
        match &m.level_range {
            None if m.config.increments => {
                return Err(ModelError::Parse {
                    path: p,
                    message: "a model of increments without `level_range` (the observations' \
                              training range, written since this build): train it again"
                        .into(),
                });
            }
            Some((lo, hi)) if lo.len() != d_o || hi.len() != d_o => {
                return Err(ModelError::Parse {
                    path: p,
                    message: format!(
                        "`level_range` has {} and {} values, expected d_o = {d_o} each",
                        lo.len(),
                        hi.len()
                    ),
                });
            }
            _ => {}
        }
        m.as_core()
            .map_err(|source| ModelError::Core { path: p, source })?;
        Ok(m)
    }
}
