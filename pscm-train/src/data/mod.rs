//! Trajectory CSV: loading, validation, selection by id ranges, summary statistics.
//!
//! Format (`../shared/data/README.md`): one header `traj, obs_0..obs_{d_o−1}, act_0..act_{d_a−1}`,
//! then one row per step; a trajectory's rows are contiguous and in time order. Row t holds the
//! action a_t and the observation o_t received after it. Every error names the file, the line
//! (1-based, the header is line 1) and the column.

pub mod synth;

use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};

/// Largest magnitude a cell may have. Squares of such values (≤ 1e30) and their sums over
/// up to 10^8 rows stay inside the f32 range the device computes in, and the f64 statistics
/// (mean, variance, standardisation) keep their digits; larger values are almost always a
/// unit or logging error, and would train a model that gives NaN on the device.
pub const MAX_MAGNITUDE: f64 = 1e15;

/// One trajectory: T steps of (a_t, o_t), row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// The `traj` id of the CSV.
    pub id: u64,
    /// Observations, `T×d_o` row-major.
    pub obs: Vec<f64>,
    /// Actions, `T×d_a` row-major.
    pub act: Vec<f64>,
    /// Line of the trajectory's first row in its file (for error messages).
    pub first_line: u64,
}

impl Trajectory {
    /// Number of steps T.
    pub fn len(&self, d_o: usize) -> usize {
        self.obs.len() / d_o.max(1)
    }

    /// The same trajectory with observation increments `Δo_t = o_t − o_{t−1}` (`Δo_0 = 0`) in
    /// place of the observations (see [`pscm_core::increments`]).
    pub fn increments(&self, d_o: usize) -> Trajectory {
        let mut obs = vec![0.0; self.obs.len()];
        for t in 1..self.len(d_o) {
            pscm_core::increments::delta(
                &self.obs[(t - 1) * d_o..t * d_o],
                &self.obs[t * d_o..(t + 1) * d_o],
                &mut obs[t * d_o..(t + 1) * d_o],
            );
        }
        Trajectory {
            id: self.id,
            obs,
            act: self.act.clone(),
            first_line: self.first_line,
        }
    }

    /// What the filter of a model takes: this trajectory, or (a model of `increments`) its
    /// increments; borrowed when nothing changes.
    pub fn filter_input(&self, d_o: usize, increments: bool) -> std::borrow::Cow<'_, Trajectory> {
        if increments {
            std::borrow::Cow::Owned(self.increments(d_o))
        } else {
            std::borrow::Cow::Borrowed(self)
        }
    }
}

/// Per-coordinate `(min, max)` of the observations of `trajs`.
pub fn observation_range(trajs: &[&Trajectory], d_o: usize) -> (Vec<f64>, Vec<f64>) {
    let mut lo = vec![f64::INFINITY; d_o];
    let mut hi = vec![f64::NEG_INFINITY; d_o];
    for t in trajs {
        for row in t.obs.chunks_exact(d_o) {
            for i in 0..d_o {
                lo[i] = lo[i].min(row[i]);
                hi[i] = hi[i].max(row[i]);
            }
        }
    }
    (lo, hi)
}

/// A loaded trajectory file.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// Where it came from (for messages and reports).
    pub source: String,
    /// Observation dimension.
    pub d_o: usize,
    /// Action dimension.
    pub d_a: usize,
    /// The trajectories in file order.
    pub trajectories: Vec<Trajectory>,
}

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
}

/// Parses the header; returns (d_o, d_a).
fn parse_header(path: &Path, header: &csv::StringRecord) -> Result<(usize, usize), DataError> {
    let bad = |why: String| DataError::Header {
        path: path.to_path_buf(),
        why,
    };
    let cells: Vec<&str> = header.iter().map(str::trim).collect();
    if cells.first() != Some(&"traj") {
        return Err(bad(format!(
            "first column is `{}`, not `traj`",
            cells.first().unwrap_or(&"")
        )));
    }
    let mut d_o = 0;
    let mut d_a = 0;
    for (col, name) in cells.iter().enumerate().skip(1) {
        if d_a == 0 && *name == format!("obs_{d_o}") {
            d_o += 1;
        } else if *name == format!("act_{d_a}") {
            d_a += 1;
        } else {
            let want = if d_a == 0 {
                format!("`obs_{d_o}` or `act_0`")
            } else {
                format!("`act_{d_a}`")
            };
            return Err(bad(format!(
                "column {} is `{name}`, expected {want}",
                col + 1
            )));
        }
    }
    if d_o == 0 {
        return Err(bad("no `obs_*` columns".into()));
    }
    if d_a == 0 {
        return Err(bad("no `act_*` columns".into()));
    }
    Ok((d_o, d_a))
}

impl Dataset {
    /// The trajectory CSV text of this dataset, in the format [`Dataset::parse`] reads:
    /// header `traj,obs_0..,act_0..`, one row per step, floats written so that they read
    /// back to the same bits.
    pub fn to_csv(&self) -> String {
        let mut s = String::from("traj");
        (0..self.d_o).for_each(|i| s.push_str(&format!(",obs_{i}")));
        (0..self.d_a).for_each(|i| s.push_str(&format!(",act_{i}")));
        s.push('\n');
        for t in &self.trajectories {
            for (o, a) in t
                .obs
                .chunks_exact(self.d_o)
                .zip(t.act.chunks_exact(self.d_a))
            {
                s.push_str(&t.id.to_string());
                o.iter()
                    .chain(a)
                    .for_each(|v| s.push_str(&format!(",{v:?}")));
                s.push('\n');
            }
        }
        s
    }

    /// Reads and validates a trajectory CSV.
    pub fn load(path: &Path) -> Result<Dataset, DataError> {
        let file = std::fs::File::open(path).map_err(|source| DataError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(path, file)
    }

    /// Validates trajectory CSV text read from `input`; `path` names it in errors.
    pub fn parse(path: &Path, input: impl std::io::Read) -> Result<Dataset, DataError> {
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .from_reader(input);
        let mut records = reader.records();
        let csv_err = |e: csv::Error| {
            let line = e.position().map(|p| p.line()).unwrap_or(0);
            let message = e.to_string();
            match e.into_kind() {
                csv::ErrorKind::Io(source) => DataError::Io {
                    path: path.to_path_buf(),
                    source,
                },
                csv::ErrorKind::Utf8 { pos, err } => DataError::Csv {
                    path: path.to_path_buf(),
                    line: pos.map(|p| p.line()).unwrap_or(line),
                    message: format!(
                        "column {} is not UTF-8 text (invalid byte after {} valid bytes); \
                         save the file as UTF-8",
                        err.field() + 1,
                        err.valid_up_to()
                    ),
                },
                _ => DataError::Csv {
                    path: path.to_path_buf(),
                    line,
                    message,
                },
            }
        };
        let header = match records.next() {
            None => {
                return Err(DataError::Empty {
                    path: path.to_path_buf(),
                });
            }
            Some(r) => r.map_err(csv_err)?,
        };
        if header.len() == 1 && header.get(0).is_some_and(|c| c.trim().is_empty()) {
            return Err(DataError::Empty {
                path: path.to_path_buf(),
            });
        }
        let (d_o, d_a) = parse_header(path, &header)?;
        let names: Vec<String> = header.iter().map(|s| s.trim().to_string()).collect();
        let width = 1 + d_o + d_a;
        let mut trajectories: Vec<Trajectory> = Vec::new();
        let mut seen: BTreeSet<u64> = BTreeSet::new();
        for record in records {
            let record = record.map_err(csv_err)?;
            let line = record.position().map(|p| p.line()).unwrap_or(0);
            if record.len() == 1 && record.get(0).is_some_and(|c| c.trim().is_empty()) {
                continue; // a blank line
            }
            if record.len() != width {
                return Err(DataError::Ragged {
                    path: path.to_path_buf(),
                    line,
                    expected: width,
                    found: record.len(),
                });
            }
            let cell_err = |column: usize, expected: &'static str| DataError::Cell {
                path: path.to_path_buf(),
                line,
                column: column + 1,
                name: names[column].clone(),
                cell: record.get(column).unwrap_or("").to_string(),
                expected,
            };
            let id: u64 = record[0]
                .trim()
                .parse()
                .map_err(|_| cell_err(0, "a non-negative integer trajectory id"))?;
            let mut values = [0.0f64; 0].to_vec();
            values.reserve(d_o + d_a);
            for column in 1..width {
                let v: f64 = record[column]
                    .trim()
                    .parse()
                    .map_err(|_| cell_err(column, "a number"))?;
                if !v.is_finite() {
                    return Err(cell_err(
                        column,
                        "a finite number (NaN and ±inf are rejected)",
                    ));
                }
                if v.abs() > MAX_MAGNITUDE {
                    return Err(cell_err(
                        column,
                        "a number of magnitude at most 1e15 (larger values overflow the \
                         statistics and the device's f32 arithmetic; rescale the column)",
                    ));
                }
                values.push(v);
            }
            let current = trajectories.last().map(|t| t.id);
            if current != Some(id) {
                if !seen.insert(id) {
                    let first_line = trajectories
                        .iter()
                        .find(|t| t.id == id)
                        .map(|t| t.first_line)
                        .unwrap_or(0);
                    return Err(DataError::NotContiguous {
                        path: path.to_path_buf(),
                        line,
                        id,
                        first_line,
                    });
                }
                trajectories.push(Trajectory {
                    id,
                    obs: Vec::new(),
                    act: Vec::new(),
                    first_line: line,
                });
            }
            let traj = trajectories.last_mut().expect("pushed above");
            traj.obs.extend_from_slice(&values[..d_o]);
            traj.act.extend_from_slice(&values[d_o..]);
        }
        if trajectories.is_empty() {
            return Err(DataError::NoRows {
                path: path.to_path_buf(),
            });
        }
        Ok(Dataset {
            source: path.display().to_string(),
            d_o,
            d_a,
            trajectories,
        })
    }

    /// The trajectories whose ids `spec` (e.g. `0-9,12`) names, in file order.
    ///
    /// Errors if the spec is malformed, names an id the file lacks, or selects nothing.
    pub fn select(&self, spec: &str) -> Result<Vec<&Trajectory>, DataError> {
        let wanted = parse_id_ranges(spec)?;
        let present: BTreeSet<u64> = self.trajectories.iter().map(|t| t.id).collect();
        let missing: Vec<u64> = wanted
            .iter()
            .filter(|id| !present.contains(id))
            .copied()
            .collect();
        let selection_err = |why: String| DataError::Selection {
            path: self.source.clone(),
            spec: spec.to_string(),
            why,
            available: format_id_ranges(&present),
        };
        if !missing.is_empty() {
            let set: BTreeSet<u64> = missing.into_iter().collect();
            return Err(selection_err(format!(
                "names ids {} that the file does not have",
                format_id_ranges(&set)
            )));
        }
        let chosen: Vec<&Trajectory> = self
            .trajectories
            .iter()
            .filter(|t| wanted.contains(&t.id))
            .collect();
        if chosen.is_empty() {
            return Err(selection_err("selects no trajectory".into()));
        }
        Ok(chosen)
    }

    /// Checks that this file has the dimensions `d_o`, `d_a` of `what` (a model, a blob, a
    /// second file); the error names both.
    pub fn check_dims(&self, d_o: usize, d_a: usize, what: &str) -> Result<(), DataError> {
        if (self.d_o, self.d_a) == (d_o, d_a) {
            return Ok(());
        }
        Err(DataError::DimensionMismatch {
            what: format!("{} and {what}", self.source),
            a_o: self.d_o,
            a_a: self.d_a,
            b_o: d_o,
            b_a: d_a,
        })
    }

    /// Checks that selections of this file are pairwise disjoint: `sets` holds each one's role
    /// (`training`, `validation`, `test`), its spec and its trajectories. With `allow`, an
    /// overlap is printed as a warning on stderr instead.
    pub fn check_disjoint(
        &self,
        sets: &[(&'static str, &str, &[&Trajectory])],
        allow: bool,
    ) -> Result<(), DataError> {
        for (i, (a, spec_a, ta)) in sets.iter().enumerate() {
            for (b, spec_b, tb) in &sets[i + 1..] {
                let ids: BTreeSet<u64> = ta.iter().map(|t| t.id).collect();
                let shared: BTreeSet<u64> = tb
                    .iter()
                    .map(|t| t.id)
                    .filter(|id| ids.contains(id))
                    .collect();
                if shared.is_empty() {
                    continue;
                }
                let err = DataError::Overlap {
                    path: self.source.clone(),
                    which: format!("the {a} ids `{spec_a}` and the {b} ids `{spec_b}`"),
                    shared: format_id_ranges(&shared),
                };
                if !allow {
                    return Err(err);
                }
                eprintln!("WARNING: {err}; the scores are not held-out figures");
            }
        }
        Ok(())
    }

    /// Checks that every trajectory in `trajs` has at least `needed` steps.
    pub fn check_min_len(
        &self,
        trajs: &[&Trajectory],
        needed: usize,
        purpose: &str,
    ) -> Result<(), DataError> {
        for t in trajs {
            let len = t.len(self.d_o);
            if len < needed {
                return Err(DataError::TooShort {
                    path: self.source.clone(),
                    line: t.first_line,
                    id: t.id,
                    len,
                    needed,
                    purpose: purpose.to_string(),
                });
            }
        }
        Ok(())
    }

    /// Summary statistics of a selection (or of the whole file).
    pub fn summary(&self, trajs: &[&Trajectory]) -> Summary {
        let mut s = Summary {
            trajectories: trajs.len(),
            steps: 0,
            min_len: usize::MAX,
            max_len: 0,
            obs: vec![ColumnStats::default(); self.d_o],
            act: vec![ColumnStats::default(); self.d_a],
        };
        for t in trajs {
            let len = t.len(self.d_o);
            s.steps += len;
            s.min_len = s.min_len.min(len);
            s.max_len = s.max_len.max(len);
            for (i, c) in s.obs.iter_mut().enumerate() {
                c.extend(t.obs.iter().skip(i).step_by(self.d_o).copied());
            }
            for (i, c) in s.act.iter_mut().enumerate() {
                c.extend(t.act.iter().skip(i).step_by(self.d_a).copied());
            }
        }
        if trajs.is_empty() {
            s.min_len = 0;
        }
        s
    }
}

/// Parses `0-9,12,20-24` into the set of ids it names.
pub fn parse_id_ranges(spec: &str) -> Result<BTreeSet<u64>, DataError> {
    let err = |why: String| DataError::RangeSyntax {
        spec: spec.to_string(),
        why,
    };
    let mut out = BTreeSet::new();
    if spec.trim().is_empty() {
        return Err(err("it is empty".into()));
    }
    for part in spec.split(',') {
        let part = part.trim();
        let num = |s: &str| {
            s.trim()
                .parse::<u64>()
                .map_err(|_| err(format!("`{s}` is not a non-negative integer")))
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b)?);
                if a > b {
                    return Err(err(format!("range `{part}` runs backwards")));
                }
                if b - a > 10_000_000 {
                    return Err(err(format!("range `{part}` is implausibly large")));
                }
                out.extend(a..=b);
            }
            None => {
                out.insert(num(part)?);
            }
        }
    }
    Ok(out)
}

/// Formats a set of ids compactly as ranges (`0-9,12`).
pub fn format_id_ranges(ids: &BTreeSet<u64>) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut iter = ids.iter().copied().peekable();
    while let Some(start) = iter.next() {
        let mut end = start;
        while iter.peek() == Some(&(end + 1)) {
            end = iter.next().expect("peeked");
        }
        parts.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(",")
    }
}

/// Running statistics of one column.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColumnStats {
    /// Count.
    pub n: usize,
    /// Sum.
    pub sum: f64,
    /// Sum of squares.
    pub sum_sq: f64,
    /// Minimum.
    pub min: f64,
    /// Maximum.
    pub max: f64,
}

impl ColumnStats {
    fn extend(&mut self, xs: impl Iterator<Item = f64>) {
        for x in xs {
            if self.n == 0 {
                self.min = x;
                self.max = x;
            }
            self.n += 1;
            self.sum += x;
            self.sum_sq += x * x;
            self.min = self.min.min(x);
            self.max = self.max.max(x);
        }
    }
    /// Mean.
    pub fn mean(&self) -> f64 {
        self.sum / self.n.max(1) as f64
    }
    /// Population variance.
    pub fn var(&self) -> f64 {
        (self.sum_sq / self.n.max(1) as f64 - self.mean().powi(2)).max(0.0)
    }
}

/// Summary of a set of trajectories.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    /// Number of trajectories.
    pub trajectories: usize,
    /// Total steps.
    pub steps: usize,
    /// Shortest trajectory.
    pub min_len: usize,
    /// Longest trajectory.
    pub max_len: usize,
    /// Per observation column.
    pub obs: Vec<ColumnStats>,
    /// Per action column.
    pub act: Vec<ColumnStats>,
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} trajectories, {} steps (length {}..{})",
            self.trajectories, self.steps, self.min_len, self.max_len
        )?;
        for (name, cols) in [("obs", &self.obs), ("act", &self.act)] {
            for (i, c) in cols.iter().enumerate() {
                writeln!(
                    f,
                    "  {name}_{i}: mean {:+.4}  std {:.4}  min {:+.4}  max {:+.4}",
                    c.mean(),
                    c.var().sqrt(),
                    c.min,
                    c.max
                )?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn write(contents: &str) -> tempfile::NamedTempFile {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(contents.as_bytes()).unwrap();
        f
    }

    #[test]
    fn loads_a_valid_file() {
        let f = write("traj,obs_0,obs_1,act_0\n0,1,2,3\n0,4,5,6\n1,7,8,9\n");
        let d = Dataset::load(f.path()).unwrap();
        assert_eq!((d.d_o, d.d_a), (2, 1));
        assert_eq!(d.trajectories.len(), 2);
        assert_eq!(d.trajectories[0].obs, vec![1.0, 2.0, 4.0, 5.0]);
        assert_eq!(d.trajectories[0].act, vec![3.0, 6.0]);
        assert_eq!(d.trajectories[1].first_line, 4);
    }

    #[test]
    fn errors_name_line_and_column() {
        let cases: [(&str, &str); 8] = [
            ("", "empty"),
            ("0,1,2\n", "bad header"),
            (
                "traj,obs_0,act_0\n0,1\n",
                ":2: row has 2 columns, the header has 3",
            ),
            (
                "traj,obs_0,act_0\n0,1,x\n",
                ":2: column 3 (`act_0`): `x` is not a number",
            ),
            (
                "traj,obs_0,act_0\n0,NaN,1\n",
                ":2: column 2 (`obs_0`): `NaN` is not a finite number",
            ),
            (
                "traj,obs_0,act_0\n0,1,inf\n",
                "column 3 (`act_0`): `inf` is not a finite",
            ),
            (
                "traj,obs_0,act_0\n0,1,1\n1,1,1\n0,1,1\n",
                ":4: trajectory 0 continues here",
            ),
            ("traj,obs_0,act_0\n", "no data rows"),
        ];
        for (text, want) in cases {
            let f = write(text);
            let e = Dataset::load(f.path()).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: `{e}` lacks `{want}`");
        }
    }

    #[test]
    fn huge_finite_values_and_non_utf8_are_refused_with_line_and_column() {
        let f = write("traj,obs_0,act_0\n0,1,1\n0,1e300,1\n");
        let e = Dataset::load(f.path()).unwrap_err().to_string();
        assert!(
            e.contains(":3: column 2 (`obs_0`): `1e300` is not a number of magnitude at most 1e15"),
            "{e}"
        );
        let f = write("traj,obs_0,act_0\n0,1,-2e15\n");
        assert!(
            Dataset::load(f.path())
                .unwrap_err()
                .to_string()
                .contains("column 3")
        );
        // The bound itself is accepted.
        let f = write("traj,obs_0,act_0\n0,1e15,-1e15\n");
        Dataset::load(f.path()).unwrap();
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(b"traj,obs_0,act_0\n0,1,1\n0,\xff\xfe,1\n")
            .unwrap();
        let e = Dataset::load(f.path()).unwrap_err().to_string();
        assert!(
            e.contains(":3: column 2 is not UTF-8 text") && !e.contains("Utf8"),
            "{e}"
        );
    }

    #[test]
    fn overlapping_selections_are_refused_or_warned() {
        let f = write("traj,obs_0,act_0\n0,1,1\n1,1,1\n2,1,1\n");
        let d = Dataset::load(f.path()).unwrap();
        let (a, b, c) = (
            d.select("0-1").unwrap(),
            d.select("1-2").unwrap(),
            d.select("2").unwrap(),
        );
        let e = d
            .check_disjoint(&[("training", "0-1", &a), ("validation", "1-2", &b)], false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("share trajectories 1"), "{e}");
        d.check_disjoint(&[("training", "0-1", &a), ("test", "2", &c)], false)
            .unwrap();
        d.check_disjoint(&[("training", "0-1", &a), ("validation", "1-2", &b)], true)
            .unwrap();
    }

    #[test]
    fn id_ranges() {
        let ids = parse_id_ranges("0-3, 7,9-10").unwrap();
        assert_eq!(
            ids.into_iter().collect::<Vec<_>>(),
            vec![0, 1, 2, 3, 7, 9, 10]
        );
        assert!(parse_id_ranges("3-1").is_err());
        assert!(parse_id_ranges("a").is_err());
        assert!(parse_id_ranges("").is_err());
        assert_eq!(
            format_id_ranges(&parse_id_ranges("0-9,12").unwrap()),
            "0-9,12"
        );
    }

    #[test]
    fn selection_errors() {
        let f = write("traj,obs_0,act_0\n0,1,1\n1,1,1\n");
        let d = Dataset::load(f.path()).unwrap();
        assert_eq!(d.select("1").unwrap()[0].id, 1);
        let e = d.select("5-6").unwrap_err().to_string();
        assert!(
            e.contains("names ids 5-6 that the file does not have")
                && e.contains("trajectories 0-1"),
            "{e}"
        );
    }

    proptest::proptest! {
        #[test]
        fn loader_never_panics(text in "[traj,obs_01act\\-.e0-9\n]{0,200}") {
            let f = write(&text);
            let _ = Dataset::load(f.path());
        }

        #[test]
        fn ranges_roundtrip(ids in proptest::collection::btree_set(0u64..500, 1..50)) {
            let spec = format_id_ranges(&ids);
            proptest::prop_assert_eq!(parse_id_ranges(&spec).unwrap(), ids);
        }
    }
}
