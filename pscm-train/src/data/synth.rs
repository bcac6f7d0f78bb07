//! The synthetic benchmark system of Boots, Gretton and Gordon (UAI 2013), the project's
//! embedded default data:
//!
//! ẋ1 = x2 − 0.1·cos(x1)·(5x1 − 4x1³ + x1⁵) − 0.5·cos(x1)·u
//! ẋ2 = −65x1 + 50x1³ − 15x1⁵ − x2 − 100u,   y = x1,
//!
//! sampled at 20 Hz with RK4 sub-steps; the action u ~ U(−0.5, 0.5) of row t is held over the
//! interval that ends at observation t.

use crate::data::{Dataset, Trajectory};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Sampling interval (20 Hz).
pub const DT: f64 = 0.05;

/// Settings of the generator.
#[derive(Clone, Debug)]
pub struct SynthConfig {
    /// Number of trajectories.
    pub trajectories: usize,
    /// Steps per trajectory.
    pub steps: usize,
    /// RK4 sub-steps per sampling interval.
    pub substeps: usize,
    /// Steps simulated and discarded before recording, so the start state is on the attractor.
    pub warmup: usize,
    /// Seed of the action and start-state generator.
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            trajectories: 25,
            steps: 100,
            substeps: 10,
            warmup: 50,
            seed: 0,
        }
    }
}

/// Time derivative of the state under action `u`.
pub fn derivative(x: [f64; 2], u: f64) -> [f64; 2] {
    let (x1, x2) = (x[0], x[1]);
    let x1_3 = x1 * x1 * x1;
    let x1_5 = x1_3 * x1 * x1;
    let c = x1.cos();
    [
        x2 - 0.1 * c * (5.0 * x1 - 4.0 * x1_3 + x1_5) - 0.5 * c * u,
        -65.0 * x1 + 50.0 * x1_3 - 15.0 * x1_5 - x2 - 100.0 * u,
    ]
}

/// Advances the state over one sampling interval with `u` held, by `substeps` RK4 steps.
pub fn advance(mut x: [f64; 2], u: f64, substeps: usize) -> [f64; 2] {
    let h = DT / substeps as f64;
    let add = |x: [f64; 2], k: [f64; 2], s: f64| [x[0] + s * k[0], x[1] + s * k[1]];
    for _ in 0..substeps {
        let k1 = derivative(x, u);
        let k2 = derivative(add(x, k1, h / 2.0), u);
        let k3 = derivative(add(x, k2, h / 2.0), u);
        let k4 = derivative(add(x, k3, h), u);
        x = [
            x[0] + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            x[1] + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        ];
    }
    x
}

/// Observations `x1` after each action, from the state before the first one.
pub fn replay(x0: [f64; 2], actions: &[f64], substeps: usize) -> Vec<f64> {
    let mut x = x0;
    actions
        .iter()
        .map(|&u| {
            x = advance(x, u, substeps);
            x[0]
        })
        .collect()
}

/// Generates a dataset (`d_o = d_a = 1`), deterministic in the seed.
pub fn generate(cfg: &SynthConfig) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let trajectories = (0..cfg.trajectories)
        .map(|id| {
            let mut x = [0.0, 0.0];
            for _ in 0..cfg.warmup {
                x = advance(x, rng.random_range(-0.5..0.5), cfg.substeps);
            }
            let act: Vec<f64> = (0..cfg.steps)
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            let obs = replay(x, &act, cfg.substeps);
            Trajectory {
                id: id as u64,
                obs,
                act,
                first_line: 0,
            }
        })
        .collect();
    Dataset {
        source: format!(
            "synth(seed={}, {}x{})",
            cfg.seed, cfg.trajectories, cfg.steps
        ),
        d_o: 1,
        d_a: 1,
        trajectories,
        shards: Vec::new(),
    }
}

/// How well the generator reproduces one recorded trajectory.
#[derive(Clone, Debug)]
pub struct ReplayFit {
    /// Trajectory id.
    pub id: u64,
    /// The fitted state before the first action.
    pub x0: [f64; 2],
    /// Root-mean-square residual `o_t − x1_t` over the whole trajectory.
    pub rms: f64,
    /// Largest absolute residual.
    pub max_abs: f64,
    /// RMS of the observations themselves, for scale.
    pub obs_rms: f64,
}

fn sse(x0: [f64; 2], actions: &[f64], obs: &[f64], substeps: usize) -> f64 {
    replay(x0, actions, substeps)
        .iter()
        .zip(obs)
        .map(|(a, b)| (a - b).powi(2))
        .sum()
}

/// Nelder–Mead minimisation in two dimensions (enough for fitting a start state).
fn nelder_mead(
    f: &dyn Fn([f64; 2]) -> f64,
    start: [f64; 2],
    scale: [f64; 2],
    iters: usize,
) -> [f64; 2] {
    let mut s = [
        start,
        [start[0] + scale[0], start[1]],
        [start[0], start[1] + scale[1]],
    ];
    let mut fs = s.map(f);
    for _ in 0..iters {
        let mut idx = [0, 1, 2];
        idx.sort_by(|&a, &b| fs[a].total_cmp(&fs[b]));
        let (b, m, w) = (idx[0], idx[1], idx[2]);
        let c = [(s[b][0] + s[m][0]) / 2.0, (s[b][1] + s[m][1]) / 2.0];
        let at = |t: f64| [c[0] + t * (s[w][0] - c[0]), c[1] + t * (s[w][1] - c[1])];
        let r = at(-1.0);
        let fr = f(r);
        if fr < fs[b] {
            let e = at(-2.0);
            let fe = f(e);
            if fe < fr {
                (s[w], fs[w]) = (e, fe)
            } else {
                (s[w], fs[w]) = (r, fr)
            }
        } else if fr < fs[m] {
            (s[w], fs[w]) = (r, fr);
        } else {
            let k = at(0.5);
            let fk = f(k);
            if fk < fs[w] {
                (s[w], fs[w]) = (k, fk);
            } else {
                for i in [m, w] {
                    s[i] = [(s[i][0] + s[b][0]) / 2.0, (s[i][1] + s[b][1]) / 2.0];
                    fs[i] = f(s[i]);
                }
            }
        }
    }
    let best = (0..3).min_by(|&a, &b| fs[a].total_cmp(&fs[b])).unwrap_or(0);
    s[best]
}

/// Fits the start state of each trajectory by least squares (a grid, then Nelder–Mead on
/// growing prefixes) and reports the replay residual over the whole trajectory.
pub fn fit_replay(data: &Dataset, substeps: usize) -> Vec<ReplayFit> {
    data.trajectories
        .iter()
        .map(|t| {
            let n = t.act.len();
            let mut best = ([0.0, 0.0], f64::INFINITY);
            let prefix = 8.min(n);
            for i in 0..=40 {
                for j in 0..=40 {
                    let x0 = [-1.5 + 3.0 * i as f64 / 40.0, -30.0 + 60.0 * j as f64 / 40.0];
                    let e = sse(x0, &t.act[..prefix], &t.obs[..prefix], substeps);
                    if e < best.1 {
                        best = (x0, e);
                    }
                }
            }
            let mut x0 = best.0;
            let mut len = prefix;
            loop {
                let f = |x: [f64; 2]| sse(x, &t.act[..len], &t.obs[..len], substeps);
                x0 = nelder_mead(&f, x0, [0.01, 0.2], 300);
                if len == n {
                    break;
                }
                len = (len * 2).min(n);
            }
            let pred = replay(x0, &t.act, substeps);
            let res: Vec<f64> = pred.iter().zip(&t.obs).map(|(a, b)| b - a).collect();
            ReplayFit {
                id: t.id,
                x0,
                rms: (res.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt(),
                max_abs: res.iter().fold(0.0, |m, r| m.max(r.abs())),
                obs_rms: (t.obs.iter().map(|o| o * o).sum::<f64>() / n as f64).sqrt(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generator_is_deterministic_and_bounded() {
        let cfg = SynthConfig {
            trajectories: 3,
            steps: 200,
            ..Default::default()
        };
        let a = generate(&cfg);
        let b = generate(&cfg);
        assert_eq!(a, b);
        let c = generate(&SynthConfig { seed: 1, ..cfg });
        assert_ne!(a.trajectories[0].obs, c.trajectories[0].obs);
        for t in &a.trajectories {
            assert!(t.obs.iter().all(|o| o.is_finite() && o.abs() < 3.0));
            assert!(t.act.iter().all(|u| (-0.5..0.5).contains(u)));
        }
    }

    #[test]
    fn rk4_converges_with_substeps() {
        let x = [0.3, -1.0];
        let coarse = advance(x, 0.2, 10);
        let fine = advance(x, 0.2, 200);
        assert!((coarse[0] - fine[0]).abs() < 1e-5 && (coarse[1] - fine[1]).abs() < 1e-3);
    }

    #[test]
    fn replay_fit_recovers_a_generated_start() {
        let d = generate(&SynthConfig {
            trajectories: 2,
            steps: 60,
            ..Default::default()
        });
        for fit in fit_replay(&d, 10) {
            assert!(fit.rms < 1e-6, "rms {}", fit.rms);
        }
    }
}
