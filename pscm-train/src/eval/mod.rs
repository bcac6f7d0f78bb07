//! Scoring forecasts (docs/algorithm.md §8): the protocol every model is run through, the
//! reference models scored beside the PSCM, and what people read of the scores.
//!
//! - [`protocol`]: the [`Forecaster`](protocol::Forecaster) trait and the paper's protocol;
//!   device-against-host error measures;
//! - [`baselines`]: last observation, ARX, kernel ARX, N4SID and the GRU;
//! - [`report`]: the MSE-per-horizon table and its JSON;
//! - [`plot`]: learning curves, MSE against horizon, forecast traces and control returns.

pub mod baselines;
pub mod plot;
pub mod protocol;
pub mod report;
