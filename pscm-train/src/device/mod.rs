//! What a model becomes on a device, computed on the host: the blob it is written to
//! ([`export`]: f32, i16 or i8 weights, frequencies stored or regenerated), the operations of
//! the core's step, forecast and `act` counted with [`counted::Counted`] arithmetic (the
//! device's f32 path, bit for bit), their µs on MCU [`profiles`], and the blob's flash and RAM
//! ([`budget()`]).
//!
//! `tune --profile` keeps only the settings that fit; `pscm-firmware-sim budget` prints the
//! same figures (it re-exports these modules).

pub mod budget;
pub mod counted;
pub mod export;
pub mod profiles;

pub use budget::{Budget, Fit, budget};
