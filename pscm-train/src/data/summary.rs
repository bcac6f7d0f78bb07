//! Summary statistics of a selection of trajectories (the `summary` command): per column,
//! count, mean, variance, minimum and maximum.

use std::fmt;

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
    pub(super) fn extend(&mut self, xs: impl Iterator<Item = f64>) {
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
