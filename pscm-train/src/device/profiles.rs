//! MCU profiles: clock, flash, RAM and cycles per operation, and the estimate of µs per step
//! from the counted operations.
//!
//! The costs are per operation *of the core's compiled loops* (a multiply comes with the loads
//! of a weight and an operand, the index arithmetic and the bounds checks), so they are not
//! instruction latencies. For the three Arm profiles they are **measured**: the firmware of
//! `cortex-m/`, run under QEMU with instruction counting (`pscm-firmware-sim qemu`), on 27
//! synth models (p ∈ {5, 10, 20} × D ∈ {50, 100, 300} × f32/i16/i8), fitted to the counted
//! operations of each step and forecast: per multiply-add *of a model of that weight type*
//! (the quantised rows convert each weight and fold a scale: `mul_i16`, `mul_i8`), per sine or cosine, per division or square root (which also carries the solve's
//! per-pivot work), and per regenerated frequency (an f64 Box–Muller) from blobs with
//! `--regenerate-features`. Boards (fitted 2026-12-21 for the least largest relative error;
//! `docs/DEVICE.md`; the M4F's and M7's multiplications and sine refitted 2026-12-25 by
//! `FIT=mul,mul_i16,mul_i8,trig scripts/profile-fit` over the 54 f32, i16 and i8 runs a
//! board of `WEIGHTS="f32 i16 i8" FILTERS="kbr bilinear" scripts/qemu-sweep` on the build
//! with the f32 feature maps in blocks): STM32F405 (`cortex-m4f`: a multiply-add 5.2 / 8.3 /
//! 8.0 instructions in an f32 / i16 / i8 model, a sine or cosine 60.0, a division or square
//! root 215), MPS2 AN500 Cortex-M7 with a double-precision FPU (`cortex-m7`: 4.4 / 7.4 / 7.1,
//! 59.4 and 191), nRF51 Cortex-M0 (`cortex-m0plus`, the same ARMv6-M instruction set: 208.0 /
//! 264.1 / 256.8 and 1,757, all in soft float, the addition priced as the f32 multiplication,
//! its division and square root held at an earlier fit's 450, which the fits leave
//! undetermined; its code did not change). The fit is within −15.9…+15.4 % (M4F),
//! −17.3…+18.0 % (M7) and −11.7…+10.2 % (M0) of every measured step and forecast of those
//! sweeps. The integer path (q15 blobs; refitted 2026-12-25 by `HOLD=conv=20
//! scripts/profile-fit` over the 51 runs of `WEIGHTS=q15 FILTERS="kbr bilinear"
//! scripts/qemu-sweep` — both filters — of the build with W_h output-major, the other costs
//! held) adds an integer multiply-add of a sum taken block by block (`imac`, the products by
//! columns, the general dots, the solve's, the phases': 12.5 / 13.0 / 25.2 instructions on the
//! M4F / M7 / M0), one of a one-pass dot over a contiguous row, two a pair (`idot`, the feature
//! maps' projections and the one-block dots: 1.6 / 1.9 / 14.1), a conversion between a float
//! and a mantissa (`conv`: 20, held — the free fit makes it negative), an integer sine–cosine
//! pair with its phase (`itrig`: 71.1 / 69.8 / 115.1) and a call of one of the integer kernels
//! (`icall`, its set-up and loop ends: 798 / 797 / 1,837), within −14.5…+14.4 % (M4F),
//! −14.1…+14.1 % (M7) and −4.7…+4.7 % (M0) of every step and forecast. The sweep's
//! models do not separate the costs well (their counts grow together): the sum is what
//! predicts, not any figure alone (docs/DEVICE.md). The regenerated frequency's cost (6,260, 411 and 18,870) is the former fit's:
//! that path did not change. They count instructions, used here as cycles: flash wait states and stalls (more cycles) and the M7's
//! dual issue (fewer) are not in them. The ESP32-S3's figures are unmeasured estimates (its
//! Xtensa LX7 has a single-precision FPU with pipelined add/mul/madd but no divide or square
//! root; ±50 %). A profile file (`--profile-file`) overrides them with figures of your own.

use super::counted::OpCounts;
use pscm_core::blob::WeightType;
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
    /// Cycles per multiplication, with its operand loads, in a model of f32 weights.
    pub mul: f64,
    /// Cycles per multiplication in a model of i16 weights (the row kernels convert each
    /// weight to float and fold its row's scale); `mul` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mul_i16: Option<f64>,
    /// Cycles per multiplication in a model of i8 weights; `mul` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mul_i8: Option<f64>,
    /// Cycles per integer multiply-add of the integer path (a q15 model's sums over its
    /// weights, with their loads); `mul` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imac: Option<f64>,
    /// Cycles per integer multiply-add taken two a pair over contiguous rows (the feature
    /// maps' projections and the output-major products: the M4's dual multiply-add);
    /// `imac` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub idot: Option<f64>,
    /// Cycles per conversion between a float and an integer mantissa (the integer path's
    /// quantisation and its block sums' conversion back); `mul` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conv: Option<f64>,
    /// Cycles per sine–cosine pair of the integer path (its table and interpolation);
    /// `trig` when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub itrig: Option<f64>,
    /// Cycles per call of one of the integer path's kernels (its set-up and loop ends, which
    /// the costs per operation do not carry); none when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub icall: Option<f64>,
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
    quantised_mul: Option<[f64; 2]>,
    integer: Option<[f64; 5]>,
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
        mul_i16: quantised_mul.map(|m| m[0]),
        mul_i8: quantised_mul.map(|m| m[1]),
        imac: integer.map(|c| c[0]),
        idot: integer.map(|c| c[1]),
        conv: integer.map(|c| c[2]),
        itrig: integer.map(|c| c[3]),
        icall: integer.map(|c| c[4]),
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
            [1.0, 4.2, 215.0, 215.0, 60.0, 2.0, 6260.0],
            Some([7.3, 7.0]),
            Some([12.5, 1.6, 20.0, 71.1, 798.0]),
        ),
        profile(
            "cortex-m7",
            "Cortex-M7 at 480 MHz (STM32H743 class: 2 MiB flash, 1 MiB RAM)",
            480.0,
            2048,
            1024,
            [1.0, 3.4, 191.0, 191.0, 59.4, 1.0, 411.0],
            Some([6.4, 6.1]),
            Some([13.0, 1.9, 20.0, 69.8, 797.4]),
        ),
        profile(
            "cortex-m0plus",
            "Cortex-M0+ at 64 MHz, no FPU (STM32G0B1 class: 512 KiB flash, 144 KiB RAM)",
            64.0,
            512,
            144,
            [104.0, 104.0, 450.0, 450.0, 1757.4, 30.0, 18870.0],
            Some([160.1, 152.8]),
            Some([25.2, 14.1, 20.0, 115.1, 1837.1]),
        ),
        profile(
            "esp32-s3",
            "ESP32-S3 (Xtensa LX7) at 240 MHz (8 MiB flash module, 512 KiB SRAM)",
            240.0,
            8192,
            512,
            [1.0, 3.0, 30.0, 30.0, 100.0, 2.0, 2000.0],
            None,
            None,
        ),
    ]
}

/// The built-in profile called `name`.
pub fn find(name: &str) -> Option<Profile> {
    builtin().into_iter().find(|p| p.name == name)
}

impl Profile {
    /// Cycles per multiplication in a model of `weights`.
    pub fn mul_of(&self, weights: WeightType) -> f64 {
        match weights {
            WeightType::F32 => self.mul,
            WeightType::I16 => self.mul_i16.unwrap_or(self.mul),
            WeightType::I8 => self.mul_i8.unwrap_or(self.mul),
            // The integer path's float multiplications are f32 ones (its sums over the
            // weights are `imac`).
            WeightType::Q15 => self.mul,
        }
    }

    /// Estimated cycles for `ops` plus `normals` regenerated frequencies, in a model of
    /// `weights`.
    pub fn cycles(&self, ops: &OpCounts, normals: u64, weights: WeightType) -> f64 {
        ops.add as f64 * self.add
            + ops.mul as f64 * self.mul_of(weights)
            + ops.div as f64 * self.div
            + ops.sqrt as f64 * self.sqrt
            + ops.trig as f64 * self.trig
            + ops.cmp as f64 * self.cmp
            + ops.imac as f64 * self.imac.unwrap_or(self.mul)
            + ops.idot as f64 * self.idot.or(self.imac).unwrap_or(self.mul)
            + ops.conv as f64 * self.conv.unwrap_or(self.mul)
            + ops.itrig as f64 * self.itrig.unwrap_or(self.trig)
            + ops.icall as f64 * self.icall.unwrap_or(0.0)
            + normals as f64 * self.normal
    }

    /// Estimated microseconds for `ops` plus `normals` regenerated frequencies, in a model of
    /// `weights`.
    pub fn micros(&self, ops: &OpCounts, normals: u64, weights: WeightType) -> f64 {
        1e6 * self.cycles(ops, normals, weights) / self.clock_hz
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
            ..OpCounts::default()
        };
        // 100·1 + 100·4.2 + 215 + 215 + 2·60 = 1070 cycles at 168 MHz
        let f32 = WeightType::F32;
        assert!((p.cycles(&ops, 0, f32) - 1070.0).abs() < 1e-9);
        assert!((p.micros(&ops, 0, f32) - 1070.0 / 168.0).abs() < 1e-9);
        assert!((p.cycles(&OpCounts::default(), 2, f32) - 12520.0).abs() < 1e-9);
        // The quantised types' multiplications: 7.3 and 7.0 cycles, not 4.2.
        assert!((p.cycles(&ops, 0, WeightType::I16) - (1070.0 + 310.0)).abs() < 1e-9);
        assert!((p.cycles(&ops, 0, WeightType::I8) - (1070.0 + 280.0)).abs() < 1e-9);
        // The integer path's operations: 10 integer multiply-adds at 12.5, 20 taken two a
        // pair at 1.6, 2 conversions at 20, one integer sine–cosine pair at 71.1, 3 calls
        // of its kernels at 798; q15's float multiplications are f32's.
        let int = OpCounts {
            imac: 10,
            idot: 20,
            conv: 2,
            itrig: 1,
            icall: 3,
            ..ops
        };
        let q15 = 1070.0 + 125.0 + 32.0 + 40.0 + 71.1 + 2394.0;
        assert!((p.cycles(&int, 0, WeightType::Q15) - q15).abs() < 1e-9);
        assert_eq!(builtin().len(), 4);
        assert!(find("z80").is_none());
    }

    /// A profile file written before the per-type costs still reads: its multiplications
    /// cost `mul` in every weight type; a file that gives them is read back whole.
    #[test]
    fn a_profile_without_quantised_costs_prices_every_type_alike() {
        let mut old = serde_json::to_value(find("esp32-s3").unwrap()).unwrap();
        assert!(old.get("mul_i16").is_none(), "{old}");
        old["mul"] = 4.0.into();
        let p: Profile = serde_json::from_value(old).unwrap();
        for w in [
            WeightType::F32,
            WeightType::I16,
            WeightType::Q15,
            WeightType::I8,
        ] {
            assert_eq!(p.mul_of(w), 4.0);
        }
        // Without the integer path's costs its operations are priced as their float kin,
        // and its kernels' calls at nothing.
        let ops = OpCounts {
            imac: 1,
            idot: 1,
            conv: 1,
            itrig: 1,
            icall: 5,
            ..OpCounts::default()
        };
        assert_eq!(p.cycles(&ops, 0, WeightType::Q15), 4.0 + 4.0 + 4.0 + p.trig);
        let m7 = find("cortex-m7").unwrap();
        let back: Profile = serde_json::from_str(&serde_json::to_string(&m7).unwrap()).unwrap();
        assert_eq!(back, m7);
        assert_eq!(back.mul_of(WeightType::I16), 6.4);
    }
}
