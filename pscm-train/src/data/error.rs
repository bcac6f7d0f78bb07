//! [`DataError`]: what can go wrong reading or selecting trajectories, each variant naming
//! the file, the line and the column (or the id range) a user has to fix.

use std::path::PathBuf;

/// What went wrong reading or selecting trajectories.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened or read.
    #[error("{path}: cannot read")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file has no header row.
    #[error("{path}: the file is empty; expected a header `traj,obs_0,...,act_0,...`")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// The header does not have the shape `traj, obs_*, act_*`.
    #[error(
        "{path}:1: bad header: {why}; expected `traj,obs_0,...,obs_{{d_o-1}},act_0,...,act_{{d_a-1}}`"
    )]
    Header {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// A row has the wrong number of cells.
    #[error("{path}:{line}: row has {found} columns, the header has {expected}")]
    Ragged {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// Header width.
        expected: usize,
        /// This row's width.
        found: usize,
    },
    /// A cell is not a number (or the id is not an integer).
    #[error("{path}:{line}: column {column} (`{name}`): `{cell}` is not {expected}")]
    Cell {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// 1-based column.
        column: usize,
        /// Column name from the header.
        name: String,
        /// The offending text.
        cell: String,
        /// What was expected there.
        expected: &'static str,
    },
    /// A trajectory's rows are not contiguous.
    #[error(
        "{path}:{line}: trajectory {id} continues here after other trajectories; its rows must be contiguous (it started on line {first_line})"
    )]
    NotContiguous {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// The trajectory id.
        id: u64,
        /// Where it started.
        first_line: u64,
    },
    /// The header is fine but there are no rows.
    #[error("{path}: the header is there but the file has no data rows")]
    NoRows {
        /// The file.
        path: PathBuf,
    },
    /// A CSV-level error (quoting, encoding).
    #[error("{path}:{line}: {message}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: u64,
        /// The parser's message.
        message: String,
    },
    /// An id range like `0-9,12` is malformed.
    #[error("bad trajectory id range `{spec}`: {why} (expected e.g. `0-9,12`)")]
    RangeSyntax {
        /// The spec as given.
        spec: String,
        /// What is wrong.
        why: String,
    },
    /// An id range selects nothing, or ids missing from the file.
    #[error("{path}: the id range `{spec}` {why}; the file has trajectories {available}")]
    Selection {
        /// The file.
        path: String,
        /// The spec.
        spec: String,
        /// What is wrong.
        why: String,
        /// The ids present, as ranges.
        available: String,
    },
    /// A trajectory is too short for the windows the method needs.
    #[error("{path}:{line}: trajectory {id} has {len} steps; {purpose} needs at least {needed}")]
    TooShort {
        /// The file.
        path: String,
        /// Line of its first row.
        line: u64,
        /// The trajectory id.
        id: u64,
        /// Its length.
        len: usize,
        /// Minimum length.
        needed: usize,
        /// Why (e.g. `training with L=20, k=10`).
        purpose: String,
    },
    /// Two selections of one file that must be disjoint share trajectories.
    #[error(
        "{path}: {which} share trajectories {shared}: held-out trajectories must not be trained on or chosen on (pass --allow-overlap to go on, with a warning)"
    )]
    Overlap {
        /// The file.
        path: String,
        /// The two selections, e.g. "the training ids `0-9` and the validation ids `5-12`".
        which: String,
        /// The shared ids, as ranges.
        shared: String,
    },
    /// Two files to be used together differ in dimensions.
    #[error("{what}: dimensions differ: d_o={a_o}, d_a={a_a} versus d_o={b_o}, d_a={b_a}")]
    DimensionMismatch {
        /// Which files.
        what: String,
        /// First file's d_o.
        a_o: usize,
        /// First file's d_a.
        a_a: usize,
        /// Second file's d_o.
        b_o: usize,
        /// Second file's d_a.
        b_a: usize,
    },
    /// Two shards of one dataset hold the same trajectory id.
    #[error(
        "{path}:{line}: trajectory {id} is also in {first_path} (line {first_line}); the ids of the files given together must be distinct"
    )]
    DuplicateId {
        /// The later file.
        path: PathBuf,
        /// Where the id starts in it.
        line: u64,
        /// The trajectory id.
        id: u64,
        /// The earlier file.
        first_path: String,
        /// Where the id starts there.
        first_line: u64,
    },
    /// A directory or a comma-joined list given as data names no `.csv` file.
    #[error(
        "`{path}` names no trajectory file; give a trajectory CSV, a directory of them, or files joined by commas"
    )]
    NoShards {
        /// The directory or list.
        path: PathBuf,
    },
}
