//! What a search is given and what it gives: its [`Limits`], each [`Trial`] (settings,
//! phase, status, validation scores, device figures), the [`Progress`] reported after each,
//! the [`Outcome`] and the [`TuneError`]s.

use super::device::DeviceFigures;
use super::space::{Refinement, Structure};
use crate::fit::config::Config;
use crate::fit::model::Model;
use crate::refine::RefineReport;
use std::time::Duration;

/// How much the search may do.
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// Wall-clock limit of the whole search.
    pub time_limit: Option<Duration>,
    /// Structures screened (unrefined fits) at most.
    pub screen: usize,
    /// Refinement arms (structure × refinement settings) of the first rung.
    pub arms: usize,
    /// Refinement epochs of the last rung (0: no refinement).
    pub max_epochs: usize,
    /// Worker threads.
    pub jobs: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            time_limit: None,
            screen: 32,
            arms: 9,
            max_epochs: 162,
            jobs: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }
}

impl Limits {
    /// The epochs of each rung: `max_epochs/27, /9, /3, max_epochs`, those ≥ 1, distinct.
    pub fn rungs(&self) -> Vec<usize> {
        let mut r: Vec<usize> = [27, 9, 3, 1]
            .iter()
            .map(|d| self.max_epochs / d)
            .filter(|&e| e >= 1)
            .collect();
        r.dedup();
        r
    }

    /// Trials the search plans (the screen and every rung): the progress bar's length.
    pub fn planned(&self) -> usize {
        let mut n = self.screen;
        let mut alive = self.arms;
        for _ in self.rungs() {
            n += alive;
            alive = alive.div_ceil(3);
        }
        n
    }
}

/// Where a trial stands.
#[derive(Clone, Debug, PartialEq)]
pub enum Status {
    /// Fitted (and refined) and scored.
    Ok,
    /// Refinement stopped at the time limit (the best epoch so far kept and scored).
    Cut,
    /// Does not fit the device (why, in words); not scored.
    DoesNotFit(String),
    /// The fit or its scoring failed (the error, in words).
    Failed(String),
}

impl Status {
    /// The CSV word.
    pub fn word(&self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Cut => "cut-at-time-limit",
            Status::DoesNotFit(_) => "does-not-fit",
            Status::Failed(_) => "failed",
        }
    }
}

/// Which part of the search a trial belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Unrefined fit.
    Screen,
    /// Refinement rung (index from 0).
    Rung(usize),
}

/// One trial: its settings, scores and costs.
#[derive(Clone, Debug)]
pub struct Trial {
    /// Number in the search, from 0.
    pub id: usize,
    /// The bracket (screen, then successive halving) it belongs to, from 0.
    pub bracket: usize,
    /// Screen or rung.
    pub phase: Phase,
    /// The structural settings' indices.
    pub structure: Structure,
    /// The refinement settings' indices, if refined.
    pub refinement: Option<Refinement>,
    /// Every setting (with `refine.iterations` = the epochs run).
    pub config: Config,
    /// Outcome.
    pub status: Status,
    /// Validation MSE at horizons 1..k (empty when not scored).
    pub val_mse: Vec<f64>,
    /// Their mean (∞ when not scored).
    pub val_mean: f64,
    /// The device figures, when a target is set.
    pub device: Option<DeviceFigures>,
    /// Wall time of the trial (fit or refinement, and scoring).
    pub seconds: f64,
}

/// What the search found.
pub struct Outcome {
    /// The trial of lowest validation MSE.
    pub best: usize,
    /// Its model.
    pub model: Model,
    /// Its refinement report, if refined.
    pub refine: Option<RefineReport>,
    /// Every trial, in order.
    pub trials: Vec<Trial>,
    /// The time limit ended the search.
    pub stopped_by_limit: bool,
    /// Wall time of the search.
    pub seconds: f64,
}

/// Progress of the search, after every trial.
pub struct Progress<'a> {
    /// Trials done.
    pub done: usize,
    /// The trial just done.
    pub trial: &'a Trial,
    /// Lowest validation MSE so far and its trial.
    pub best: Option<(f64, usize)>,
}

/// Why the search found nothing.
#[derive(Debug, thiserror::Error)]
pub enum TuneError {
    /// Validation trajectories are needed to choose.
    #[error("tune chooses on validation trajectories: give --val (none were given)")]
    NoValidation,
    /// A limit is out of range.
    #[error("{0}")]
    Limits(&'static str),
    /// No trial gave a model that fits and scores.
    #[error("no trial gave a model{}: {first}", if *.device { " that fits the device" } else { "" })]
    NothingFound {
        /// A device target was set.
        device: bool,
        /// The first trial's outcome, in words.
        first: String,
    },
}
