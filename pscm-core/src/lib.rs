#![doc = include_str!("../README.md")]
//!
//! ## Modules, in the symbols of the algorithm
//! - [`blob`]: the model blob (header, postcard payload, CRC-32) read in place from flash;
//! - [`filter`]: `q_{t+1} = f(q_t, a_t, o_t)`, the kernel-Bayes-rule state update (§5), and
//!   [`State`];
//! - [`bilinear`]: the bilinear (PSRNN) filter, a normalised multiplicative update with no
//!   solve, in place of kernel Bayes rule;
//! - [`mod@forecast`]: the k-step forecast given the planned actions (§6);
//! - [`linear`]: the linear path beside the state, `W_linᵀ x_t` of the recent pairs and the
//!   plan, direct or rolled out;
//! - [`increments`]: models of observation increments for drifting observations;
//! - [`policy`]: the reactive policy over the state, `a_{t+1} = clip(μ(q_t, o_t, o_{t−1}))`
//!   (§9);
//! - [`real`]: the scalar the arithmetic is generic over; [`error`]: the one error type.
#![no_std]
#![forbid(unsafe_code)]

pub mod bilinear;
pub mod blob;
pub mod error;
pub mod filter;
pub mod forecast;
pub mod increments;
pub mod linear;
mod model;
pub mod policy;
pub mod real;

// The kernels under the filter: public for the host crates of this workspace (the trainer's
// f64 reference runs them, the tests pin them), hidden from the documented API because a
// firmware never calls them and they change with the arithmetic.
#[doc(hidden)]
pub mod crc32;
#[doc(hidden)]
pub mod features;
#[doc(hidden)]
pub mod fixed;
#[doc(hidden)]
pub mod linalg;
#[doc(hidden)]
pub mod rng;
#[doc(hidden)]
pub mod tensor;

pub use error::Error;
#[doc(hidden)]
pub use features::FeatureMapRef;
#[cfg(feature = "host")]
pub use filter::HostState;
pub use filter::{State, step, step_features};
pub use forecast::forecast;
#[cfg(feature = "host")]
pub use model::ModelParts;
pub use model::{Dims, ModelRef};
#[doc(hidden)]
pub use policy::PolicyRef;
pub use policy::{act, act_sampled};
pub use real::Real;
#[doc(hidden)]
pub use tensor::{Storage, Tensor};
