//! The search of `tune`: a screen of unrefined two-stage fits (cheap: seconds each), then
//! successive halving over refinement epochs among the best structures, every trial scored on
//! validation (mean MSE over horizons 1..k, the protocol of `bench`).
//!
//! Screen: batches of [`BATCH`] structures — the base settings (the paper's) first, then half
//! drawn uniformly and half mutations (one or two settings moved) of the three best so far.
//! Refinement: the best structures (one per value of λ first), each with
//! [`REFINEMENTS_PER_STRUCTURE`] refinement settings, are refined to `max_epochs/27`, `/9`,
//! `/3` and `max_epochs` epochs; after each rung the best third goes on (successive halving
//! with η = 3). An arm's refinement continues from rung to rung, and a continued refinement is
//! bit for bit an uninterrupted one ([`RefineRun`]), so each trial's model is exactly what
//! `train` gives with the trial's settings; a refinement that its own schedule ended is final
//! and not run again.
//!
//! Without a time limit the search is a function of its seed and limits (same bits on any
//! number of threads). With one, no new unrefined fit starts after 35 % of it (once a model
//! has been found: the search always returns one when a trial fits), refinements stop at it
//! (keeping their best epoch, recorded as the epochs run, so the row still reproduces), and
//! the best trial found is kept; the fits under way finish first, so the limit holds to
//! within one fit.

use super::device::DeviceTarget;
use super::runner::{Book, Ctx};
use super::space::{REFINEMENT_AXES, Refinement, Space, Structure};
use super::trial::{Limits, Outcome, Phase, Progress, Status, Trial, TuneError};
use crate::data::Trajectory;
use crate::eval::protocol::Protocol;
use crate::fit::config::Config;
use crate::fit::model::Model;
use crate::refine::RefineRun;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeSet;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Structures per screening batch (fixed, so the search does not depend on the threads).
pub const BATCH: usize = 4;
/// Refinement settings tried per structure.
pub const REFINEMENTS_PER_STRUCTURE: usize = 3;
/// Share of the time limit the screen may take.
pub const SCREEN_SHARE: f64 = 0.35;
/// Stream of the search's random draws (apart from the fits' own streams).
const TUNE_STREAM: u64 = 0x7475_6e65;

/// The screened structures with a model for which `keep` holds, best validation MSE first
/// (ties: the earlier trial).
fn ranked(screened: &[(Trial, Option<Model>)], keep: impl Fn(usize) -> bool) -> Vec<usize> {
    let mut r: Vec<usize> = (0..screened.len())
        .filter(|&i| screened[i].1.is_some() && keep(i))
        .collect();
    r.sort_by(|&a, &b| {
        screened[a]
            .0
            .val_mean
            .total_cmp(&screened[b].0.val_mean)
            .then(a.cmp(&b))
    });
    r
}

/// The structures to refine: the best by unrefined validation MSE, one per value of λ first
/// (then the next best), because the unrefined ranking of λ does not survive refinement
/// (README: on synth λ = 1e-3 screens best unrefined, λ = 0.1 refines best).
/// Only structures for which `open` holds (refinement settings left to try) are taken.
fn refine_candidates(
    screened: &[(Trial, Option<Model>)],
    n: usize,
    open: impl Fn(usize) -> bool,
) -> Vec<usize> {
    let ranked = ranked(screened, open);
    let mut picked: Vec<usize> = Vec::new();
    for &i in &ranked {
        let lambda = screened[i].0.config.lambda;
        if picked.len() < n
            && picked
                .iter()
                .all(|&j| screened[j].0.config.lambda != lambda)
        {
            picked.push(i);
        }
    }
    for &i in &ranked {
        if picked.len() < n && !picked.contains(&i) {
            picked.push(i);
        }
    }
    picked
}

/// Searches the settings of a PSCM on `val` (see the module's documentation).
#[allow(clippy::too_many_arguments)]
pub fn search(
    train: &[&Trajectory],
    val: &[&Trajectory],
    d_o: usize,
    d_a: usize,
    base: &Config,
    space: &Space,
    limits: &Limits,
    target: Option<&DeviceTarget>,
    progress: &(dyn Fn(&Progress<'_>) + Sync),
) -> Result<Outcome, TuneError> {
    if val.is_empty() {
        return Err(TuneError::NoValidation);
    }
    if limits.screen == 0 {
        return Err(TuneError::Limits("--screen must be at least 1"));
    }
    if limits.jobs == 0 {
        return Err(TuneError::Limits("--jobs must be at least 1"));
    }
    let start = Instant::now();
    let book = Book {
        trials: Mutex::new(Vec::new()),
        best: Mutex::new(None),
        next_id: AtomicUsize::new(0),
        deadline: limits.time_limit.map(|t| start + t),
        progress,
    };
    let ctx = Ctx {
        train,
        val,
        d_o,
        d_a,
        base,
        space,
        target,
        protocol: Protocol::from_training(train, d_o, base.horizon),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(base.seed ^ TUNE_STREAM);

    // Brackets: a screen, then successive halving. Without a time limit, one; with one, as
    // many as fit (each screens new structures and refines new pairs of settings).
    let mut seen = BTreeSet::new();
    let mut screened: Vec<(Trial, Option<Model>)> = Vec::new();
    let mut tried: BTreeSet<(Structure, Refinement)> = BTreeSet::new();
    for bracket in 0.. {
        let bracket_start = Instant::now();
        let screen_until = book.deadline.map(|d| {
            bracket_start
                + d.saturating_duration_since(bracket_start)
                    .mul_f64(SCREEN_SHARE)
        });
        let screen_over = || screen_until.is_some_and(|t| Instant::now() >= t);
        // The first batch always runs: a time limit leaves the search with a model.
        let target = screened.len() + limits.screen;
        let first = screened.len();
        while screened.len() < target && (screened.len() == first || !screen_over()) {
            let n = BATCH.min(target - screened.len());
            let parents: Vec<Structure> = ranked(&screened, |_| true)
                .into_iter()
                .take(3)
                .map(|i| screened[i].0.structure)
                .collect();
            let mut batch = Vec::with_capacity(n);
            for i in 0..n {
                let mut s = space.random_structure(&mut rng);
                for _ in 0..64 {
                    s = if seen.is_empty() && i == 0 {
                        space.nearest(base)
                    } else if i % 2 == 1 && !parents.is_empty() {
                        let parent = parents[rng.random_range(0..parents.len())];
                        space.mutate(parent, &mut rng)
                    } else {
                        space.random_structure(&mut rng)
                    };
                    if !seen.contains(&s) {
                        break;
                    }
                }
                if seen.insert(s) {
                    batch.push(s);
                }
            }
            if batch.is_empty() {
                break; // the space is exhausted
            }
            let first_id = book.next_id.fetch_add(batch.len(), Ordering::Relaxed);
            let results = crate::parallel::map(limits.jobs, &batch, |i, &s| {
                // Past the deadline (or the screen's share of it) no new fit starts, so the
                // limit holds to within the fits under way — unless no model has been found
                // yet: a time limit still leaves the search with one.
                if (book.past_deadline() || screen_over()) && book.has_best() {
                    return None;
                }
                let (trial, model) = ctx.screen(first_id + i, bracket, s);
                book.record(trial.clone(), model.as_ref().map(|m| (m, None)));
                Some((trial, model))
            });
            for (s, r) in batch.iter().zip(results) {
                match r {
                    Some(done) => screened.push(done),
                    // Not screened: a later bracket may draw it again.
                    None => {
                        seen.remove(s);
                    }
                }
            }
            if book.past_deadline() {
                break;
            }
        }

        // Successive halving over refinement epochs; each arm's refinement continues from rung
        // to rung.
        let mut arms: Vec<(usize, Refinement)> = Vec::new();
        let open = |i: usize| {
            let s = screened[i].0.structure;
            tried
                .range((s, Refinement([0; REFINEMENT_AXES]))..)
                .take_while(|(t, _)| *t == s)
                .count()
                < space.refinements()
        };
        let n_structures = limits.arms.div_ceil(REFINEMENTS_PER_STRUCTURE);
        for i in refine_candidates(&screened, n_structures, open) {
            let mut mine = BTreeSet::new();
            for _ in 0..64 {
                if mine.len() == REFINEMENTS_PER_STRUCTURE {
                    break;
                }
                let r = space.random_refinement(&mut rng);
                if !tried.contains(&(screened[i].0.structure, r)) {
                    mine.insert(r);
                }
            }
            arms.extend(mine.into_iter().map(|r| (i, r)));
        }
        arms.truncate(limits.arms);
        if limits.max_epochs == 0 {
            arms.clear();
        }
        tried.extend(arms.iter().map(|&(i, r)| (screened[i].0.structure, r)));
        let progressed = screened.len() > first || !arms.is_empty();
        let runs: Vec<Mutex<Option<RefineRun>>> = arms.iter().map(|_| Mutex::new(None)).collect();
        // Per arm: its latest validation mean.
        let mut latest: Vec<f64> = vec![f64::INFINITY; arms.len()];
        let mut alive: Vec<usize> = (0..arms.len()).collect();
        for (rung, &epochs) in limits.rungs().iter().enumerate() {
            if book.past_deadline() || alive.is_empty() {
                break;
            }
            // An arm whose schedule stopped it is final: it keeps its score, unrun.
            let stopped = |a: usize| {
                let run = runs[a].lock().unwrap_or_else(|e| e.into_inner());
                run.as_ref().is_some_and(|r| r.stopped())
            };
            let to_run: Vec<usize> = alive.iter().copied().filter(|&a| !stopped(a)).collect();
            let first_id = book.next_id.fetch_add(to_run.len(), Ordering::Relaxed);
            let results = crate::parallel::map(limits.jobs, &to_run, |i, &a| {
                if book.past_deadline() {
                    return None;
                }
                let (si, r) = arms[a];
                let (screen_trial, fit) = &screened[si];
                let fit = fit.as_ref().expect("refined structures have models");
                let mut slot = runs[a].lock().unwrap_or_else(|e| e.into_inner());
                if slot.is_none() {
                    let rc = space.refine_config(r, limits.max_epochs, base.seed);
                    match RefineRun::new(fit, train, val, &rc) {
                        Ok(run) => *slot = Some(run),
                        Err(e) => {
                            let mut trial = screen_trial.clone();
                            trial.id = first_id + i;
                            trial.phase = Phase::Rung(rung);
                            trial.bracket = bracket;
                            trial.refinement = Some(r);
                            trial.config.refine = Some(rc);
                            trial.status = Status::Failed(format!("refinement: {e}"));
                            (trial.val_mse, trial.val_mean, trial.seconds) =
                                (Vec::new(), f64::INFINITY, 0.0);
                            book.record(trial, None);
                            return Some(f64::INFINITY);
                        }
                    }
                }
                let run = slot.as_mut().expect("set above");
                let (trial, out) = ctx.refine(
                    first_id + i,
                    bracket,
                    rung,
                    screen_trial,
                    run,
                    r,
                    epochs,
                    &book,
                );
                let mean = trial.val_mean;
                book.record(trial, out.as_ref().map(|(m, rep)| (m, Some(rep))));
                Some(mean)
            });
            for (&a, r) in to_run.iter().zip(results) {
                if let Some(r) = r {
                    latest[a] = r;
                }
            }
            let keep = alive.len().div_ceil(3);
            alive.sort_by(|&a, &b| (latest[a], a).partial_cmp(&(latest[b], b)).expect("no NaN"));
            alive.retain(|&a| latest[a].is_finite());
            alive.truncate(keep);
        }

        if limits.time_limit.is_none() || book.past_deadline() || !progressed {
            break;
        }
    }

    let mut trials = book.trials.into_inner().unwrap_or_else(|e| e.into_inner());
    trials.sort_by_key(|t| t.id);
    // Numbered 0.. without the gaps of rung slots the deadline left unrun.
    let renumber = |id: usize| trials.iter().position(|t| t.id == id).unwrap_or(id);
    let best = book.best.into_inner().unwrap_or_else(|e| e.into_inner());
    let best = best.map(|(v, id, m, r)| (v, renumber(id), m, r));
    for (i, t) in trials.iter_mut().enumerate() {
        t.id = i;
    }
    let stopped_by_limit = book.deadline.is_some_and(|d| Instant::now() >= d)
        || trials.iter().any(|t| t.status == Status::Cut);
    match best {
        Some((_, best, model, refine)) => Ok(Outcome {
            best,
            model,
            refine,
            trials,
            stopped_by_limit,
            seconds: start.elapsed().as_secs_f64(),
        }),
        None => Err(TuneError::NothingFound {
            device: target.is_some(),
            first: trials
                .first()
                .map_or("no trial ran".into(), |t| match &t.status {
                    Status::DoesNotFit(why) => format!("trial 0 does not fit ({why})"),
                    Status::Failed(why) => format!("trial 0 failed ({why})"),
                    _ => "no score".into(),
                }),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synth::{SynthConfig, generate};
    use crate::device::profiles::{self, Profile};
    use crate::fit::two_stage;
    use crate::refine;
    use pscm_core::blob::WeightType;
    use std::ops::ControlFlow;
    use std::time::Duration;

    fn data() -> crate::data::Dataset {
        generate(&SynthConfig {
            trajectories: 6,
            steps: 90,
            ..SynthConfig::default()
        })
    }

    /// A space small enough for a test: two values of most settings.
    fn small_space() -> Space {
        Space {
            p: vec![4, 8],
            lambda: vec![1e-3, 0.1],
            lambda_filter: vec![1e-3],
            num_freqs: vec![40, 80],
            past: vec![5, 10],
            bandwidth_percentile: vec![50.0],
            method: vec![crate::fit::config::Stage1Method::Joint],
            increments: vec![false, true],
            history_linear: vec![false, true],
            linear: vec![0, 3],
            orthogonal: vec![false],
            recursive: vec![0, 20],
            recursive_refine: vec![0, 2],
            bilinear: vec![false, true],
            learning_rate: vec![1e-3, 3e-3],
            weight_decay: vec![0.0, 1.0],
            batch: vec![1, 0],
            scope: vec![
                crate::fit::config::RefineScope::Weights,
                crate::fit::config::RefineScope::Filter,
            ],
        }
    }

    fn base() -> Config {
        Config {
            horizon: 4,
            num_freqs: 80,
            p: 8,
            past: 10,
            seed: 3,
            ..Config::default()
        }
    }

    fn limits(jobs: usize) -> Limits {
        Limits {
            time_limit: None,
            screen: 8,
            arms: 4,
            max_epochs: 9,
            jobs,
        }
    }

    /// Same seed, same trials and model on one thread or three; the best is the trial of
    /// lowest validation MSE, and its settings give its model again through `fit` + `refine`.
    #[test]
    fn the_search_is_deterministic_and_keeps_the_best_trial_which_reproduces() {
        let ds = data();
        let all: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let (train, val) = (&all[..4], &all[4..]);
        let go = |jobs| {
            search(
                train,
                val,
                1,
                1,
                &base(),
                &small_space(),
                &limits(jobs),
                None,
                &|_| {},
            )
            .unwrap()
        };
        let (a, b) = (go(1), go(3));
        assert_eq!(a.model, b.model);
        assert_eq!(a.best, b.best);
        let key = |o: &Outcome| {
            o.trials
                .iter()
                .map(|t| (t.config.clone(), t.val_mean.to_bits(), t.status.clone()))
                .collect::<Vec<_>>()
        };
        assert_eq!(key(&a), key(&b));
        // Screen 8, then rungs of 1, 3 and 9 epochs over 4 arms, the best third going on.
        assert_eq!(limits(1).rungs(), vec![1, 3, 9]);
        let screened = a.trials.iter().filter(|t| t.phase == Phase::Screen).count();
        assert_eq!(screened, 8);
        assert!(a.trials.iter().any(|t| t.phase == Phase::Rung(2)));
        assert_eq!(
            a.trials[0].config,
            small_space().config(&base(), small_space().nearest(&base()))
        );
        let best = &a.trials[a.best];
        let lowest = a
            .trials
            .iter()
            .map(|t| t.val_mean)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(best.val_mean, lowest);
        assert_eq!(&a.model.config, &best.config);
        // `train` with the chosen settings: the same model, bit for bit.
        let mut again = two_stage::fit_validated(
            train,
            val,
            1,
            1,
            &Config {
                refine: None,
                ..best.config.clone()
            },
            &|_| {},
        )
        .unwrap();
        if let Some(r) = &best.config.refine {
            refine::refine(&mut again, train, val, r, &|_, _, _| {
                ControlFlow::Continue(())
            })
            .unwrap();
            again.config.refine = Some(r.clone());
        }
        assert_eq!(again, a.model);
        let csv = super::super::record::tune_csv(&a.trials, 4, a.best).unwrap();
        let text = String::from_utf8(csv).unwrap();
        assert_eq!(text.lines().count(), a.trials.len() + 1);
        let mut rows = csv::Reader::from_reader(text.as_bytes());
        let chosen = rows
            .headers()
            .unwrap()
            .iter()
            .position(|h| h == "chosen")
            .unwrap();
        let marked: Vec<usize> = rows
            .records()
            .map(|r| r.unwrap())
            .enumerate()
            .filter(|(_, r)| &r[chosen] == "true")
            .map(|(i, _)| i)
            .collect();
        assert_eq!(marked, vec![a.best]);
    }

    /// With a device target only models that fit are scored and chosen; when none fits the
    /// search says so.
    #[test]
    fn a_device_target_keeps_only_models_that_fit() {
        let ds = data();
        let all: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let (train, val) = (&all[..4], &all[4..]);
        let mut profile = profiles::find("cortex-m4f").unwrap();
        // A flash between the blobs of D = 40 and D = 80 at p = 4 (i8 weights).
        let size = |d: usize, p: usize| {
            let cfg = Config {
                num_freqs: d,
                p,
                past: 5,
                ..base()
            };
            let m = two_stage::fit(train, 1, 1, &cfg, &|_| {}).unwrap();
            crate::device::export::to_blob(&m, WeightType::I8, false)
                .unwrap()
                .len()
        };
        profile.flash_bytes = (size(40, 4) + size(80, 4)) / 2;
        let target = DeviceTarget {
            profile,
            rate_hz: 1.0,
            weights: WeightType::I8,
            with_forecast: false,
        };
        let lim = Limits {
            max_epochs: 3,
            ..limits(2)
        };
        let found = search(
            train,
            val,
            1,
            1,
            &base(),
            // p = 4 alone, so that the screen draws structures on both sides of the bound.
            &Space {
                p: vec![4],
                ..small_space()
            },
            &lim,
            Some(&target),
            &|_| {},
        )
        .unwrap();
        let misfits = found
            .trials
            .iter()
            .filter(|t| matches!(t.status, Status::DoesNotFit(_)));
        assert!(misfits.clone().count() > 0);
        assert!(
            misfits
                .clone()
                .all(|t| t.val_mse.is_empty()
                    && t.device.as_ref().is_some_and(|d| !d.fit.flash_fits))
        );
        let best = &found.trials[found.best];
        assert!(best.device.as_ref().unwrap().fit.fits());
        assert_eq!(best.config.num_freqs, 40);
        let blob = crate::device::export::to_blob(&found.model, WeightType::I8, false).unwrap();
        assert_eq!(blob.len(), best.device.as_ref().unwrap().flash);
        let tiny = DeviceTarget {
            profile: Profile {
                flash_bytes: 100,
                ..target.profile.clone()
            },
            ..target
        };
        let e = search(
            train,
            val,
            1,
            1,
            &base(),
            &small_space(),
            &lim,
            Some(&tiny),
            &|_| {},
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("no trial gave a model that fits the device"),
            "{e}"
        );
        assert!(e.contains("> flash 100 B"), "{e}");
    }

    /// With a time limit, brackets follow each other; a space used up ends the search before
    /// the limit, every structure screened once and no pair of settings refined twice.
    #[test]
    fn brackets_run_until_the_space_is_used_up() {
        let ds = data();
        let all: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let space = Space {
            p: vec![4],
            lambda: vec![1e-3, 0.1],
            num_freqs: vec![40],
            past: vec![5],
            increments: vec![false],
            history_linear: vec![false, true],
            linear: vec![0],
            recursive: vec![0],
            recursive_refine: vec![0],
            bilinear: vec![false],
            learning_rate: vec![1e-3],
            weight_decay: vec![0.0, 1.0],
            batch: vec![0],
            scope: vec![crate::fit::config::RefineScope::Weights],
            ..small_space()
        };
        let lim = Limits {
            time_limit: Some(Duration::from_secs(3600)),
            screen: 2,
            arms: 3,
            max_epochs: 3,
            jobs: 2,
        };
        let found = search(
            &all[..4],
            &all[4..],
            1,
            1,
            &base(),
            &space,
            &lim,
            None,
            &|_| {},
        )
        .unwrap();
        assert!(!found.stopped_by_limit);
        let screens: Vec<&Trial> = found
            .trials
            .iter()
            .filter(|t| t.phase == Phase::Screen)
            .collect();
        assert_eq!(screens.len(), 4);
        assert!(found.trials.iter().any(|t| t.bracket >= 1));
        let mut pairs = BTreeSet::new();
        for t in found.trials.iter().filter(|t| t.phase == Phase::Rung(0)) {
            assert!(pairs.insert((t.structure, t.refinement)), "refined twice");
        }
        // 4 structures × 2 refinement settings.
        assert_eq!(pairs.len(), 8);
    }

    /// A time limit too short for the plan stops the search with the best model so far.
    #[test]
    fn a_time_limit_keeps_the_best_found() {
        let ds = data();
        let all: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let lim = Limits {
            time_limit: Some(Duration::from_millis(1)),
            screen: 1000,
            ..limits(1)
        };
        let found = search(
            &all[..4],
            &all[4..],
            1,
            1,
            &base(),
            &small_space(),
            &lim,
            None,
            &|_| {},
        )
        .unwrap();
        assert!(found.stopped_by_limit);
        // Past the limit no new fit starts once one gave a model: on one thread, the first
        // fit (the paper's settings) is the only trial (the whole first batch of four ran).
        assert_eq!(found.trials.len(), 1, "{:?}", found.trials);
        assert!(found.trials[found.best].val_mean.is_finite());
        // On two threads, the two fits started together.
        let two = search(
            &all[..4],
            &all[4..],
            1,
            1,
            &base(),
            &small_space(),
            &Limits {
                jobs: 2,
                ..lim.clone()
            },
            None,
            &|_| {},
        )
        .unwrap();
        assert!(two.trials.len() <= 2, "{:?}", two.trials);
        let e = search(
            &all[..4],
            &[],
            1,
            1,
            &base(),
            &small_space(),
            &limits(1),
            None,
            &|_| {},
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("give --val"), "{e}");
    }
}
