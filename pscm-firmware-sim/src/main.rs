//! `pscm-firmware-sim`: budget, conformance, streams, soaks, closed-loop control and the
//! Cortex-M conformance under QEMU of the device path (one module per command in `cli/`).

mod cli;

use clap::{Parser, Subcommand};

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
    Budget(cli::budget::BudgetArgs),
    /// Run the device path and the f64 reference side by side; exit non-zero on failure.
    Conform(cli::conform::ConformArgs),
    /// Stream the firmware's forecasts over trajectories as CSV, with optional fault injection.
    Run(cli::run::RunArgs),
    /// Close the loop: the firmware steps and acts on an environment, next to the f64
    /// reference agent and a random policy on the same episodes; report the mean returns.
    Control(cli::control::ControlArgs),
    /// Build the Cortex-M firmware for a board with this blob and data, run it under QEMU,
    /// compare every state, action and forecast with the host core bit for bit, and report
    /// flash, RAM, stack and instructions; exit non-zero on a mismatch.
    Qemu(cli::qemu::QemuArgs),
    /// Drive the firmware with the synthetic system generated live, next to the f64 reference.
    Soak(cli::soak::SoakArgs),
}

fn main() {
    let result = match Cli::parse().command {
        Command::Budget(a) => cli::budget::run(a),
        Command::Conform(a) => cli::conform::run(a),
        Command::Run(a) => cli::run::run(a),
        Command::Control(a) => cli::control::run(a),
        Command::Qemu(a) => cli::qemu::run(a),
        Command::Soak(a) => cli::soak::run(a),
    };
    if let Err(e) = result {
        pscm_train::output::exit_with(&e);
    }
}
