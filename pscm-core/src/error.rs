//! The one error type of the core: small, `Copy`, and precise about what failed.

use core::fmt;

/// Everything that can go wrong in the core. Each variant names the offending item so a
/// firmware log line is enough to find the cause.
///
/// `#[non_exhaustive]`: a later version may add variants (a new section, a new check), so a
/// `match` on it ends in a wildcard arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Error {
    /// A parameter tensor does not have the length its dimensions require.
    Dimension {
        /// Which tensor (e.g. `"w_ex"`).
        tensor: &'static str,
        /// The length the model's dimensions imply.
        expected: usize,
        /// The length that was supplied.
        found: usize,
    },
    /// An input vector (action, observation, future actions or output buffer) has the wrong length.
    InputLength {
        /// Which input (e.g. `"action"`).
        input: &'static str,
        /// The required length.
        expected: usize,
        /// The supplied length.
        found: usize,
    },
    /// An input holds NaN or ±infinity at `index`.
    NonFinite {
        /// Which input (e.g. `"observation"`).
        input: &'static str,
        /// The first non-finite coordinate.
        index: usize,
    },
    /// A value exceeds a compile-time capacity (state length or scratch space).
    Capacity {
        /// Which capacity (e.g. `"state"`).
        what: &'static str,
        /// What the model needs.
        needed: usize,
        /// What is available.
        available: usize,
    },
    /// A Cholesky factorisation met a non-positive pivot: the regularised matrix is not
    /// positive definite (λ too small, or corrupted parameters).
    NotPositiveDefinite {
        /// The pivot index that failed.
        index: usize,
    },
    /// A scalar parameter is out of range (must be positive and finite).
    InvalidParameter {
        /// Which parameter (e.g. `"lambda"`).
        name: &'static str,
    },
    /// A blob does not start with the magic `PSCM`.
    BadMagic,
    /// A blob's format version is not one this build reads.
    UnsupportedVersion {
        /// The blob's version.
        found: u16,
        /// The newest version this build reads (it reads every one from 1).
        supported: u16,
    },
    /// A blob's flags name an unknown weight type or set reserved bits, or a q15 blob lacks
    /// a bit of its layouts (interleaved projections, output-major bilinear factors: a blob
    /// of the layout before them; re-export the model).
    BadFlags {
        /// The flags field.
        found: u16,
    },
    /// A blob's length disagrees with its header (truncated or padded).
    Length {
        /// The length the header implies.
        expected: usize,
        /// The length supplied.
        found: usize,
    },
    /// A blob's CRC-32 does not match its contents.
    Crc {
        /// The CRC in the trailer.
        stored: u32,
        /// The CRC of the bytes.
        computed: u32,
    },
    /// A blob's payload does not decode.
    Payload,
    /// The state update produced NaN or ±infinity (the state was left as it was).
    Diverged,
    /// A model parameter holds NaN or ±infinity (a corrupt or badly exported blob).
    NonFiniteParameter {
        /// Which tensor (e.g. `"w_ex"`, `"obs_map.proj scales"`).
        tensor: &'static str,
        /// The first non-finite element.
        index: usize,
    },
    /// A model dimension is 0.
    ZeroDimension {
        /// Which dimension (e.g. `"d_o"`).
        name: &'static str,
    },
    /// A size computed from the dimensions overflows `usize`.
    Overflow {
        /// Which size.
        what: &'static str,
    },
    /// The model has no policy section, so it cannot act (a forecasting model).
    NoPolicy,
    /// The model has a linear path, whose history needs the raw action and observation:
    /// [`crate::step_features`] cannot update it (call [`crate::step`]).
    NeedsRawInputs,
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Error::Dimension {
                tensor,
                expected,
                found,
            } => {
                write!(
                    f,
                    "tensor `{tensor}` has {found} elements, its dimensions need {expected}"
                )
            }
            Error::InputLength {
                input,
                expected,
                found,
            } => {
                write!(f, "input `{input}` has length {found}, expected {expected}")
            }
            Error::NonFinite { input, index } => {
                write!(f, "input `{input}` is not finite at index {index}")
            }
            Error::Capacity {
                what,
                needed,
                available,
            } => {
                write!(
                    f,
                    "{what} needs {needed} elements but the capacity is {available}"
                )
            }
            Error::NotPositiveDefinite { index } => {
                write!(f, "matrix is not positive definite (pivot {index})")
            }
            Error::InvalidParameter { name } => {
                write!(f, "parameter `{name}` must be positive and finite")
            }
            Error::BadMagic => write!(f, "not a pscm blob (magic is not `PSCM`)"),
            Error::UnsupportedVersion { found, supported } => {
                write!(
                    f,
                    "blob format version {found}, this build reads versions 1 to {supported}"
                )
            }
            Error::BadFlags { found } if found & 0b11 == 3 && found & 0x10 == 0 => write!(
                f,
                "blob flags {found:#06x}: a q15 blob of the layout before interleaved \
                 projections (flag bit 4), which this build does not read; export the model again"
            ),
            Error::BadFlags { found } if found & 0b11 == 3 && found & 0x20 == 0 => write!(
                f,
                "blob flags {found:#06x}: a q15 blob of the layout before output-major bilinear \
                 factors (flag bit 5), which this build does not read; export the model again"
            ),
            Error::BadFlags { found } => write!(
                f,
                "blob flags {found:#06x} name no known weight type, set reserved bits, or set \
                 bit 4 or 5 (the q15 layouts) without the q15 weight type"
            ),
            Error::Length { expected, found } => {
                write!(f, "blob has {found} bytes, its header says {expected}")
            }
            Error::Crc { stored, computed } => {
                write!(
                    f,
                    "blob CRC-32 mismatch: stored {stored:#010x}, computed {computed:#010x}"
                )
            }
            Error::Payload => write!(f, "blob payload does not decode"),
            Error::Diverged => write!(f, "the state update produced a non-finite value"),
            Error::NonFiniteParameter { tensor, index } => write!(
                f,
                "parameter `{tensor}` is NaN or infinite at element {index}"
            ),
            Error::ZeroDimension { name } => {
                write!(
                    f,
                    "dimension `{name}` is 0; every dimension must be at least 1"
                )
            }
            Error::Overflow { what } => {
                write!(f, "the size of {what} overflows the address space")
            }
            Error::NeedsRawInputs => write!(
                f,
                "the model has a linear path, whose history needs the raw action and observation: call `step`, not `step_features`"
            ),
            Error::NoPolicy => write!(
                f,
                "the model has no policy (a forecasting model): export an agent that `pscm-train control --out` wrote to act"
            ),
        }
    }
}

impl core::error::Error for Error {}
