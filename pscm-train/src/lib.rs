//! `pscm-train`: the host side of pscm. Loads trajectories, learns a predictive state
//! controlled model by two-stage regression (docs/algorithm.md §1–4), refines it by
//! back-propagation through time (§7), evaluates its k-step forecasts by the paper's protocol
//! (§8) against reference models, exports it for the device, and trains policies over its
//! predictive states (§9). The filter and forecast arithmetic is `pscm-core`'s, instantiated
//! in `f64`.
//!
//! The folders follow the value chain, each using only those above it:
//!
//! - [`data`]: trajectory CSV (loading, checks, id ranges, summaries) and the synthetic system;
//! - [`linalg`], [`optim`], [`gru`]: streamed row matrices, randomised SVD and ridge; Adam and
//!   the early-stopping schedule; the GRU cell of the GRU forecaster and the GRU policy;
//! - [`fit`]: the two-stage fit — settings, windows, random Fourier features, stage 1, the
//!   model it produces;
//! - [`refine`]: refinement of a fitted model by back-propagation through time;
//! - [`eval`]: the evaluation protocol, the reference forecasters, reports and plots;
//! - [`tune`]: choosing on validation — restarts over seeds, and the settings search;
//! - [`bench`](mod@bench): every model on one split, scored side by side;
//! - [`control`]: environments, exploration, RPSP and its baselines, trained agents;
//! - [`device`]: the device blob and what a model costs on an MCU;
//! - [`output`]: writing artefacts atomically, and exiting with an error in words;
//! - [`parallel`]: the threads of a pass (`--jobs`), and results that do not depend on them.

pub mod bench;
pub mod control;
pub mod data;
pub mod device;
pub mod eval;
pub mod fit;
pub mod gru;
pub mod linalg;
pub mod optim;
pub mod output;
pub mod parallel;
pub mod refine;
pub mod tune;
