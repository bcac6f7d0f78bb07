//! Cortex-M conformance firmware: pscm-core on the board's instruction set, under QEMU.
//!
//! Embeds a blob and an input sequence (both chosen at build time), runs `step` over the
//! sequence — and `act` after each step when the blob has a policy — then one forecast, and
//! reports over semihosting, one line each: every state and action and the forecast as f32
//! bit patterns, the SysTick ticks each operation took (with `-icount shift=0` the emulated
//! clock counts instructions; a calibration loop of known length gives instructions per
//! tick), the features' share of a step and of the forecast (the feature maps timed on their
//! own), and the stack's high-water mark (the stack is painted before the run). Exits
//! non-zero over semihosting on any error. `pscm-firmware-sim qemu` builds, runs and checks it.
//!
//! Input layout (little-endian): u32 steps n, u32 plan length m (= k·d_a), then n rows of
//! (a_t: d_a f32, the o_t the filter takes: d_o f32, the raw o_t the policy reads: d_o f32 —
//! they differ for a model of increments), then the m planned actions (f32).
#![no_std]
#![no_main]

use core::fmt::Write;
use core::sync::atomic::{AtomicU32, Ordering};
use cortex_m::peripheral::SYST;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hio};
use pscm_core::{State, act, blob, forecast, step};

include!(concat!(env!("OUT_DIR"), "/caps.rs"));

static BLOB: &[u8] = include_bytes!(env!("PSCM_FW_BLOB"));
static INPUT: &[u8] = include_bytes!(env!("PSCM_FW_INPUT"));

/// The pattern the stack is painted with.
const PAINT: u32 = 0x5CA1_AB1E;
/// Iterations of the calibration loop (2 instructions each).
const CALIBRATION_LOOPS: u32 = 1_000_000;

/// Semihosting output, one line at a time.
struct Out(hio::HostStream);

impl Out {
    fn line(&mut self, args: core::fmt::Arguments<'_>) {
        // A lost line shows as a missing field on the host, which refuses the run.
        let _ = self.0.write_fmt(args);
        let _ = self.0.write_str("\n");
    }

    /// `tag index hex hex …` (f32 bit patterns).
    fn words(&mut self, tag: &str, index: usize, xs: &[f32]) {
        let _ = write!(self.0, "{tag} {index}");
        for x in xs {
            let _ = write!(self.0, " {:08x}", x.to_bits());
        }
        let _ = self.0.write_str("\n");
    }
}

fn fail(out: &mut Out, what: &str, e: pscm_core::Error) -> ! {
    out.line(format_args!("err {what}: {e}"));
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}

#[cortex_m_rt::exception]
unsafe fn HardFault(_frame: &cortex_m_rt::ExceptionFrame) -> ! {
    if let Ok(s) = hio::hstdout() {
        let _ = Out(s).0.write_str("err hard fault\n");
    }
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    if let Ok(s) = hio::hstdout() {
        let _ = Out(s).0.write_str("err panic\n");
    }
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}

/// SysTick's reload value: the counter runs down from it at the core clock.
const RELOAD: u32 = 0x00FF_FFFF;

/// SysTick's wraps so far, counted by its exception (only the handler writes it: a load and
/// a store, which ARMv6-M has, no read-modify-write).
static WRAPS: AtomicU32 = AtomicU32::new(0);

#[cortex_m_rt::exception]
fn SysTick() {
    WRAPS.store(
        WRAPS.load(Ordering::Relaxed).wrapping_add(1),
        Ordering::Relaxed,
    );
}

/// Ticks since the counter started: the wraps so far, and the counter's run down from
/// [`RELOAD`] within the current one. Read until consistent: the count of wraps unchanged
/// across the reads, the counter not reloaded between its two reads, and a wrap whose
/// exception is still pending (taken after these instructions) added.
fn now() -> u64 {
    loop {
        let before = WRAPS.load(Ordering::SeqCst);
        let first = SYST::get_current();
        let pending = cortex_m::peripheral::SCB::is_pendst_pending();
        let current = SYST::get_current();
        if WRAPS.load(Ordering::SeqCst) != before || current > first {
            continue;
        }
        let wraps = before as u64 + u64::from(pending);
        return (wraps + 1) * (RELOAD as u64 + 1) - current as u64;
    }
}

/// SysTick ticks `f` took, however many times the counter wrapped meanwhile (its exception
/// counts them: an operation of 2^24 ticks or more — about 10^8 instructions on the
/// STM32F405 — is not reported short by whole wraps, as it was when only one was accounted).
fn timed<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let t0 = now();
    let r = f();
    (r, now() - t0)
}

/// `n` iterations of `subs r0, #1; bne` — exactly 2n instructions.
#[inline(never)]
fn spin(n: u32) {
    // SAFETY: a register-only loop; no memory, no stack.
    unsafe {
        core::arch::asm!("2:", "subs r0, #1", "bne 2b", inout("r0") n => _, options(nomem, nostack));
    }
}

unsafe extern "C" {
    static __sheap: u32;
    static _stack_start: u32;
}

/// Paints the free RAM between the end of .bss and the current stack pointer (less a margin).
fn paint_stack() {
    // SAFETY: the region between the heap start (end of .bss/.uninit) and the live stack is
    // unused: no heap exists in this firmware.
    unsafe {
        let bottom = core::ptr::addr_of!(__sheap) as usize;
        let sp = cortex_m::register::msp::read() as usize - 256;
        let mut p = bottom;
        while p < sp {
            core::ptr::write_volatile(p as *mut u32, PAINT);
            p += 4;
        }
    }
}

/// Bytes of stack ever used: from the top of RAM down to the lowest overwritten word.
fn stack_high_water() -> usize {
    // SAFETY: reads the painted region only.
    unsafe {
        let bottom = core::ptr::addr_of!(__sheap) as usize;
        let top = core::ptr::addr_of!(_stack_start) as usize;
        let mut p = bottom;
        while p < top && core::ptr::read_volatile(p as *const u32) == PAINT {
            p += 4;
        }
        top - p
    }
}

fn f32_at(b: &[u8], i: usize) -> f32 {
    let at = 4 * i;
    match b.get(at..at + 4) {
        Some(w) => f32::from_le_bytes([w[0], w[1], w[2], w[3]]),
        None => f32::NAN,
    }
}

fn u32_at(b: &[u8], i: usize) -> u32 {
    f32_at(b, i).to_bits()
}

#[entry]
fn main() -> ! {
    paint_stack();
    let mut out = match hio::hstdout() {
        Ok(s) => Out(s),
        Err(()) => {
            debug::exit(debug::EXIT_FAILURE);
            loop {}
        }
    };
    let Some(mut p) = cortex_m::Peripherals::take() else {
        out.line(format_args!("err the peripherals are taken"));
        debug::exit(debug::EXIT_FAILURE);
        loop {}
    };
    let syst = &mut p.SYST;
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(RELOAD);
    syst.clear_current();
    syst.enable_interrupt();
    syst.enable_counter();
    // The counter reloads from 0 on its first tick (without setting COUNTFLAG): wait for it.
    while SYST::get_current() == 0 {}
    let ((), cal) = timed(|| spin(CALIBRATION_LOOPS));
    out.line(format_args!("board {BOARD}"));
    out.line(format_args!("cal {} {cal}", 2 * CALIBRATION_LOOPS));

    let model = match blob::load(BLOB) {
        Ok(m) => m,
        Err(e) => fail(&mut out, "blob", e),
    };
    let d = model.dims();
    let (d_a, d_o) = (d.d_a, d.d_o);
    let (steps, plan_len) = (u32_at(INPUT, 0) as usize, u32_at(INPUT, 1) as usize);
    let width = d_a + 2 * d_o;
    let row = |t: usize, c: usize| f32_at(INPUT, 2 + t * width + c);
    let mut state: State<f32, P_CAP, W_CAP, H_CAP> = match State::initial(&model) {
        Ok(s) => s,
        Err(e) => fail(&mut out, "state", e),
    };
    let has_policy = model.has_policy();
    // [o_t, o_{t−1}], both the first observation before the first step.
    let mut recent = [0.0f32; IO_CAP];
    for c in 0..d_o {
        recent[c] = row(0, d_a + d_o + c);
        recent[d_o + c] = row(0, d_a + d_o + c);
    }
    let n_recent = pscm_core::policy::recent_len(&model);
    let (mut step_total, mut step_max, mut act_total) = (0u64, 0u64, 0u64);
    let mut a = [0.0f32; IO_CAP];
    let mut o = [0.0f32; IO_CAP];
    for t in 0..steps {
        for c in 0..d_a {
            a[c] = row(t, c);
        }
        for c in 0..d_o {
            o[c] = row(t, d_a + c);
        }
        let (r, ticks) = timed(|| step(&model, &mut state, &a[..d_a], &o[..d_o]));
        if let Err(e) = r {
            fail(&mut out, "step", e);
        }
        step_total += ticks;
        step_max = step_max.max(ticks);
        out.words("q", t, state.as_slice());
        if has_policy {
            recent.copy_within(0..d_o, d_o);
            for c in 0..d_o {
                recent[c] = row(t, d_a + d_o + c);
            }
            let mut next = [0.0f32; IO_CAP];
            let (r, ticks) = timed(|| act(&model, &state, &recent[..n_recent], &mut next[..d_a]));
            if let Err(e) = r {
                fail(&mut out, "act", e);
            }
            act_total += ticks;
            out.words("a", t, &next[..d_a]);
        }
    }
    let mut plan = [0.0f32; IO_CAP];
    for (i, x) in plan.iter_mut().take(plan_len).enumerate() {
        *x = f32_at(INPUT, 2 + steps * width + i);
    }
    // Where the time goes: the features of the last step's (a, o) — the very calls `step`
    // makes first — and of the plan, the forecast's first call, timed on their own.
    let [act_map, obs_map, fut_act_map] = model.feature_maps();
    let mut phi = [0.0f32; P_CAP];
    let ((), step_features) = timed(|| {
        act_map.apply(&a[..d_a], &mut phi[..d.p_a]);
        obs_map.apply(&o[..d_o], &mut phi[..d.p_o]);
    });
    core::hint::black_box(&phi);
    let ((), forecast_features) = timed(|| {
        fut_act_map.apply(&plan[..plan_len], &mut phi[..d.p_fa]);
    });
    core::hint::black_box(&phi);
    let mut fc = [0.0f32; IO_CAP];
    let n_out = d.k * d_o;
    let (r, f_ticks) = timed(|| forecast(&model, &state, &plan[..plan_len], &mut fc[..n_out]));
    if let Err(e) = r {
        fail(&mut out, "forecast", e);
    }
    out.words("f", 0, &fc[..n_out]);
    out.line(format_args!("ticks step {step_total} {step_max} {steps}"));
    out.line(format_args!("ticks act {act_total}"));
    out.line(format_args!("ticks forecast {f_ticks}"));
    out.line(format_args!(
        "ticks features {step_features} {forecast_features}"
    ));
    // Where a step goes: the last (a, o) once more, from a copy of the final state, the timer
    // read as each phase ends (features, extended state, covariance, solve, new state).
    let mut probe_state = state;
    let mut marks = [0u32; 6];
    let mut n_marks = 1;
    marks[0] = SYST::get_current();
    let r =
        pscm_core::filter::step_probed(&model, &mut probe_state, &a[..d_a], &o[..d_o], &mut |_| {
            if let Some(m) = marks.get_mut(n_marks) {
                *m = SYST::get_current();
            }
            n_marks += 1;
        });
    if let Err(e) = r {
        fail(&mut out, "probed step", e);
    }
    // The counter runs down and wraps at RELOAD + 1; each phase is far shorter than a wrap.
    let span = |i: usize| marks[i - 1].wrapping_sub(marks[i]) & RELOAD;
    out.line(format_args!(
        "ticks phases {} {} {} {} {}",
        span(1),
        span(2),
        span(3),
        span(4),
        span(5)
    ));
    out.line(format_args!("stack {}", stack_high_water()));
    out.line(format_args!("done"));
    debug::exit(debug::EXIT_SUCCESS);
    loop {}
}
