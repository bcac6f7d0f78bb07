//! pscm-core as a crate a firmware author picks up: its own tests build the core alone, and
//! what it packages holds what its documentation's example runs.

use std::path::Path;
use std::process::Command;

/// The workspace's `cargo metadata` (no dependencies resolved beyond the lock).
fn metadata() -> serde_json::Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
    let o = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--locked", "--no-deps"])
        .arg("--manifest-path")
        .arg(&manifest)
        .output()
        .expect("cargo runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("cargo metadata prints JSON")
}

/// `cargo test -p pscm-core` builds the core, its specs' example and its benches with no crate
/// of the host side: none of its dependencies, dev-dependencies included, is the trainer, the
/// firmware simulator or faer; its only path dependency is itself (for the `host` feature in
/// its tests).
#[test]
fn pscm_core_tests_build_no_host_crate() {
    let meta = metadata();
    let core = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "pscm-core")
        .expect("pscm-core is a workspace member");
    let deps = core["dependencies"].as_array().unwrap();
    let names: Vec<&str> = deps.iter().filter_map(|d| d["name"].as_str()).collect();
    for host in ["pscm-train", "pscm-firmware-sim", "pscm-tests", "faer"] {
        assert!(
            !names.contains(&host),
            "pscm-core depends on {host}: {names:?}"
        );
    }
    for d in deps.iter().filter(|d| d["path"].is_string()) {
        assert_eq!(
            d["name"], "pscm-core",
            "a path dependency of pscm-core: {d}"
        );
        assert_eq!(d["kind"], "dev", "{d}");
    }
    for field in ["description", "license", "readme", "rust_version"] {
        assert!(
            core[field].is_string(),
            "pscm-core's manifest has no {field}"
        );
    }
    assert!(!core["keywords"].as_array().unwrap().is_empty());
    assert!(!core["categories"].as_array().unwrap().is_empty());
}

/// The crate's documentation is its README, whose firmware loop (a doctest) loads
/// `golden/agent.pscm`: the file the package includes and the smoke firmware embeds.
#[test]
fn the_crate_example_runs_the_golden_blob_the_package_ships() {
    let core = Path::new(env!("CARGO_MANIFEST_DIR")).join("../pscm-core");
    let lib = std::fs::read_to_string(core.join("src/lib.rs")).unwrap();
    assert!(lib.starts_with("#![doc = include_str!(\"../README.md\")]"));
    let readme = std::fs::read_to_string(core.join("README.md")).unwrap();
    assert!(readme.contains("```rust\n") && readme.contains("/golden/agent.pscm"));
    let manifest = std::fs::read_to_string(core.join("Cargo.toml")).unwrap();
    assert!(
        manifest.contains("\"golden/agent.pscm\""),
        "Cargo.toml's include"
    );
    let blob = std::fs::read(core.join("golden/agent.pscm")).unwrap();
    let model = pscm_core::blob::load(&blob).unwrap();
    let d = model.dims();
    // The README's capacities and buffers.
    assert!(d.max_vector() <= 16 && model.step_scratch() <= 1024);
    assert_eq!((d.d_o, d.d_a, d.k), (1, 1, 4));
    assert_eq!(pscm_core::policy::recent_len(&model), 2);
}
