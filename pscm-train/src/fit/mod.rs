//! The two-stage fit (docs/algorithm.md §1–4): from training trajectories to a PSCM, consistent and
//! free of local optima.
//!
//! - [`config`]: the hyper-parameters, checked once before any work;
//! - [`windows`]: training windows (history, futures, shifts) and standardisation;
//! - [`features`]: random Fourier feature maps compressed by randomised SVD;
//! - [`trig`]: sine and cosine of many arguments at once, for the random features;
//! - [`bilinear`]: the bilinear filter's start from the stage-1 states;
//! - [`stage1`]: the per-sample conditional operators regressed on history;
//! - [`linear`]: the linear path beside the state, fitted before the horizon predictor;
//! - [`recursive`]: the linear path's recursive form, a one-step nonlinear ARX model rolled out;
//! - [`two_stage`]: the whole fit, stage 1 → state projection → stage 2 → horizon predictor;
//! - [`model`]: the fitted model as the host keeps it (`model.json`) and the core views it.

pub mod bilinear;
pub mod config;
pub mod features;
pub mod linear;
pub mod model;
pub mod recursive;
pub mod stage1;
pub mod trig;
pub mod two_stage;
pub mod windows;
