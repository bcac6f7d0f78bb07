//! The commands of `pscm-firmware-sim`, one module each, and what they share: printing that
//! survives a closed pipe, reading a file with its name in the error, the fault options.

pub mod budget;
pub mod conform;
pub mod control;
pub mod qemu;
pub mod run;
pub mod soak;

use anyhow::{Context, Result, bail};
use std::path::Path;

/// `println!` that returns an error instead of panicking when stdout is closed (e.g. piped
/// into `head`); `main` turns a broken pipe into a quiet exit.
macro_rules! outln {
    ($($arg:tt)*) => {
        writeln!(std::io::stdout().lock(), $($arg)*)
    };
}
pub(crate) use outln;

/// The bytes of `path`, or an error naming it.
pub fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))
}

/// Prints the summary line of [`sim::fault_verdict`] on stderr; a failed verdict is an error.
pub fn verdict(v: std::result::Result<String, String>) -> Result<()> {
    match v {
        Ok(line) => {
            eprintln!("{line}");
            Ok(())
        }
        Err(line) => bail!("{line}"),
    }
}

/// Checks a `--max-fault-share`.
pub fn check_share(share: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&share) {
        bail!("--max-fault-share {share}: must be a share of ticks in [0, 1]");
    }
    Ok(())
}

/// `nan:0.01,drop:0.02` → [("nan", 0.01), ("drop", 0.02)].
pub fn parse_faults(spec: Option<&str>) -> Result<Vec<(String, f64)>> {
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
