//! Reference forecasters trained and scored in the same run as the PSCM, by the same protocol:
//! the last observation, linear ARX, kernel (random-Fourier-feature) ARX, N4SID subspace
//! identification with a Kalman predictor, and a GRU trained by back-propagation through time.
//!
//! - this file: [`LastObs`], and what the others share (validation selection, standardised
//!   windows);
//! - [`Arx`] (`arx.rs`), [`RffArx`] (`rff_arx.rs`), [`N4sid`] (`n4sid.rs`), [`Gru`] (`gru/`: settings, network and loss, training).

mod arx;
mod gru;
mod n4sid;
mod rff_arx;

pub use arx::{ARX_LAGS, ARX_LAMBDAS, Arx};
pub use gru::{Gru, GruConfig, Readout};
pub use n4sid::N4sid;
pub use rff_arx::RffArx;

use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Forecaster, Protocol};
use crate::fit::windows::Standardizer;

/// Forecasts every horizon as the last observation seen, o_{i−1}.
pub struct LastObs {
    /// Observation dimension.
    pub d_o: usize,
    /// Horizon k.
    pub k: usize,
}

impl Forecaster for LastObs {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        let len = traj.len(self.d_o);
        let mut out = vec![0.0; self.k * self.d_o];
        for i in burn_in.max(1)..=len.saturating_sub(self.k) {
            let last = &traj.obs[(i - 1) * self.d_o..i * self.d_o];
            for h in 0..self.k {
                out[h * self.d_o..(h + 1) * self.d_o].copy_from_slice(last);
            }
            visit(i, &out);
        }
        Ok(())
    }
}

/// Test trajectories of a driven system: `count` trajectories of `len` actions uniform in
/// (−amp, amp), observations `system(rng, actions)`.
#[cfg(test)]
pub(crate) fn driven(
    seed: u64,
    count: usize,
    len: usize,
    amp: f64,
    mut system: impl FnMut(&mut rand_chacha::ChaCha8Rng, &[f64]) -> Vec<f64>,
) -> Vec<Trajectory> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..count as u64)
        .map(|id| {
            let act: Vec<f64> = (0..len).map(|_| rng.random_range(-amp..amp)).collect();
            let obs = system(&mut rng, &act);
            Trajectory {
                id,
                obs,
                act,
                first_line: 0,
            }
        })
        .collect()
}

/// (standardisation, standardised (observations, actions) per trajectory, windows).
pub(crate) type StandardizedWindows =
    (Standardizer, Vec<(Vec<f64>, Vec<f64>)>, Vec<(usize, usize)>);

/// The training data of a regression baseline: the standardisation fitted on `train`, each
/// trajectory standardised (observations, actions), and every window (trajectory, t) with
/// `first ≤ t ≤ T − k`.
pub(crate) fn standardized_windows(
    train: &[&Trajectory],
    d_o: usize,
    d_a: usize,
    first: usize,
    k: usize,
) -> StandardizedWindows {
    let std = Standardizer::fit(train, d_o, d_a, true);
    let data: Vec<(Vec<f64>, Vec<f64>)> = train.iter().map(|t| std.apply(t)).collect();
    let windows = data
        .iter()
        .enumerate()
        .flat_map(|(j, (o, _))| (first..=(o.len() / d_o).saturating_sub(k)).map(move |t| (j, t)))
        .collect();
    (std, data, windows)
}

/// The sets a baseline fits on and chooses its settings on: training and validation when there
/// are validation trajectories, else the first four fifths of training and its last fifth;
/// `None` with a single training trajectory and no validation (nothing to choose on).
pub(crate) fn selection_sets<'a>(
    train: &[&'a Trajectory],
    val: &[&'a Trajectory],
) -> Option<(Vec<&'a Trajectory>, Vec<&'a Trajectory>)> {
    if !val.is_empty() {
        Some((train.to_vec(), val.to_vec()))
    } else if train.len() >= 2 {
        let cut = train.len() - (train.len() / 5).max(1);
        Some((train[..cut].to_vec(), train[cut..].to_vec()))
    } else {
        None
    }
}

/// Mean validation MSE over horizons 1..k by the paper's protocol (clamp range from `fit_set`);
/// `None` when the model fails or scores non-finite, so that a candidate setting is skipped.
pub(crate) fn validation_score(
    model: &dyn Forecaster,
    fit_set: &[&Trajectory],
    val_set: &[&Trajectory],
    d_o: usize,
    k: usize,
) -> Option<f64> {
    let score = Protocol::from_training(fit_set, d_o, k)
        .mean_mse(model, val_set)
        .ok()?;
    score.is_finite().then_some(score)
}
