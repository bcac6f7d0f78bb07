//! Train every known model on one split and score them by the paper's protocol.

use crate::data::Trajectory;
use crate::eval::baselines::{Arx, Gru, GruConfig, LastObs, N4sid, RffArx};
use crate::eval::protocol::{Forecaster, Protocol, coordinate_variance, test_variance};
use crate::eval::report::{ModelScore, Report};
use crate::fit::config::{Config, Stage1Method};
use crate::fit::model::Model;
use crate::tune::restarts;
use anyhow::{Context, Result, bail};
use std::time::Instant;

/// Every model `bench` knows, in report order.
pub const MODEL_NAMES: [&str; 11] = [
    "last-obs",
    "arx",
    "rff-arx",
    "n4sid",
    "gru",
    "pscm-joint",
    "pscm-cond",
    "pscm-joint-refined",
    "pscm-cond-refined",
    "pscm-defaults",
    "pscm-tuned",
];

/// The models run only when named: `tune`'s search inside the split (its limits apply).
pub const ON_REQUEST: [&str; 1] = ["pscm-tuned"];

/// The models that need `--refine N`.
pub const REFINED: [&str; 2] = ["pscm-joint-refined", "pscm-cond-refined"];

/// A train/validation/test split of trajectories with common dimensions.
pub struct Split<'a> {
    /// Label for the report (file and selections).
    pub label: String,
    /// Training trajectories.
    pub train: Vec<&'a Trajectory>,
    /// Validation trajectories (may be empty).
    pub val: Vec<&'a Trajectory>,
    /// Test trajectories.
    pub test: Vec<&'a Trajectory>,
    /// Observation dimension.
    pub d_o: usize,
    /// Action dimension.
    pub d_a: usize,
}

/// Checks a `--models` list against [`MODEL_NAMES`]; without a list, every model (the refined
/// ones only when `refined` is set).
pub fn parse_models(spec: Option<&str>, refined: bool) -> Result<Vec<String>> {
    let Some(spec) = spec else {
        return Ok(MODEL_NAMES
            .iter()
            .filter(|n| !ON_REQUEST.contains(n))
            .filter(|n| refined || !REFINED.contains(n))
            .map(|s| s.to_string())
            .collect());
    };
    let mut out = Vec::new();
    for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if !MODEL_NAMES.contains(&name) {
            bail!(
                "unknown model `{name}` in --models; known: {}",
                MODEL_NAMES.join(", ")
            );
        }
        if REFINED.contains(&name) && !refined {
            bail!("model `{name}` needs --refine N (epochs of refinement)");
        }
        out.push(name.to_string());
    }
    if out.is_empty() {
        bail!("--models names no model; known: {}", MODEL_NAMES.join(", "));
    }
    Ok(out)
}

/// What one benchmark run produced.
pub struct BenchRun {
    /// The MSE table.
    pub report: Report,
    /// The trained PSCMs (to be written as model folders).
    pub models: Vec<(String, Model)>,
    /// Every trained model as a forecaster, in report order (for the trace plots).
    pub forecasters: Vec<(String, Box<dyn Forecaster>)>,
    /// The protocol the report used (clamp range from training).
    pub protocol: Protocol,
}

/// Trains each named model on `split.train` (validation where a model chooses settings),
/// scores it on `split.test`. Each PSCM is the best of `restarts` feature seeds on validation;
/// `pscm-joint`, `pscm-cond` and their refined variants are fitted with `cfg`,
/// `pscm-defaults` with `defaults` (`train`'s default preset with the same explicit
/// settings: what a user's first `train` makes); `pscm-tuned` is `tune`'s search from `cfg`
/// within `tune` on the split's validation set.
#[allow(clippy::too_many_arguments)]
pub fn run(
    split: &Split<'_>,
    models: &[String],
    cfg: &Config,
    defaults: &Config,
    restarts: usize,
    gru: &GruConfig,
    tune: &crate::tune::Limits,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<BenchRun> {
    restarts::check(restarts, &split.val)?;
    let k = cfg.horizon;
    let protocol = Protocol::from_training(&split.train, split.d_o, k);
    let mut scores = Vec::new();
    let mut trained: Vec<(String, Model)> = Vec::new();
    let mut forecasters: Vec<(String, Box<dyn Forecaster>)> = Vec::new();
    // Unrefined PSCM fits of this run (one per restart), reused as the refinement's start.
    let mut fitted: Vec<(Stage1Method, Vec<restarts::Fitted>)> = Vec::new();
    for name in models {
        progress(name);
        let mut start = Instant::now();
        let mut extra_seconds = 0.0;
        let (forecaster, model): (Box<dyn Forecaster>, Option<Model>) = match name.as_str() {
            "last-obs" => (Box::new(LastObs { d_o: split.d_o, k }), None),
            "arx" => (
                Box::new(
                    Arx::fit(&split.train, &split.val, split.d_o, split.d_a, k, cfg.past)
                        .context("ARX")?,
                ),
                None,
            ),
            "rff-arx" => (
                Box::new(
                    RffArx::fit(
                        &split.train,
                        &split.val,
                        split.d_o,
                        split.d_a,
                        k,
                        cfg.past,
                        cfg.num_freqs,
                        cfg.seed,
                    )
                    .context("RFF-ARX")?,
                ),
                None,
            ),
            "n4sid" => (
                Box::new(
                    N4sid::fit(&split.train, &split.val, split.d_o, split.d_a, k, cfg.past)
                        .context("N4SID")?,
                ),
                None,
            ),
            "gru" => (
                Box::new(Gru::fit(
                    &split.train,
                    &split.val,
                    split.d_o,
                    split.d_a,
                    k,
                    &GruConfig {
                        seed: cfg.seed,
                        ..gru.clone()
                    },
                )),
                None,
            ),
            "pscm-joint" | "pscm-cond" | "pscm-joint-refined" | "pscm-cond-refined" => {
                let method = if name.starts_with("pscm-joint") {
                    Stage1Method::Joint
                } else {
                    Stage1Method::Conditional
                };
                let cached = fitted.iter().position(|(m, _)| *m == method);
                let idx = match cached {
                    Some(i) => i,
                    None => {
                        let fit_cfg = Config {
                            method,
                            ..cfg.clone()
                        };
                        let fits = restarts::fit_all(
                            &split.train,
                            &split.val,
                            split.d_o,
                            split.d_a,
                            &fit_cfg,
                            restarts,
                            &|p| progress(&format!("{name} {p}")),
                        )
                        .with_context(|| name.clone())?;
                        fitted.push((method, fits));
                        fitted.len() - 1
                    }
                };
                // The fits are shared between a model and its refined variant: each counts
                // their time (as if trained alone) plus its own refinement and scoring.
                let fits = fitted[idx].1.clone();
                extra_seconds = fits.iter().map(|f| f.fit_seconds).sum::<f64>();
                start = Instant::now();
                let refine_cfg = if name.ends_with("-refined") {
                    Some(
                        cfg.refine
                            .as_ref()
                            .context("refined models need --refine N")?,
                    )
                } else {
                    None
                };
                let m = restarts::choose(fits, &split.train, &split.val, refine_cfg, &|p| {
                    progress(&format!("{name} {p}"))
                })
                .with_context(|| name.clone())?
                .model;
                (Box::new(m.clone()), Some(m))
            }
            "pscm-defaults" => {
                let fits = restarts::fit_all(
                    &split.train,
                    &split.val,
                    split.d_o,
                    split.d_a,
                    defaults,
                    restarts,
                    &|p| progress(&format!("{name} {p}")),
                )
                .with_context(|| name.clone())?;
                let m = restarts::choose(
                    fits,
                    &split.train,
                    &split.val,
                    defaults.refine.as_ref(),
                    &|p| progress(&format!("{name} {p}")),
                )
                .with_context(|| name.clone())?
                .model;
                (Box::new(m.clone()), Some(m))
            }
            "pscm-tuned" => {
                let min_len = split
                    .train
                    .iter()
                    .map(|t| t.len(split.d_o))
                    .min()
                    .unwrap_or(0);
                let space = crate::tune::Space::for_data(min_len, k)
                    .context("pscm-tuned: the training trajectories are too short to search L")?;
                let base = Config {
                    refine: None,
                    ..cfg.clone()
                };
                let found = crate::tune::search(
                    &split.train,
                    &split.val,
                    split.d_o,
                    split.d_a,
                    &base,
                    &space,
                    tune,
                    None,
                    &|p| {
                        if let Some((v, id)) = p.best {
                            progress(&format!(
                                "pscm-tuned: {} trials, best validation MSE {v:.5} (trial {id})",
                                p.done
                            ))
                        }
                    },
                )
                .context("pscm-tuned")?;
                (Box::new(found.model.clone()), Some(found.model))
            }
            other => bail!("unknown model `{other}`"),
        };
        let train_seconds = start.elapsed().as_secs_f64() + extra_seconds;
        let mse = protocol
            .mse(forecaster.as_ref(), &split.test)
            .with_context(|| format!("evaluating {name}"))?;
        scores.push(ModelScore {
            name: name.clone(),
            mse,
            train_seconds,
            mse_min: None,
            mse_max: None,
        });
        if let Some(m) = model {
            trained.push((name.clone(), m));
        }
        forecasters.push((name.clone(), forecaster));
    }
    let report = Report {
        dataset: split.label.clone(),
        horizons: (1..=k).collect(),
        test_variance: test_variance(&split.test, split.d_o),
        seeds: None,
        models: scores,
    };
    Ok(BenchRun {
        report,
        models: trained,
        forecasters,
        protocol,
    })
}

/// Forecast-vs-truth panels: for each given test trajectory and horizon h, the coordinate of
/// largest test variance as observed, and each model's forecast of it made h steps earlier
/// (clamped to the training range as the protocol does).
pub fn traces(
    run: &BenchRun,
    test: &[&Trajectory],
    horizons: &[usize],
) -> Result<Vec<crate::eval::plot::TracePanel>> {
    let d_o = run.protocol.d_o;
    let var = |c: usize| coordinate_variance(test, d_o, c);
    let coord = (0..d_o)
        .max_by(|&a, &b| var(a).total_cmp(&var(b)))
        .unwrap_or(0);
    let (lo, hi) = (run.protocol.obs_min[coord], run.protocol.obs_max[coord]);
    let mut panels = Vec::new();
    for traj in test {
        for &h in horizons {
            let truth = (0..traj.len(d_o))
                .map(|t| (t as f64, traj.obs[t * d_o + coord]))
                .collect();
            let mut models = Vec::new();
            for (name, f) in &run.forecasters {
                let mut series = Vec::new();
                f.forecasts(traj, run.protocol.burn_in, &mut |i, out| {
                    series.push(((i + h - 1) as f64, out[(h - 1) * d_o + coord].clamp(lo, hi)))
                })
                .with_context(|| format!("traces of {name}"))?;
                models.push((name.clone(), series));
            }
            panels.push(crate::eval::plot::TracePanel {
                title: format!("trajectory {}, obs_{coord}, horizon {h}", traj.id),
                truth,
                models,
            });
        }
    }
    Ok(panels)
}
