//! [`Trajectory`]: one recorded run of (action, observation) steps, and what is computed of
//! trajectories alone (their observation range, their increments).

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
