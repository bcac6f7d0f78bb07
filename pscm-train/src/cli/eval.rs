//! `pscm-train eval`: score a saved model on test trajectories by the paper's protocol, next
//! to last-obs.

use super::{DataArgs, load, print_or_json};
use anyhow::Result;
use clap::Args;
use pscm_train::eval::baselines::LastObs;
use pscm_train::eval::protocol::{Protocol, test_variance};
use pscm_train::eval::report::{ModelScore, Report};
use pscm_train::fit::model::Model;
use std::path::PathBuf;

/// Evaluate a trained model on test trajectories (paper protocol), next to last-obs.
#[derive(Args)]
pub struct EvalArgs {
    /// Model folder written by `train`.
    #[arg(long)]
    model: PathBuf,
    #[command(flatten)]
    data: DataArgs,
    /// Test trajectory ids, e.g. `15-24`.
    #[arg(long)]
    test: String,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

/// Runs `eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let m = Model::load(&a.model.join("model.json"))?;
    let ds = load(&a.data.data)?;
    ds.check_dims(
        m.dims.d_o,
        m.dims.d_a,
        &format!("the model {}", a.model.display()),
    )?;
    let test_set = ds.select(&a.test)?;
    let protocol = Protocol::for_model(&m);
    let k = protocol.k;
    ds.check_min_len(
        &test_set,
        protocol.burn_in + k,
        "evaluation (burn-in 10 + k)",
    )?;
    let score = |name: &str, mse| ModelScore {
        name: name.into(),
        mse,
        train_seconds: 0.0,
        mse_min: None,
        mse_max: None,
    };
    let report = Report {
        dataset: format!("{} test {}", a.data.data.display(), a.test),
        horizons: (1..=k).collect(),
        test_variance: test_variance(&test_set, ds.d_o),
        seeds: None,
        models: vec![
            score(
                "last-obs",
                protocol.mse(&LastObs { d_o: ds.d_o, k }, &test_set)?,
            ),
            score(m.config.method.model_name(), protocol.mse(&m, &test_set)?),
        ],
    };
    print_or_json(&report, a.json)
}
