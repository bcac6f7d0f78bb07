//! Smoke firmware: `#![no_std]`, `#![no_main]`, its own panic handler, no heap. Embeds an
//! agent's blob (a PSCM and its policy), in i16 and in q15 (the integer path), filters an
//! embedded (action, observation) sequence
//! with the f32 device path, acts after every step, then forecasts; every state, every action
//! and the forecast must equal, bit for bit, what the host computed with the same core
//! (`expected.bin`). Prints a CRC-32 of its outputs and exits 0 on a match.
//!
//! On a microcontroller `main` would be the reset handler's callee and `write` a UART; on this
//! host it is the C runtime's `main`, and `write`/`abort` come from the C library, the only
//! `unsafe` in this crate.
#![no_std]
#![no_main]

use pscm_core::{State, act, blob, crc32::crc32, forecast, step};

static BLOB: &[u8] = include_bytes!("../../../pscm-core/golden/agent.pscm");
/// The same agent with q15 weights: the integer path.
static BLOB_Q15: &[u8] = include_bytes!("../../../pscm-core/golden/agent_q15.pscm");
/// (a_t, o_t) pairs, f32 LE.
static SEQUENCE: &[u8] = include_bytes!("../sequence.bin");
/// q and the action after every step, then the final forecast, f32 LE.
static EXPECTED: &[u8] = include_bytes!("../expected.bin");
/// The same for the q15 agent.
static EXPECTED_Q15: &[u8] = include_bytes!("../expected_q15.bin");

// The host C library stands in for the board support package (UART and reset).
#[link(name = "c")]
unsafe extern "C" {
    fn write(fd: i32, buf: *const u8, count: usize) -> isize;
    fn abort() -> !;
}

fn print(bytes: &[u8]) {
    // SAFETY: `bytes` is a valid slice for the duration of the call.
    unsafe {
        write(1, bytes.as_ptr(), bytes.len());
    }
}

fn print_hex(x: u32) {
    let mut s = *b"0x00000000\n";
    for i in 0..8 {
        let nibble = ((x >> (28 - 4 * i)) & 0xF) as u8;
        s[2 + i] = if nibble < 10 {
            b'0' + nibble
        } else {
            b'a' + nibble - 10
        };
    }
    print(&s);
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    print(b"smoke firmware: panic\n");
    // SAFETY: abort never returns and takes no arguments.
    unsafe { abort() }
}

/// The host's precompiled `core` carries unwind tables that name this symbol; with
/// `panic = "abort"` nothing ever unwinds, so it is never called. (An embedded target's
/// `core` does not need it.)
#[unsafe(no_mangle)]
pub extern "C" fn rust_eh_personality() {}

fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
}

/// Runs both agents; returns (every output matches, CRC-32 of the outputs, both agents').
fn run() -> Result<(bool, u32), pscm_core::Error> {
    let (a, crc_a) = run_one(BLOB, EXPECTED)?;
    let (b, crc_b) = run_one(BLOB_Q15, EXPECTED_Q15)?;
    Ok((a && b, crc_a ^ crc_b.rotate_left(1)))
}

/// Runs one agent; returns (its outputs match `expected`, CRC-32 of the outputs).
fn run_one(blob_bytes: &[u8], expected: &[u8]) -> Result<(bool, u32), pscm_core::Error> {
    let model = blob::load(blob_bytes)?;
    let d = model.dims();
    let mut state: State<f32, 16, 1024> = State::initial(&model)?;
    let mut out = [0u8; 4096];
    let mut n = 0;
    // [o_t, o_{t−1}], both the first observation before the first step.
    let mut recent = [f32_at(SEQUENCE, 1); 2];
    for t in 0..SEQUENCE.len() / 8 {
        let (a, o) = ([f32_at(SEQUENCE, 2 * t)], [f32_at(SEQUENCE, 2 * t + 1)]);
        step(&model, &mut state, &a, &o)?;
        for &q in state.as_slice() {
            out[n..n + 4].copy_from_slice(&q.to_le_bytes());
            n += 4;
        }
        recent = [o[0], recent[0]];
        let mut next = [0.0f32];
        act(&model, &state, &recent, &mut next)?;
        out[n..n + 4].copy_from_slice(&next[0].to_le_bytes());
        n += 4;
    }
    let plan = [0.1f32; 16];
    let mut f = [0.0f32; 16];
    forecast(&model, &state, &plan[..d.k * d.d_a], &mut f[..d.k * d.d_o])?;
    for &x in &f[..d.k * d.d_o] {
        out[n..n + 4].copy_from_slice(&x.to_le_bytes());
        n += 4;
    }
    Ok((&out[..n] == expected, crc32(&out[..n])))
}

/// The C runtime's entry point on the host.
#[unsafe(no_mangle)]
pub extern "C" fn main(_argc: i32, _argv: *const *const u8) -> i32 {
    match run() {
        Ok((matches, crc)) => {
            print(b"smoke firmware: outputs crc32 ");
            print_hex(crc);
            if matches {
                print(b"smoke firmware: bit-exact with the host core\n");
                0
            } else {
                print(b"smoke firmware: MISMATCH with the host core\n");
                1
            }
        }
        Err(_) => {
            print(b"smoke firmware: the core returned an error\n");
            2
        }
    }
}
