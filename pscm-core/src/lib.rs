//! `pscm-core`: the filter and forecast arithmetic of a predictive state controlled model
//! (PSCM), written once for every target.
//!
//! The crate is `no_std`, uses no heap and never panics on bad data: every entry point checks
//! its inputs and returns an [`Error`], leaving the caller's state untouched. The arithmetic is
//! generic over the scalar ([`Real`]), so the host trainer's f64 reference *is* this code
//! instantiated in `f64`, and a device runs the very same steps in `f32`.
//!
//! The value chain, in the symbols of `ALGORITHM.md`:
//! - [`blob`]: the model blob (header, postcard payload, CRC-32) read in place from flash;
//! - [`rng`]: the portable generator that defines the random Fourier frequencies `V_X`;
//! - [`features`]: `φ_X(x) = U_Xᵀ z(x)`, random Fourier features projected to `p` dimensions;
//! - [`linalg`]: the small dense kernels (Cholesky, conditional operators) the filter needs;
//! - [`tensor`]: [`Tensor`], a matrix read in place from f64 memory or blob bytes (f32, i16, i8);
//! - [`model`]: [`ModelRef`], a checked view of every parameter tensor;
//! - [`filter`]: `q_{t+1} = f(q_t, a_t, o_t)`, the kernel-Bayes-rule state update (§5);
//! - [`mod@forecast`]: the k-step forecast given the planned actions (§6);
//! - [`linear`]: the linear path beside the state, `W_linᵀ x_t` of the recent pairs and the plan;
//! - [`increments`]: models of observation increments for drifting observations;
//! - [`policy`]: the reactive policy over the state, `a_{t+1} = clip(μ(q_t, o_t, o_{t−1}))` (§9).
#![no_std]
#![forbid(unsafe_code)]

pub mod blob;
pub mod crc32;
pub mod error;
pub mod features;
pub mod filter;
pub mod forecast;
pub mod increments;
pub mod linalg;
pub mod linear;
pub mod model;
pub mod policy;
pub mod real;
pub mod rng;
pub mod tensor;

pub use error::Error;
pub use features::FeatureMapRef;
#[cfg(feature = "host")]
pub use filter::HostState;
pub use filter::{State, step, step_features};
pub use forecast::forecast;
pub use model::{Dims, ModelRef};
pub use policy::{PolicyRef, act, act_sampled};
pub use real::Real;
pub use tensor::{Storage, Tensor};
