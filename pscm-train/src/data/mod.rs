//! Trajectory CSV: loading, validation, selection by id ranges, summary statistics.
//!
//! Format (`../shared/data/README.md`): one header `traj, obs_0..obs_{d_o−1}, act_0..act_{d_a−1}`,
//! then one row per step; a trajectory's rows are contiguous and in time order. Row t holds the
//! action a_t and the observation o_t received after it. Every error names the file, the line
//! (1-based, the header is line 1) and the column.
//!
//! - [`trajectory`]: [`Trajectory`], and what is computed of trajectories alone;
//! - [`dataset`]: [`Dataset`], loading, checks, writing and selection;
//! - [`error`]: [`DataError`], every failure named by file, line and column;
//! - [`ids`]: id ranges (`0-9,12`) parsed and written;
//! - [`summary`]: the statistics the `summary` command prints;
//! - [`synth`]: the synthetic benchmark system, the project's embedded default data.

pub mod dataset;
pub mod error;
pub mod ids;
pub mod summary;
pub mod synth;
pub mod trajectory;

pub use dataset::Dataset;
pub use error::DataError;
pub use ids::{format_id_ranges, parse_id_ranges};
pub use summary::{ColumnStats, Summary};
pub use trajectory::{MAX_MAGNITUDE, Trajectory, observation_range};
