//! `pscm-firmware-sim run`: stream the firmware's forecasts over trajectories as CSV, with
//! optional fault injection.

use super::{check_share, parse_faults, read, verdict};
use anyhow::{Result, bail};
use clap::Args;
use pscm_firmware_sim::firmware::{Firmware, Flash};
use pscm_firmware_sim::sim;
use pscm_train::data::Dataset;
use rand::{Rng, SeedableRng};
use std::io::Write;
use std::path::PathBuf;

/// Stream the firmware's forecasts over trajectories as CSV, with optional fault injection.
#[derive(Args)]
pub struct RunArgs {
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
}

/// Runs `run`.
pub fn run(a: RunArgs) -> Result<()> {
    let RunArgs {
        blob,
        data,
        test,
        inject,
        seed,
        max_fault_share,
        flash,
        ram,
    } = a;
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
