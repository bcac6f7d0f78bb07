//! `pscm-train control`: train reactive policies over predictive states (RPSP) and the
//! finite-memory and GRU baselines with TRPO in an environment, over seeds; print the table
//! or JSON, draw the returns, write the agents.

use super::{EnvArgs, HyperArgs, ProgressArgs, model_files, out, outln};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_train::control::advantage::Discount;
use pscm_train::control::agent::{AgentFile, POLICY_FILE};
use pscm_train::control::report::{self, ControlReport};
use pscm_train::control::rpsp::{self, ControlConfig, Method, PolicyInput, Trained};
use pscm_train::control::trpo::TrpoConfig;
use pscm_train::data::parse_id_ranges;
use pscm_train::output::{check_out_dir, write_dir};
use pscm_train::plot::{ReturnCurve, returns_png};
use std::path::PathBuf;

/// Train RPSP and baseline policies with TRPO; report returns per iteration over seeds.
#[derive(Args)]
pub struct ControlArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Methods, comma-separated: rpsp, rpsp-frozen, fm1, fm2, fm5, gru.
    #[arg(long, value_delimiter = ',', default_values_t = Method::ALL.map(String::from))]
    methods: Vec<String>,
    /// TRPO iterations per run.
    #[arg(long, default_value_t = 100)]
    iterations: usize,
    /// Environment steps per iteration (the last episode is cut there).
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Seeds, as id ranges (`0-9`, `3`, `0,2,4`); one run per method and seed.
    #[arg(long, default_value = "0")]
    seeds: String,
    /// Exploration trajectories that initialise the PSCM (and every method's input scaling).
    #[arg(long, default_value_t = 50)]
    explore: usize,
    /// σ of the exploration's Gaussian actions.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    explore_std: f64,
    /// What the RPSP policy reads: the predictive state, or it and the last 2 observations.
    #[arg(long, value_enum, default_value_t = PolicyInput::State)]
    policy_input: PolicyInput,
    /// Hidden leaky-ReLU units of every policy.
    #[arg(long, default_value_t = 16)]
    hidden: usize,
    /// Units of the GRU policy's cell.
    #[arg(long, default_value_t = 16)]
    gru_hidden: usize,
    /// TRPO's KL bound δ.
    #[arg(long, default_value_t = 0.01, allow_negative_numbers = true)]
    max_kl: f64,
    /// Discount γ.
    #[arg(long, default_value_t = 0.99, allow_negative_numbers = true)]
    gamma: f64,
    /// GAE λ.
    #[arg(long, default_value_t = 0.97, allow_negative_numbers = true)]
    gae_lambda: f64,
    /// Adam step of RPSP's PSCM update (0 = no update, as rpsp-frozen).
    #[arg(long, default_value_t = 1e-3, allow_negative_numbers = true)]
    pscm_learning_rate: f64,
    /// Adam steps of the PSCM per iteration.
    #[arg(long, default_value_t = 1)]
    pscm_steps: usize,
    /// Weight w of the policy-gradient loss in RPSP's PSCM update, L_pred + w·L_pg (0: the
    /// prediction loss alone). The default, with the default learning rate, is the setting
    /// chosen on the pendulum (README "Control").
    #[arg(long, default_value_t = 100.0, allow_negative_numbers = true)]
    pscm_policy_weight: f64,
    /// The PSCM's two-stage settings (and `--refine N` to refine it after the fit).
    #[command(flatten)]
    hyper: HyperArgs,
    /// Print exactly one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
    /// Write `returns.png` (return against iteration, the band over seeds) and
    /// `returns.csv` here.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write every trained agent to `DIR/<method>/seed-<S>/` (the PSCM as `train` writes it,
    /// and `policy.json`).
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// Runs `control`.
pub fn run(a: ControlArgs) -> Result<()> {
    if a.hyper.seed != 0 {
        bail!("control takes --seeds (e.g. --seeds 3 or --seeds 0-9), not --seed");
    }
    let methods: Vec<Method> = a
        .methods
        .iter()
        .map(|m| {
            Method::parse(m).with_context(|| {
                format!("unknown method `{m}`: expected {}", Method::ALL.join(", "))
            })
        })
        .collect::<Result<_>>()?;
    let seeds: Vec<u64> = parse_id_ranges(&a.seeds)
        .with_context(|| format!("--seeds {}", a.seeds))?
        .into_iter()
        .collect();
    for dir in [&a.plot, &a.out].into_iter().flatten() {
        check_out_dir(dir)?;
    }
    let base = ControlConfig {
        iterations: a.iterations,
        samples: a.samples,
        seed: 0,
        explore_trajectories: a.explore,
        explore_std: a.explore_std,
        pscm: a.hyper.config()?,
        policy_input: a.policy_input,
        hidden: a.hidden,
        gru_hidden: a.gru_hidden,
        trpo: TrpoConfig {
            max_kl: a.max_kl,
            ..TrpoConfig::default()
        },
        discount: Discount {
            gamma: a.gamma,
            lambda: a.gae_lambda,
        },
        pscm_learning_rate: a.pscm_learning_rate,
        pscm_steps: a.pscm_steps,
        pscm_policy_weight: a.pscm_policy_weight,
    };
    base.check().map_err(anyhow::Error::msg)?;
    let mut env = a.env.open()?;
    let env_name = env.spec().name.clone();
    let total = (methods.len() * seeds.len() * a.iterations) as u64;
    let bar = a.progress.bar(total);
    let mut reports = Vec::new();
    let mut agents: Vec<(PathBuf, Vec<u8>)> = Vec::new();
    for &method in &methods {
        let mut runs: Vec<Trained> = Vec::new();
        for &seed in &seeds {
            let cfg = ControlConfig {
                seed,
                pscm: pscm_train::config::Config {
                    seed,
                    ..base.pscm.clone()
                },
                ..base.clone()
            };
            let name = method.name();
            bar.set_message(format!("{name} seed {seed}: exploring and initialising"));
            let trained = rpsp::train(&mut env, method, &cfg, &mut |i, s| {
                bar.inc(1);
                let ret = s.mean_return.map_or("-".into(), |r| format!("{r:.1}"));
                bar.set_message(format!(
                    "{name} seed {seed} iteration {}: return {ret}, KL {:.4}",
                    i + 1,
                    s.kl
                ));
            })
            .with_context(|| format!("{name}, seed {seed}, in {env_name}"))?;
            if a.out.is_some() {
                let dir = PathBuf::from(&name).join(format!("seed-{seed}"));
                if let Some(m) = &trained.model {
                    for (f, bytes) in model_files(m)? {
                        agents.push((dir.join(f), bytes));
                    }
                }
                let spec = env.spec();
                let bound = |v: &[f64]| v.iter().map(|b| b.is_finite().then_some(*b)).collect();
                let agent = AgentFile {
                    method: name.clone(),
                    env: env_name.clone(),
                    observe: env.observed().to_vec(),
                    policy_input: trained.policy_input,
                    seed,
                    act_low: bound(&spec.act_low),
                    act_high: bound(&spec.act_high),
                    policy: trained.policy.clone(),
                };
                agents.push((
                    dir.join(POLICY_FILE),
                    serde_json::to_string_pretty(&agent)?.into_bytes(),
                ));
            }
            runs.push(trained);
        }
        reports.push(report::summarise(&method.name(), &runs, a.iterations));
    }
    bar.finish_and_clear();
    let report = ControlReport {
        env: env_name.clone(),
        iterations: a.iterations,
        samples_per_iteration: a.samples,
        seeds: seeds.clone(),
        methods: reports,
    };
    if let Some(dir) = &a.plot {
        let curves: Vec<ReturnCurve> = report
            .methods
            .iter()
            .map(|m| ReturnCurve {
                name: m.name.clone(),
                mean: m.mean_return.clone(),
                lo: m.min_return.clone(),
                hi: m.max_return.clone(),
            })
            .collect();
        let title = format!(
            "{env_name}: {} samples per iteration, {} seeds",
            a.samples,
            seeds.len()
        );
        let png = returns_png(&curves, &title).map_err(anyhow::Error::msg)?;
        let mut csv = String::from("method,iteration,mean_return,min_return,max_return\n");
        for m in &report.methods {
            for i in 0..a.iterations {
                let f = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:?}"));
                csv.push_str(&format!(
                    "{},{i},{},{},{}\n",
                    m.name,
                    f(m.mean_return[i]),
                    f(m.min_return[i]),
                    f(m.max_return[i])
                ));
            }
        }
        write_dir(
            dir,
            &[
                ("returns.png".into(), png),
                ("returns.csv".into(), csv.into_bytes()),
            ],
        )?;
    }
    if let Some(dir) = &a.out {
        write_dir(dir, &agents)?;
    }
    if a.json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        out!("{}", report.table())?;
    }
    Ok(())
}
