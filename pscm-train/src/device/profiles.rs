//! MCU profiles: clock, flash, RAM and cycles per operation, and the estimate of µs per step
//! from the counted operations.
//!
//! The costs are per operation *of the core's compiled loops* (a multiply comes with the loads
//! of a weight and an operand, the index arithmetic and the bounds checks), so they are not
//! instruction latencies. For the three Arm profiles they are **measured**: the firmware of
//! `cortex-m/`, run under QEMU with instruction counting (`pscm-firmware-sim qemu`), on 27
//! synth models (p ∈ {5, 10, 20} × D ∈ {50, 100, 300} × f32/i16/i8), fitted by least squares
//! to the counted operations of each step and forecast: per multiply-add, per sine or cosine,
//! per division or square root (which also carries the solve's per-pivot work), and per
//! regenerated frequency (an f64 Box–Muller) from blobs with `--regenerate-features`. Boards
//! (fitted 2026-12-21, after the column-block kernels; `docs/DEVICE.md`): STM32F405
//! (`cortex-m4f`: a multiply-add 7.3 instructions, a sine or cosine 76, a division or square
//! root 150), MPS2 AN500 Cortex-M7 with a double-precision FPU (`cortex-m7`: 6.4, 76 and
//! 100), both fitted for the least largest relative error; nRF51 Cortex-M0 (`cortex-m0plus`,
//! the same ARMv6-M instruction set: 265 and 1,341, all in soft float, by least squares, its
//! division and square root held at an earlier fit's 450, which the fits leave
//! undetermined). The fit is within −19…+19 % (M4F), −22…+22 % (M7: the quantised types'
//! conversions, which one cost per multiply-add cannot follow, put it 2 points outside
//! ±20 %) and −12…+12 % (M0) of every measured step and forecast. The regenerated
//! frequency's cost (6,260, 411 and 18,870)
//! is the former fit's: that path did not change. They count
//! instructions, used here as cycles: flash wait states and stalls (more cycles) and the M7's
//! dual issue (fewer) are not in them. The ESP32-S3's figures are unmeasured estimates (its
//! Xtensa LX7 has a single-precision FPU with pipelined add/mul/madd but no divide or square
//! root; ±50 %). A profile file (`--profile-file`) overrides them with figures of your own.

use super::counted::OpCounts;
use serde::{Deserialize, Serialize};

/// One target.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    /// Name used on the command line.
    pub name: String,
    /// What it stands for.
    pub description: String,
    /// Core clock in Hz.
    pub clock_hz: f64,
    /// Flash bytes available for the model blob.
    pub flash_bytes: usize,
    /// RAM bytes available for the filter state and scratch.
    pub ram_bytes: usize,
    /// Cycles per addition or subtraction.
    pub add: f64,
    /// Cycles per multiplication, with its operand loads.
    pub mul: f64,
    /// Cycles per division.
    pub div: f64,
    /// Cycles per square root.
    pub sqrt: f64,
    /// Cycles per sine or cosine.
    pub trig: f64,
    /// Cycles per comparison.
    pub cmp: f64,
    /// Cycles per regenerated random frequency (an f64 Box–Muller: log, sqrt, cos in software).
    pub normal: f64,
}

fn profile(
    name: &str,
    description: &str,
    mhz: f64,
    flash_kib: usize,
    ram_kib: usize,
    ops: [f64; 7],
) -> Profile {
    let [add, mul, div, sqrt, trig, cmp, normal] = ops;
    Profile {
        name: name.into(),
        description: description.into(),
        clock_hz: mhz * 1e6,
        flash_bytes: flash_kib * 1024,
        ram_bytes: ram_kib * 1024,
        add,
        mul,
        div,
        sqrt,
        trig,
        cmp,
        normal,
    }
}

/// The built-in profiles.
pub fn builtin() -> Vec<Profile> {
    vec![
        profile(
            "cortex-m4f",
            "Cortex-M4F at 168 MHz (STM32F407 class: 1 MiB flash, 192 KiB RAM)",
            168.0,
            1024,
            192,
            [1.0, 6.3, 150.0, 150.0, 76.0, 2.0, 6260.0],
        ),
        profile(
            "cortex-m7",
            "Cortex-M7 at 480 MHz (STM32H743 class: 2 MiB flash, 1 MiB RAM)",
            480.0,
            2048,
            1024,
            [1.0, 5.4, 100.0, 100.0, 76.0, 1.0, 411.0],
        ),
        profile(
            "cortex-m0plus",
            "Cortex-M0+ at 64 MHz, no FPU (STM32G0B1 class: 512 KiB flash, 144 KiB RAM)",
            64.0,
            512,
            144,
            [132.3, 132.3, 450.0, 450.0, 1341.0, 30.0, 18870.0],
        ),
        profile(
            "esp32-s3",
            "ESP32-S3 (Xtensa LX7) at 240 MHz (8 MiB flash module, 512 KiB SRAM)",
            240.0,
            8192,
            512,
            [1.0, 3.0, 30.0, 30.0, 100.0, 2.0, 2000.0],
        ),
    ]
}

/// The built-in profile called `name`.
pub fn find(name: &str) -> Option<Profile> {
    builtin().into_iter().find(|p| p.name == name)
}

impl Profile {
    /// Estimated cycles for `ops` plus `normals` regenerated frequencies.
    pub fn cycles(&self, ops: &OpCounts, normals: u64) -> f64 {
        ops.add as f64 * self.add
            + ops.mul as f64 * self.mul
            + ops.div as f64 * self.div
            + ops.sqrt as f64 * self.sqrt
            + ops.trig as f64 * self.trig
            + ops.cmp as f64 * self.cmp
            + normals as f64 * self.normal
    }

    /// Estimated microseconds for `ops` plus `normals` regenerated frequencies.
    pub fn micros(&self, ops: &OpCounts, normals: u64) -> f64 {
        1e6 * self.cycles(ops, normals) / self.clock_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn micros_are_cycles_over_clock() {
        let p = find("cortex-m4f").unwrap();
        let ops = OpCounts {
            add: 100,
            mul: 100,
            div: 1,
            sqrt: 1,
            trig: 2,
            cmp: 0,
        };
        // 100·1 + 100·6.3 + 150 + 150 + 2·76 = 1182 cycles at 168 MHz
        assert!((p.cycles(&ops, 0) - 1182.0).abs() < 1e-9);
        assert!((p.micros(&ops, 0) - 1182.0 / 168.0).abs() < 1e-9);
        assert!((p.cycles(&OpCounts::default(), 2) - 12520.0).abs() < 1e-9);
        assert_eq!(builtin().len(), 4);
        assert!(find("z80").is_none());
    }
}
