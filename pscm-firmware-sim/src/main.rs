//! `pscm-firmware-sim`: budget, conformance, streams and soaks of the device path.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use pscm_firmware_sim::closed_loop;
use pscm_firmware_sim::firmware::{Firmware, Flash};
use pscm_firmware_sim::profiles::{self, Profile};
use pscm_firmware_sim::sim;
use pscm_train::control::agent::{Agent, agent_core};
use pscm_train::control::args::EnvArgs;
use pscm_train::control::observe::PscmState;
use pscm_train::data::Dataset;
use pscm_train::model::Model;
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Simulate a controller firmware running a pscm model blob.
#[derive(Parser)]
#[command(name = "pscm-firmware-sim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Count the operations of one step, one forecast and (for an agent) one `act`; estimate
    /// µs, CPU share per tick, flash and RAM fit on MCU profiles.
    Budget {
        /// The model blob.
        #[arg(long)]
        blob: PathBuf,
        /// One profile (default: every built-in one): cortex-m4f, cortex-m7, cortex-m0plus, esp32-s3.
        #[arg(long)]
        profile: Option<String>,
        /// A JSON file with a list of profiles (overrides the built-in ones).
        #[arg(long)]
        profile_file: Option<PathBuf>,
        /// Control rate in Hz.
        #[arg(long, default_value_t = 100.0, allow_negative_numbers = true)]
        rate: f64,
        /// Count one forecast per tick in the CPU share.
        #[arg(long)]
        with_forecast: bool,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Run the device path and the f64 reference side by side; exit non-zero on failure.
    Conform {
        /// The model blob.
        #[arg(long)]
        blob: PathBuf,
        /// The trained model folder (the f64 reference).
        #[arg(long)]
        model: PathBuf,
        /// Trajectory CSV.
        #[arg(long)]
        data: PathBuf,
        /// Trajectory ids to compare on.
        #[arg(long)]
        test: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Stream the firmware's forecasts over trajectories as CSV, with optional fault injection.
    Run {
        /// The model blob.
        #[arg(long)]
        blob: PathBuf,
        /// Trajectory CSV (the sensor/actuator stream).
        #[arg(long)]
        data: PathBuf,
        /// Trajectory ids (default: all).
        #[arg(long)]
        test: Option<String>,
        /// Per-tick fault probabilities, e.g. `nan:0.01,drop:0.01,stuck:0.01,range:0.01,action:0.01`.
        #[arg(long)]
        inject: Option<String>,
        /// Seed of the fault injection.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Exit non-zero when more than this share of ticks fault (or when every tick does).
        #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
        max_fault_share: f64,
        /// Flash region size in bytes.
        #[arg(long, default_value_t = 8 << 20)]
        flash: usize,
        /// RAM budget in bytes.
        #[arg(long, default_value_t = 1 << 20)]
        ram: usize,
    },
    /// Close the loop: the firmware steps and acts on an environment, next to the f64
    /// reference agent and a random policy on the same episodes; report the mean returns.
    Control {
        /// The agent's blob (`pscm-train export --model AGENT_DIR`).
        #[arg(long)]
        blob: PathBuf,
        /// The environment and what it observes.
        #[command(flatten)]
        env: EnvArgs,
        /// The trained agent directory (`control --out`): the f64 reference. Without it the
        /// reference is the blob's own parameters in f64 arithmetic.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Episodes per controller.
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        /// Seed of the episodes' start states (and of the random policy and the faults).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Per-tick fault probabilities on the device, as `run` takes them.
        #[arg(long)]
        inject: Option<String>,
        /// Exit non-zero when the ratio is below this (or undefined).
        #[arg(long, allow_negative_numbers = true)]
        min_ratio: Option<f64>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Print no progress bar (it is also off when stderr is not a terminal).
        #[arg(long)]
        quiet: bool,
    },
    /// Build the Cortex-M firmware for a board with this blob and data, run it under QEMU,
    /// compare every state, action and forecast with the host core bit for bit, and report
    /// flash, RAM, stack and instructions; exit non-zero on a mismatch.
    Qemu {
        /// The model blob.
        #[arg(long)]
        blob: PathBuf,
        /// The board: stm32f405 (QEMU netduinoplus2), cortex-m7 (mps2-an500), nrf51 (microbit).
        #[arg(long)]
        board: String,
        /// Trajectory CSV; the first trajectory of `--test` is the input sequence.
        #[arg(long)]
        data: PathBuf,
        /// Trajectory ids (the first one is used).
        #[arg(long)]
        test: String,
        /// Steps to run (default 100, at most the trajectory's length less k: the k actions
        /// after the last step are the forecast's plan).
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Seconds QEMU may run.
        #[arg(long, default_value_t = 300)]
        timeout: u64,
        /// Where the firmware builds are cached (default: the workspace's target/cortex-m).
        #[arg(long)]
        build_dir: Option<PathBuf>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Drive the firmware with the synthetic system generated live, next to the f64 reference.
    Soak {
        /// The model blob.
        #[arg(long)]
        blob: PathBuf,
        /// The trained model folder (the f64 reference).
        #[arg(long)]
        model: PathBuf,
        /// Ticks to run.
        #[arg(long, default_value_t = 1_000_000)]
        ticks: u64,
        /// Seed of the actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Exit non-zero when more than this share of ticks fault (clean data: none should).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        max_fault_share: f64,
        /// Print no progress bar (it is also off when stderr is not a terminal).
        #[arg(long)]
        quiet: bool,
    },
}

/// `println!` that returns an error instead of panicking when stdout is closed (e.g. piped
/// into `head`); `main` turns a broken pipe into a quiet exit.
macro_rules! outln {
    ($($arg:tt)*) => {
        writeln!(std::io::stdout().lock(), $($arg)*)
    };
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        pscm_train::output::exit_with(&e);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Budget {
            blob,
            profile,
            profile_file,
            rate,
            with_forecast,
            json,
        } => {
            if !(rate > 0.0 && rate.is_finite()) {
                bail!(
                    "--rate {rate}: the control rate must be a positive number of ticks per second"
                );
            }
            let bytes = read(&blob)?;
            let budget =
                sim::budget(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", blob.display()))?;
            let mut list: Vec<Profile> = match &profile_file {
                Some(f) => serde_json::from_slice(&read(f)?)
                    .with_context(|| format!("{}: not a list of profiles", f.display()))?,
                None => profiles::builtin(),
            };
            if let Some(name) = &profile {
                list.retain(|p| &p.name == name);
                if list.is_empty() {
                    bail!(
                        "unknown profile `{name}`; known: {}",
                        profiles::builtin()
                            .iter()
                            .map(|p| p.name.clone())
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                }
            }
            let fits: Vec<sim::Fit> = list
                .iter()
                .map(|p| budget.on(p, rate, with_forecast))
                .collect();
            if json {
                outln!(
                    "{}",
                    serde_json::json!({ "budget": budget, "rate_hz": rate, "profiles": fits })
                )?;
                return Ok(());
            }
            let s = &budget.step;
            let f = &budget.forecast;
            outln!(
                "{}: flash {} B, RAM {} B (f32 state + scratch)",
                blob.display(),
                budget.flash,
                budget.ram
            )?;
            outln!(
                "{:<10}{:>12}{:>10}{:>8}{:>8}{:>10}{:>12}",
                "per",
                "mul-add",
                "add",
                "div",
                "sqrt",
                "sin/cos",
                "regen. freq"
            )?;
            outln!(
                "{:<10}{:>12}{:>10}{:>8}{:>8}{:>10}{:>12}",
                "step",
                s.mac(),
                s.add,
                s.div,
                s.sqrt,
                s.trig,
                budget.normals_step
            )?;
            outln!(
                "{:<10}{:>12}{:>10}{:>8}{:>8}{:>10}{:>12}",
                "forecast",
                f.mac(),
                f.add,
                f.div,
                f.sqrt,
                f.trig,
                budget.normals_forecast
            )?;
            if let Some(a) = &budget.act {
                outln!(
                    "{:<10}{:>12}{:>10}{:>8}{:>8}{:>10}{:>12}",
                    "act",
                    a.mac(),
                    a.add,
                    a.div,
                    a.sqrt,
                    a.trig,
                    0
                )?;
            }
            let act = if budget.act.is_some() {
                " and one act"
            } else {
                ""
            };
            outln!(
                "at {rate} Hz{}:",
                if with_forecast {
                    format!(", one step{act} and one forecast per tick")
                } else {
                    format!(", one step{act} per tick")
                }
            )?;
            outln!(
                "{:<16}{:>12}{:>10}{:>14}{:>11}{:>7}{:>7}",
                "profile",
                "µs/step",
                "µs/act",
                "µs/forecast",
                "CPU share",
                "flash",
                "RAM"
            )?;
            for fit in &fits {
                let yes = |b: bool| if b { "fits" } else { "NO" };
                outln!(
                    "{:<16}{:>12.1}{:>10}{:>14.1}{:>10.1}%{:>7}{:>7}",
                    fit.profile,
                    fit.step_us,
                    fit.act_us.map_or("-".into(), |a| format!("{a:.1}")),
                    fit.forecast_us,
                    100.0 * fit.cpu_share,
                    yes(fit.flash_fits),
                    yes(fit.ram_fits)
                )?;
            }
            Ok(())
        }
        Command::Conform {
            blob,
            model,
            data,
            test,
            json,
        } => {
            let bytes = read(&blob)?;
            let reference = Model::load(&model.join("model.json"))?;
            let ds = Dataset::load(&data)?;
            ds.check_dims(
                reference.dims.d_o,
                reference.dims.d_a,
                &format!("the model {}", model.display()),
            )?;
            let trajs = ds.select(&test)?;
            ds.check_min_len(
                &trajs,
                pscm_train::eval::BURN_IN + reference.dims.k,
                "conformance (burn-in 10 + k)",
            )?;
            let report =
                sim::conform(&bytes, &reference, &trajs).map_err(|e| anyhow::anyhow!("{e}"))?;
            if json {
                outln!("{}", serde_json::to_string(&report)?)?;
            } else {
                let row = |label: &str, v: &[f64], pct: bool| {
                    outln!(
                        "{label:<22}{}",
                        v.iter()
                            .map(|x| if pct {
                                format!("{:>10.4}", 100.0 * x)
                            } else {
                                format!("{x:>10.5}")
                            })
                            .collect::<String>()
                    )
                };
                outln!(
                    "{} ({} weights) against {} on {} steps",
                    blob.display(),
                    report.weights,
                    model.display(),
                    report.steps
                )?;
                outln!(
                    "{:<22}{}",
                    "horizon",
                    (1..=report.mse_reference.len())
                        .map(|h| format!("{h:>10}"))
                        .collect::<String>()
                )?;
                row("MSE f64 reference", &report.mse_reference, false)?;
                row("MSE device", &report.mse_device, false)?;
                row("relative change %", &report.mse_relative_change, true)?;
                outln!(
                    "state error (relative): max {:.3e}, mean {:.3e}; forecast difference max {:.3e}",
                    report.state_error_max,
                    report.state_error_mean,
                    report.forecast_error_max
                )?;
                outln!(
                    "tolerances: MSE change ≤ {} %, mean state error ≤ {:e} → {}",
                    100.0 * report.mse_tolerance,
                    report.state_tolerance,
                    if report.pass { "PASS" } else { "FAIL" }
                )?;
            }
            if !report.pass {
                std::process::exit(1);
            }
            Ok(())
        }
        Command::Run {
            blob,
            data,
            test,
            inject,
            seed,
            max_fault_share,
            flash,
            ram,
        } => {
            check_share(max_fault_share)?;
            let bytes = read(&blob)?;
            let flash = Flash::program(flash, &bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
            let ds = Dataset::load(&data)?;
            let trajs = match &test {
                Some(t) => ds.select(t)?,
                None => ds.trajectories.iter().collect(),
            };
            let rates = parse_faults(inject.as_deref())?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let out = std::io::stdout();
            let mut out = out.lock();
            let mut counts = std::collections::BTreeMap::<String, u64>::new();
            for t in trajs {
                let mut fw: Firmware<'_, f32> = Firmware::boot(flash.blob(), ram)
                    .map_err(|e| anyhow::anyhow!("firmware refuses to start: {e}"))?;
                let d = fw.model().dims();
                if (ds.d_o, ds.d_a) != (d.d_o, d.d_a) {
                    bail!(
                        "{}: d_o={}, d_a={}, the blob expects d_o={}, d_a={}",
                        data.display(),
                        ds.d_o,
                        ds.d_a,
                        d.d_o,
                        d.d_a
                    );
                }
                if counts.is_empty() {
                    let head: Vec<String> = (1..=d.k)
                        .flat_map(|h| (0..d.d_o).map(move |c| format!("h{h}_obs_{c}")))
                        .collect();
                    writeln!(out, "traj,t,status,{}", head.join(","))?;
                }
                let len = t.len(d.d_o);
                let mut stuck: Option<Vec<f32>> = None;
                let mut fc = vec![0.0f32; d.k * d.d_o];
                for i in 0..len {
                    let mut a: Vec<f32> = t.act[i * d.d_a..(i + 1) * d.d_a]
                        .iter()
                        .map(|&x| x as f32)
                        .collect();
                    let mut o: Vec<f32> = t.obs[i * d.d_o..(i + 1) * d.d_o]
                        .iter()
                        .map(|&x| x as f32)
                        .collect();
                    let mut drop = false;
                    for (kind, p) in &rates {
                        if rng.random::<f64>() < *p {
                            match kind.as_str() {
                                "nan" => o[0] = f32::NAN,
                                "drop" => drop = true,
                                "range" => o[0] = 1e6,
                                "action" => a[0] = f32::INFINITY,
                                "stuck" => stuck = Some(o.clone()),
                                _ => {}
                            }
                        }
                    }
                    if let Some(s) = &stuck {
                        o.clone_from(s);
                        if rng.random::<f64>() < 0.2 {
                            stuck = None;
                        }
                    }
                    let status = match fw.tick(&a, if drop { None } else { Some(&o) }) {
                        Ok(()) => "ok".to_string(),
                        Err(f) => f.kind().to_string(),
                    };
                    *counts.entry(status.clone()).or_default() += 1;
                    if i + d.k < len {
                        let plan: Vec<f32> = t.act[(i + 1) * d.d_a..(i + 1 + d.k) * d.d_a]
                            .iter()
                            .map(|&x| x as f32)
                            .collect();
                        fw.forecast(&plan, &mut fc)?;
                        let cells: Vec<String> = fc.iter().map(|v| format!("{v}")).collect();
                        writeln!(out, "{},{},{status},{}", t.id, i, cells.join(","))?;
                    } else {
                        writeln!(out, "{},{},{status}{}", t.id, i, ",".repeat(d.k * d.d_o))?;
                    }
                }
            }
            eprintln!(
                "ticks by status: {}",
                counts
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let ticks: u64 = counts.values().sum();
            let faults = ticks - counts.get("ok").copied().unwrap_or(0);
            verdict(sim::fault_verdict(faults, ticks, max_fault_share))
        }
        Command::Control {
            blob,
            env,
            model,
            episodes,
            seed,
            inject,
            min_ratio,
            json,
            quiet,
        } => control(ControlArgs {
            blob,
            env,
            model,
            episodes,
            seed,
            inject,
            min_ratio,
            json,
            quiet,
        }),
        Command::Qemu {
            blob,
            board,
            data,
            test,
            steps,
            timeout,
            build_dir,
            json,
        } => qemu_run(QemuArgs {
            blob,
            board,
            data,
            test,
            steps,
            timeout,
            build_dir,
            json,
        }),
        Command::Soak {
            blob,
            model,
            ticks,
            seed,
            max_fault_share,
            quiet,
        } => {
            check_share(max_fault_share)?;
            let bytes = read(&blob)?;
            let reference = Model::load(&model.join("model.json"))?;
            let start = std::time::Instant::now();
            let bar = indicatif::ProgressBar::new(ticks);
            if quiet {
                bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
            } else {
                bar.set_style(
                    indicatif::ProgressStyle::with_template(
                        "[{elapsed}] {bar:30} {pos}/{len} ticks (about {eta} left)",
                    )
                    .expect("a valid template"),
                );
            }
            let r = sim::soak(&bytes, &reference, ticks, seed, &|t| bar.set_position(t))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            bar.finish_and_clear();
            outln!(
                "{} ticks in {:.1} s: faults {} {:?}, plant restarts {}, non-finite {}, max ‖q‖ {:.4}, drift against f64: final {:.3e}, mean {:.3e}, max {:.3e} ({} ticks above 1e-3)",
                r.ticks,
                start.elapsed().as_secs_f64(),
                r.faults,
                r.fault_kinds,
                r.plant_restarts,
                r.non_finite,
                r.max_state_norm,
                r.final_drift,
                r.mean_drift,
                r.max_drift,
                r.ticks_above_1e_3
            )?;
            verdict(sim::fault_verdict(r.faults, r.ticks, max_fault_share))
        }
    }
}

/// The settings of `qemu`.
struct QemuArgs {
    blob: PathBuf,
    board: String,
    data: PathBuf,
    test: String,
    steps: usize,
    timeout: u64,
    build_dir: Option<PathBuf>,
    json: bool,
}

/// `qemu`: build, run, compare, report.
fn qemu_run(a: QemuArgs) -> Result<()> {
    use pscm_firmware_sim::qemu;
    let board = qemu::board(&a.board)?;
    let bytes = read(&a.blob)?;
    let header =
        pscm_core::blob::parse_header(&bytes).with_context(|| a.blob.display().to_string())?;
    let model = pscm_core::blob::load(&bytes).with_context(|| a.blob.display().to_string())?;
    qemu::check_fits(&board, &bytes).with_context(|| a.blob.display().to_string())?;
    let d = model.dims();
    let ds = Dataset::load(&a.data)?;
    ds.check_dims(d.d_o, d.d_a, &format!("the blob {}", a.blob.display()))?;
    let trajs = ds.select(&a.test)?;
    let t = trajs[0];
    let len = t.len(d.d_o);
    if a.steps == 0 || len <= d.k {
        bail!(
            "trajectory {} has {len} steps; the run needs --steps ≥ 1 and k = {} more for the forecast's plan",
            t.id,
            d.k
        );
    }
    let steps = a.steps.min(len - d.k);
    let fed = t.filter_input(d.d_o, header.increments);
    let f32s = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<f32>>();
    let input = qemu::Input {
        d_a: d.d_a,
        d_o: d.d_o,
        actions: f32s(&t.act[..steps * d.d_a]),
        fed: f32s(&fed.obs[..steps * d.d_o]),
        raw: f32s(&t.obs[..steps * d.d_o]),
        plan: f32s(&t.act[steps * d.d_a..(steps + d.k) * d.d_a]),
    };
    let host = qemu::host_outputs(&bytes, &input)?;
    let tools = qemu::Toolchain::find()?;
    let root = match &a.build_dir {
        Some(dir) => dir.clone(),
        None => std::env::var_os("CARGO_TARGET_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"))
            .join("cortex-m"),
    };
    let build_dir = root.join(board.name);
    let inputs = build_dir.join("inputs");
    std::fs::create_dir_all(&inputs)
        .with_context(|| format!("{}: cannot create", inputs.display()))?;
    let (blob_path, input_path) = (inputs.join("model.pscm"), inputs.join("input.bin"));
    // Rewritten only when changed, so cargo's cache holds across identical runs.
    for (path, content) in [(&blob_path, bytes.clone()), (&input_path, input.to_bytes())] {
        if std::fs::read(path).ok().as_deref() != Some(&content[..]) {
            pscm_train::output::write_atomic(path, &content)?;
        }
    }
    // A spinner on stderr (drawn only on a terminal): a first build for a board compiles
    // `core` and takes about a minute.
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    spinner.set_message(format!(
        "building the firmware for {} ({})",
        board.name, board.target
    ));
    let built = qemu::build(&tools, &board, &blob_path, &input_path, &build_dir);
    spinner.set_message(format!("running it under QEMU {}", board.machine));
    let ran = built.and_then(|elf| {
        let text = qemu::run(
            &tools,
            &board,
            &elf,
            std::time::Duration::from_secs(a.timeout),
        )?;
        Ok((elf, text))
    });
    spinner.finish_and_clear();
    let (elf, text) = ran?;
    let elf_bytes = read(&elf)?;
    let sizes = qemu::elf_sizes(&elf_bytes)?;
    let fw = qemu::parse(&text)?;
    let estimate = qemu::estimate(&board, &bytes)?;
    let report = qemu::compare(
        &board,
        &host,
        &fw,
        sizes,
        bytes.len(),
        model.parts().policy.is_some(),
        estimate,
    );
    if a.json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        outln!(
            "{} on {} ({}, {}), {} steps:",
            a.blob.display(),
            board.name,
            board.part,
            board.target,
            report.steps
        )?;
        outln!(
            "outputs: {} compared, {}",
            report.outputs,
            match report.first_mismatch {
                None => "bit-exact with the host core".to_string(),
                Some(i) => format!(
                    "first mismatch at output {i}, max |difference| {:.3e}",
                    report.max_abs_diff
                ),
            }
        )?;
        outln!(
            "flash {} B (blob {} B), RAM {} B static + {} B stack",
            report.flash_bytes,
            report.blob_bytes,
            report.ram_bytes,
            report.stack_bytes
        )?;
        outln!(
            "instructions: {:.0} per step (longest {:.0}), {:.0} per forecast{}",
            report.instructions_per_step,
            report.instructions_max_step,
            report.instructions_per_forecast,
            report
                .instructions_per_act
                .map_or(String::new(), |a| format!(", {a:.0} per act"))
        )?;
        outln!(
            "profile {} estimates {:.0} cycles per step ({:.2}× the instructions), {:.0} per forecast ({:.2}×)",
            report.profile,
            report.estimated_cycles_per_step,
            report.estimated_cycles_per_step / report.instructions_per_step,
            report.estimated_cycles_per_forecast,
            report.estimated_cycles_per_forecast / report.instructions_per_forecast
        )?;
    }
    if !report.bit_exact {
        bail!(
            "{} differs from the host core on {} (first at output {:?})",
            a.blob.display(),
            board.name,
            report.first_mismatch
        );
    }
    Ok(())
}

/// The settings of `control`.
struct ControlArgs {
    blob: PathBuf,
    env: EnvArgs,
    model: Option<PathBuf>,
    episodes: usize,
    seed: u64,
    inject: Option<String>,
    min_ratio: Option<f64>,
    json: bool,
    quiet: bool,
}

/// `control`: the device, the reference and the random policy on the same episodes.
fn control(a: ControlArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let rates = parse_faults(a.inject.as_deref())?;
    let bytes = read(&a.blob)?;
    let header =
        pscm_core::blob::parse_header(&bytes).with_context(|| a.blob.display().to_string())?;
    let loaded = pscm_core::blob::load(&bytes).with_context(|| a.blob.display().to_string())?;
    if loaded.parts().policy.is_none() {
        bail!("{}: {}", a.blob.display(), pscm_core::Error::NoPolicy);
    }
    let d = loaded.dims();
    let agent = match &a.model {
        Some(dir) => Some(Agent::load(dir)?),
        None => None,
    };
    let mut env = a.env.open()?;
    let spec = env.spec().clone();
    if (spec.obs_dim, spec.act_dim) != (d.d_o, d.d_a) {
        bail!(
            "{}: the blob takes d_o = {}, d_a = {}, but {} observes {} values (indices {:?}) and takes {} actions; choose the agent's --observe",
            a.blob.display(),
            d.d_o,
            d.d_a,
            spec.name,
            spec.obs_dim,
            env.observed(),
            spec.act_dim
        );
    }
    let device_agent = match &agent {
        Some(ag) => {
            if ag.file.env != a.env.env || ag.file.observe != env.observed() {
                bail!(
                    "{}: the agent was trained on {} observing {:?}, this run is {} observing {:?}",
                    ag.dir.display(),
                    ag.file.env,
                    ag.file.observe,
                    a.env.env,
                    env.observed()
                );
            }
            let (model, policy) = ag.for_device()?;
            if model.dims.p != d.p || model.dims.k != d.k {
                bail!(
                    "{} and {} are different models: p = {} and {}",
                    a.blob.display(),
                    ag.dir.display(),
                    d.p,
                    model.dims.p
                );
            }
            Some((model, policy))
        }
        None => None,
    };
    let bar = indicatif::ProgressBar::new(3 * a.episodes as u64);
    if a.quiet {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    } else {
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "[{elapsed}] {bar:30} {pos}/{len} episodes {msg}",
            )
            .expect("a valid template"),
        );
    }
    let n = a.episodes as u64;
    let mut status = BTreeMap::new();
    let mut run = |label: &str,
                   ctl: &mut dyn closed_loop::Controller,
                   faults: Option<&mut closed_loop::Faults>,
                   status: &mut BTreeMap<String, u64>|
     -> Result<Vec<f64>> {
        bar.set_message(label.to_string());
        let mut faults = faults;
        (0..n)
            .map(|i| {
                let r =
                    closed_loop::episode(&mut env, ctl, a.seed, i, faults.as_deref_mut(), status)
                        .with_context(|| format!("{label}, episode {i}"))?;
                bar.inc(1);
                Ok(r.ret)
            })
            .collect()
    };
    let mut device = closed_loop::FirmwareController {
        firmware: Firmware::<f32>::boot(&bytes, usize::MAX)
            .map_err(|e| anyhow::anyhow!("{}: {e}", a.blob.display()))?,
    };
    let mut faults = closed_loop::Faults::new(rates, a.seed);
    let device_returns = run("device (f32)", &mut device, Some(&mut faults), &mut status)?;
    let mut ignored = BTreeMap::new();
    let (reference_label, reference_returns) = match &device_agent {
        Some((model, policy)) => {
            let core = agent_core(model, policy)?;
            let filter = PscmState::new(model, policy.input.recent_observations() > 0)?;
            let mut ctl = closed_loop::ReferenceController {
                filter,
                agent: core,
            };
            let dir = a
                .model
                .as_ref()
                .map(|m| m.display().to_string())
                .unwrap_or_default();
            (
                format!("agent {dir}"),
                run("reference (f64)", &mut ctl, None, &mut ignored)?,
            )
        }
        None => {
            let mut ctl = closed_loop::FirmwareController {
                firmware: Firmware::<f64>::boot(&bytes, usize::MAX)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", a.blob.display()))?,
            };
            (
                "blob in f64".to_string(),
                run("reference (blob in f64)", &mut ctl, None, &mut ignored)?,
            )
        }
    };
    let mut random = closed_loop::RandomController::new(&spec.act_low, &spec.act_high, a.seed);
    let random_returns = run("random policy", &mut random, None, &mut ignored)?;
    bar.finish_and_clear();
    let weights = format!("{:?}", header.weights).to_lowercase();
    let report = closed_loop::report(
        &a.env.env,
        a.seed,
        &weights,
        &reference_label,
        [device_returns, reference_returns, random_returns],
        status,
    );
    if a.json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        outln!(
            "{} ({weights} weights) on {}, {} episodes from seed {}:",
            a.blob.display(),
            report.env,
            report.episodes,
            report.seed
        )?;
        let reference_row = format!("reference ({reference_label})");
        let w = reference_row.chars().count().max(14) + 2;
        outln!("{:<w$}{:>14}", "controller", "mean return")?;
        outln!("{:<w$}{:>14.2}", "device (f32)", report.return_mean)?;
        outln!(
            "{:<w$}{:>14.2}",
            reference_row,
            report.reference_return_mean
        )?;
        outln!("{:<w$}{:>14.2}", "random policy", report.random_return_mean)?;
        outln!(
            "ratio (device − random)/(reference − random): {}",
            report.ratio.map_or(
                "undefined (the reference does no better than random)".into(),
                |r| format!("{r:.4}")
            )
        )?;
        outln!(
            "device ticks by status: {}",
            report
                .ticks_by_status
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        )?;
    }
    if let Some(min) = a.min_ratio {
        match report.ratio {
            Some(r) if r >= min => {}
            Some(r) => bail!("ratio {r:.4} is below --min-ratio {min}"),
            None => bail!(
                "the ratio is undefined (the reference does no better than random), --min-ratio {min} cannot hold"
            ),
        }
    }
    Ok(())
}

/// Prints the summary line of [`sim::fault_verdict`] on stderr; a failed verdict is an error.
fn verdict(v: std::result::Result<String, String>) -> Result<()> {
    match v {
        Ok(line) => {
            eprintln!("{line}");
            Ok(())
        }
        Err(line) => bail!("{line}"),
    }
}

/// Checks a `--max-fault-share`.
fn check_share(share: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&share) {
        bail!("--max-fault-share {share}: must be a share of ticks in [0, 1]");
    }
    Ok(())
}

/// `nan:0.01,drop:0.02` → [("nan", 0.01), ("drop", 0.02)].
fn parse_faults(spec: Option<&str>) -> Result<Vec<(String, f64)>> {
    let Some(spec) = spec else {
        return Ok(Vec::new());
    };
    spec.split(',')
        .map(|part| {
            let (kind, p) = part
                .split_once(':')
                .with_context(|| format!("fault `{part}`: expected KIND:PROBABILITY"))?;
            if !["nan", "drop", "stuck", "range", "action"].contains(&kind) {
                bail!("unknown fault `{kind}`; known: nan, drop, stuck, range, action");
            }
            let p: f64 = p
                .parse()
                .with_context(|| format!("fault `{part}`: `{p}` is not a number"))?;
            if !(0.0..=1.0).contains(&p) {
                bail!("fault `{part}`: probability must be in [0, 1]");
            }
            Ok((kind.to_string(), p))
        })
        .collect()
}
