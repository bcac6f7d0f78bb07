//! `pscm-train`: fit, evaluate and benchmark predictive state controlled models. One module
//! per command in `cli/`.

mod cli;

use clap::{Parser, Subcommand};

/// Learn predictive state controlled models (PSCMs) from (action, observation) trajectories.
#[derive(Parser)]
#[command(name = "pscm-train", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate the synthetic benchmark, train joint and conditional PSCMs, compare with the
    /// reference models, print the table and write the report, plots and models.
    Demo(cli::demo::DemoArgs),
    /// Fit a PSCM on trajectories of a CSV and write model.json and config.json.
    Train(cli::train::TrainArgs),
    /// Search the PSCM settings on validation trajectories (optionally among those that fit
    /// an MCU profile); write the best model like `train`, and tune.csv.
    Tune(cli::tune::TuneCmdArgs),
    /// Evaluate a trained model on test trajectories (paper protocol), next to last-obs.
    Eval(cli::eval::EvalArgs),
    /// Train every known model (or those named) on one split and print the MSE table.
    Bench(cli::bench::BenchArgs),
    /// Export a trained model as a device blob; print the flash and RAM it needs.
    Export(cli::export::ExportArgs),
    /// Print a blob's header, dimensions and sizes.
    Inspect(cli::inspect::InspectArgs),
    /// Write a synthetic-system dataset as trajectory CSV.
    Generate(cli::generate::GenerateArgs),
    /// Replay a synthetic-system CSV through the generator from fitted start states and
    /// report the residual (how well the generator's equations match the data).
    SynthCheck(cli::synth_check::SynthCheckArgs),
    /// Redraw the plots of a `bench --plot DIR` folder from its `report.json` and
    /// `traces.csv` (no retraining).
    Plot(cli::plot::PlotArgs),
    /// Print summary statistics of a trajectory CSV (or of a selection of it).
    Summary(cli::summary::SummaryArgs),
    /// Run exploration episodes in an environment (built in, or Gymnasium through the
    /// adapter) and write them as trajectory CSV.
    Collect(cli::collect::CollectArgs),
    /// Train reactive policies over predictive states (RPSP) and finite-memory and GRU
    /// baselines with TRPO in an environment; report returns per iteration over seeds.
    Control(cli::control::ControlArgs),
    /// Measure steps per second of environments and the Gymnasium adapter's overhead.
    EnvBench(cli::env_bench::EnvBenchArgs),
}

fn main() {
    let result = match Cli::parse().command {
        Command::Demo(a) => cli::demo::run(a),
        Command::Train(a) => cli::train::run(a),
        Command::Tune(a) => cli::tune::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Export(a) => cli::export::run(a),
        Command::Inspect(a) => cli::inspect::run(a),
        Command::Generate(a) => cli::generate::run(a),
        Command::SynthCheck(a) => cli::synth_check::run(a),
        Command::Plot(a) => cli::plot::run(a),
        Command::Summary(a) => cli::summary::run(a),
        Command::Collect(a) => cli::collect::run(a),
        Command::Control(a) => cli::control::run(a),
        Command::EnvBench(a) => cli::env_bench::run(a),
    };
    if let Err(e) = result {
        pscm_train::output::exit_with(&e);
    }
}
