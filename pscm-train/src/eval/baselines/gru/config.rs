//! The GRU forecaster's settings: sizes, optimiser, early stopping and the readout form.

/// Training settings of the GRU baseline.
#[derive(Clone, Debug)]
pub struct GruConfig {
    /// Hidden sizes tried; the one with the best validation loss is kept.
    pub hidden: Vec<usize>,
    /// Epochs at most (one pass over the training trajectories each).
    pub max_epochs: usize,
    /// Initial Adam step size.
    pub learning_rate: f64,
    /// Trajectories per gradient step.
    pub batch: usize,
    /// Epochs without a better validation loss before the step is halved (best weights
    /// restored).
    pub patience: usize,
    /// Stop after this many halvings.
    pub max_halvings: usize,
    /// Global gradient-norm clip.
    pub clip_norm: f64,
    /// What the readout forecasts: the observation, its change from the fed observation
    /// (`ô = x_o + V h' + v`), or whichever of the two scores better on validation.
    pub readout: Readout,
    /// Horizon of the training loss: 1 trains on one-step predictions from the observed
    /// history (teacher forcing), k (or 0) on the protocol's k-step rollouts. Validation (early
    /// stopping, the hidden size) always scores the k-step protocol MSE.
    pub train_horizon: usize,
    /// Seed of the initial weights and of the batch order.
    pub seed: u64,
}

impl Default for GruConfig {
    /// 64 units, the observation forecast directly, a teacher-forced one-step training loss,
    /// Adam at 3e-3 with patience 400 over at most 6,000 epochs. On synth (train 0-9, val 10-14,
    /// test 15-24) this scores 0.00004 / 0.0035 at h = 1 / 10, against 0.0030 / 0.0406 for the
    /// earlier default (8, 16 or 32 units, the change from the fed observation, the k-step
    /// rollout loss, 400 epochs at 1e-2, patience 20).
    fn default() -> Self {
        GruConfig {
            hidden: vec![64],
            max_epochs: 6000,
            learning_rate: 3e-3,
            batch: 2,
            patience: 400,
            max_halvings: 4,
            clip_norm: 1.0,
            readout: Readout::Choose,
            train_horizon: 1,
            seed: 0,
        }
    }
}

/// The readout form of the GRU baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Readout {
    /// `ô = V h' + v`: the observation itself.
    Observation,
    /// `ô = x_o + V h' + v`: the change from the observation fed to the cell.
    Change,
    /// Both trained; the one of lower k-step validation MSE kept (synth, seed 0: the
    /// observation, h = 10 0.0035 against 0.0418; swimmer: the change, 0.87 against 2.08).
    Choose,
}

impl Readout {
    /// The `residual` flags to train.
    pub(super) fn forms(self) -> &'static [bool] {
        match self {
            Readout::Observation => &[false],
            Readout::Change => &[true],
            Readout::Choose => &[false, true],
        }
    }
}

impl GruConfig {
    /// Checks every setting; the error names the first one out of range, in words.
    pub fn check(&self) -> Result<(), String> {
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(format!(
                "--gru-hidden {:?}: every hidden size must be at least 1",
                self.hidden
            ));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return Err(format!(
                "--gru-learning-rate {}: must be a positive finite number",
                self.learning_rate
            ));
        }
        if !(self.clip_norm >= 0.0 && self.clip_norm.is_finite()) {
            return Err(format!(
                "GRU clip norm {}: must be finite and ≥ 0",
                self.clip_norm
            ));
        }
        if self.max_epochs == 0 || self.batch == 0 {
            return Err("--gru-epochs and --gru-batch must be at least 1".into());
        }
        Ok(())
    }
}
