//! Training windows (docs/algorithm.md §1) and the standardisation of raw coordinates.
//!
//! At each valid t (L ≤ t ≤ T−k−1) of every training trajectory: history
//! h_t = [o_{t−L}..o_{t−1} ; a_{t−L}..a_{t−1}], future ō_t = [o_t..o_{t+k−1}],
//! ā_t = [a_t..a_{t+k−1}], their shifts ō_{t+1}, ā_{t+1} (stored for each trajectory's last
//! window only: the others are the next window's), and the immediate o_t, a_t — all in
//! standardised units.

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
    /// The row of each trajectory's last window, in row order. Every other window's shifted
    /// futures ō_{t+1}, ā_{t+1} are the next row's ō, ā ([`Windows::shifted`]), so only
    /// these rows store theirs.
    pub last: Vec<usize>,
    /// ō_{t+1} of the last windows (`|last| × k·d_o`).
    pub last_fut_obs_next: Mat<f64>,
    /// ā_{t+1} of the last windows (`|last| × k·d_a`).
    pub last_fut_act_next: Mat<f64>,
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
        // Rows r of t + 1 is not the next row's t: each trajectory's last window.
        let last: Vec<usize> = (0..n)
            .filter(|&r| idx.get(r + 1) != Some(&(idx[r].0, idx[r].1 + 1)))
            .collect();
        let window_of = |rows: &[usize], which_obs: bool, shift: usize, width: usize| {
            let d = if which_obs { d_o } else { d_a };
            Mat::from_fn(rows.len(), width * d, |r, c| {
                let (i, t) = idx[rows[r]];
                let m = if which_obs {
                    &std_trajs[i].0
                } else {
                    &std_trajs[i].1
                };
                get(m, d, t + shift + c / d, c % d)
            })
        };
        let all: Vec<usize> = (0..n).collect();
        let window = |which_obs: bool, width: usize| window_of(&all, which_obs, 0, width);
        Windows {
            hist,
            obs: window(true, 1),
            act: window(false, 1),
            fut_obs: window(true, k),
            fut_act: window(false, k),
            last_fut_obs_next: window_of(&last, true, 1, k),
            last_fut_act_next: window_of(&last, false, 1, k),
            last,
            index: idx,
        }
    }

    /// A per-window quantity of the shifted futures: row r is `this`'s row r + 1 (the next
    /// window's, the same trajectory one step on), and the j-th last window's row is row j
    /// of `of_last` (computed from [`Windows::last_fut_obs_next`] or
    /// [`Windows::last_fut_act_next`]). For the features ψ(ō_{t+1}) this replaces a pass over
    /// N windows by one over the trajectories' last windows.
    pub fn shifted(&self, this: &Mat<f64>, of_last: &Mat<f64>) -> Mat<f64> {
        assert_eq!(
            of_last.nrows(),
            self.last.len(),
            "shifted: one row per last window"
        );
        let mut out = Mat::zeros(self.len(), this.ncols());
        let mut last = self.last.iter().enumerate().peekable();
        for r in 0..self.len() {
            match last.next_if(|&(_, &row)| row == r) {
                Some((j, _)) => out.row_mut(r).copy_from(of_last.row(j)),
                None => out.row_mut(r).copy_from(this.row(r + 1)),
            }
        }
        out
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
        assert_eq!(w.last, vec![1]);
        assert_eq!(row(&w.last_fut_act_next, 0), vec![104.0, 105.0, 106.0]);
        assert_eq!(row(&w.last_fut_obs_next, 0), vec![4.0, 5.0, 6.0]);
        // The shifted futures of every window: the next row's, or the last window's own.
        let next = w.shifted(&w.fut_obs, &w.last_fut_obs_next);
        assert_eq!(row(&next, 0), vec![3.0, 4.0, 5.0]);
        assert_eq!(row(&next, 1), vec![4.0, 5.0, 6.0]);
    }

    /// Two trajectories: the last window of each stores its own shift, the others take the
    /// next row's, and the result is ō_{t+1} of every window.
    #[test]
    fn shifted_futures_are_the_next_windows_across_trajectories() {
        let traj = |id: u64, len: usize, base: f64| Trajectory {
            id,
            obs: (0..len).map(|x| base + x as f64).collect(),
            act: (0..len).map(|x| -(base + x as f64)).collect(),
            first_line: 2,
        };
        let (a, b) = (traj(0, 8, 0.0), traj(1, 6, 50.0));
        let std = Standardizer::fit(&[&a, &b], 1, 1, false);
        let w = Windows::build(&[&a, &b], &std, 1, 2);
        assert_eq!(w.len(), 5 + 3);
        assert_eq!(w.last, vec![4, 7]);
        let next_obs = w.shifted(&w.fut_obs, &w.last_fut_obs_next);
        let next_act = w.shifted(&w.fut_act, &w.last_fut_act_next);
        for r in 0..w.len() {
            let (i, t) = w.index[r];
            let (o, a) = if i == 0 {
                (&a.obs, &a.act)
            } else {
                (&b.obs, &b.act)
            };
            for c in 0..2 {
                assert_eq!(next_obs[(r, c)], o[t + 1 + c], "row {r}");
                assert_eq!(next_act[(r, c)], a[t + 1 + c], "row {r}");
            }
        }
    }
}
