//! `pscm-train inspect`: a blob's header, dimensions, tensor sizes and RAM.

use super::outln;
use anyhow::{Context, Result};
use clap::Args;
use pscm_train::device::export::{Footprint, state_type};
use std::path::PathBuf;

/// Print a blob's header, dimensions and sizes.
#[derive(Args)]
pub struct InspectArgs {
    /// The blob file.
    blob: PathBuf,
}

/// Runs `inspect`.
pub fn run(a: InspectArgs) -> Result<()> {
    let bytes =
        std::fs::read(&a.blob).with_context(|| format!("{}: cannot read", a.blob.display()))?;
    let header =
        pscm_core::blob::parse_header(&bytes).with_context(|| format!("{}", a.blob.display()))?;
    let model = pscm_core::blob::load(&bytes).with_context(|| format!("{}", a.blob.display()))?;
    let d = model.dims();
    let freqs = if header.regenerated {
        "regenerated from the seed"
    } else {
        "stored"
    };
    outln!(
        "{}: pscm blob, format version {}, {:?} weights, frequencies {freqs}",
        a.blob.display(),
        header.version,
        header.weights
    )?;
    outln!(
        "bytes: {} (header 12, payload {}, CRC 4; CRC-32 {:#010x})",
        bytes.len(),
        header.payload_len,
        header.crc
    )?;
    outln!(
        "dims: d_o={} d_a={} k={} p={} p_o={} p_a={} p_fo={} p_fa={} p_xo={} p_xa={} p_oo={}",
        d.d_o,
        d.d_a,
        d.k,
        d.p,
        d.p_o,
        d.p_a,
        d.p_fo,
        d.p_fa,
        d.p_xo,
        d.p_xa,
        d.p_oo
    )?;
    let parts = model.parts();
    match &parts.bilinear {
        None => outln!("filter: kernel Bayes rule (λ = {})", parts.lambda)?,
        Some(b) => outln!(
            "filter: bilinear, rank {}, radius {}, factors {} bytes (no kernel-Bayes-rule tensors)",
            b.rank,
            b.radius,
            b.stored_bytes()
        )?,
    }
    let tensors = [
        ("w_ex", parts.w_ex),
        ("w_oo", parts.w_oo),
        ("u_xa", parts.u_xa),
        ("u_oo", parts.u_oo),
        ("u_xo", parts.u_xo),
        ("u_st", parts.u_st),
        ("w_h", parts.w_h),
    ];
    for (name, t) in tensors {
        outln!(
            "  {name:<11} {:>5}x{:<5} {:>8} bytes",
            t.rows,
            t.cols,
            t.stored_bytes()
        )?;
    }
    for (name, f) in [
        ("obs_map", parts.obs_map),
        ("act_map", parts.act_map),
        ("fut_act_map", parts.fut_act_map),
    ] {
        outln!(
            "  {name:<11} D={:<5} freqs {:>8} bytes, projection {:>8} bytes",
            f.num_freqs(),
            f.freqs.stored_bytes(),
            f.proj.stored_bytes()
        )?;
    }
    match &parts.linear {
        None => outln!("linear path: none")?,
        Some(l) => {
            outln!(
                "linear path: {} lags, {} form, w_lin {}x{} (f32) {} bytes",
                l.lags,
                if l.recursive.is_some() {
                    "recursive"
                } else {
                    "direct"
                },
                l.w.rows,
                l.w.cols,
                l.w.stored_bytes()
            )?;
            if let Some(f) = &l.recursive {
                outln!(
                    "  recursive map: history {}, {} step, input {}, D = {}, freqs {} bytes, U_r {}x{} (f32) {} bytes",
                    match l.form {
                        pscm_core::linear::StepForm::Levels => "levels",
                        pscm_core::linear::StepForm::Differences => "differences",
                    },
                    if l.affine { "control-affine" } else { "plain" },
                    f.input_dim(),
                    f.num_freqs(),
                    f.freqs.stored_bytes(),
                    f.proj.rows,
                    f.proj.cols,
                    f.proj.stored_bytes()
                )?;
            }
        }
    }
    match &parts.policy {
        None => outln!("policy: none (a forecasting model; `act` refuses it)")?,
        Some(p) => {
            let span = |t: &pscm_core::Tensor<'_>| -> String {
                (0..t.rows)
                    .map(|i| format!("{:.4}", t.get::<f64>(i)))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            outln!(
                "policy: input {:?} ({} values), {} hidden leaky-ReLU units (slope {}), {} actions, {} bytes",
                p.input,
                p.input_dim(&d),
                p.hidden(),
                p.leak,
                d.d_a,
                p.stored_bytes()
            )?;
            outln!(
                "  w1 {:>5}x{:<5} {:>8} bytes; w2 {:>5}x{:<5} {:>8} bytes",
                p.w1.rows,
                p.w1.cols,
                p.w1.stored_bytes(),
                p.w2.rows,
                p.w2.cols,
                p.w2.stored_bytes()
            )?;
            outln!(
                "  action bounds [{}] to [{}], log-std [{}]",
                span(&p.act_low),
                span(&p.act_high),
                span(&p.log_std)
            )?;
            match pscm_core::blob::environment(&bytes)? {
                Some(env) => outln!(
                    "  trained on {}, observing indices {:?}",
                    env.name,
                    (0..env.observed_len())
                        .filter_map(|i| env.observed(i))
                        .collect::<Vec<_>>()
                )?,
                None => outln!("  environment: not recorded (format 2)")?,
            }
        }
    }
    let fp = Footprint::of(bytes.len(), &model);
    outln!(
        "RAM: state {} B, step scratch {} B, {} = {} B",
        fp.state,
        fp.scratch,
        state_type(&model),
        fp.state_struct
    )?;
    Ok(())
}
