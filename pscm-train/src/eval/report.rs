//! Reports: the MSE-per-horizon table people read, and its JSON form for machines.

use serde::{Deserialize, Serialize};
use std::fmt::Write;

/// One model's row of a report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelScore {
    /// Model name (`last-obs`, `arx`, `pscm-joint`, `pscm-cond`).
    pub name: String,
    /// MSE at horizons 1..k (mean over seeds when several).
    pub mse: Vec<f64>,
    /// Training wall time in seconds (mean over seeds when several).
    pub train_seconds: f64,
    /// Per-horizon minimum over seeds (only with several seeds).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub mse_min: Option<Vec<f64>>,
    /// Per-horizon maximum over seeds (only with several seeds).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub mse_max: Option<Vec<f64>>,
}

/// A benchmark or evaluation report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// What was evaluated (file and selection).
    pub dataset: String,
    /// Horizons 1..k.
    pub horizons: Vec<usize>,
    /// Variance of the test observations (summed over coordinates).
    pub test_variance: f64,
    /// Seeds the figures aggregate (omitted for one seed).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub seeds: Option<Vec<u64>>,
    /// One entry per model.
    pub models: Vec<ModelScore>,
}

impl Report {
    /// The table as text: one row per model, one column per horizon.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "dataset: {}", self.dataset);
        if let Some(seeds) = &self.seeds {
            let _ = writeln!(
                s,
                "seeds: {seeds:?} (mean, with [min, max] below each model)"
            );
        }
        let _ = writeln!(s, "test observation variance: {:.4}", self.test_variance);
        let _ = write!(s, "{:<20}", "MSE at horizon");
        for h in &self.horizons {
            let _ = write!(s, "{h:>9}");
        }
        let _ = writeln!(s, "{:>10}", "train s");
        for m in &self.models {
            let _ = write!(s, "{:<20}", m.name);
            for v in &m.mse {
                let _ = write!(s, "{v:>9.4}");
            }
            let _ = writeln!(s, "{:>10.2}", m.train_seconds);
            if let (Some(lo), Some(hi)) = (&m.mse_min, &m.mse_max) {
                for (label, row) in [("  min", lo), ("  max", hi)] {
                    let _ = write!(s, "{label:<20}");
                    for v in row {
                        let _ = write!(s, "{v:>9.4}");
                    }
                    let _ = writeln!(s);
                }
            }
        }
        s
    }

    /// Aggregates single-seed reports of the same models: mean, min and max per horizon.
    pub fn aggregate(runs: &[Report], seeds: Vec<u64>) -> Report {
        let first = &runs[0];
        let models = first
            .models
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let k = m.mse.len();
                let col = |h: usize| runs.iter().map(move |r| r.models[i].mse[h]);
                ModelScore {
                    name: m.name.clone(),
                    mse: (0..k)
                        .map(|h| col(h).sum::<f64>() / runs.len() as f64)
                        .collect(),
                    train_seconds: runs.iter().map(|r| r.models[i].train_seconds).sum::<f64>()
                        / runs.len() as f64,
                    mse_min: Some(
                        (0..k)
                            .map(|h| col(h).fold(f64::INFINITY, f64::min))
                            .collect(),
                    ),
                    mse_max: Some(
                        (0..k)
                            .map(|h| col(h).fold(f64::NEG_INFINITY, f64::max))
                            .collect(),
                    ),
                }
            })
            .collect();
        Report {
            dataset: first.dataset.clone(),
            horizons: first.horizons.clone(),
            test_variance: first.test_variance,
            seeds: Some(seeds),
            models,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(v: f64) -> Report {
        Report {
            dataset: "d".into(),
            horizons: vec![1, 2],
            test_variance: 1.0,
            seeds: None,
            models: vec![ModelScore {
                name: "m".into(),
                mse: vec![v, 2.0 * v],
                train_seconds: v,
                mse_min: None,
                mse_max: None,
            }],
        }
    }

    #[test]
    fn aggregate_gives_mean_min_max() {
        let a = Report::aggregate(&[run(1.0), run(3.0)], vec![0, 1]);
        let m = &a.models[0];
        assert_eq!(m.mse, vec![2.0, 4.0]);
        assert_eq!(m.mse_min, Some(vec![1.0, 2.0]));
        assert_eq!(m.mse_max, Some(vec![3.0, 6.0]));
        assert_eq!(m.train_seconds, 2.0);
        let json = serde_json::to_value(run(1.0)).unwrap();
        assert!(json.get("seeds").is_none() && json["models"][0].get("mse_min").is_none());
        assert!(a.table().contains("min"));
    }
}
