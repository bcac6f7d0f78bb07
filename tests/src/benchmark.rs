//! The benchmark data of the paper's authors (`../shared/data/`, beside the repository in CI;
//! a user's clone does not have it). A test that needs it asks [`benchmark`]: without the
//! data it is skipped with a one-line message — except under `CI=true`, where the data must
//! be there and its absence fails the test.

use pscm_train::data::Dataset;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where the benchmark data is looked for: `PSCM_BENCHMARK_DATA`, else `shared/data` beside
/// the repository's folder.
pub fn data_dir() -> PathBuf {
    std::env::var_os("PSCM_BENCHMARK_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"))
}

/// The benchmark files `names`, loaded from [`data_dir`]; `None` (after a one-line message on
/// stderr naming `test`) when one is absent outside CI. Panics under `CI=true` when one is
/// absent, and on a file that is present but does not load.
pub fn benchmark<const N: usize>(test: &str, names: [&str; N]) -> Option<[Dataset; N]> {
    let ci = std::env::var("CI").as_deref() == Ok("true");
    match load_from(&data_dir(), names, ci) {
        Ok(sets) => Some(sets),
        Err(missing) => {
            // Straight to stderr, not `eprintln!`: the test harness captures the print
            // macros of a passing test, and a skip must be seen.
            let _ = writeln!(
                std::io::stderr(),
                "skipping {test}: needs the benchmark data, {} not found (set PSCM_BENCHMARK_DATA)",
                missing.display()
            );
            None
        }
    }
}

/// The files `names` of `dir`, or the first one missing; under `ci` a missing one panics.
fn load_from<const N: usize>(
    dir: &Path,
    names: [&str; N],
    ci: bool,
) -> Result<[Dataset; N], PathBuf> {
    if let Some(missing) = names.iter().map(|n| dir.join(n)).find(|p| !p.is_file()) {
        if ci {
            panic!(
                "CI=true and the benchmark data is missing: {} (shared/ beside the repository)",
                missing.display()
            );
        }
        return Err(missing);
    }
    Ok(names.map(|n| {
        let path = dir.join(n);
        Dataset::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_data_is_a_skip_outside_ci_and_a_failure_in_it() {
        let dir = tempfile_dir();
        std::fs::write(
            dir.join("a.csv"),
            "traj,obs_0,act_0\n0,1.0,0.5\n0,2.0,0.5\n",
        )
        .unwrap();
        let [a] = load_from(&dir, ["a.csv"], true).unwrap();
        assert_eq!(a.trajectories.len(), 1);
        assert_eq!(
            load_from(&dir, ["a.csv", "b.csv"], false).err(),
            Some(dir.join("b.csv"))
        );
        let ci = std::panic::catch_unwind(|| load_from(&dir, ["b.csv"], true));
        assert!(ci.is_err(), "under CI=true a missing file fails");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A fresh folder under the system's temporary one (this crate has no tempfile).
    fn tempfile_dir() -> PathBuf {
        let dir = std::env::temp_dir().join(format!("pscm-benchmark-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
