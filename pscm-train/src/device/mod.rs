//! What a model costs on a device, computed on the host: the operations of the core's step,
//! forecast and `act` counted with [`counted::Counted`] arithmetic (the device's f32 path, bit
//! for bit), their µs on MCU [`profiles`], and the blob's flash and RAM ([`budget()`]).
//!
//! `tune --profile` keeps only the settings that fit; `pscm-firmware-sim budget` prints the
//! same figures (it re-exports these modules).

pub mod budget;
pub mod counted;
pub mod export;
pub mod profiles;

pub use budget::{Budget, Fit, budget};
