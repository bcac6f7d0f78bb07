//! `pscm-train control`: train reactive policies over predictive states (RPSP) and the
//! finite-memory and GRU baselines with TRPO in an environment, over seeds; print the table
//! or JSON, draw the returns, write the agents.

use super::{EnvArgs, HyperArgs, MODEL_FILES, ProgressArgs, model_files, out, outln};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_train::control::advantage::Discount;
use pscm_train::control::agent::{AgentFile, POLICY_FILE};
use pscm_train::control::report::{self, ControlReport};
use pscm_train::control::rpsp::{self, Trained};
use pscm_train::control::settings::{ControlConfig, Method, PolicyInput};
use pscm_train::control::trpo::TrpoConfig;
use pscm_train::data::parse_id_ranges;
use pscm_train::eval::plot::{ReturnCurve, returns_png};
use pscm_train::output::{NamedBytes, check_out_files, write_dirs};
use std::path::PathBuf;

/// Train RPSP and baseline policies with TRPO; report returns per iteration over seeds.
#[derive(Args)]
// The PSCM's defaults here are `control`'s own, not `train`'s (the paper's): the settings
// chosen on tuning seeds of both built-in environments (docs/CONTROL.md, "`control`'s
// defaults"). A flag the user gives is kept.
#[command(
    mut_arg("num_freqs", |a| a.default_value("200")),
    mut_arg("p", |a| a.default_value("10")),
    mut_arg("past", |a| a.default_value("5")),
    mut_arg("horizon", |a| a.default_value("5")),
    mut_arg("lambda_filter", |a| a.default_value("1e-2")),
    mut_arg("refine", |a| a.default_value("300")),
    mut_arg("refine_scope", |a| a.default_value("filter")),
    mut_arg("increments", |a| a
        .action(clap::ArgAction::Set)
        .value_parser(clap::value_parser!(bool))
        .num_args(0..=1)
        .default_value("true")
        .default_missing_value("true")
        .help("The PSCM models the observation increments o_t − o_{t−1}; `--increments false` models the observations themselves")),
)]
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
    #[arg(long, value_enum, default_value_t = PolicyInput::StateObs)]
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
    #[arg(long, default_value_t = 1e-4, allow_negative_numbers = true)]
    pscm_learning_rate: f64,
    /// Adam steps of the PSCM per iteration.
    #[arg(long, default_value_t = 1)]
    pscm_steps: usize,
    /// Weight w of the policy-gradient loss in RPSP's PSCM update, L_pred + w·L_pg (0: the
    /// prediction loss alone, the default: with `control`'s other defaults the term did not
    /// pay on the tuning seeds, docs/CONTROL.md).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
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

/// The files of one agent folder: the PSCM's for RPSP methods, and the policy.
fn agent_file_names(method: Method) -> Vec<&'static str> {
    let mut names = if method.uses_pscm() {
        MODEL_FILES.to_vec()
    } else {
        Vec::new()
    };
    names.push(POLICY_FILE);
    names
}

/// What `--plot` writes.
const PLOT_FILES: [&str; 2] = ["returns.png", "returns.csv"];

/// Runs `control`.
pub fn run(a: ControlArgs) -> Result<()> {
    let mut methods: Vec<Method> = Vec::new();
    for m in &a.methods {
        let method = Method::parse(m).with_context(|| {
            format!("unknown method `{m}`: expected {}", Method::ALL.join(", "))
        })?;
        if methods.contains(&method) {
            bail!("--methods lists `{m}` twice: each method trains once per seed");
        }
        methods.push(method);
    }
    let seeds: Vec<u64> = parse_id_ranges(&a.seeds)
        .with_context(|| format!("--seeds {}", a.seeds))?
        .into_iter()
        .collect();
    // Every output path, before any work.
    let agent_dir =
        |method: Method, seed: u64| PathBuf::from(method.name()).join(format!("seed-{seed}"));
    if let Some(dir) = &a.out {
        let names: Vec<PathBuf> = methods
            .iter()
            .flat_map(|&m| seeds.iter().map(move |&s| (m, s)))
            .flat_map(|(m, s)| {
                let d = agent_dir(m, s);
                agent_file_names(m).into_iter().map(move |f| d.join(f))
            })
            .collect();
        check_out_files(dir, &names)?;
    }
    if let Some(dir) = &a.plot {
        check_out_files(dir, &PLOT_FILES)?;
    }
    let pscm = a.hyper.config(0)?;
    if pscm.linear.is_some() {
        bail!(
            "--linear/--recursive: the linear path (direct or recursive) is a forecasting lever, \
             and the agents' PSCM has none — the policy reads the predictive state, and RPSP's \
             update re-reads the filter's features, which a linear path's history cannot \
             follow; drop --linear and --recursive"
        );
    }
    let base = ControlConfig {
        iterations: a.iterations,
        samples: a.samples,
        seed: 0,
        explore_trajectories: a.explore,
        explore_std: a.explore_std,
        pscm,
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
    let config_of = |seed: u64| ControlConfig {
        seed,
        pscm: pscm_train::fit::config::Config {
            seed,
            ..base.pscm.clone()
        },
        ..base.clone()
    };
    let mut env = a.env.open()?;
    let env_name = env.spec().name.clone();
    let episode_len = env.spec().max_steps;
    if let Some(len) = episode_len.filter(|&len| a.samples < len) {
        eprintln!(
            "warning: --samples {} is below the {len} steps of a {env_name} episode: an \
             iteration has a return only when an episode ends early within it",
            a.samples
        );
    }
    let total = (methods.len() * seeds.len() * a.iterations) as u64;
    let bar = a.progress.bar(total);
    // Each seed's exploration, once for all its methods and before any training, so that a
    // PSCM that cannot be fitted on it is said first.
    let mut explorations = Vec::with_capacity(seeds.len());
    for &seed in &seeds {
        bar.set_message(format!("seed {seed}: exploring"));
        let cfg = config_of(seed);
        let explored =
            rpsp::explore(&mut env, &cfg).with_context(|| format!("seed {seed}, in {env_name}"))?;
        if methods.iter().any(|m| m.uses_pscm()) {
            let short = explored.check_windows(&cfg)?;
            if short > 0 {
                bar.suspend(|| {
                    eprintln!(
                        "note: seed {seed}: {short} of {} exploration trajectories are shorter \
                         than the L + k + 1 = {} steps of a window and do not enter the PSCM's fit",
                        explored.collected.dataset.trajectories.len(),
                        cfg.pscm.min_train_len()
                    )
                });
            }
        }
        explorations.push(explored);
    }
    let mut reports = Vec::new();
    let mut agents: Vec<(PathBuf, Vec<u8>)> = Vec::new();
    for &method in &methods {
        let mut runs: Vec<Trained> = Vec::new();
        for (&seed, explored) in seeds.iter().zip(&explorations) {
            let cfg = config_of(seed);
            let name = method.name();
            bar.set_message(format!("{name} seed {seed}: initialising"));
            let trained = rpsp::train_explored(&mut env, method, &cfg, explored, &mut |i, s| {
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
                let dir = agent_dir(method, seed);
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
                    obs_noise: env.obs_noise(),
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
    for m in &reports {
        let empty = m.mean_return.iter().filter(|r| r.is_none()).count();
        if empty > 0 {
            let len = episode_len.map_or(String::new(), |n| {
                format!("; a {env_name} episode lasts up to {n} steps")
            });
            eprintln!(
                "warning: {}: {empty} of {} iterations finished no episode in any seed \
                 (--samples {}{len}): they have no return, and the AUC is over the others",
                m.name, a.iterations, a.samples
            );
        }
    }
    let report = ControlReport {
        env: env_name.clone(),
        obs_noise: env.obs_noise(),
        iterations: a.iterations,
        samples_per_iteration: a.samples,
        seeds: seeds.clone(),
        methods: reports,
    };
    let mut outputs: Vec<(&std::path::Path, Vec<NamedBytes>)> = Vec::new();
    if let Some(dir) = &a.out {
        outputs.push((dir, std::mem::take(&mut agents)));
    }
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
        outputs.push((
            dir,
            vec![
                (PLOT_FILES[0].into(), png),
                (PLOT_FILES[1].into(), csv.into_bytes()),
            ],
        ));
    }
    let views: Vec<_> = outputs.iter().map(|(d, f)| (*d, &f[..])).collect();
    write_dirs(&views)?;
    if a.json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        out!("{}", report.table())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use pscm_train::fit::config::RefineScope;

    #[derive(Parser)]
    struct Control {
        #[command(flatten)]
        a: ControlArgs,
    }

    fn parse(args: &[&str]) -> ControlArgs {
        let argv = ["t", "--env", "pendulum"]
            .into_iter()
            .chain(args.iter().copied());
        Control::try_parse_from(argv).unwrap().a
    }

    /// (D, p, L, k, λ_filter, increments) of the PSCM `a` fits.
    fn pscm_settings(a: &ControlArgs) -> (usize, usize, usize, usize, f64, bool) {
        let c = a.hyper.config(0).unwrap();
        let l = c.lambda_filter;
        (c.num_freqs, c.p, c.past, c.horizon, l, c.increments)
    }

    /// `control`'s PSCM defaults are its own (not `train`'s), and a flag the user gives is
    /// kept, `--increments false` included.
    #[test]
    fn control_has_its_own_pscm_defaults_and_keeps_given_flags() {
        let a = parse(&[]);
        let got = pscm_settings(&a);
        assert_eq!(got, (200, 10, 5, 5, 1e-2, true));
        // The filter refined on the exploration, every projection and λ too.
        let r = a.hyper.config(0).unwrap().refine.unwrap();
        assert_eq!((r.iterations, r.scope), (300, RefineScope::Filter));
        let off = parse(&["--refine", "0"]).hyper.config(0).unwrap();
        assert!(off.refine.is_none());
        let weights = parse(&["--refine-scope", "weights"])
            .hyper
            .config(0)
            .unwrap();
        assert_eq!(weights.refine.unwrap().scope, RefineScope::Weights);
        assert_eq!(a.policy_input, PolicyInput::StateObs);
        assert_eq!((a.pscm_learning_rate, a.pscm_policy_weight), (1e-4, 0.0));
        let a = parse(&[
            "--num-freqs",
            "1000",
            "--p",
            "20",
            "--past",
            "20",
            "--horizon",
            "10",
            "--lambda-filter",
            "1e-3",
            "--increments",
            "false",
            "--policy-input",
            "state",
        ]);
        let got = pscm_settings(&a);
        assert_eq!(got, (1000, 20, 20, 10, 1e-3, false));
        assert_eq!(a.policy_input, PolicyInput::State);
        // The bare flag, as README's commands write it, still turns increments on.
        assert!(parse(&["--increments", "--p", "8"]).hyper.increments);
        assert!(Control::try_parse_from(["t", "--env", "x", "--increments", "maybe"]).is_err());
        // The other commands keep the paper's: no increments unless given, p = 20.
        #[derive(Parser)]
        struct Hyper {
            #[command(flatten)]
            h: HyperArgs,
        }
        let h = Hyper::try_parse_from(["t"]).unwrap().h;
        assert_eq!((h.increments, h.p, h.past), (false, 20, 20));
    }
}
