//! The figures of a `control` run: per method, the mean return per iteration over seeds (each
//! seed's value the mean return of the episodes finished in that iteration), its area under
//! the curve (the mean over iterations), the final return (the mean of the last 10
//! iterations), the seconds per seed and where an iteration's time goes.

use super::rpsp::{PhaseSeconds, Trained};
use serde::Serialize;

/// One method over its seeds.
#[derive(Clone, Debug, Serialize)]
pub struct MethodReport {
    /// The method's name.
    pub name: String,
    /// Mean over seeds, per iteration (`null` where no seed finished an episode).
    pub mean_return: Vec<Option<f64>>,
    /// Lowest seed's value per iteration.
    pub min_return: Vec<Option<f64>>,
    /// Highest seed's value per iteration.
    pub max_return: Vec<Option<f64>>,
    /// Mean of `mean_return` over the iterations that have one.
    pub auc: Option<f64>,
    /// Mean of the last 10 iterations' `mean_return`.
    pub final_return: Option<f64>,
    /// Wall-clock seconds per seed (exploration and initialisation included).
    pub seconds: Vec<f64>,
    /// Seconds per iteration, mean over seeds (iterations alone).
    pub seconds_per_iteration: f64,
    /// `seconds_per_iteration` split into sampling, the policy's update and the PSCM's
    /// (mean over seeds; the rest is bookkeeping).
    pub phase_seconds_per_iteration: PhaseSeconds,
}

/// A whole run, as `control --json` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct ControlReport {
    /// The environment.
    pub env: String,
    /// The sensor noise's σ on the observations (`--obs-noise`; 0: none).
    pub obs_noise: f64,
    /// Iterations per run.
    pub iterations: usize,
    /// Environment steps per iteration.
    pub samples_per_iteration: usize,
    /// The seeds.
    pub seeds: Vec<u64>,
    /// Per method, in the order asked.
    pub methods: Vec<MethodReport>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Summarises the runs of one method (one per seed).
pub fn summarise(name: &str, runs: &[Trained], iterations: usize) -> MethodReport {
    let per_iteration = |i: usize| runs.iter().filter_map(move |r| r.curve.get(i)?.mean_return);
    let mean_return: Vec<Option<f64>> = (0..iterations).map(|i| mean(per_iteration(i))).collect();
    let min_return = (0..iterations)
        .map(|i| per_iteration(i).reduce(f64::min))
        .collect();
    let max_return = (0..iterations)
        .map(|i| per_iteration(i).reduce(f64::max))
        .collect();
    let auc = mean(mean_return.iter().flatten().copied());
    let tail = iterations.saturating_sub(10);
    let final_return = mean(mean_return[tail..].iter().flatten().copied());
    MethodReport {
        name: name.into(),
        mean_return,
        min_return,
        max_return,
        auc,
        final_return,
        seconds: runs.iter().map(|r| r.seconds).collect(),
        seconds_per_iteration: mean(
            runs.iter()
                .map(|r| r.iteration_seconds / iterations.max(1) as f64),
        )
        .unwrap_or(0.0),
        phase_seconds_per_iteration: {
            let per = |f: fn(&PhaseSeconds) -> f64| {
                mean(runs.iter().map(|r| f(&r.phases) / iterations.max(1) as f64)).unwrap_or(0.0)
            };
            PhaseSeconds {
                sampling: per(|p| p.sampling),
                policy_update: per(|p| p.policy_update),
                pscm_update: per(|p| p.pscm_update),
            }
        },
    }
}

impl ControlReport {
    /// The table `control` prints.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{}: {} iterations × {} samples, seeds {:?}\n{:<14} {:>12} {:>12} {:>10} {:>12} {:>34}\n",
            self.env,
            self.iterations,
            self.samples_per_iteration,
            self.seeds,
            "method",
            "AUC",
            "final",
            "s/seed",
            "s/iteration",
            "of which sampling / policy / PSCM"
        );
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
        for m in &self.methods {
            let secs = mean(m.seconds.iter().copied()).unwrap_or(0.0);
            s.push_str(&format!(
                "{:<14} {:>12} {:>12} {:>10.1} {:>12.4} {:>34}\n",
                m.name,
                f(m.auc),
                f(m.final_return),
                secs,
                m.seconds_per_iteration,
                {
                    let p = &m.phase_seconds_per_iteration;
                    format!(
                        "{:.4} / {:.4} / {:.4}",
                        p.sampling, p.policy_update, p.pscm_update
                    )
                }
            ));
        }
        s
    }
}
