//! Replays the committed, minimised fuzz corpus (`fuzz/corpus/<target>/`) through the
//! harnesses the cargo-fuzz targets run: every input that libFuzzer kept must still pass.

use std::path::Path;

fn replay(target: &str, harness: fn(&[u8])) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/corpus")
        .join(target);
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        let run = std::panic::catch_unwind(|| harness(&bytes));
        assert!(run.is_ok(), "{target}: {} panicked", path.display());
        n += 1;
    }
    // A corpus that vanished must not pass as an empty replay.
    assert!(
        n >= 3,
        "{target}: only {n} corpus inputs in {}",
        dir.display()
    );
}

#[test]
fn blob_corpus() {
    replay("blob", pscm_tests::fuzz::blob_then_filter);
}

#[test]
fn csv_corpus() {
    replay("csv", pscm_tests::fuzz::csv_loader);
}

#[test]
fn firmware_tick_corpus() {
    replay("firmware_tick", pscm_tests::fuzz::firmware_tick);
}
