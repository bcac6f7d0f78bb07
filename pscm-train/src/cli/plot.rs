//! `pscm-train plot`: redraw a `bench --plot` folder from its `report.json` and `traces.csv`;
//! and the plot files `bench` and `demo` write.

use anyhow::{Context, Result};
use clap::Args;
use pscm_train::eval::plot::{self, TracePanel};
use pscm_train::eval::report::Report;
use pscm_train::output::write_dir;
use std::path::PathBuf;

/// Redraw the plots of a `bench --plot DIR` folder (no retraining).
#[derive(Args)]
pub struct PlotArgs {
    /// The folder `bench --plot` wrote.
    #[arg(long)]
    dir: PathBuf,
}

/// Runs `plot`.
pub fn run(a: PlotArgs) -> Result<()> {
    let read = |name: &str| {
        let path = a.dir.join(name);
        std::fs::read_to_string(&path).with_context(|| format!("{}: cannot read", path.display()))
    };
    let report: Report = serde_json::from_str(&read("report.json")?).with_context(|| {
        format!(
            "{}: not a bench report",
            a.dir.join("report.json").display()
        )
    })?;
    let panels = plot::traces_from_csv(&read("traces.csv")?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.dir.join("traces.csv").display()))?;
    write_dir(&a.dir, &bench_plot_files(&report, &panels)?)?;
    eprintln!("wrote {}", a.dir.display());
    Ok(())
}

/// The names [`bench_plot_files`] writes.
pub const BENCH_PLOT_FILES: [&str; 5] = [
    "mse.png",
    "mse.csv",
    "report.json",
    "traces.png",
    "traces.csv",
];

/// The benchmark's plots and their data: `mse.png`, `mse.csv`, `report.json`, `traces.png`,
/// `traces.csv`.
pub fn bench_plot_files(report: &Report, panels: &[TracePanel]) -> Result<Vec<(PathBuf, Vec<u8>)>> {
    let seeds = report
        .seeds
        .as_ref()
        .map(|s| format!(", seeds {}–{} (bars: min–max)", s[0], s[s.len() - 1]))
        .unwrap_or_default();
    let title = format!("MSE against horizon{seeds}");
    let mse =
        plot::mse_vs_horizon_png(report, &title).map_err(|e| anyhow::anyhow!("MSE plot: {e}"))?;
    let traces = plot::traces_png(panels, 2).map_err(|e| anyhow::anyhow!("trace plot: {e}"))?;
    Ok(vec![
        ("mse.png".into(), mse),
        ("mse.csv".into(), plot::mse_csv(report).into_bytes()),
        (
            "report.json".into(),
            serde_json::to_string_pretty(report)?.into_bytes(),
        ),
        ("traces.png".into(), traces),
        ("traces.csv".into(), plot::traces_csv(panels).into_bytes()),
    ])
}
