//! `pscm-train export`: write a device blob of a saved model — or of an agent, its policy
//! included — print its flash and RAM, and optionally compare the device path with the f64
//! reference before anything is written.

use super::{load, outln};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_core::blob::WeightType;
use pscm_train::control::agent::Agent;
use pscm_train::device::export::{self, Footprint, state_type};
use pscm_train::eval::protocol::{DeviceModel, Protocol, state_error};
use pscm_train::fit::config::BURN_IN;
use pscm_train::fit::model::Model;
use pscm_train::output::{check_out_file, write_atomic};
use std::path::PathBuf;

/// Weight storage of an exported blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum WeightArg {
    /// 32-bit floats.
    F32,
    /// 16-bit integers, one f32 scale per row.
    I16,
    /// 8-bit integers, one f32 scale per row.
    I8,
    /// i16's bytes, run by the integer path: the device sums the products over the weights
    /// in integers (no float multiply-add per term; for cores without a float unit).
    Q15,
}

impl WeightArg {
    /// The blob's weight type.
    pub fn kind(self) -> WeightType {
        match self {
            WeightArg::F32 => WeightType::F32,
            WeightArg::I16 => WeightType::I16,
            WeightArg::I8 => WeightType::I8,
            WeightArg::Q15 => WeightType::Q15,
        }
    }
}

/// Export a trained model as a device blob; print the flash and RAM it needs.
#[derive(Args)]
pub struct ExportArgs {
    /// Model folder written by `train`, or an agent folder written by `control --out` (its
    /// `policy.json` goes into the blob's policy section).
    #[arg(long)]
    model: PathBuf,
    /// Weight storage: f32, or i16/i8 with a symmetric per-row scale, or q15 (i16's bytes,
    /// summed in integers on the device).
    #[arg(long, value_enum, default_value_t = WeightArg::F32)]
    weights: WeightArg,
    /// Leave the random frequencies out: the device regenerates them from the seed.
    #[arg(long)]
    regenerate_features: bool,
    /// Output blob file.
    #[arg(long)]
    out: PathBuf,
    /// Also run the f32 device path against the f64 reference on these trajectories (before
    /// the blob is written: a failed check writes nothing).
    #[arg(long, requires = "check_test")]
    check_data: Option<PathBuf>,
    /// Trajectory ids of `--check-data` to compare on.
    #[arg(long, requires = "check_data")]
    check_test: Option<String>,
}

/// Runs `export`.
pub fn run(a: ExportArgs) -> Result<()> {
    check_out_file(&a.out)?;
    let agent = if Agent::is_agent_dir(&a.model) {
        Some(Agent::load(&a.model)?)
    } else {
        None
    };
    let device_agent = match &agent {
        Some(agent) => Some(agent.for_device()?),
        None => None,
    };
    let loaded_model;
    let m: &Model = match &device_agent {
        Some((model, _)) => model,
        None => {
            loaded_model = Model::load(&a.model.join("model.json"))?;
            &loaded_model
        }
    };
    let check = match (&a.check_data, &a.check_test) {
        (Some(path), Some(ids)) => {
            let ds = load(path)?;
            ds.check_dims(
                m.dims.d_o,
                m.dims.d_a,
                &format!("the model {}", a.model.display()),
            )?;
            Some((ds, ids.clone()))
        }
        _ => None,
    };
    if a.regenerate_features && m.has_trained_freqs() {
        bail!(
            "{}: its frequencies are not the seed's Gaussian draws (refined by `--refine-scope \
             all`, or `--orthogonal-features`), so a device cannot regenerate them: export \
             without --regenerate-features (the blob then stores them), or train with \
             `--refine-scope filter` and Gaussian features, which leave them the seed's",
            a.model.display()
        );
    }
    let bytes = match (&device_agent, &agent) {
        (Some((_, policy)), Some(agent)) => export::to_agent_blob(
            m,
            policy,
            Some(agent.environment()),
            a.weights.kind(),
            a.regenerate_features,
        ),
        _ => export::to_blob(m, a.weights.kind(), a.regenerate_features),
    }
    .context("encoding the blob")?;
    let device = DeviceModel { blob: bytes };
    let loaded = pscm_core::blob::load(&device.blob).context("the exported blob does not load")?;
    let fp = Footprint::of(device.blob.len(), &loaded);
    // The comparison runs before the blob is written.
    let comparison = match &check {
        Some((ds, ids)) => {
            let test = ds.select(ids)?;
            let protocol = Protocol::for_model(m);
            ds.check_min_len(
                &test,
                BURN_IN + protocol.k,
                "the device check (burn-in 10 + k)",
            )?;
            let reference = protocol.mse(m, &test)?;
            let dev = protocol.mse(&device, &test)?;
            let (worst, mean) = state_error(m, &device, &test)?;
            Some((reference, dev, worst, mean))
        }
        None => None,
    };
    write_atomic(&a.out, &device.blob)?;
    let freqs = if a.regenerate_features {
        "regenerated"
    } else {
        "stored"
    };
    outln!(
        "wrote {} ({:?} weights, frequencies {freqs})",
        a.out.display(),
        a.weights.kind()
    )?;
    outln!("flash: {} bytes", fp.flash)?;
    outln!(
        "RAM:   {} bytes state q + {} bytes step scratch; {} = {} bytes; stack during a step or forecast ≤ {} bytes",
        fp.state,
        fp.scratch,
        state_type(&loaded),
        fp.state_struct,
        fp.stack
    )?;
    if let (Some(agent), Some(p)) = (&agent, loaded.parts().policy) {
        outln!(
            "policy: {} agent for {}, input {:?} ({} values), {} hidden units, {} actions, {} bytes",
            agent.file.method,
            agent.file.env,
            p.input,
            p.input_dim(&loaded.dims()),
            p.hidden(),
            loaded.dims().d_a,
            p.stored_bytes()
        )?;
    }
    if let Some((reference, dev, worst, mean)) = comparison {
        let k = m.dims.k;
        let row = |label: &str, v: &[f64]| {
            outln!(
                "{label:<22}{}",
                v.iter().map(|x| format!("{x:>10.5}")).collect::<String>()
            )
        };
        outln!(
            "{:<22}{}",
            "horizon",
            (1..=k).map(|h| format!("{h:>10}")).collect::<String>()
        )?;
        row("MSE f64 reference", &reference)?;
        // The device computes in f32 whatever its weights are stored as.
        row(&format!("MSE device (f32, {:?})", a.weights.kind()), &dev)?;
        let change: Vec<f64> = reference
            .iter()
            .zip(&dev)
            .map(|(r, d)| 100.0 * (d - r) / r)
            .collect();
        row("relative change %", &change)?;
        outln!("state error |q_dev - q_ref|/|q_ref|: max {worst:.3e}, mean {mean:.3e}")?;
    }
    Ok(())
}
