//! The benchmark data of the paper's authors (`../shared/data/`, beside the repository in CI;
//! a user's clone does not have it). A test that needs it asks [`benchmark`]: without the
//! data it is skipped with a one-line message — except under `CI=true`, where the data must
//! be there and its absence fails the test.

use pscm_train::data::Dataset;
use std::io::Write;
use std::path::PathBuf;

/// Where the benchmark data is looked for: `PSCM_BENCHMARK_DATA`, else `shared/data` beside
/// the repository's folder.
pub fn data_dir() -> PathBuf {
    std::env::var_os("PSCM_BENCHMARK_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data")
        })
}

/// The benchmark files `names`, loaded; `None` (after a one-line message on stderr naming
/// `test`) when one is absent outside CI. Panics under `CI=true` when one is absent, and on a
/// file that is present but does not load.
pub fn benchmark<const N: usize>(test: &str, names: [&str; N]) -> Option<[Dataset; N]> {
    let dir = data_dir();
    if let Some(missing) = names.iter().map(|n| dir.join(n)).find(|p| !p.is_file()) {
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!(
                "CI=true and the benchmark data is missing: {} (shared/ beside the repository)",
                missing.display()
            );
        }
        // Straight to stderr, not `eprintln!`: the test harness captures the print macros of
        // a passing test, and a skip must be seen.
        let _ = writeln!(
            std::io::stderr(),
            "skipping {test}: needs the benchmark data, {} not found (set PSCM_BENCHMARK_DATA)",
            missing.display()
        );
        return None;
    }
    Some(names.map(|n| {
        let path = dir.join(n);
        Dataset::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }))
}
