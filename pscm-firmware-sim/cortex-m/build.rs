//! Build script of the Cortex-M conformance firmware: the board's memory map becomes
//! `memory.x` (for cortex-m-rt's `link.x`), and the blob's dimensions become the state's
//! compile-time capacities (`State<f32, P_CAP, W_CAP, H_CAP>`), so the firmware holds exactly the
//! model it embeds.
//!
//! Inputs (environment, set by `pscm-firmware-sim qemu`): `PSCM_FW_BOARD` (stm32f405,
//! cortex-m7, nrf51), `PSCM_FW_BLOB` (the blob), `PSCM_FW_INPUT` (the input sequence).

use std::path::PathBuf;

fn main() {
    for var in ["PSCM_FW_BOARD", "PSCM_FW_BLOB", "PSCM_FW_INPUT"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    let board = std::env::var("PSCM_FW_BOARD").expect("PSCM_FW_BOARD names the board");
    let blob_path = std::env::var("PSCM_FW_BLOB").expect("PSCM_FW_BLOB names the blob");
    println!("cargo:rerun-if-changed={blob_path}");
    if let Ok(input) = std::env::var("PSCM_FW_INPUT") {
        println!("cargo:rerun-if-changed={input}");
    }
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let memory = manifest.join("boards").join(format!("{board}.x"));
    println!("cargo:rerun-if-changed={}", memory.display());
    std::fs::copy(&memory, out.join("memory.x")).unwrap_or_else(|e| {
        panic!(
            "no memory map for board `{board}` ({}): {e}",
            memory.display()
        )
    });
    println!("cargo:rustc-link-search={}", out.display());

    let blob = std::fs::read(&blob_path).unwrap_or_else(|e| panic!("{blob_path}: {e}"));
    let model = pscm_core::blob::load(&blob).unwrap_or_else(|e| panic!("{blob_path}: {e}"));
    let d = model.dims();
    let caps = format!(
        "/// Largest state or feature dimension of the embedded model.\n\
         pub const P_CAP: usize = {};\n\
         /// Step scratch of the embedded model.\n\
         pub const W_CAP: usize = {};\n\
         /// History of the embedded model's linear path (0 without one).\n\
         pub const H_CAP: usize = {};\n\
         /// Largest k·d_o, k·d_a or 2·d_o of the embedded model.\n\
         pub const IO_CAP: usize = {};\n\
         /// The board.\n\
         pub const BOARD: &str = \"{board}\";\n",
        d.max_vector(),
        model.step_scratch(),
        pscm_core::linear::model_history_len(&model),
        (d.k * d.d_o).max(d.k * d.d_a).max(2 * d.d_o).max(d.d_a),
    );
    std::fs::write(out.join("caps.rs"), caps).expect("OUT_DIR is writable");
}
