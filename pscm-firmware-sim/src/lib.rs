//! `pscm-firmware-sim`: a host-run simulator of a controller firmware built on `pscm-core`,
//! for firmware CI: the exact device code path on the host, its operation budget per MCU, and
//! its conformance against the f64 reference.
//!
//! - [`firmware`]: the controller loop (flash region, RAM budget, fault policy) on the core only;
//! - [`counted`], [`profiles`]: the counting `f32` and the MCU profiles, `pscm-train`'s
//!   (`tune` checks the same figures), re-exported;
//! - [`sim`]: budgets, conformance runs and streams over trajectories;
//! - [`closed_loop`]: the firmware controlling an environment, next to the f64 agent;
//! - [`qemu`]: the Cortex-M firmware (`cortex-m/`) built for a board and run under QEMU.
//!
//! `smoke/` holds the `no_std` smoke firmware, built on its own by `.ci/run`; `cortex-m/` the
//! firmware for real Cortex-M boards.
#![forbid(unsafe_code)]

pub mod closed_loop;
pub mod firmware;
pub mod qemu;
pub mod sim;
pub use pscm_train::device::{counted, profiles};
