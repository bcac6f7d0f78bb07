//! `pscm-firmware-sim qemu`: the Cortex-M firmware on every board, for a small synth model in
//! f32, i16 and i8, the same with a linear path (format 4), and for an agent's blob (states, actions and the forecast), bit for bit
//! against the host core; a blob too large for the board is refused before anything is built.
//!
//! Needs Debian's rustc-web, rust-web-src and qemu-system-arm (`scripts/test-tools` installs
//! them). Without them the tests say so and pass — except under `CI=true`, where they fail.

use pscm_core::blob::WeightType;
use pscm_train::data::synth::{SynthConfig, generate};
use pscm_train::device::export::to_blob;
use pscm_train::fit::config::Config;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pscm-firmware-sim"))
        .args(args)
        .output()
        .expect("the binary runs")
}

/// True when the tools are here; false (after saying why) when they are not and this is not
/// CI; a failure under CI=true.
fn tools_present() -> bool {
    match pscm_firmware_sim::qemu::Toolchain::find() {
        Ok(_) => true,
        Err(e) if std::env::var("CI").as_deref() == Ok("true") => {
            panic!("CI=true and the Cortex-M tools are missing: {e:#}")
        }
        Err(e) => {
            // Straight to stderr: the harness would capture `eprintln!` of a passing test.
            let _ = writeln!(std::io::stderr(), "skipping the QEMU conformance: {e:#}");
            false
        }
    }
}

/// Synth data, a small model's blobs in the three weight types, and an agent's blob (the smoke
/// firmware's: i16, frequencies regenerated, a policy over the state and two observations).
struct Fixture {
    dir: tempfile::TempDir,
    data: PathBuf,
    blobs: Vec<(WeightType, PathBuf)>,
    agent: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let ds = generate(&SynthConfig {
            trajectories: 6,
            steps: 60,
            seed: 3,
            ..Default::default()
        });
        let cfg = Config {
            num_freqs: 24,
            p: 5,
            past: 6,
            horizon: 4,
            ..Config::default()
        };
        let model =
            pscm_train::fit::two_stage::fit(&ds.select("0-3").unwrap(), 1, 1, &cfg, &|_| {})
                .unwrap();
        let data = dir.path().join("d.csv");
        std::fs::write(&data, ds.to_csv()).unwrap();
        let mut blobs: Vec<(WeightType, PathBuf)> = [
            WeightType::F32,
            WeightType::I16,
            WeightType::Q15,
            WeightType::I8,
        ]
        .into_iter()
        .map(|w| {
            let p = dir.path().join(format!("m-{w:?}.pscm"));
            std::fs::write(&p, to_blob(&model, w, false).unwrap()).unwrap();
            (w, p)
        })
        .collect();
        // The same model with a linear path of 3 lags (format 4; its history in the state).
        let linear_cfg = Config {
            linear: Some(pscm_train::fit::config::LinearConfig {
                lags: 3,
                lambda: 1e-3,
                recursive: None,
            }),
            ..cfg.clone()
        };
        let linear =
            pscm_train::fit::two_stage::fit(&ds.select("0-3").unwrap(), 1, 1, &linear_cfg, &|_| {})
                .unwrap();
        let p = dir.path().join("m-linear-I8.pscm");
        let bytes = to_blob(&linear, WeightType::I8, false).unwrap();
        assert_eq!(pscm_core::blob::parse_header(&bytes).unwrap().version, 4);
        std::fs::write(&p, bytes).unwrap();
        blobs.push((WeightType::I8, p));
        // With the recursive form seeing the history's differences (format 6; its map's
        // frequencies regenerated on the device, its rollout in every forecast).
        let recursive_cfg = Config {
            linear: Some(pscm_train::fit::config::LinearConfig {
                lags: 2,
                lambda: 1e-3,
                recursive: Some(pscm_train::fit::config::RecursiveConfig {
                    form: Some(pscm_core::linear::StepForm::Differences),
                    affine: Some(false),
                    ..pscm_train::fit::config::RecursiveConfig::new(16)
                }),
            }),
            ..cfg.clone()
        };
        let recursive = pscm_train::fit::two_stage::fit(
            &ds.select("0-3").unwrap(),
            1,
            1,
            &recursive_cfg,
            &|_| {},
        )
        .unwrap();
        let p = dir.path().join("m-recursive-F32.pscm");
        let bytes = to_blob(&recursive, WeightType::F32, true).unwrap();
        assert_eq!(pscm_core::blob::parse_header(&bytes).unwrap().version, 6);
        std::fs::write(&p, bytes).unwrap();
        blobs.push((WeightType::F32, p));
        // Its step control-affine (format 7: the map's projection (1 + L·d_a)-fold, the
        // actions' terms after the map in every rollout step).
        let affine_cfg = Config {
            linear: Some(pscm_train::fit::config::LinearConfig {
                lags: 2,
                lambda: 1e-3,
                recursive: Some(pscm_train::fit::config::RecursiveConfig {
                    form: Some(pscm_core::linear::StepForm::Differences),
                    affine: Some(true),
                    ..pscm_train::fit::config::RecursiveConfig::new(16)
                }),
            }),
            ..cfg.clone()
        };
        let affine =
            pscm_train::fit::two_stage::fit(&ds.select("0-3").unwrap(), 1, 1, &affine_cfg, &|_| {})
                .unwrap();
        let p = dir.path().join("m-affine-F32.pscm");
        let bytes = to_blob(&affine, WeightType::F32, true).unwrap();
        assert_eq!(pscm_core::blob::parse_header(&bytes).unwrap().version, 7);
        std::fs::write(&p, bytes).unwrap();
        blobs.push((WeightType::F32, p));
        // The bilinear filter (format 8: its factors in place of kernel Bayes rule's tensors,
        // no solve in the step).
        let bilinear_cfg = Config {
            bilinear: Some(pscm_train::fit::config::BilinearConfig { rank: 7 }),
            ..cfg
        };
        let bilinear = pscm_train::fit::two_stage::fit(
            &ds.select("0-3").unwrap(),
            1,
            1,
            &bilinear_cfg,
            &|_| {},
        )
        .unwrap();
        let p = dir.path().join("m-bilinear-F32.pscm");
        let bytes = to_blob(&bilinear, WeightType::F32, false).unwrap();
        assert_eq!(pscm_core::blob::parse_header(&bytes).unwrap().version, 8);
        std::fs::write(&p, bytes).unwrap();
        blobs.push((WeightType::F32, p));
        let agent = Path::new(env!("CARGO_MANIFEST_DIR")).join("../pscm-core/golden/agent.pscm");
        Fixture {
            data,
            blobs,
            agent,
            dir,
        }
    })
}

fn qemu_json(blob: &Path, board: &str, data: &Path) -> serde_json::Value {
    let o = run(&[
        "qemu",
        "--blob",
        blob.to_str().unwrap(),
        "--board",
        board,
        "--data",
        data.to_str().unwrap(),
        "--test",
        "5",
        "--steps",
        "30",
        "--json",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{board}: {err}");
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{board}: {e}: {err}"))
}

fn conforms_on(board: &str, target: &str) {
    if !tools_present() {
        return;
    }
    let f = fixture();
    for (w, blob) in &f.blobs {
        let r = qemu_json(blob, board, &f.data);
        assert_eq!(r["board"], board);
        assert_eq!(r["target"], target);
        assert_eq!(r["bit_exact"], true, "{w:?}: {r}");
        assert_eq!(r["max_abs_diff"], 0.0, "{w:?}: {r}");
        assert_eq!(r["steps"], 30);
        // 30 states of p = 5 and a forecast of k = 4.
        assert_eq!(r["outputs"], 30 * 5 + 4);
        let blob_len = std::fs::metadata(blob).unwrap().len();
        let flash = r["flash_bytes"].as_u64().unwrap();
        assert!(flash > blob_len && flash < blob_len + 200_000, "{r}");
        let stack = r["stack_bytes"].as_u64().unwrap();
        assert!((1000..16_384).contains(&stack), "{r}");
        for key in ["instructions_per_step", "instructions_per_forecast"] {
            assert!(r[key].as_f64().unwrap() > 1000.0, "{key}: {r}");
        }
        assert!(r["instructions_per_act"].is_null());
        // The step's parts, timed once more on the last inputs, add up to a step.
        let ph = &r["instructions_phases_per_step"];
        let parts: Vec<f64> = [
            "features",
            "extended_state",
            "covariance",
            "solve",
            "new_state",
        ]
        .iter()
        .map(|k| ph[k].as_f64().unwrap_or_else(|| panic!("{k}: {r}")))
        .collect();
        // The bilinear filter's update is all new state: kernel Bayes rule's three middle
        // phases are the probe's own few instructions there.
        let bilinear = pscm_core::blob::parse_header(&std::fs::read(blob).unwrap())
            .unwrap()
            .version
            == pscm_core::blob::BILINEAR_VERSION;
        let timed: &[usize] = if bilinear { &[0, 4] } else { &[0, 1, 2, 3, 4] };
        assert!(timed.iter().all(|&i| parts[i] > 0.0), "{r}");
        let whole = parts.iter().sum::<f64>() / r["instructions_per_step"].as_f64().unwrap();
        assert!((0.8..1.2).contains(&whole), "parts / step = {whole}: {r}");
        // The board's profile, calibrated on these boards, estimates within the fit's spread
        // (−16 … +15 % over the calibration models, each weight type priced on its own), here
        // with room for a model outside them (p = 5, D = 24).
        let ratio = r["estimated_cycles_per_step"].as_f64().unwrap()
            / r["instructions_per_step"].as_f64().unwrap();
        assert!(
            (0.6..1.5).contains(&ratio),
            "{w:?}: estimate / measured = {ratio}: {r}"
        );
    }
    // An agent: its actions are compared too.
    let r = qemu_json(&f.agent, board, &f.data);
    assert_eq!(r["bit_exact"], true, "{r}");
    assert_eq!(r["outputs"], 30 * (5 + 1) + 4);
    assert!(r["instructions_per_act"].as_f64().unwrap() > 100.0, "{r}");
}

/// `blob` (an agent, format 2) as format 3: the same sections and an environment record
/// after the policy (`pscm-core/BLOB.md`), naming `name` and observing index 0.
fn with_environment(blob: &[u8], name: &str) -> Vec<u8> {
    use pscm_core::blob::{HEADER_LEN, TRAILER_LEN};
    assert_eq!(pscm_core::blob::parse_header(blob).unwrap().version, 2);
    let d_o = pscm_core::blob::load(blob).unwrap().dims().d_o;
    let mut out = blob[..blob.len() - TRAILER_LEN].to_vec();
    out[4..6].copy_from_slice(&3u16.to_le_bytes());
    out.extend_from_slice(&[1, name.len() as u8]);
    out.extend_from_slice(name.as_bytes());
    out.push(2 * d_o as u8);
    out.extend((0..d_o as u16).flat_map(u16::to_le_bytes));
    let len = (out.len() - HEADER_LEN) as u32;
    out[8..12].copy_from_slice(&len.to_le_bytes());
    let crc = pscm_core::crc32::crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

#[test]
fn the_firmware_is_bit_exact_on_the_stm32f405() {
    conforms_on("stm32f405", "thumbv7em-none-eabihf");
    if !tools_present() {
        return;
    }
    // An agent's blob that names its environment (format 3) runs as its format-2 twin.
    let f = fixture();
    let three = f.dir.path().join("agent-format-3.pscm");
    std::fs::write(
        &three,
        with_environment(&std::fs::read(&f.agent).unwrap(), "pendulum"),
    )
    .unwrap();
    let bytes = std::fs::read(&three).unwrap();
    let env = pscm_core::blob::environment(&bytes).unwrap().unwrap();
    assert_eq!(env.name, "pendulum");
    let r = qemu_json(&three, "stm32f405", &f.data);
    assert_eq!(r["bit_exact"], true, "{r}");
    assert_eq!(r["outputs"], 30 * (5 + 1) + 4);
}

#[test]
fn the_firmware_is_bit_exact_on_the_cortex_m7() {
    conforms_on("cortex-m7", "thumbv7em-none-eabihf");
}

#[test]
fn the_firmware_is_bit_exact_on_the_nrf51() {
    conforms_on("nrf51", "thumbv6m-none-eabi");
}

/// A blob larger than the nRF51's 256 KB of flash is refused with both numbers, before any
/// build (no tools needed for that).
#[test]
fn a_model_too_large_for_the_board_is_refused_before_building() {
    let f = fixture();
    let ds = generate(&SynthConfig {
        trajectories: 3,
        steps: 80,
        seed: 3,
        ..Default::default()
    });
    let cfg = Config {
        num_freqs: 40,
        p: 40,
        past: 6,
        horizon: 4,
        ..Config::default()
    };
    let model =
        pscm_train::fit::two_stage::fit(&ds.select("0-2").unwrap(), 1, 1, &cfg, &|_| {}).unwrap();
    let big = f.dir.path().join("big.pscm");
    std::fs::write(&big, to_blob(&model, WeightType::I8, false).unwrap()).unwrap();
    let build = f.dir.path().join("build");
    let o = run(&[
        "qemu",
        "--blob",
        big.to_str().unwrap(),
        "--board",
        "nrf51",
        "--data",
        f.data.to_str().unwrap(),
        "--test",
        "5",
        "--build-dir",
        build.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    let size = std::fs::metadata(&big).unwrap().len();
    assert!(size > 262_144);
    assert!(
        e.contains(&format!(
            "the blob has {size} bytes, with the firmware's code"
        )) && e.contains("the nrf51 has 262144 bytes of flash"),
        "{e}"
    );
    assert!(!build.exists(), "nothing may be built");
    let o = run(&[
        "qemu",
        "--blob",
        big.to_str().unwrap(),
        "--board",
        "esp32",
        "--data",
        "x",
        "--test",
        "0",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown board `esp32`"));
}

/// `1.85`, `1.85.0` → (1, 85, 0).
fn version(v: &str) -> (u32, u32, u32) {
    let mut n = v
        .split('.')
        .map(|x| x.parse::<u32>().expect("a version number"));
    let mut next = || n.next().unwrap_or(0);
    (next(), next(), next())
}

/// Every package in the firmware's locks (the Cortex-M firmware's and the smoke firmware's)
/// builds with the compiler the workspace declares: no locked crate asks for a newer rustc.
/// Reads the locks with `cargo metadata --locked`, so it needs no firmware tools and cannot
/// skip.
#[test]
fn every_locked_firmware_crate_builds_with_the_declared_rust_version() {
    let declared = env!("CARGO_PKG_RUST_VERSION");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    for firmware in ["cortex-m", "smoke"] {
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(firmware)
            .join("Cargo.toml");
        let o = Command::new(&cargo)
            .args([
                "metadata",
                "--format-version",
                "1",
                "--locked",
                "--manifest-path",
            ])
            .arg(&manifest)
            .output()
            .expect("cargo runs");
        assert!(
            o.status.success(),
            "{firmware}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let meta: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let packages = meta["packages"].as_array().unwrap();
        assert!(
            packages.iter().any(|p| p["name"] == "postcard"),
            "{firmware}"
        );
        let newer: Vec<String> = packages
            .iter()
            .filter_map(|p| {
                let v = p["rust_version"].as_str()?;
                let (name, at) = (p["name"].as_str()?, p["version"].as_str()?);
                (version(v) > version(declared)).then(|| format!("{name} {at} needs rustc {v}"))
            })
            .collect();
        assert!(
            newer.is_empty(),
            "{firmware}/Cargo.lock: the workspace declares rust-version {declared}, but {newer:?}"
        );
        let own = packages
            .iter()
            .find(|p| p["manifest_path"].as_str() == manifest.to_str())
            .unwrap();
        assert_eq!(
            own["rust_version"], declared,
            "{firmware}'s own rust-version"
        );
    }
}

/// The compiler of the workspace's `rust-version` that `scripts/test-tools` unpacks (Debian's
/// rustc-web of that version), or `PSCM_MSRV_RUSTC`.
fn declared_rustc() -> Option<PathBuf> {
    let path = std::env::var_os("PSCM_MSRV_RUSTC")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            let target = std::env::var_os("CARGO_TARGET_DIR")
                .map(PathBuf::from)
                .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"));
            target
                .join(format!("rustc-{}", env!("CARGO_PKG_RUST_VERSION")))
                .join("rustc")
        });
    let runs = Command::new(&path)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    match runs {
        true => Some(path),
        false if std::env::var("CI").as_deref() == Ok("true") => panic!(
            "CI=true and {} does not run: scripts/test-tools unpacks rustc {} there",
            path.display(),
            env!("CARGO_PKG_RUST_VERSION")
        ),
        false => {
            let _ = writeln!(
                std::io::stderr(),
                "skipping the build with rustc {}: {} does not run (scripts/test-tools unpacks it on Debian)",
                env!("CARGO_PKG_RUST_VERSION"),
                path.display()
            );
            None
        }
    }
}

/// pscm-core, with the host's feature too, builds with the oldest compiler the workspace
/// declares (the firmware build below covers it without that feature).
#[test]
fn pscm_core_checks_with_the_declared_rust_version() {
    let Some(rustc) = declared_rustc() else {
        return;
    };
    let target = tempfile::tempdir().unwrap();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let o = Command::new(cargo)
        .args([
            "check",
            "--locked",
            "--quiet",
            "-p",
            "pscm-core",
            "--lib",
            "--features",
            "host",
        ])
        .arg("--manifest-path")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml"))
        .env("RUSTC", &rustc)
        .env_remove("RUSTC_WRAPPER")
        .env_remove("RUSTFLAGS")
        .env_remove("CARGO_ENCODED_RUSTFLAGS")
        .env("CARGO_TARGET_DIR", target.path())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "pscm-core with {}: {}",
        rustc.display(),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The firmware builds with the oldest compiler the workspace declares, and runs bit for
/// bit on a Cortex-M4F and a Cortex-M0 (both instruction sets) for a model and an agent.
#[test]
fn the_firmware_builds_with_the_declared_rust_version_and_stays_bit_exact() {
    if !tools_present() {
        return;
    }
    let Some(rustc) = declared_rustc() else {
        return;
    };
    let f = fixture();
    let build = f.dir.path().join("build-declared-rustc");
    for board in ["stm32f405", "nrf51"] {
        for blob in [&f.blobs[0].1, &f.agent] {
            let o = Command::new(env!("CARGO_BIN_EXE_pscm-firmware-sim"))
                .args([
                    "qemu", "--board", board, "--test", "5", "--steps", "30", "--json",
                ])
                .arg("--blob")
                .arg(blob)
                .arg("--data")
                .arg(&f.data)
                .arg("--build-dir")
                .arg(&build)
                .env("PSCM_FIRMWARE_RUSTC", &rustc)
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(o.status.success(), "{board}, {}: {err}", rustc.display());
            let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            assert_eq!(r["bit_exact"], true, "{board}: {r}");
        }
    }
}
