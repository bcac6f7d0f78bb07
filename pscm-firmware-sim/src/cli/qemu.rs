//! `pscm-firmware-sim qemu`: build the Cortex-M firmware for a board with this blob and data,
//! run it under QEMU, compare every state, action and forecast with the host core bit for bit,
//! and report flash, RAM, stack and instructions; exit non-zero on a mismatch.

use super::{outln, read};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_train::data::Dataset;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Build the Cortex-M firmware for a board with this blob and data, run it under QEMU,
/// compare every state, action and forecast with the host core bit for bit, and report
/// flash, RAM, stack and instructions; exit non-zero on a mismatch.
#[derive(Args)]
pub struct QemuArgs {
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
}

/// `qemu`: build, run, compare, report.
pub fn run(a: QemuArgs) -> Result<()> {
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
            "where they go: features {:.0} and filter update {:.0} of a step; features {:.0} and readout {:.0} of the forecast",
            report.instructions_features_per_step,
            report.instructions_per_step - report.instructions_features_per_step,
            report.instructions_features_per_forecast,
            report.instructions_per_forecast - report.instructions_features_per_forecast
        )?;
        let ph = &report.instructions_phases_per_step;
        outln!(
            "a step's parts: features {:.0}, extended state {:.0}, covariance {:.0}, solve {:.0}, new state {:.0}",
            ph.features,
            ph.extended_state,
            ph.covariance,
            ph.solve,
            ph.new_state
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
