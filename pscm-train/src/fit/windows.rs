//! Training windows (ALGORITHM.md §1) and the standardisation of raw coordinates.
//!
//! At each valid t (L ≤ t ≤ T−k−1) of every training trajectory: history
//! h_t = [o_{t−L}..o_{t−1} ; a_{t−L}..a_{t−1}], future ō_t = [o_t..o_{t+k−1}],
//! ā_t = [a_t..a_{t+k−1}], their shifts ō_{t+1}, ā_{t+1}, and the immediate o_t, a_t —
//! all in standardised units.

use crate::data::Trajectory;
use faer::Mat;
use serde::{Deserialize, Serialize};

/// Per-coordinate affine standardisation `s = (x − mean)/scale`, fitted on training data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    /// Observation means.
    pub obs_mean: Vec<f64>,
    /// Observation scales (standard deviations; 1 where a coordinate is constant).
    pub obs_scale: Vec<f64>,
    /// Action means.
    pub act_mean: Vec<f64>,
    /// Action scales.
    pub act_scale: Vec<f64>,
}

fn mean_scale(
    trajs: &[&Trajectory],
    d: usize,
    pick: impl Fn(&Trajectory) -> &[f64],
    enabled: bool,
) -> (Vec<f64>, Vec<f64>) {
    if !enabled {
        return (vec![0.0; d], vec![1.0; d]);
    }
    let mut sum = vec![0.0; d];
    let mut sq = vec![0.0; d];
    let mut n = 0usize;
    for t in trajs {
        for row in pick(t).chunks_exact(d) {
            for i in 0..d {
                sum[i] += row[i];
                sq[i] += row[i] * row[i];
            }
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let scale = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| {
            let sd = (s / n - m * m).max(0.0).sqrt();
            if sd > 1e-12 { sd } else { 1.0 }
        })
        .collect();
    (mean, scale)
}

impl Standardizer {
    /// Fits the standardisation on training trajectories (identity when `enabled` is false).
    pub fn fit(trajs: &[&Trajectory], d_o: usize, d_a: usize, enabled: bool) -> Self {
        let (obs_mean, obs_scale) = mean_scale(trajs, d_o, |t| &t.obs, enabled);
        let (act_mean, act_scale) = mean_scale(trajs, d_a, |t| &t.act, enabled);
        Standardizer {
            obs_mean,
            obs_scale,
            act_mean,
            act_scale,
        }
    }

    /// Standardised copies of a trajectory's observations and actions.
    pub fn apply(&self, t: &Trajectory) -> (Vec<f64>, Vec<f64>) {
        let f = |x: &[f64], m: &[f64], s: &[f64]| {
            x.chunks_exact(m.len())
                .flat_map(|r| r.iter().zip(m).zip(s).map(|((x, m), s)| (x - m) / s))
                .collect()
        };
        (
            f(&t.obs, &self.obs_mean, &self.obs_scale),
            f(&t.act, &self.act_mean, &self.act_scale),
        )
    }

    /// Standardised observation rows (time-major, `n·d_o`) back to raw units in place:
    /// `x = s·scale + mean`.
    pub fn obs_to_raw(&self, rows: &mut [f64]) {
        let d_o = self.obs_mean.len().max(1);
        for row in rows.chunks_exact_mut(d_o) {
            for ((x, m), s) in row.iter_mut().zip(&self.obs_mean).zip(&self.obs_scale) {
                *x = *x * s + m;
            }
        }
    }
}

/// All training windows, one row per (trajectory, t), standardised.
pub struct Windows {
    /// Histories h_t (`N × L(d_o+d_a)`).
    pub hist: Mat<f64>,
    /// o_t (`N × d_o`).
    pub obs: Mat<f64>,
    /// a_t (`N × d_a`).
    pub act: Mat<f64>,
    /// ō_t (`N × k·d_o`).
    pub fut_obs: Mat<f64>,
    /// ā_t (`N × k·d_a`).
    pub fut_act: Mat<f64>,
    /// ō_{t+1}.
    pub fut_obs_next: Mat<f64>,
    /// ā_{t+1}.
    pub fut_act_next: Mat<f64>,
    /// The window of each row: (trajectory, t).
    pub index: Vec<(usize, usize)>,
}

impl Windows {
    /// Number of windows N.
    pub fn len(&self) -> usize {
        self.obs.nrows()
    }

    /// True if there are no windows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Extracts the windows of every trajectory (trajectories shorter than L+k+1 give none).
    pub fn build(trajs: &[&Trajectory], std: &Standardizer, past: usize, k: usize) -> Windows {
        let (d_o, d_a) = (std.obs_mean.len(), std.act_mean.len());
        let std_trajs: Vec<(Vec<f64>, Vec<f64>)> = trajs.iter().map(|t| std.apply(t)).collect();
        let mut idx: Vec<(usize, usize)> = Vec::new();
        for (i, (o, _)) in std_trajs.iter().enumerate() {
            let len = o.len() / d_o;
            for s in past..len.saturating_sub(k) {
                idx.push((i, s));
            }
        }
        let n = idx.len();
        let get = |m: &Vec<f64>, d: usize, t: usize, c: usize| m[t * d + c];
        let hist = Mat::from_fn(n, past * (d_o + d_a), |r, c| {
            let (i, t) = idx[r];
            let (o, a) = &std_trajs[i];
            if c < past * d_o {
                get(o, d_o, t - past + c / d_o, c % d_o)
            } else {
                let c = c - past * d_o;
                get(a, d_a, t - past + c / d_a, c % d_a)
            }
        });
        let window = |which_obs: bool, shift: usize, width: usize| {
            let d = if which_obs { d_o } else { d_a };
            Mat::from_fn(n, width * d, |r, c| {
                let (i, t) = idx[r];
                let m = if which_obs {
                    &std_trajs[i].0
                } else {
                    &std_trajs[i].1
                };
                get(m, d, t + shift + c / d, c % d)
            })
        };
        Windows {
            hist,
            obs: window(true, 0, 1),
            act: window(false, 0, 1),
            fut_obs: window(true, 0, k),
            fut_act: window(false, 0, k),
            fut_obs_next: window(true, 1, k),
            fut_act_next: window(false, 1, k),
            index: idx,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_follow_the_index_conventions() {
        // o_t = t, a_t = 100 + t, identity standardisation, L = 2, k = 3, T = 7 ⇒ t ∈ {2, 3}.
        let t = Trajectory {
            id: 0,
            obs: (0..7).map(|x| x as f64).collect(),
            act: (0..7).map(|x| 100.0 + x as f64).collect(),
            first_line: 2,
        };
        let std = Standardizer::fit(&[&t], 1, 1, false);
        let w = Windows::build(&[&t], &std, 2, 3);
        assert_eq!(w.len(), 2);
        let row = |m: &Mat<f64>, r: usize| (0..m.ncols()).map(|c| m[(r, c)]).collect::<Vec<_>>();
        assert_eq!(row(&w.hist, 0), vec![0.0, 1.0, 100.0, 101.0]);
        assert_eq!(row(&w.obs, 1), vec![3.0]);
        assert_eq!(row(&w.act, 1), vec![103.0]);
        assert_eq!(row(&w.fut_obs, 0), vec![2.0, 3.0, 4.0]);
        assert_eq!(row(&w.fut_act_next, 1), vec![104.0, 105.0, 106.0]);
        assert_eq!(row(&w.fut_obs_next, 1), vec![4.0, 5.0, 6.0]);
    }
}
