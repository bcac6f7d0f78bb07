//! Choosing on validation trajectories: the best of several feature seeds, and `tune` — the
//! most accurate PSCM, optionally among those that fit a device, by a search over the
//! settings the README's best models were found by hand with.
//!
//! - [`restarts`]: R fits (and refinements) from R seeds, the best on validation kept;
//! - [`space`]: the settings searched and their values;
//! - [`device`]: the flash, RAM and time-per-tick constraint of a profile;
//! - [`search`](mod@search): the screen of unrefined fits, then successive halving over refinement epochs;
//! - [`trial`]: the limits of a search, its trials, progress, outcome and errors;
//! - `runner.rs`: one screening fit or refinement arm, scored and recorded, on `jobs` threads;
//! - [`record`]: `tune.csv`, one row per trial.

pub mod device;
pub mod record;
pub mod restarts;
mod runner;
pub mod search;
pub mod space;
pub mod trial;

pub use device::{DeviceFigures, DeviceTarget};
pub use search::search;
pub use space::Space;
pub use trial::{Limits, Outcome, Phase, Progress, Status, Trial, TuneError};
