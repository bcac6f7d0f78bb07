//! [`Dataset`]: a trajectory CSV loaded and checked (every error names the file, the line and
//! the column), written back, and selected from by id ranges.

use super::error::DataError;
use super::ids::{format_id_ranges, parse_id_ranges};
use super::summary::{ColumnStats, Summary};
use super::trajectory::{MAX_MAGNITUDE, Trajectory};
use std::collections::BTreeSet;
use std::path::Path;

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
    /// The files of a dataset read from several ([`Dataset::load`]): each one's path and its
    /// number of trajectories, which follow one another in `trajectories`. Empty for one
    /// file (or none: generated data), which `source` then names.
    pub shards: Vec<(String, usize)>,
}

/// The files `--data` names: a directory's `.csv` files in name order, the parts of a
/// comma-joined list (each itself a file or a directory), or the one file.
fn shard_files(path: &Path) -> Result<Vec<std::path::PathBuf>, DataError> {
    if path.is_dir() {
        let entries = std::fs::read_dir(path).map_err(|source| DataError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut files = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|source| DataError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            let file = entry.path();
            let csv = file
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("csv"));
            if csv && !file.is_dir() {
                files.push(file);
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(DataError::NoShards {
                path: path.to_path_buf(),
            });
        }
        return Ok(files);
    }
    let text = path.to_string_lossy();
    if path.exists() || !text.contains(',') {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files = Vec::new();
    for part in text.split(',') {
        let part = Path::new(part.trim());
        if part.as_os_str().is_empty() {
            continue;
        }
        files.extend(shard_files(part)?);
    }
    if files.is_empty() {
        return Err(DataError::NoShards {
            path: path.to_path_buf(),
        });
    }
    Ok(files)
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

    /// Reads and validates a trajectory CSV, or the shards of one dataset: a directory (its
    /// `.csv` files in name order) or files joined by commas (`a.csv,b.csv`; a path that
    /// exists is taken whole, commas and all). Shards are merged in that order
    /// ([`Dataset::merge`]), so a fit on them is the fit on one file holding their rows one
    /// after the other, to the bit.
    pub fn load(path: &Path) -> Result<Dataset, DataError> {
        let files = shard_files(path)?;
        match files.as_slice() {
            [one] => Self::load_file(one),
            _ => Self::merge(
                files
                    .iter()
                    .map(|f| Self::load_file(f))
                    .collect::<Result<_, _>>()?,
            ),
        }
    }

    /// Concatenates datasets of the same dimensions, in order: the trajectories of each after
    /// those of the one before. Errors when the dimensions differ or an id repeats (naming
    /// both files and lines).
    pub fn merge(parts: Vec<Dataset>) -> Result<Dataset, DataError> {
        let mut parts = parts.into_iter();
        let Some(first) = parts.next() else {
            return Err(DataError::NoShards {
                path: std::path::PathBuf::from(""),
            });
        };
        let mut seen: std::collections::BTreeMap<u64, (usize, u64)> =
            std::collections::BTreeMap::new();
        let mut merged = Dataset {
            source: String::new(),
            d_o: first.d_o,
            d_a: first.d_a,
            trajectories: Vec::new(),
            shards: Vec::new(),
        };
        for part in std::iter::once(first).chain(parts) {
            if (part.d_o, part.d_a) != (merged.d_o, merged.d_a) {
                return Err(DataError::DimensionMismatch {
                    what: format!("{} and {}", merged.shards[0].0, part.source),
                    a_o: merged.d_o,
                    a_a: merged.d_a,
                    b_o: part.d_o,
                    b_a: part.d_a,
                });
            }
            for t in &part.trajectories {
                if let Some(&(shard, first_line)) = seen.get(&t.id) {
                    return Err(DataError::DuplicateId {
                        path: part.source.clone().into(),
                        line: t.first_line,
                        id: t.id,
                        first_path: merged.shards[shard].0.clone(),
                        first_line,
                    });
                }
                seen.insert(t.id, (merged.shards.len(), t.first_line));
            }
            merged.shards.push((part.source, part.trajectories.len()));
            merged.trajectories.extend(part.trajectories);
        }
        merged.source = merged
            .shards
            .iter()
            .map(|(p, _)| p.as_str())
            .collect::<Vec<_>>()
            .join(",");
        Ok(merged)
    }

    /// The file trajectory `id` was read from (`source` for a dataset of one file).
    pub fn file_of(&self, id: u64) -> &str {
        let Some(index) = self.trajectories.iter().position(|t| t.id == id) else {
            return &self.source;
        };
        let mut end = 0;
        for (path, count) in &self.shards {
            end += count;
            if index < end {
                return path;
            }
        }
        &self.source
    }

    /// Reads and validates one trajectory CSV.
    fn load_file(path: &Path) -> Result<Dataset, DataError> {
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
            shards: Vec::new(),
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
                    path: self.file_of(t.id).to_string(),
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
    }

    /// Shards: a directory (name order) and a comma-joined list give the trajectories of one
    /// file holding the same rows one after the other, and so the same fit, to the bit;
    /// errors name the file and line.
    #[test]
    fn shards_merge_into_the_single_files_dataset_and_fit() {
        use crate::data::synth::{SynthConfig, generate};
        let whole = generate(&SynthConfig {
            trajectories: 6,
            steps: 80,
            ..SynthConfig::default()
        });
        let part = |ids: std::ops::Range<usize>| Dataset {
            trajectories: whole.trajectories[ids].to_vec(),
            shards: Vec::new(),
            ..whole.clone()
        };
        let dir = tempfile::tempdir().unwrap();
        let path = |name: &str| dir.path().join(name);
        std::fs::write(path("all.csv.txt"), whole.to_csv()).unwrap();
        std::fs::create_dir(path("shards")).unwrap();
        std::fs::write(path("shards/b.csv"), part(2..6).to_csv()).unwrap();
        std::fs::write(path("shards/a.csv"), part(0..2).to_csv()).unwrap();
        std::fs::write(path("shards/notes.txt"), "not a shard").unwrap();
        let single = Dataset::load(&path("all.csv.txt")).unwrap();
        let from_dir = Dataset::load(&path("shards")).unwrap();
        let list = format!(
            "{},{}",
            path("shards/a.csv").display(),
            path("shards/b.csv").display()
        );
        let from_list = Dataset::load(Path::new(&list)).unwrap();
        let rows = |d: &Dataset| {
            d.trajectories
                .iter()
                .map(|t| (t.id, t.obs.clone(), t.act.clone()))
                .collect::<Vec<_>>()
        };
        assert_eq!(rows(&from_dir), rows(&single));
        assert_eq!(rows(&from_list), rows(&single));
        assert_eq!(from_dir.shards.len(), 2);
        assert!(from_dir.file_of(1).ends_with("a.csv") && from_dir.file_of(5).ends_with("b.csv"));
        assert_eq!(from_dir.source, list);
        let fit = |d: &Dataset| {
            let train = d.select("0-5").unwrap();
            let cfg = crate::fit::config::Config {
                num_freqs: 30,
                p: 4,
                ..Default::default()
            };
            let m = crate::fit::two_stage::fit(&train, 1, 1, &cfg, &|_| {}).unwrap();
            serde_json::to_string(&m).unwrap()
        };
        assert_eq!(fit(&from_dir), fit(&single));
        // A short trajectory is reported in its own file, on its own line.
        let e = from_dir
            .check_min_len(&from_dir.select("4").unwrap(), 1000, "a test")
            .unwrap_err()
            .to_string();
        assert!(e.contains("b.csv:") && e.contains("trajectory 4"), "{e}");
        // An id in two shards; two shards of different dimensions; a directory without CSVs.
        std::fs::write(path("shards/c.csv"), part(1..2).to_csv()).unwrap();
        let e = Dataset::load(&path("shards")).unwrap_err().to_string();
        assert!(
            e.contains("c.csv:2: trajectory 1 is also in") && e.contains("a.csv (line"),
            "{e}"
        );
        std::fs::write(path("shards/c.csv"), "traj,obs_0,obs_1,act_0\n9,1,2,3\n").unwrap();
        let e = Dataset::load(&path("shards")).unwrap_err().to_string();
        assert!(
            e.contains("dimensions differ: d_o=1, d_a=1 versus d_o=2, d_a=1"),
            "{e}"
        );
        std::fs::create_dir(path("empty")).unwrap();
        let e = Dataset::load(&path("empty")).unwrap_err().to_string();
        assert!(e.contains("names no trajectory file"), "{e}");
        let e = Dataset::load(Path::new(" , ")).unwrap_err().to_string();
        assert!(e.contains("` , ` names no trajectory file"), "{e}");
        let missing = format!(
            "{},{}",
            path("shards/a.csv").display(),
            path("nope.csv").display()
        );
        let e = Dataset::load(Path::new(&missing)).unwrap_err().to_string();
        assert!(e.contains("nope.csv: cannot read"), "{e}");
    }
}
