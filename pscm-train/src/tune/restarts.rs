//! Restarts over feature seeds, chosen on validation.
//!
//! Two-stage regression has no local optima for a fixed draw of random features, but the
//! draw (frequencies V_X, the randomised SVDs) and the local optimum refinement reaches from
//! it both depend on the seed. `--restarts R` fits (and refines) R models from R seeds and
//! keeps the one with the lowest mean validation MSE over horizons 1..k, scored by the
//! paper's protocol. Restart 0 uses the configured seed itself, so `R = 1` is the plain fit.

use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Protocol};
use crate::fit::config::{Config, RefineConfig};
use crate::fit::model::Model;
use crate::fit::two_stage::{self, LearnError};
use crate::refine::{self, RefineReport};
use std::time::Instant;

/// Why choosing among restarts failed.
#[derive(Debug, thiserror::Error)]
pub enum RestartError {
    /// More than one restart was asked for but there is nothing to choose on.
    #[error(
        "{restarts} restarts need validation trajectories to choose on (give --val, or --restarts 1)"
    )]
    NoValidation {
        /// The restarts asked for.
        restarts: usize,
    },
    /// Zero restarts.
    #[error("--restarts must be at least 1, found 0")]
    Zero,
    /// A fit failed.
    #[error("restart {restart} (seed {seed}): {source}")]
    Fit {
        /// Restart index.
        restart: usize,
        /// Its seed.
        seed: u64,
        /// What failed.
        source: LearnError,
    },
    /// A refinement failed.
    #[error("restart {restart} (seed {seed}) refinement: {source}")]
    Refine {
        /// Restart index.
        restart: usize,
        /// Its seed.
        seed: u64,
        /// What failed.
        source: pscm_core::Error,
    },
    /// Scoring on validation failed.
    #[error("restart {restart} (seed {seed}) validation: {source}")]
    Score {
        /// Restart index.
        restart: usize,
        /// Its seed.
        seed: u64,
        /// What failed.
        source: EvalError,
    },
    /// Every restart scored non-finite on validation.
    #[error("every one of the {restarts} restarts scored a non-finite validation MSE")]
    NoneFinite {
        /// The restarts tried.
        restarts: usize,
    },
}

/// Seed of restart `r`: the configured seed for `r = 0`, then seeds spread by the golden-ratio
/// increment so that neighbouring `--seed` values do not share restarts.
pub fn restart_seed(seed: u64, r: usize) -> u64 {
    seed ^ (r as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// One unrefined fit of a restart, with its wall time.
#[derive(Clone, Debug)]
pub struct Fitted {
    /// Restart index.
    pub restart: usize,
    /// The model (its `config.seed` is the restart's seed).
    pub model: Model,
    /// Seconds the two-stage fit took.
    pub fit_seconds: f64,
}

/// How one restart scored.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    /// Restart index.
    pub restart: usize,
    /// Its seed.
    pub seed: u64,
    /// Mean validation MSE over horizons 1..k (protocol, raw units; infinite if it diverged).
    pub val_mse: f64,
    /// Seconds of fit and refinement.
    pub seconds: f64,
}

/// The restart kept and what every restart scored.
#[derive(Clone, Debug)]
pub struct Chosen {
    /// The model of lowest validation MSE.
    pub model: Model,
    /// Its refinement report, if refined.
    pub refine: Option<RefineReport>,
    /// Every restart, in order.
    pub candidates: Vec<Candidate>,
    /// Index into `candidates` of the one kept.
    pub chosen: usize,
}

/// What a restart is doing, for progress display.
#[derive(Clone, Copy, Debug)]
pub enum Progress<'a> {
    /// A stage of the two-stage fit.
    Fit {
        /// Restart index.
        restart: usize,
        /// Stage name.
        stage: &'a str,
    },
    /// An epoch of refinement.
    Refine {
        /// Restart index.
        restart: usize,
        /// Epoch.
        iteration: usize,
        /// Training loss.
        train: f64,
        /// Validation loss.
        val: Option<f64>,
    },
}

impl std::fmt::Display for Progress<'_> {
    /// `restart r: stage`, or `restart r: refine epoch i train … [val …]` (r counted from 1).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Progress::Fit { restart, stage } => write!(f, "restart {}: {stage}", restart + 1),
            Progress::Refine {
                restart,
                iteration,
                train,
                val,
            } => {
                write!(
                    f,
                    "restart {}: refine epoch {iteration} train {train:.5}",
                    restart + 1
                )?;
                match val {
                    Some(v) => write!(f, " val {v:.5}"),
                    None => Ok(()),
                }
            }
        }
    }
}

/// Checks the restart count against the validation set.
pub fn check(restarts: usize, val: &[&Trajectory]) -> Result<(), RestartError> {
    match restarts {
        0 => Err(RestartError::Zero),
        1 => Ok(()),
        r if val.is_empty() => Err(RestartError::NoValidation { restarts: r }),
        _ => Ok(()),
    }
}

/// The unrefined two-stage fits of `restarts` seeds (`cfg.refine` is ignored here), with
/// `val` for what the fit chooses itself ([`two_stage::fit_validated`]).
pub fn fit_all(
    train: &[&Trajectory],
    val: &[&Trajectory],
    d_o: usize,
    d_a: usize,
    cfg: &Config,
    restarts: usize,
    progress: &dyn Fn(Progress<'_>),
) -> Result<Vec<Fitted>, RestartError> {
    (0..restarts)
        .map(|restart| {
            let seed = restart_seed(cfg.seed, restart);
            let fit_cfg = Config {
                seed,
                refine: None,
                ..cfg.clone()
            };
            let start = Instant::now();
            let model = two_stage::fit_validated(train, val, d_o, d_a, &fit_cfg, &|stage| {
                progress(Progress::Fit { restart, stage })
            })
            .map_err(|source| RestartError::Fit {
                restart,
                seed,
                source,
            })?;
            Ok(Fitted {
                restart,
                model,
                fit_seconds: start.elapsed().as_secs_f64(),
            })
        })
        .collect()
}

/// Refines each fit with `refine_cfg` (seeded by its restart's seed) when given, scores each
/// on `val` and keeps the best. With a single fit and no validation, that fit is kept unscored.
pub fn choose(
    fits: Vec<Fitted>,
    train: &[&Trajectory],
    val: &[&Trajectory],
    refine_cfg: Option<&RefineConfig>,
    progress: &dyn Fn(Progress<'_>),
) -> Result<Chosen, RestartError> {
    check(fits.len(), val)?;
    // Every restart has the same dimensions, so one protocol (clamp range from `train`).
    let protocol = fits
        .first()
        .map(|f| Protocol::from_training(train, f.model.dims.d_o, f.model.dims.k));
    let mut best: Option<(usize, f64, Model, Option<RefineReport>)> = None;
    let mut candidates = Vec::with_capacity(fits.len());
    for Fitted {
        restart,
        mut model,
        fit_seconds,
    } in fits
    {
        let seed = model.config.seed;
        let start = Instant::now();
        let report = match refine_cfg {
            Some(r) => {
                let r = RefineConfig { seed, ..r.clone() };
                model.config.refine = Some(r.clone());
                let rep = refine::refine(&mut model, train, val, &r, &|iteration, tr, va| {
                    progress(Progress::Refine {
                        restart,
                        iteration,
                        train: tr,
                        val: va,
                    });
                    std::ops::ControlFlow::Continue(())
                })
                .map_err(|source| RestartError::Refine {
                    restart,
                    seed,
                    source,
                })?;
                Some(rep)
            }
            None => None,
        };
        let val_mse = match &protocol {
            Some(protocol) if !val.is_empty() => {
                let mean =
                    protocol
                        .mean_mse(&model, val)
                        .map_err(|source| RestartError::Score {
                            restart,
                            seed,
                            source,
                        })?;
                if mean.is_finite() {
                    mean
                } else {
                    f64::INFINITY
                }
            }
            _ => 0.0,
        };
        candidates.push(Candidate {
            restart,
            seed,
            val_mse,
            seconds: fit_seconds + start.elapsed().as_secs_f64(),
        });
        let better = best
            .as_ref()
            .is_none_or(|(_, score, _, _)| val_mse < *score);
        if val_mse.is_finite() && better {
            best = Some((candidates.len() - 1, val_mse, model, report));
        }
    }
    let Some((chosen, _, model, refine)) = best else {
        return Err(RestartError::NoneFinite {
            restarts: candidates.len(),
        });
    };
    Ok(Chosen {
        model,
        refine,
        candidates,
        chosen,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synth::{SynthConfig, generate};

    fn data() -> Vec<Trajectory> {
        generate(&SynthConfig {
            trajectories: 6,
            steps: 80,
            ..SynthConfig::default()
        })
        .trajectories
    }

    fn small() -> Config {
        Config {
            past: 4,
            horizon: 3,
            num_freqs: 60,
            p: 5,
            ..Config::default()
        }
    }

    #[test]
    fn restart_zero_is_the_configured_seed_and_others_differ() {
        assert_eq!(restart_seed(7, 0), 7);
        let seeds: Vec<u64> = (0..5).map(|r| restart_seed(7, r)).collect();
        for (i, a) in seeds.iter().enumerate() {
            for b in &seeds[i + 1..] {
                assert_ne!(a, b);
            }
        }
        // Neighbouring seeds do not share their restarts.
        assert!((1..5).all(|r| restart_seed(0, r) != 1 && restart_seed(1, r) != 0));
    }

    #[test]
    fn one_restart_is_the_plain_fit() {
        let ds = data();
        let train: Vec<&Trajectory> = ds[..4].iter().collect();
        let cfg = small();
        let plain = two_stage::fit(&train, 1, 1, &cfg, &|_| {}).unwrap();
        let fits = fit_all(&train, &[], 1, 1, &cfg, 1, &|_| {}).unwrap();
        let chosen = choose(fits, &train, &[], None, &|_| {}).unwrap();
        assert_eq!(chosen.model, plain);
        assert_eq!(chosen.chosen, 0);
    }

    #[test]
    fn keeps_the_lowest_validation_mse_and_it_is_that_models_score() {
        let ds = data();
        let train: Vec<&Trajectory> = ds[..4].iter().collect();
        let val: Vec<&Trajectory> = ds[4..].iter().collect();
        let cfg = small();
        let fits = fit_all(&train, &[], 1, 1, &cfg, 4, &|_| {}).unwrap();
        let chosen = choose(fits, &train, &val, None, &|_| {}).unwrap();
        assert_eq!(chosen.candidates.len(), 4);
        let scores: Vec<f64> = chosen.candidates.iter().map(|c| c.val_mse).collect();
        let min = scores.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(scores[chosen.chosen], min);
        // The seeds really differ, and so do the scores.
        assert!(scores.iter().any(|&s| s != min));
        assert_eq!(
            chosen.model.config.seed,
            chosen.candidates[chosen.chosen].seed
        );
        let protocol = Protocol::from_training(&train, 1, cfg.horizon);
        let mse = protocol.mse(&chosen.model, &val).unwrap();
        assert_eq!(mse.iter().sum::<f64>() / mse.len() as f64, min);
    }

    #[test]
    fn refined_restarts_are_refined_from_their_own_seed() {
        let ds = data();
        let train: Vec<&Trajectory> = ds[..4].iter().collect();
        let val: Vec<&Trajectory> = ds[4..].iter().collect();
        let cfg = small();
        let r = RefineConfig {
            iterations: 3,
            ..RefineConfig::default()
        };
        let fits = fit_all(&train, &[], 1, 1, &cfg, 2, &|_| {}).unwrap();
        let second = fits[1].clone();
        let chosen = choose(fits, &train, &val, Some(&r), &|_| {}).unwrap();
        // The second restart refined alone gives its candidate's score.
        let alone = choose(vec![second], &train, &val, Some(&r), &|_| {}).unwrap();
        assert_eq!(alone.candidates[0].val_mse, chosen.candidates[1].val_mse);
        let kept = &chosen.model;
        assert_eq!(kept.config.refine.as_ref().unwrap().seed, kept.config.seed);
        assert!(chosen.refine.is_some());
    }

    #[test]
    fn several_restarts_without_validation_is_an_error() {
        assert!(matches!(
            check(3, &[]),
            Err(RestartError::NoValidation { restarts: 3 })
        ));
        assert!(matches!(check(0, &[]), Err(RestartError::Zero)));
        assert!(check(1, &[]).is_ok());
    }
}
