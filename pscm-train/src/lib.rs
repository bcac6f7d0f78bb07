//! `pscm-train`: the host side of pscm. Loads trajectories, learns a predictive state
//! controlled model by two-stage regression (ALGORITHM.md §1–4), evaluates its k-step
//! forecasts by the paper's protocol (§8) against reference models, and writes models and
//! reports; `control` holds the environments policies act in. The filter and forecast
//! arithmetic is `pscm-core`'s, instantiated in `f64`.

pub mod baselines;
pub mod bench;
pub mod config;
pub mod control;
pub mod data;
pub mod device;
pub mod eval;
pub mod export;
pub mod features;
pub mod learn;
pub mod linalg;
pub mod model;
pub mod optim;
pub mod output;
pub mod plot;
pub mod refine;
pub mod report;
pub mod restarts;
pub mod rows;
pub mod stage1;
pub mod synth;
pub mod tune;
pub mod windows;
