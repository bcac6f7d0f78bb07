//! The Cortex-M conformance run: build the firmware of `pscm-firmware-sim/cortex-m/` for a
//! board with a blob and an input sequence included, run it under `qemu-system-arm`, and
//! compare every state, action and the forecast with the host core run in the same numeric
//! path (f32), bit for bit. Reads flash and RAM from the ELF's sections, the stack's
//! high-water mark and the instruction counts from the firmware's report.
//!
//! Toolchain (Debian's packages `rustc-web`, `rust-web-src`, `qemu-system-arm`): the firmware
//! is compiled by Debian's rustc (`PSCM_FIRMWARE_RUSTC`, default `/usr/bin/rustc`) with
//! `-Zbuild-std=core` (`RUSTC_BOOTSTRAP=1`), linked by the rustup toolchain's `rust-lld`.

use anyhow::{Context, Result, bail};
use pscm_core::{State, act, blob, forecast, step};
use serde::Serialize;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A board QEMU emulates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Board {
    /// `--board` name.
    pub name: &'static str,
    /// QEMU `-machine`.
    pub machine: &'static str,
    /// Rust target.
    pub target: &'static str,
    /// `-C target-cpu`.
    pub cpu: &'static str,
    /// Flash bytes of the part.
    pub flash_bytes: usize,
    /// RAM bytes of the part.
    pub ram_bytes: usize,
    /// What it is.
    pub part: &'static str,
    /// The `budget` profile calibrated on it.
    pub profile: &'static str,
    /// Flash set aside for the firmware's code in the check before anything is built. The
    /// code depends on the model: over the sweeps of `docs/DEVICE.md` 134.7–155.8 KB
    /// (stm32f405), 118.0–139.0 KB (cortex-m7) and 123.1–134.9 KB (nrf51), a kernel-Bayes-rule
    /// q15 model's firmware the least, a bilinear f32 model's the most. The reserve lies in
    /// that range: a blob that passes the check can still overflow at link time, and is then
    /// refused as not fitting with the linker's count ([`build`]); a reserve at the largest
    /// would refuse blobs that fit (the nRF51's p = 20 i16 and i8 kernel-Bayes-rule models).
    pub code_reserve: usize,
}

/// The boards (their memory maps are `cortex-m/boards/<name>.x`).
pub const BOARDS: [Board; 3] = [
    Board {
        name: "stm32f405",
        machine: "netduinoplus2",
        target: "thumbv7em-none-eabihf",
        cpu: "cortex-m4",
        flash_bytes: 1024 * 1024,
        ram_bytes: 128 * 1024,
        part: "STM32F405, Cortex-M4F (single-precision FPU) at 168 MHz",
        profile: "cortex-m4f",
        code_reserve: 144 * 1024,
    },
    Board {
        name: "cortex-m7",
        machine: "mps2-an500",
        target: "thumbv7em-none-eabihf",
        cpu: "cortex-m7",
        flash_bytes: 4096 * 1024,
        ram_bytes: 4096 * 1024,
        part: "MPS2 AN500, Cortex-M7 (double-precision FPU) at 25 MHz",
        profile: "cortex-m7",
        code_reserve: 127 * 1024,
    },
    Board {
        name: "nrf51",
        machine: "microbit",
        target: "thumbv6m-none-eabi",
        cpu: "cortex-m0",
        flash_bytes: 256 * 1024,
        ram_bytes: 16 * 1024,
        part: "nRF51822, Cortex-M0 without FPU (soft float) at 16 MHz",
        profile: "cortex-m0plus",
        code_reserve: 126 * 1024,
    },
];

/// The board called `name`, or an error listing the boards.
pub fn board(name: &str) -> Result<Board> {
    BOARDS
        .iter()
        .copied()
        .find(|b| b.name == name)
        .with_context(|| {
            format!(
                "unknown board `{name}`; known: {}",
                BOARDS.map(|b| b.name).join(", ")
            )
        })
}

/// Stack the firmware uses besides the state (semihosting output, the I/O buffers, the
/// frames of step and forecast): the measured high-water mark less the state and scratch is
/// 6.4–7.9 KB on every board for p = 5 and 10 (`docs/DEVICE.md`); the least of them.
pub const STACK_BASE: usize = 6400;

/// Stack the integer path adds to a step of a q15 model (`pscm_core::fixed::EXTRA_STACK`).
pub const INTEGER_PATH_STACK: usize = pscm_core::fixed::EXTRA_STACK;

/// RAM the firmware needs for `model` at least: the state and its scratch in f32 on the
/// stack, plus [`STACK_BASE`], plus [`INTEGER_PATH_STACK`] for a q15 model. (More is caught
/// at run time: a stack that leaves RAM faults, and the firmware reports the fault.)
pub fn ram_needed(model: &pscm_core::ModelRef<'_>) -> usize {
    let d = model.dims();
    let integer = matches!(model.parts().w_ex.storage, pscm_core::Storage::Q15 { .. });
    4 * (d.max_vector() + model.step_scratch())
        + STACK_BASE
        + if integer { INTEGER_PATH_STACK } else { 0 }
}

/// Refuses a blob that cannot fit the board, with both numbers, before anything is built.
pub fn check_fits(board: &Board, blob_bytes: &[u8]) -> Result<()> {
    let model = blob::load(blob_bytes).context("the blob does not load")?;
    let reserve = board.code_reserve;
    let flash = blob_bytes.len() + reserve;
    if flash > board.flash_bytes {
        bail!(
            "the blob has {} bytes, with the firmware's code ({reserve} reserved) {flash}; the {} has {} bytes of flash: it does not fit (a smaller D, i8 weights or regenerated frequencies shrink it)",
            blob_bytes.len(),
            board.name,
            board.flash_bytes
        );
    }
    let ram = ram_needed(&model);
    if ram > board.ram_bytes {
        bail!(
            "the model needs {ram} bytes of RAM (state and step scratch in f32 plus {STACK_BASE} of stack, and {INTEGER_PATH_STACK} for a q15 model's integer path), the {} has {}: it does not fit (a smaller p or D does)",
            board.name,
            board.ram_bytes
        );
    }
    Ok(())
}

/// The firmware's input: steps, plan length, then per step (a_t, the o_t the filter takes,
/// the raw o_t the policy reads), then the plan (see `cortex-m/src/main.rs`).
#[derive(Clone, Debug, PartialEq)]
pub struct Input {
    /// d_a.
    pub d_a: usize,
    /// d_o.
    pub d_o: usize,
    /// Actions, `steps × d_a`.
    pub actions: Vec<f32>,
    /// What the filter takes (increments for a model of increments), `steps × d_o`.
    pub fed: Vec<f32>,
    /// Raw observations, `steps × d_o`.
    pub raw: Vec<f32>,
    /// The planned actions of the final forecast, `k·d_a`.
    pub plan: Vec<f32>,
}

impl Input {
    /// Steps.
    pub fn steps(&self) -> usize {
        self.actions.len() / self.d_a.max(1)
    }

    /// The bytes the firmware includes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(&(self.steps() as u32).to_le_bytes());
        b.extend_from_slice(&(self.plan.len() as u32).to_le_bytes());
        for t in 0..self.steps() {
            let row = self.actions[t * self.d_a..(t + 1) * self.d_a]
                .iter()
                .chain(&self.fed[t * self.d_o..(t + 1) * self.d_o])
                .chain(&self.raw[t * self.d_o..(t + 1) * self.d_o]);
            row.for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
        }
        self.plan
            .iter()
            .for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
        b
    }
}

/// What the firmware computes, as f32 bit patterns: per step q_t then (with a policy) the
/// action, then the forecast.
pub type Outputs = Vec<u32>;

/// The host core on `input`, in the firmware's numeric path (f32) and order.
pub fn host_outputs(blob_bytes: &[u8], input: &Input) -> Result<Outputs> {
    let model = blob::load(blob_bytes)?;
    let d = model.dims();
    let mut state: Box<
        State<
            f32,
            { pscm_core::filter::HOST_STATE_CAPACITY },
            { pscm_core::filter::HOST_SCRATCH_CAPACITY },
            { pscm_core::filter::HOST_HISTORY_CAPACITY },
        >,
    > = Box::new(State::initial(&model)?);
    let mut out = Vec::new();
    let (d_a, d_o) = (d.d_a, d.d_o);
    let n_recent = pscm_core::policy::recent_len(&model);
    let mut recent: Vec<f32> = [&input.raw[..d_o], &input.raw[..d_o]].concat();
    for t in 0..input.steps() {
        step(
            &model,
            &mut *state,
            &input.actions[t * d_a..(t + 1) * d_a],
            &input.fed[t * d_o..(t + 1) * d_o],
        )
        .with_context(|| format!("host step {t}"))?;
        out.extend(state.as_slice().iter().map(|q| q.to_bits()));
        if model.parts().policy.is_some() {
            recent.copy_within(0..d_o, d_o);
            recent[..d_o].copy_from_slice(&input.raw[t * d_o..(t + 1) * d_o]);
            let mut a = vec![0.0f32; d_a];
            act(&model, &*state, &recent[..n_recent], &mut a)
                .with_context(|| format!("host act {t}"))?;
            out.extend(a.iter().map(|x| x.to_bits()));
        }
    }
    let mut f = vec![0.0f32; d.k * d_o];
    forecast(&model, &*state, &input.plan, &mut f).context("host forecast")?;
    out.extend(f.iter().map(|x| x.to_bits()));
    Ok(out)
}

/// Instructions of the parts of one filter step (`pscm_core::filter::Phase`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StepPhases {
    /// φa = φ_a(a_t) and φo = φ_o(o_t).
    pub features: f64,
    /// §5 steps 1–2: C_ξ = mat(W_exᵀq), B, C = C_ξ·B.
    pub extended_state: f64,
    /// §5 step 3: c = mat(W_ooᵀq)·φa, C_oo = mat(U_oo·c).
    pub covariance: f64,
    /// §5 step 4: G = C_ooᵀC_oo + λI, C_ooᵀφo, the Cholesky factor and solve.
    pub solve: f64,
    /// §5 steps 5–6: A, q_{t+1} = U_stᵀ vec(A·C).
    pub new_state: f64,
}

/// What the firmware reported.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FirmwareReport {
    /// Instructions of the calibration loop and the ticks it took.
    pub calibration: (u64, u64),
    /// The outputs, in [`host_outputs`]' order.
    pub outputs: Outputs,
    /// Ticks of all steps, of the longest one, and the number of steps.
    pub step_ticks: (u64, u64, u64),
    /// Ticks of all `act`s.
    pub act_ticks: u64,
    /// Ticks of the forecast.
    pub forecast_ticks: u64,
    /// Ticks of the feature maps alone: the action and observation maps of one step (the
    /// last one's inputs), and the planned actions' map of the forecast.
    pub feature_ticks: (u64, u64),
    /// Ticks of the parts of one step (the last inputs once more, from the final state): the
    /// features, the extended state (§5 steps 1–2), the covariance (3), the solve (4) and the
    /// new state (5–6).
    pub phase_ticks: [u64; 5],
    /// Stack high-water mark, bytes.
    pub stack_bytes: u64,
}

impl FirmwareReport {
    /// Instructions per SysTick tick (with `-icount shift=0`).
    pub fn instructions_per_tick(&self) -> f64 {
        self.calibration.0 as f64 / self.calibration.1.max(1) as f64
    }
}

/// Parses the firmware's semihosting output; an `err` line or a missing `done` is an error.
pub fn parse(text: &str) -> Result<FirmwareReport> {
    let mut r = FirmwareReport::default();
    let (mut done, mut features, mut phases) = (false, false, false);
    let num = |s: Option<&str>, what: &str| -> Result<u64> {
        s.and_then(|v| v.parse().ok())
            .with_context(|| format!("the firmware's `{what}` line is malformed"))
    };
    for line in text.lines() {
        let mut w = line.split_whitespace();
        match w.next() {
            Some("err") => bail!("the firmware reported: {}", line.trim_start_matches("err ")),
            Some("cal") => r.calibration = (num(w.next(), "cal")?, num(w.next(), "cal")?),
            Some("q" | "a" | "f") => {
                w.next();
                for h in w {
                    r.outputs.push(u32::from_str_radix(h, 16).with_context(|| {
                        format!("the firmware printed `{h}` where an f32 bit pattern belongs")
                    })?);
                }
            }
            Some("ticks") => match w.next() {
                Some("step") => {
                    r.step_ticks = (
                        num(w.next(), "ticks step")?,
                        num(w.next(), "ticks step")?,
                        num(w.next(), "ticks step")?,
                    )
                }
                Some("act") => r.act_ticks = num(w.next(), "ticks act")?,
                Some("forecast") => r.forecast_ticks = num(w.next(), "ticks forecast")?,
                Some("features") => {
                    features = true;
                    r.feature_ticks = (
                        num(w.next(), "ticks features")?,
                        num(w.next(), "ticks features")?,
                    )
                }
                Some("phases") => {
                    phases = true;
                    for t in &mut r.phase_ticks {
                        *t = num(w.next(), "ticks phases")?;
                    }
                }
                _ => bail!("the firmware printed an unknown line `{line}`"),
            },
            Some("stack") => r.stack_bytes = num(w.next(), "stack")?,
            Some("done") => done = true,
            _ => {}
        }
    }
    if !done {
        bail!("the firmware stopped before its report was complete");
    }
    if !features || !phases {
        bail!(
            "the firmware's report has no `ticks {}` line (is it an older firmware?)",
            if features { "phases" } else { "features" }
        );
    }
    Ok(r)
}

/// Flash (alloc, non-writable sections: vector table, code, read-only data — the blob is
/// there) and RAM (alloc, writable: .data and .bss) of the firmware ELF.
pub fn elf_sizes(elf: &[u8]) -> Result<(u64, u64)> {
    use object::{Object, ObjectSection, SectionFlags};
    let file = object::File::parse(elf).context("the firmware is not an ELF file")?;
    let (mut flash, mut ram) = (0u64, 0u64);
    for s in file.sections() {
        let SectionFlags::Elf { sh_flags } = s.flags() else {
            continue;
        };
        const SHF_WRITE: u64 = 1;
        const SHF_ALLOC: u64 = 2;
        if sh_flags & SHF_ALLOC == 0 {
            continue;
        }
        if sh_flags & SHF_WRITE != 0 {
            ram += s.size();
        } else {
            flash += s.size();
        }
    }
    Ok((flash, ram))
}

/// Where the tools are.
#[derive(Clone, Debug)]
pub struct Toolchain {
    /// Debian's rustc (with its standard library's source, for `-Zbuild-std=core`).
    pub rustc: PathBuf,
    /// rustup's `rust-lld`.
    pub lld: PathBuf,
    /// `qemu-system-arm`.
    pub qemu: PathBuf,
}

/// What to install when a tool is missing.
pub const INSTALL_HINT: &str = "install Debian's packages rustc-web, rust-web-src and qemu-system-arm (scripts/test-tools does, as root)";

impl Toolchain {
    /// Finds the tools, or says which is missing and how to install it.
    pub fn find() -> Result<Toolchain> {
        let rustc = std::env::var_os("PSCM_FIRMWARE_RUSTC")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from("/usr/bin/rustc"));
        let sysroot = Command::new(&rustc)
            .args(["--print", "sysroot"])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .with_context(|| {
                format!(
                    "the firmware compiler `{}` does not run; {INSTALL_HINT}",
                    rustc.display()
                )
            })?;
        check_rustc_version(&rustc)?;
        let sysroot = PathBuf::from(String::from_utf8_lossy(&sysroot.stdout).trim());
        let src = sysroot.join("lib/rustlib/src/rust/library/core");
        if !src.is_dir() {
            bail!(
                "`{}` has no standard-library source at {} (needed for -Zbuild-std=core); {INSTALL_HINT}",
                rustc.display(),
                src.display()
            );
        }
        let host_sysroot = Command::new("rustc")
            .args(["--print", "sysroot"])
            .output()
            .context("the rustup toolchain's rustc does not run")?;
        let host_sysroot = PathBuf::from(String::from_utf8_lossy(&host_sysroot.stdout).trim());
        let lld = std::fs::read_dir(host_sysroot.join("lib/rustlib"))
            .ok()
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path().join("bin/rust-lld"))
            .find(|p| p.is_file())
            .with_context(|| {
                format!(
                    "no rust-lld under {} (the rustup toolchain ships it)",
                    host_sysroot.display()
                )
            })?;
        let qemu = PathBuf::from("qemu-system-arm");
        if Command::new(&qemu)
            .arg("--version")
            .stdout(Stdio::null())
            .status()
            .map(|s| !s.success())
            .unwrap_or(true)
        {
            bail!("`qemu-system-arm` does not run; {INSTALL_HINT}");
        }
        Ok(Toolchain { rustc, lld, qemu })
    }
}

/// The oldest compiler the firmware builds with: the workspace's `rust-version`, which the
/// firmware's lock is resolved for (`cortex-m/Cargo.toml`).
pub const MIN_RUSTC: &str = env!("CARGO_PKG_RUST_VERSION");

/// `(major, minor)` of a version such as `1.85` or `rustc 1.85.0 (4d91de4e4 2025-02-17)`.
pub fn rustc_version(text: &str) -> Option<(u32, u32)> {
    let v = text.strip_prefix("rustc ").unwrap_or(text);
    let mut parts = v.split(['.', '-', ' ']);
    let major = parts.next()?.parse().ok()?;
    let minor = parts.next()?.parse().ok()?;
    Some((major, minor))
}

/// Refuses a firmware compiler older than [`MIN_RUSTC`], in words, before any build.
fn check_rustc_version(rustc: &Path) -> Result<()> {
    let out = Command::new(rustc)
        .arg("--version")
        .output()
        .with_context(|| format!("the firmware compiler `{}` does not run", rustc.display()))?;
    let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let need = rustc_version(MIN_RUSTC).expect("the workspace's rust-version is a version");
    match rustc_version(&text) {
        Some(found) if found >= need => Ok(()),
        Some(_) => bail!(
            "the firmware needs rustc {MIN_RUSTC} or newer (the workspace's rust-version, which its Cargo.lock is resolved for); `{}` is {text}; {INSTALL_HINT}, or set PSCM_FIRMWARE_RUSTC",
            rustc.display()
        ),
        None => bail!(
            "`{} --version` printed `{text}`, not a rustc version",
            rustc.display()
        ),
    }
}

/// The firmware crate's manifest.
pub fn firmware_manifest() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("cortex-m/Cargo.toml")
}

/// Builds the firmware for `board` with `blob` and `input` included, in `build_dir` (one
/// cargo target directory per board, so a rebuild for another blob recompiles the firmware
/// crate only). Returns the ELF's path.
pub fn build(
    tools: &Toolchain,
    board: &Board,
    blob_path: &Path,
    input_path: &Path,
    build_dir: &Path,
) -> Result<PathBuf> {
    let rustflags = format!(
        "-C linker={} -C link-arg=-Tlink.x -C target-cpu={}",
        tools.lld.display(),
        board.cpu
    );
    let out = Command::new("cargo")
        .args([
            "build",
            "--release",
            "--quiet",
            "--target",
            board.target,
            "-Zbuild-std=core",
        ])
        .arg("--manifest-path")
        .arg(firmware_manifest())
        .env("RUSTC", &tools.rustc)
        .env("RUSTC_BOOTSTRAP", "1")
        .env("RUSTFLAGS", rustflags)
        .env_remove("RUSTC_WRAPPER")
        .env_remove("CARGO_ENCODED_RUSTFLAGS")
        .env("CARGO_TARGET_DIR", build_dir)
        .env("PSCM_FW_BOARD", board.name)
        .env("PSCM_FW_BLOB", blob_path)
        .env("PSCM_FW_INPUT", input_path)
        .stdin(Stdio::null())
        .output()
        .context("cargo does not run")?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if let Some(over) = flash_overflow(&err) {
            let blob = std::fs::metadata(blob_path).map_or(0, |m| m.len());
            bail!(
                "the blob has {blob} bytes, and with the firmware's code it overflows the {}'s {} bytes of flash by {over} bytes (the linker's count): it does not fit (a smaller D, i8 weights or regenerated frequencies shrink it)",
                board.name,
                board.flash_bytes
            );
        }
        let tail: Vec<&str> = err.lines().rev().take(25).collect();
        bail!(
            "building the firmware for {} failed:\n{}",
            board.name,
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    Ok(build_dir
        .join(board.target)
        .join("release/pscm-cortex-m-firmware"))
}

/// The bytes by which the linker found the image overflowing the board's flash, from its
/// message (`section '…' will not fit in region 'FLASH': overflowed by N bytes`).
fn flash_overflow(stderr: &str) -> Option<u64> {
    stderr
        .lines()
        .filter(|l| l.contains("will not fit in region 'FLASH'"))
        .find_map(|l| {
            let rest = &l[l.find("overflowed by ")? + "overflowed by ".len()..];
            rest.split_whitespace().next()?.parse().ok()
        })
}

/// Runs `elf` under QEMU on `board`, instruction-counted, and returns its output; stops it
/// after `timeout`.
pub fn run(tools: &Toolchain, board: &Board, elf: &Path, timeout: Duration) -> Result<String> {
    let mut child = Command::new(&tools.qemu)
        .args(["-machine", board.machine, "-nographic"])
        .args([
            "-semihosting-config",
            "enable=on,target=native",
            "-icount",
            "shift=0",
        ])
        .arg("-kernel")
        .arg(elf)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("qemu-system-arm does not start")?;
    let mut stdout = child.stdout.take().context("qemu's stdout")?;
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stdout.read_to_string(&mut s);
        s
    });
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().context("waiting for qemu")? {
            break s;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            bail!(
                "the firmware did not finish within {} s under QEMU ({}); raise --timeout",
                timeout.as_secs(),
                board.machine
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let text = reader.join().unwrap_or_default();
    if !status.success() {
        let mut err = String::new();
        if let Some(mut e) = child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        let last = text
            .lines()
            .rev()
            .find(|l| l.starts_with("err"))
            .unwrap_or("");
        // A stack that leaves RAM faults in the fault handler's own push: the core locks up.
        let lockup = if err.contains("Lockup") {
            format!(
                "; the core locked up in a fault, as a stack that leaves the {}'s {} bytes of RAM does: the model does not fit its RAM (a smaller p or D does)",
                board.name, board.ram_bytes
            )
        } else {
            String::new()
        };
        bail!(
            "the firmware exited with {status} under QEMU {}{lockup}{}{}",
            board.machine,
            if last.is_empty() {
                String::new()
            } else {
                format!(": {last}")
            },
            if err.trim().is_empty() {
                String::new()
            } else {
                format!(" (qemu: {})", err.trim())
            }
        );
    }
    Ok(text)
}

/// The `--json` report of one conformance run.
#[derive(Clone, Debug, Serialize)]
pub struct QemuReport {
    /// Board.
    pub board: String,
    /// Rust target.
    pub target: String,
    /// Every output equal, bit for bit.
    pub bit_exact: bool,
    /// Largest |device − host| over the outputs.
    pub max_abs_diff: f64,
    /// Index of the first differing output, if any.
    pub first_mismatch: Option<usize>,
    /// Outputs compared.
    pub outputs: usize,
    /// Flash: vector table, code and read-only data (the blob included), from the ELF.
    pub flash_bytes: u64,
    /// RAM: .data and .bss, from the ELF.
    pub ram_bytes: u64,
    /// Stack high-water mark (painted before the run).
    pub stack_bytes: u64,
    /// Blob bytes.
    pub blob_bytes: usize,
    /// Mean instructions of one step.
    pub instructions_per_step: f64,
    /// Instructions of the longest step.
    pub instructions_max_step: f64,
    /// Instructions of the forecast.
    pub instructions_per_forecast: f64,
    /// Instructions of one step's feature maps, `φ_a(a_t)` and `φ_o(o_t)` (the rest of a step
    /// is the filter update: the stage-2 products and the p_o×p_o solve).
    pub instructions_features_per_step: f64,
    /// Instructions of the forecast's feature map `φ_fa(ā_t)` (the rest is the readout).
    pub instructions_features_per_forecast: f64,
    /// Instructions of the parts of one step, timed on the last inputs once more (the probe
    /// reads the timer between them, a few instructions each).
    pub instructions_phases_per_step: StepPhases,
    /// Mean instructions of one `act` (agents' blobs).
    pub instructions_per_act: Option<f64>,
    /// Instructions per SysTick tick, from the calibration loop.
    pub instructions_per_tick: f64,
    /// Steps run.
    pub steps: usize,
    /// The `budget` profile of this board.
    pub profile: String,
    /// That profile's estimate of one step, in cycles (its costs are instruction counts
    /// measured on this board, see `profiles.rs`).
    pub estimated_cycles_per_step: f64,
    /// That profile's estimate of the forecast.
    pub estimated_cycles_per_forecast: f64,
}

/// Compares the firmware's outputs with the host's.
pub fn compare(
    board: &Board,
    host: &[u32],
    fw: &FirmwareReport,
    sizes: (u64, u64),
    blob_bytes: usize,
    has_policy: bool,
    estimate: (f64, f64),
) -> QemuReport {
    let first_mismatch =
        (0..host.len().max(fw.outputs.len())).find(|&i| host.get(i) != fw.outputs.get(i));
    let max_abs_diff = host
        .iter()
        .zip(&fw.outputs)
        .map(|(&a, &b)| (f32::from_bits(a) as f64 - f32::from_bits(b) as f64).abs())
        .fold(
            0.0f64,
            |m, x| if x.is_nan() { f64::INFINITY } else { m.max(x) },
        );
    let ipt = fw.instructions_per_tick();
    let steps = fw.step_ticks.2.max(1) as f64;
    QemuReport {
        board: board.name.into(),
        target: board.target.into(),
        bit_exact: first_mismatch.is_none(),
        max_abs_diff: if host.len() == fw.outputs.len() {
            max_abs_diff
        } else {
            f64::INFINITY
        },
        first_mismatch,
        outputs: host.len(),
        flash_bytes: sizes.0,
        ram_bytes: sizes.1,
        stack_bytes: fw.stack_bytes,
        blob_bytes,
        instructions_per_step: fw.step_ticks.0 as f64 * ipt / steps,
        instructions_max_step: fw.step_ticks.1 as f64 * ipt,
        instructions_per_forecast: fw.forecast_ticks as f64 * ipt,
        instructions_features_per_step: fw.feature_ticks.0 as f64 * ipt,
        instructions_features_per_forecast: fw.feature_ticks.1 as f64 * ipt,
        instructions_phases_per_step: {
            let [f, e, c, s, n] = fw.phase_ticks.map(|t| t as f64 * ipt);
            StepPhases {
                features: f,
                extended_state: e,
                covariance: c,
                solve: s,
                new_state: n,
            }
        },
        instructions_per_act: has_policy.then(|| fw.act_ticks as f64 * ipt / steps),
        instructions_per_tick: ipt,
        steps: fw.step_ticks.2 as usize,
        profile: board.profile.into(),
        estimated_cycles_per_step: estimate.0,
        estimated_cycles_per_forecast: estimate.1,
    }
}

/// The board's profile estimate of one step and one forecast of the blob, in cycles.
pub fn estimate(board: &Board, blob_bytes: &[u8]) -> Result<(f64, f64)> {
    let b = crate::sim::budget(blob_bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    let p = crate::profiles::find(board.profile).context("the board's profile")?;
    Ok((
        p.cycles(&b.step, b.normals_step, b.weights),
        p.cycles(&b.forecast, b.normals_forecast, b.weights),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_report_parses_and_a_broken_one_is_an_error() {
        let text = "board nrf51\ncal 2000000 32000\nq 0 3f800000 00000000\na 0 bf800000\nf 0 40000000\nticks step 6400 6400 1\nticks act 64\nticks forecast 320\nticks features 3200 160\nticks phases 3200 1000 400 800 1000\nstack 7000\ndone\n";
        let r = parse(text).unwrap();
        assert_eq!(r.outputs, vec![0x3f80_0000, 0, 0xbf80_0000, 0x4000_0000]);
        assert_eq!(r.instructions_per_tick(), 62.5);
        assert_eq!(
            (r.step_ticks, r.act_ticks, r.forecast_ticks, r.stack_bytes),
            ((6400, 6400, 1), 64, 320, 7000)
        );
        let rep = compare(
            &BOARDS[2],
            &[0x3f80_0000, 0, 0xbf80_0000, 0x4000_0001],
            &r,
            (10, 2),
            5,
            true,
            (1.0, 2.0),
        );
        assert_eq!((rep.bit_exact, rep.first_mismatch), (false, Some(3)));
        assert!(rep.max_abs_diff > 0.0 && rep.max_abs_diff < 1e-6);
        assert_eq!(rep.instructions_per_step, 400_000.0);
        assert_eq!(rep.instructions_per_act, Some(4000.0));
        assert_eq!(
            (
                rep.instructions_features_per_step,
                rep.instructions_features_per_forecast
            ),
            (200_000.0, 10_000.0)
        );
        let ph = &rep.instructions_phases_per_step;
        assert_eq!(
            [
                ph.features,
                ph.extended_state,
                ph.covariance,
                ph.solve,
                ph.new_state
            ],
            [200_000.0, 62_500.0, 25_000.0, 50_000.0, 62_500.0]
        );
        for (cut, named) in [
            ("ticks phases 3200 1000 400 800 1000\n", "ticks phases"),
            (
                "ticks phases 3200 1000 400 800 1000",
                "ticks phases 3200 1000 400 800",
            ),
        ] {
            let e = parse(&text.replace(cut, named)).unwrap_err().to_string();
            assert!(e.contains("ticks phases"), "{e}");
        }
        assert!(
            parse(&text.replace("ticks features 3200 160\n", ""))
                .unwrap_err()
                .to_string()
                .contains("ticks features")
        );
        assert!(
            parse("cal 1 1\nerr step: matrix is not positive definite\n")
                .unwrap_err()
                .to_string()
                .contains("positive definite")
        );
        assert!(
            parse("cal 1 1\nq 0 3f80")
                .unwrap_err()
                .to_string()
                .contains("before its report")
        );
        assert!(parse("q 0 zz\ndone\n").is_err());
    }

    #[test]
    fn an_old_firmware_compiler_is_refused_with_the_version_it_needs() {
        assert_eq!(rustc_version("1.85"), Some((1, 85)));
        assert_eq!(
            rustc_version("rustc 1.96.0 (ac68faa20 2026-05-25) (built from a source tarball)"),
            Some((1, 96))
        );
        assert_eq!(rustc_version("rustc 1.88.0-nightly"), Some((1, 88)));
        assert_eq!(rustc_version("cargo"), None);
        // A stand-in compiler that says it is 1.63 (Debian 12's plain `rustc`).
        let dir = tempfile::tempdir().unwrap();
        let fake = dir.path().join("rustc");
        // Written by a `sh` child, so no fork of this multi-threaded process holds it open
        // (executing it would fail with "Text file busy").
        let status = Command::new("sh")
            .args([
                "-c",
                "printf '%s' \"$1\" > \"$2\" && chmod 755 \"$2\"",
                "sh",
            ])
            .arg("#!/bin/sh\necho 'rustc 1.63.0 (4b91a6ea7 2022-08-08)'\n")
            .arg(&fake)
            .status()
            .unwrap();
        assert!(status.success());
        let e = format!("{:#}", check_rustc_version(&fake).unwrap_err());
        assert!(
            e.contains(&format!("the firmware needs rustc {MIN_RUSTC} or newer"))
                && e.contains("is rustc 1.63.0"),
            "{e}"
        );
    }

    #[test]
    fn boards_are_named_and_an_unknown_one_lists_them() {
        assert_eq!(board("nrf51").unwrap().target, "thumbv6m-none-eabi");
        let e = board("esp32").unwrap_err().to_string();
        assert!(e.contains("stm32f405, cortex-m7, nrf51"), "{e}");
    }

    /// rust-lld's words for an image larger than the board's flash (the sweep's p = 20 q15
    /// model on the nRF51) give the overflow; any other link error gives none.
    #[test]
    fn a_flash_overflow_is_read_from_the_linker() {
        let lld = "  = note: rust-lld: error: section '.rodata' will not fit in region 'FLASH': overflowed by 3840 bytes\n          rust-lld: error: section '.data' will not fit in region 'FLASH': overflowed by 3840 bytes";
        assert_eq!(flash_overflow(lld), Some(3840));
        assert_eq!(
            flash_overflow("rust-lld: error: undefined symbol: main"),
            None
        );
        assert_eq!(
            flash_overflow("will not fit in region 'FLASH': overflowed by many bytes"),
            None
        );
    }
}
