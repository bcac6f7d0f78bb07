//! Running trials: the inputs every trial shares (`Ctx`), one screening fit and one
//! refinement arm over the rungs, each scored on validation and recorded in the `Book`
//! (trials, the best model so far, the deadline), on up to `jobs` threads (`parallel`).

use super::device::DeviceTarget;
use super::space::{Refinement, Space, Structure};
use super::trial::{Phase, Progress, Status, Trial};
use crate::data::Trajectory;
use crate::eval::protocol::Protocol;
use crate::fit::config::Config;
use crate::fit::model::Model;
use crate::fit::two_stage;
use crate::refine::{RefineReport, RefineRun};
use std::ops::ControlFlow;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// The best trial so far: its validation mean, id, model and refinement report.
pub(super) type Best = (f64, usize, Model, Option<RefineReport>);

/// The search's shared state: trials done, the best model, the deadline.
pub(super) struct Book<'a> {
    pub(super) trials: Mutex<Vec<Trial>>,
    pub(super) best: Mutex<Option<Best>>,
    pub(super) next_id: AtomicUsize,
    pub(super) deadline: Option<Instant>,
    pub(super) progress: &'a (dyn Fn(&Progress<'_>) + Sync),
}

impl Book<'_> {
    pub(super) fn past_deadline(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }

    /// A trial has given a model (the search has something to return).
    pub(super) fn has_best(&self) -> bool {
        self.best
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_some()
    }

    /// Records a trial (ids are given in record order within a batch by the caller).
    pub(super) fn record(&self, trial: Trial, model: Option<(&Model, Option<&RefineReport>)>) {
        let mut best = self.best.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((m, rep)) = model {
            let better = match &*best {
                None => true,
                Some((v, id, _, _)) => (trial.val_mean, trial.id) < (*v, *id),
            };
            if trial.val_mean.is_finite() && better {
                *best = Some((trial.val_mean, trial.id, m.clone(), rep.cloned()));
            }
        }
        let best_now = best.as_ref().map(|(v, id, _, _)| (*v, *id));
        drop(best);
        let mut trials = self.trials.lock().unwrap_or_else(|e| e.into_inner());
        trials.push(trial);
        let done = trials.len();
        (self.progress)(&Progress {
            done,
            trial: trials.last().expect("just pushed"),
            best: best_now,
        });
    }
}

/// The inputs every trial shares.
pub(super) struct Ctx<'a> {
    pub(super) train: &'a [&'a Trajectory],
    pub(super) val: &'a [&'a Trajectory],
    pub(super) d_o: usize,
    pub(super) d_a: usize,
    pub(super) base: &'a Config,
    pub(super) space: &'a Space,
    pub(super) target: Option<&'a DeviceTarget>,
    pub(super) protocol: Protocol,
}

impl Ctx<'_> {
    /// Validation MSE per horizon and its mean; an error in words.
    pub(super) fn score(&self, model: &Model) -> Result<(Vec<f64>, f64), String> {
        let mse = self
            .protocol
            .mse(model, self.val)
            .map_err(|e| e.to_string())?;
        let mean = mse.iter().sum::<f64>() / mse.len().max(1) as f64;
        if mean.is_finite() {
            Ok((mse, mean))
        } else {
            Err("the validation MSE is not finite (the filter diverged)".into())
        }
    }

    /// The unrefined fit of `s`: the trial, and the model when it fits and scores.
    pub(super) fn screen(&self, id: usize, bracket: usize, s: Structure) -> (Trial, Option<Model>) {
        let start = Instant::now();
        let config = self.space.config(self.base, s);
        let mut trial = Trial {
            id,
            bracket,
            phase: Phase::Screen,
            structure: s,
            refinement: None,
            config: config.clone(),
            status: Status::Ok,
            val_mse: Vec::new(),
            val_mean: f64::INFINITY,
            device: None,
            seconds: 0.0,
        };
        let model = match two_stage::fit_validated(
            self.train,
            self.val,
            self.d_o,
            self.d_a,
            &config,
            &|_| {},
        ) {
            Ok(m) => m,
            Err(e) => {
                trial.status = Status::Failed(e.to_string());
                trial.seconds = start.elapsed().as_secs_f64();
                return (trial, None);
            }
        };
        if let Some(target) = self.target {
            match target.figures(&model) {
                Ok(f) => {
                    if let Some(why) = f.misfit(target) {
                        trial.status = Status::DoesNotFit(why);
                    }
                    trial.device = Some(f);
                }
                Err(e) => trial.status = Status::Failed(format!("blob: {e}")),
            }
            if trial.status != Status::Ok {
                trial.seconds = start.elapsed().as_secs_f64();
                return (trial, None);
            }
        }
        let model = match self.score(&model) {
            Ok((mse, mean)) => {
                (trial.val_mse, trial.val_mean) = (mse, mean);
                Some(model)
            }
            Err(e) => {
                trial.status = Status::Failed(e);
                None
            }
        };
        trial.seconds = start.elapsed().as_secs_f64();
        (trial, model)
    }

    /// Continues the arm's refinement to `epochs` epochs (stopping at the deadline): the
    /// trial, and the model with its report when it scores.
    pub(super) fn refine(
        &self,
        id: usize,
        bracket: usize,
        rung: usize,
        screened: &Trial,
        run: &mut RefineRun,
        r: Refinement,
        epochs: usize,
        book: &Book<'_>,
    ) -> (Trial, Option<(Model, RefineReport)>) {
        let start = Instant::now();
        let cut = std::sync::atomic::AtomicBool::new(false);
        run.run_to(epochs, &|_, _, _| {
            if book.past_deadline() {
                cut.store(true, Ordering::Relaxed);
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        // `iterations` = the epochs run: `train` with these settings gives this model.
        let model = run.model();
        let mut trial = Trial {
            id,
            bracket,
            phase: Phase::Rung(rung),
            structure: screened.structure,
            refinement: Some(r),
            config: model.config.clone(),
            status: if cut.into_inner() {
                Status::Cut
            } else {
                Status::Ok
            },
            val_mse: Vec::new(),
            val_mean: f64::INFINITY,
            device: screened.device.clone(),
            seconds: 0.0,
        };
        let out = match self.score(&model) {
            Ok((mse, mean)) => {
                (trial.val_mse, trial.val_mean) = (mse, mean);
                Some((model, run.report()))
            }
            Err(e) => {
                trial.status = Status::Failed(e);
                None
            }
        };
        trial.seconds = start.elapsed().as_secs_f64();
        (trial, out)
    }
}
