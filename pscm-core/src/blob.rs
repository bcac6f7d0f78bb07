//! The model blob: how a trained model travels to a device and sits in its flash
//! (specification: `pscm-core/BLOB.md`).
//!
//! ```text
//! offset  size  field
//! 0       4     magic "PSCM"
//! 4       2     format version, u16 LE: 1 model, 2 + policy section, 3 + environment
//!               record, 4 + linear path
//! 6       2     flags, u16 LE: bits 0–1 weight type (0 f32, 1 i16, 2 i8),
//!               bit 2 frequencies regenerated from the seed,
//!               bit 3 model of observation increments; other bits 0
//! 8       4     payload length n, u32 LE
//! 12      n     payload: postcard encoding of [`Payload`] (version ≥ 2: then of
//!               `Option<`[`PolicyWire`]`>`, ≥ 3: `Option<`[`EnvironmentWire`]`>`,
//!               4: `Option<`[`LinearWire`]`>`, 5–7 the recursive path's map and step
//!               byte, 8: `Option<`[`BilinearWire`]`>`)
//! 12+n    4     CRC-32 (IEEE) of bytes 0..12+n, u32 LE
//! ```
//!
//! [`load`] checks magic, version, flags, length and CRC before it reads the payload, then
//! builds a [`ModelRef`] whose tensors point into the blob's bytes (zero copy): postcard
//! writes each tensor as a length-prefixed byte string of little-endian elements, which the
//! [`crate::Tensor`] kernels read in place.

use crate::bilinear::BilinearRef;
use crate::crc32::crc32;
use crate::linear::{self, LinearRef, StepForm};
use crate::model::ModelParts;
use crate::policy::{InputLayout, PolicyRef};
use crate::tensor::Storage;
use crate::{Dims, Error, FeatureMapRef, ModelRef, Tensor};
use serde::{Deserialize, Serialize};

/// First four bytes of every blob.
pub const MAGIC: [u8; 4] = *b"PSCM";
/// The newest format version this build reads and writes (it reads every one from 1): the
/// sections of format 3 followed by the linear path's, for a model with one.
pub const FORMAT_VERSION: u16 = 8;
/// Format of a blob whose filter is the bilinear one ([`crate::bilinear`]): the sections of
/// format 7 (the linear path's possibly absent), then the filter's factors.
pub const BILINEAR_VERSION: u16 = 8;
/// Format of a blob whose recursive linear path has a control-affine step (format 7: bit 1 of
/// the step byte set; format 6 is the step byte of the plain step).
pub const AFFINE_VERSION: u16 = 7;
/// Format of a blob whose recursive linear path sees the history's differences with the plain
/// step (the step byte after the map, 1).
pub const STEP_FORM_VERSION: u16 = 6;
/// Format of a blob whose recursive linear path sees the history's levels (format 6 adds the
/// form's code after the map).
pub const RECURSIVE_VERSION: u16 = 5;
/// Format of a blob whose linear path has the direct form (format 5 adds the recursive form's map).
pub const LINEAR_VERSION: u16 = 4;
/// The version of an agent whose policy section is followed by the environment it was
/// trained on, and no linear path.
pub const ENVIRONMENT_VERSION: u16 = 3;
/// The version of an agent without an environment record (the policy section alone).
pub const POLICY_ONLY_VERSION: u16 = 2;
/// Longest environment name an agent's blob may hold, in bytes (UTF-8).
pub const MAX_ENVIRONMENT_NAME: usize = 64;
/// The version of a blob without a policy section: `encode` writes it so, byte for byte
/// the blob of format 1, which every reader of format 1 still loads.
pub const MODEL_ONLY_VERSION: u16 = 1;
/// Bytes before the payload.
pub const HEADER_LEN: usize = 12;
/// Bytes after the payload (the CRC).
pub const TRAILER_LEN: usize = 4;
/// Largest dimension (and number of frequencies) a blob may declare: far beyond any MCU
/// model, and above every D the trainer takes (the authors' D = 5000 among them; `train`
/// refuses more); products of dimensions are computed saturating, so no declared size can
/// overflow.
pub const MAX_DIM: u32 = 65_536;
/// Flag bit: frequencies are regenerated from the seed instead of stored.
pub const FLAG_REGENERATED: u16 = 1 << 2;
/// Flag bit: the model filters and forecasts observation increments.
pub const FLAG_INCREMENTS: u16 = 1 << 3;
/// Flag bit, set in every q15 blob and only there: the filter's feature-map projections are
/// stored output-major with each frequency's cosine and sine weights side by side (BLOB.md
/// "q15"). A q15 blob without it has the layout before that (2D × p rows) and is refused:
/// readers of that layout refuse this bit in turn, so neither misreads the other's blobs.
pub const FLAG_Q15_INTERLEAVED: u16 = 1 << 4;
/// Flag bit, set in every q15 blob and only there (with [`FLAG_Q15_INTERLEAVED`]): the
/// bilinear filter's four factors and the forecast's `W_h` are stored output-major, each the
/// transpose of its `input × output` matrix with one scale per output (BLOB.md "q15"), so that
/// each output of their products is one integer dot over a contiguous row. A q15 blob without it is of the layout
/// before (2026-12-24) and is refused, as readers before refuse the bit.
pub const FLAG_Q15_FACTORS_BY_OUTPUT: u16 = 1 << 5;

/// Both bits every q15 blob sets: the integer path's layouts.
const Q15_LAYOUT: u16 = FLAG_Q15_INTERLEAVED | FLAG_Q15_FACTORS_BY_OUTPUT;

/// How the weight tensors are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightType {
    /// Little-endian f32.
    F32 = 0,
    /// i16 with one f32 scale per row.
    I16 = 1,
    /// i8 with one f32 scale per row.
    I8 = 2,
    /// The bytes of [`WeightType::I16`], run by the integer path: the filter's and the
    /// feature maps' sums of products over the weights in integers ([`crate::fixed`]).
    Q15 = 3,
}

impl WeightType {
    /// Bytes per weight.
    pub const fn bytes(self) -> usize {
        match self {
            WeightType::F32 => 4,
            WeightType::I16 | WeightType::Q15 => 2,
            WeightType::I8 => 1,
        }
    }
}

/// The smallest input dimension `d` whose feature map a q15 blob stores with integer
/// frequencies ([`integer_frequencies`]). Below it `ωᵀs` is one float multiplication, which
/// costs less than the integer dot's quantisation, conversion and row scale.
pub const Q15_FREQS_MIN_INPUT: usize = 2;

/// Whether a feature map of input dimension `d` stores its frequencies as i16 with one f32
/// scale per row, the integer path's operand (BLOB.md "q15: the integer path"): in a q15 blob
/// whose frequencies are stored (not regenerated), for the filter's three maps of
/// `d ≥` [`Q15_FREQS_MIN_INPUT`]; the bytes `D×d` i16, then `D` f32 scales. Every other map
/// stores `D×d` f32.
pub const fn integer_frequencies(weights: WeightType, regenerated: bool, d: usize) -> bool {
    matches!(weights, WeightType::Q15) && !regenerated && d >= Q15_FREQS_MIN_INPUT
}

/// The fixed header of a blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Format version.
    pub version: u16,
    /// Weight storage.
    pub weights: WeightType,
    /// Frequencies regenerated from the seed.
    pub regenerated: bool,
    /// A model of observation increments.
    pub increments: bool,
    /// Payload length in bytes.
    pub payload_len: usize,
    /// The CRC-32 stored in the trailer.
    pub crc: u32,
}

impl Header {
    /// The flags field for these settings.
    pub const fn flags(weights: WeightType, regenerated: bool, increments: bool) -> u16 {
        weights as u16
            | if regenerated { FLAG_REGENERATED } else { 0 }
            | if increments { FLAG_INCREMENTS } else { 0 }
            | if matches!(weights, WeightType::Q15) {
                Q15_LAYOUT
            } else {
                0
            }
    }
}

// The payload's sections as postcard writes them. The reader decodes them in place; the writer
// (the `host` feature) fills them, so they are public there only.
pub use wire::EnvironmentWire;
#[cfg(not(feature = "host"))]
use wire::{BilinearWire, LinearWire, MapWire, Payload, PolicyWire, WeightWire};
#[cfg(feature = "host")]
pub use wire::{BilinearWire, LinearWire, MapWire, Payload, PolicyWire, WeightWire};

mod wire {
    use super::*;

    /// A weight tensor on the wire: elements, and per-row scales (empty for f32).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct WeightWire<'a> {
        /// Little-endian elements, row-major.
        #[serde(borrow)]
        pub data: &'a [u8],
        /// Little-endian f32 scales, one per row (quantised types only).
        #[serde(borrow)]
        pub scales: &'a [u8],
    }

    /// A feature map on the wire.
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct MapWire<'a> {
        /// Number of frequencies D.
        pub num_freqs: u32,
        /// Generator stream of the frequencies.
        pub stream: u64,
        /// Bandwidth σ (regenerated frequencies are `n/σ`).
        pub sigma: f64,
        /// Standardisation offset, f32 LE (`d`).
        #[serde(borrow)]
        pub offset: &'a [u8],
        /// Standardisation inverse scale, f32 LE (`d`).
        #[serde(borrow)]
        pub inv_scale: &'a [u8],
        /// Frequencies `D×d`, f32 LE; empty when regenerated; in a q15 blob's maps of
        /// `d ≥ 2`, `D×d` i16 LE then `D` f32 row scales ([`super::integer_frequencies`]).
        #[serde(borrow)]
        pub freqs: &'a [u8],
        /// Projection `2D×p`.
        #[serde(borrow)]
        pub proj: WeightWire<'a>,
    }

    /// The payload: dimensions, scalars and every tensor.
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct Payload<'a> {
        /// `[d_o, d_a, k, p, p_o, p_a, p_fo, p_fa, p_ξo, p_ξa, p_oo]`.
        pub dims: [u32; 11],
        /// Filter regulariser λ.
        pub lambda: f64,
        /// Optional state-norm clamp.
        pub state_norm_clamp: Option<f64>,
        /// Seed of the frequencies.
        pub seed: u64,
        /// `φ_o`.
        #[serde(borrow)]
        pub obs_map: MapWire<'a>,
        /// `φ_a`.
        #[serde(borrow)]
        pub act_map: MapWire<'a>,
        /// `φ_fa`.
        #[serde(borrow)]
        pub fut_act_map: MapWire<'a>,
        /// `W_ex`, `W_oo`, `U_ξa`, `U_oo`, `U_ξo`, `U_st`, `W_h`, in this order.
        #[serde(borrow)]
        pub weights: [WeightWire<'a>; 7],
        /// `q_0`, obs mean, obs scale, obs min, obs max: f32 LE vectors.
        #[serde(borrow)]
        pub vectors: [&'a [u8]; 5],
    }

    /// The policy section of a format-2 or format-3 blob (`pscm-core/BLOB.md`).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct PolicyWire<'a> {
        /// What the policy reads besides the state.
        pub input: InputLayout,
        /// Hidden units.
        pub hidden: u32,
        /// Slope of the leaky ReLU below 0.
        pub leak: f64,
        /// W₁ (`n_in × hidden`), in the blob's weight type.
        #[serde(borrow)]
        pub w1: WeightWire<'a>,
        /// W₂ (`hidden × d_a`), in the blob's weight type.
        #[serde(borrow)]
        pub w2: WeightWire<'a>,
        /// Input offset (`n_in`), input inverse scale (`n_in`), b₁ (`hidden`), b₂, log-std,
        /// lower and upper action bounds (`d_a` each): f32 LE vectors.
        #[serde(borrow)]
        pub vectors: [&'a [u8]; 7],
    }

    /// The linear path of a model that has one (format 4, after the environment record,
    /// `pscm-core/BLOB.md`): its lags and `W_lin`, always f32 (a few hundred weights whose
    /// quantisation would cost the accuracy they bring).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct LinearWire<'a> {
        /// Lags `L`.
        pub lags: u32,
        /// `W_lin` (direct form: `(L·(d_o+d_a) + k·d_a + 1) × k·d_o`; recursive form: `W_1`,
        /// `(L·(d_o+d_a) + d_a + 1) × d_o`), f32 LE, row-major.
        #[serde(borrow)]
        pub w: &'a [u8],
        /// The recursive form's one-step map (format 5: its own section after this one, its
        /// weights `U_r` f32 whatever the blob's weight type, its frequencies stored or
        /// regenerated as the maps' are); `None` for the direct form.
        #[serde(skip)]
        pub recursive: Option<MapWire<'a>>,
        /// How the recursive form sees the history (format 6: a `u8` code after the map's
        /// section, bit 0; format 5 is [`StepForm::Levels`]).
        #[serde(skip)]
        pub form: StepForm,
        /// Whether the recursive form's step is control-affine (format 6: bit 1 of the code;
        /// format 5 is not).
        #[serde(skip)]
        pub affine: bool,
    }

    /// The bilinear filter of a model that has it (format 8, after the step byte,
    /// `pscm-core/BLOB.md`): its rank, radius and factors in the blob's weight type.
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct BilinearWire<'a> {
        /// Rank R.
        pub rank: u32,
        /// Radius ρ of the normalised state.
        pub radius: f64,
        /// `U_q` (`p × R`), `U_o` (`p_o × R`), `U_a` (`p_a × R`), `U_out` (`R × p`), in this
        /// order.
        #[serde(borrow)]
        pub factors: [WeightWire<'a>; 4],
    }

    /// The environment an agent was trained on (format 3, after the policy section), so that a
    /// device or a simulator refuses to run it on another: its name and the indices of the full
    /// observation it sees. Its observation and action dimensions are the model's d_o and d_a,
    /// its action bounds the policy's.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
    pub struct EnvironmentWire<'a> {
        /// The name it is selected by (`pendulum`, `gym:Swimmer-v5`): UTF-8, 1 to
        /// [`MAX_ENVIRONMENT_NAME`] bytes.
        #[serde(borrow)]
        pub name: &'a str,
        /// The observed indices of the environment's full observation, u16 LE, d_o of them.
        #[serde(borrow)]
        pub observe: &'a [u8],
    }

    impl EnvironmentWire<'_> {
        /// The `i`-th observed index.
        pub fn observed(&self, i: usize) -> Option<u16> {
            let b = self.observe.get(2 * i..2 * i + 2)?;
            Some(u16::from_le_bytes([b[0], b[1]]))
        }

        /// How many indices it holds.
        pub fn observed_len(&self) -> usize {
            self.observe.len() / 2
        }

        /// Checks the record against the model's observation dimension.
        pub(super) fn validate(&self, d_o: usize) -> Result<(), Error> {
            if self.name.is_empty() || self.name.len() > MAX_ENVIRONMENT_NAME {
                return Err(Error::Dimension {
                    tensor: "environment name",
                    expected: MAX_ENVIRONMENT_NAME,
                    found: self.name.len(),
                });
            }
            if self.observe.len() != 2 * d_o {
                return Err(Error::Dimension {
                    tensor: "environment observe",
                    expected: 2 * d_o,
                    found: self.observe.len(),
                });
            }
            Ok(())
        }
    }
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Checks magic, version, flags, length and CRC, in that order, touching nothing else.
pub fn parse_header(blob: &[u8]) -> Result<Header, Error> {
    if blob.len() < HEADER_LEN + TRAILER_LEN {
        return Err(Error::Length {
            expected: HEADER_LEN + TRAILER_LEN,
            found: blob.len(),
        });
    }
    if blob[0..4] != MAGIC {
        return Err(Error::BadMagic);
    }
    let version = u16_at(blob, 4);
    if !(MODEL_ONLY_VERSION..=FORMAT_VERSION).contains(&version) {
        return Err(Error::UnsupportedVersion {
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    let flags = u16_at(blob, 6);
    let weights = match flags & 0b11 {
        0 => WeightType::F32,
        1 => WeightType::I16,
        2 => WeightType::I8,
        _ => WeightType::Q15,
    };
    // The q15 layouts' bits go with the q15 weight type, both ways: both set in a q15 blob,
    // neither in another.
    let q15_layout = if matches!(weights, WeightType::Q15) {
        Q15_LAYOUT
    } else {
        0
    };
    if flags & !(0b11 | FLAG_REGENERATED | FLAG_INCREMENTS | Q15_LAYOUT) != 0
        || flags & Q15_LAYOUT != q15_layout
    {
        return Err(Error::BadFlags { found: flags });
    }
    let payload_len = u32_at(blob, 8) as usize;
    let expected = payload_len.saturating_add(HEADER_LEN + TRAILER_LEN);
    if blob.len() != expected {
        return Err(Error::Length {
            expected,
            found: blob.len(),
        });
    }
    let body = HEADER_LEN + payload_len;
    let crc = u32_at(blob, body);
    let computed = crc32(&blob[..body]);
    if crc != computed {
        return Err(Error::Crc {
            stored: crc,
            computed,
        });
    }
    Ok(Header {
        version,
        weights,
        regenerated: flags & FLAG_REGENERATED != 0,
        increments: flags & FLAG_INCREMENTS != 0,
        payload_len,
        crc,
    })
}

/// The sections of a blob, decoded but not checked against each other: the model's payload,
/// the policy section (format ≥ 2), the environment record (format ≥ 3) and the linear path
/// (format 4).
struct Sections<'a> {
    header: Header,
    payload: Payload<'a>,
    policy: Option<PolicyWire<'a>>,
    environment: Option<EnvironmentWire<'a>>,
    linear: Option<LinearWire<'a>>,
    bilinear: Option<BilinearWire<'a>>,
}

fn sections(blob: &[u8]) -> Result<Sections<'_>, Error> {
    let header = parse_header(blob)?;
    let payload_bytes = &blob[HEADER_LEN..HEADER_LEN + header.payload_len];
    let (payload, rest): (Payload<'_>, &[u8]) =
        postcard::take_from_bytes(payload_bytes).map_err(|_| Error::Payload)?;
    let (policy, rest): (Option<PolicyWire<'_>>, &[u8]) = if header.version >= 2 {
        postcard::take_from_bytes(rest).map_err(|_| Error::Payload)?
    } else {
        (None, rest)
    };
    let (environment, rest): (Option<EnvironmentWire<'_>>, &[u8]) = if header.version >= 3 {
        postcard::take_from_bytes(rest).map_err(|_| Error::Payload)?
    } else {
        (None, rest)
    };
    let (mut linear, rest): (Option<LinearWire<'_>>, &[u8]) = if header.version >= LINEAR_VERSION {
        postcard::take_from_bytes(rest).map_err(|_| Error::Payload)?
    } else {
        (None, rest)
    };
    let (recursive, rest): (Option<MapWire<'_>>, &[u8]) = if header.version >= RECURSIVE_VERSION {
        postcard::take_from_bytes(rest).map_err(|_| Error::Payload)?
    } else {
        (None, rest)
    };
    let ((form, affine), rest): ((StepForm, bool), &[u8]) = if header.version >= STEP_FORM_VERSION {
        let (code, rest): (u8, &[u8]) =
            postcard::take_from_bytes(rest).map_err(|_| Error::Payload)?;
        (StepForm::from_step_code(code).ok_or(Error::Payload)?, rest)
    } else {
        ((StepForm::Levels, false), rest)
    };
    let (bilinear, rest): (Option<BilinearWire<'_>>, &[u8]) = if header.version >= BILINEAR_VERSION
    {
        postcard::take_from_bytes(rest).map_err(|_| Error::Payload)?
    } else {
        (None, rest)
    };
    // Nothing may follow; an environment needs a policy; format 4 exists for a linear path,
    // format 5 for a recursive one, formats 6–7 for a recursive one of another form or step
    // and format 8 for the bilinear filter (any linear path or none; a map and a step byte
    // other than 0 only with a recursive path).
    let plain_step = form == StepForm::Levels && !affine;
    let bad_version = (header.version == LINEAR_VERSION && linear.is_none())
        || ((RECURSIVE_VERSION..BILINEAR_VERSION).contains(&header.version)
            && (linear.is_none() || recursive.is_none()))
        || (header.version == STEP_FORM_VERSION && (form == StepForm::Levels || affine))
        || (header.version == AFFINE_VERSION && !affine)
        || (header.version == BILINEAR_VERSION
            && (bilinear.is_none()
                || (recursive.is_some() && linear.is_none())
                || (recursive.is_none() && !plain_step)));
    if let Some(l) = linear.as_mut() {
        l.recursive = recursive;
        l.form = form;
        l.affine = affine;
    }
    if !rest.is_empty() || (environment.is_some() && policy.is_none()) || bad_version {
        return Err(Error::Payload);
    }
    if let Some(env) = &environment {
        env.validate(payload.dims[0] as usize)?;
    }
    Ok(Sections {
        header,
        payload,
        policy,
        environment,
        linear,
        bilinear,
    })
}

/// Parses and checks a blob; the model's tensors borrow from `blob` (keep it in flash).
pub fn load(blob: &[u8]) -> Result<ModelRef<'_>, Error> {
    let s = sections(blob)?;
    model_from_payload(
        &s.header,
        &s.payload,
        s.policy.as_ref(),
        s.linear.as_ref(),
        s.bilinear.as_ref(),
    )
}

/// The environment an agent's blob names (format ≥ 3), after checking the whole blob as
/// [`load`] does; `None` for a forecasting model or a format-2 agent, which name none.
pub fn environment(blob: &[u8]) -> Result<Option<EnvironmentWire<'_>>, Error> {
    let s = sections(blob)?;
    model_from_payload(
        &s.header,
        &s.payload,
        s.policy.as_ref(),
        s.linear.as_ref(),
        s.bilinear.as_ref(),
    )?;
    Ok(s.environment)
}

/// The [`ModelRef`] a payload (and policy section, linear path and bilinear filter, if any)
/// describes (shapes checked by `ModelRef::new`).
pub(crate) fn model_from_payload<'a>(
    header: &Header,
    p: &Payload<'a>,
    policy: Option<&PolicyWire<'a>>,
    linear: Option<&LinearWire<'a>>,
    bilinear: Option<&BilinearWire<'a>>,
) -> Result<ModelRef<'a>, Error> {
    if let Some(&big) = p.dims.iter().find(|&&x| x > MAX_DIM) {
        return Err(Error::Capacity {
            what: "blob dimension",
            needed: big as usize,
            available: MAX_DIM as usize,
        });
    }
    let [d_o, d_a, k, pp, p_o, p_a, p_fo, p_fa, p_xo, p_xa, p_oo] = p.dims.map(|x| x as usize);
    let dims = Dims {
        d_o,
        d_a,
        k,
        p: pp,
        p_o,
        p_a,
        p_fo,
        p_fa,
        p_xo,
        p_xa,
        p_oo,
    };
    let weight = |w: &WeightWire<'a>, rows: usize, cols: usize| -> Result<Tensor<'a>, Error> {
        let storage = match header.weights {
            WeightType::F32 if w.scales.is_empty() => Storage::F32(w.data),
            WeightType::F32 => {
                return Err(Error::Dimension {
                    tensor: "scales",
                    expected: 0,
                    found: w.scales.len(),
                });
            }
            WeightType::I16 => Storage::I16 {
                data: w.data,
                scales: w.scales,
            },
            WeightType::I8 => Storage::I8 {
                data: w.data,
                scales: w.scales,
            },
            WeightType::Q15 => Storage::Q15 {
                data: w.data,
                scales: w.scales,
            },
        };
        Ok(Tensor {
            storage,
            rows,
            cols,
        })
    };
    let vector = |b: &'a [u8], n: usize| Tensor {
        storage: Storage::F32(b),
        rows: n,
        cols: 1,
    };
    // `filter`: one of the filter's three maps (not the recursive linear path's, whose
    // frequencies stay f32 as its weights do).
    let map =
        |m: &MapWire<'a>, d: usize, out: usize, filter: bool| -> Result<FeatureMapRef<'a>, Error> {
            let nf = m.num_freqs as usize;
            if nf > MAX_DIM as usize {
                return Err(Error::Capacity {
                    what: "num_freqs",
                    needed: nf,
                    available: MAX_DIM as usize,
                });
            }
            let freqs = if header.regenerated {
                if !m.freqs.is_empty() {
                    return Err(Error::Dimension {
                        tensor: "freqs",
                        expected: 0,
                        found: m.freqs.len(),
                    });
                }
                Storage::Normal {
                    seed: p.seed,
                    stream: m.stream,
                    sigma: m.sigma,
                }
            } else if filter && integer_frequencies(header.weights, false, d) {
                // D×d i16, then D f32 scales (their lengths checked with the map's shape).
                let (data, scales) = m
                    .freqs
                    .split_at(m.freqs.len().min(nf.saturating_mul(d).saturating_mul(2)));
                Storage::Q15 { data, scales }
            } else {
                Storage::F32(m.freqs)
            };
            Ok(FeatureMapRef {
                offset: vector(m.offset, d),
                inv_scale: vector(m.inv_scale, d),
                freqs: Tensor {
                    storage: freqs,
                    rows: nf,
                    cols: d,
                },
                // A filter map's q15 projection is stored output-major (p × 2D, each
                // frequency's cosine and sine weights side by side); every other is 2D × p.
                proj: if filter && header.weights == WeightType::Q15 {
                    weight(&m.proj, out, nf.saturating_mul(2))?
                } else {
                    weight(&m.proj, nf.saturating_mul(2), out)?
                },
            })
        };
    let policy = match policy {
        None => None,
        Some(pw) => {
            let hidden = pw.hidden as usize;
            if hidden > crate::policy::MAX_HIDDEN {
                return Err(Error::Capacity {
                    what: "policy hidden units",
                    needed: hidden,
                    available: crate::policy::MAX_HIDDEN,
                });
            }
            let n_in = pp.saturating_add(pw.input.recent_observations().saturating_mul(d_o));
            let v = &pw.vectors;
            Some(PolicyRef {
                input: pw.input,
                leak: pw.leak,
                in_offset: vector(v[0], n_in),
                in_inv_scale: vector(v[1], n_in),
                w1: weight(&pw.w1, n_in, hidden)?,
                b1: vector(v[2], hidden),
                w2: weight(&pw.w2, hidden, d_a)?,
                b2: vector(v[3], d_a),
                log_std: vector(v[4], d_a),
                act_low: vector(v[5], d_a),
                act_high: vector(v[6], d_a),
            })
        }
    };
    let bilinear = match bilinear {
        None => None,
        Some(b) => {
            let rank = b.rank as usize;
            if rank > crate::bilinear::MAX_RANK {
                return Err(Error::Capacity {
                    what: "bilinear filter rank (1 to 4096)",
                    needed: rank,
                    available: crate::bilinear::MAX_RANK,
                });
            }
            let f = &b.factors;
            // A factor `input × output`; in a q15 blob its transpose (flag bit 5).
            let factor = |w: &WeightWire<'a>, input: usize, output: usize| {
                if matches!(header.weights, WeightType::Q15) {
                    weight(w, output, input)
                } else {
                    weight(w, input, output)
                }
            };
            Some(BilinearRef {
                rank,
                u_q: factor(&f[0], pp, rank)?,
                u_o: factor(&f[1], p_o, rank)?,
                u_a: factor(&f[2], p_a, rank)?,
                u_out: factor(&f[3], rank, pp)?,
                radius: b.radius,
            })
        }
    };
    let w = &p.weights;
    let v = &p.vectors;
    ModelRef::validated(ModelParts {
        dims,
        lambda: p.lambda,
        state_norm_clamp: p.state_norm_clamp,
        increments: header.increments,
        obs_map: map(&p.obs_map, d_o, p_o, true)?,
        act_map: map(&p.act_map, d_a, p_a, true)?,
        fut_act_map: map(&p.fut_act_map, k.saturating_mul(d_a), p_fa, true)?,
        w_ex: weight(&w[0], pp, p_xo.saturating_mul(p_xa))?,
        w_oo: weight(&w[1], pp, p_oo.saturating_mul(p_a))?,
        u_xa: weight(&w[2], p_a.saturating_mul(p_fa), p_xa)?,
        u_oo: weight(&w[3], p_o.saturating_mul(p_o), p_oo)?,
        u_xo: weight(&w[4], p_fo.saturating_mul(p_o), p_xo)?,
        u_st: weight(&w[5], p_fo.saturating_mul(p_fa), pp)?,
        // In a q15 blob W_h's transpose, one row an output (flag bit 5).
        w_h: if matches!(header.weights, WeightType::Q15) {
            weight(&w[6], k.saturating_mul(d_o), pp.saturating_mul(p_fa))?
        } else {
            weight(&w[6], pp.saturating_mul(p_fa), k.saturating_mul(d_o))?
        },
        q0: vector(v[0], pp),
        obs_mean: vector(v[1], d_o),
        obs_scale: vector(v[2], d_o),
        obs_min: vector(v[3], d_o),
        obs_max: vector(v[4], d_o),
        linear: match linear {
            None => None,
            Some(l) => {
                let lags = l.lags as usize;
                let (rows, cols, recursive) = match &l.recursive {
                    None => (
                        LinearRef::regressor_dim(&dims, lags),
                        k.saturating_mul(d_o),
                        None,
                    ),
                    Some(r) => {
                        let n = LinearRef::step_regressor_dim(&dims, lags);
                        // U_r is f32 in every weight type, as W_lin is.
                        if !r.proj.scales.is_empty() {
                            return Err(Error::Dimension {
                                tensor: "recursive path map scales",
                                expected: 0,
                                found: r.proj.scales.len(),
                            });
                        }
                        let outputs = linear::step_map_outputs(d_o, d_a, lags, l.affine);
                        let mut m = map(r, n, outputs, false)?;
                        m.proj.storage = Storage::F32(r.proj.data);
                        (n.saturating_add(1), d_o, Some(m))
                    }
                };
                Some(LinearRef {
                    lags,
                    w: Tensor {
                        storage: Storage::F32(l.w),
                        rows,
                        cols,
                    },
                    recursive,
                    form: l.form,
                    affine: l.affine,
                })
            }
        },
        policy,
        bilinear,
    })
}

/// Writes a blob (header, postcard payload, CRC) into `out`; returns its length. Without a
/// policy or linear path it is a format-1 blob ([`MODEL_ONLY_VERSION`]); with a policy,
/// format 2 with the policy section after the model, and with an environment too, format 3
/// with its record after the policy (an environment without a policy is refused). A linear
/// path makes it format 4: the sections of format 3 (policy and environment each possibly
/// absent), then the linear path's; a recursive linear path format 5, its map's section
/// after. Each blob is the oldest format that holds it.
///
/// The writer's side: the `host` feature only.
#[cfg(feature = "host")]
#[allow(clippy::too_many_arguments)]
pub fn encode(
    payload: &Payload<'_>,
    policy: Option<&PolicyWire<'_>>,
    environment: Option<&EnvironmentWire<'_>>,
    linear: Option<&LinearWire<'_>>,
    weights: WeightType,
    regenerated: bool,
    increments: bool,
    out: &mut [u8],
) -> Result<usize, Error> {
    encode_with_filter(
        payload,
        policy,
        environment,
        linear,
        None,
        weights,
        regenerated,
        increments,
        out,
    )
}

/// [`encode`] for a model that may have the bilinear filter: with one, a format-8 blob
/// ([`BILINEAR_VERSION`]) whose filter section follows the step byte; without, [`encode`]'s
/// blob to the byte.
///
/// The writer's side: the `host` feature only.
#[cfg(feature = "host")]
#[allow(clippy::too_many_arguments)]
pub fn encode_with_filter(
    payload: &Payload<'_>,
    policy: Option<&PolicyWire<'_>>,
    environment: Option<&EnvironmentWire<'_>>,
    linear: Option<&LinearWire<'_>>,
    bilinear: Option<&BilinearWire<'_>>,
    weights: WeightType,
    regenerated: bool,
    increments: bool,
    out: &mut [u8],
) -> Result<usize, Error> {
    if out.len() < HEADER_LEN + TRAILER_LEN {
        return Err(Error::Capacity {
            what: "blob buffer",
            needed: HEADER_LEN + TRAILER_LEN,
            available: out.len(),
        });
    }
    let available = out.len();
    let (head, body) = out.split_at_mut(HEADER_LEN);
    let full = || Error::Capacity {
        what: "blob buffer",
        needed: available + 1,
        available,
    };
    let body = &mut body[..available - HEADER_LEN - TRAILER_LEN];
    if environment.is_some() && policy.is_none() {
        return Err(Error::NoPolicy);
    }
    if let Some(e) = environment {
        e.validate(payload.dims[0] as usize)?;
    }
    let version = match (policy, environment, linear) {
        _ if bilinear.is_some() => BILINEAR_VERSION,
        (_, _, Some(l)) if l.recursive.is_some() && l.affine => AFFINE_VERSION,
        (_, _, Some(l)) if l.recursive.is_some() && l.form != StepForm::Levels => STEP_FORM_VERSION,
        (_, _, Some(l)) if l.recursive.is_some() => RECURSIVE_VERSION,
        (_, _, Some(_)) => LINEAR_VERSION,
        (None, _, None) => MODEL_ONLY_VERSION,
        (Some(_), None, None) => POLICY_ONLY_VERSION,
        (Some(_), Some(_), None) => ENVIRONMENT_VERSION,
    };
    let mut n = postcard::to_slice(payload, body).map_err(|_| full())?.len();
    if version >= POLICY_ONLY_VERSION {
        n += postcard::to_slice(&policy.copied(), &mut body[n..])
            .map_err(|_| full())?
            .len();
    }
    if version >= ENVIRONMENT_VERSION {
        n += postcard::to_slice(&environment.copied(), &mut body[n..])
            .map_err(|_| full())?
            .len();
    }
    if version >= LINEAR_VERSION {
        n += postcard::to_slice(&linear.copied(), &mut body[n..])
            .map_err(|_| full())?
            .len();
    }
    if version >= RECURSIVE_VERSION {
        let recursive = linear.and_then(|l| l.recursive);
        n += postcard::to_slice(&recursive, &mut body[n..])
            .map_err(|_| full())?
            .len();
    }
    if version >= STEP_FORM_VERSION {
        let code = linear.map_or(0, |l| l.form.step_code(l.affine));
        n += postcard::to_slice(&code, &mut body[n..])
            .map_err(|_| full())?
            .len();
    }
    if version >= BILINEAR_VERSION {
        n += postcard::to_slice(&bilinear.copied(), &mut body[n..])
            .map_err(|_| full())?
            .len();
    }
    head[0..4].copy_from_slice(&MAGIC);
    head[4..6].copy_from_slice(&version.to_le_bytes());
    head[6..8].copy_from_slice(&Header::flags(weights, regenerated, increments).to_le_bytes());
    head[8..12].copy_from_slice(&(n as u32).to_le_bytes());
    let end = HEADER_LEN + n;
    let crc = crc32(&out[..end]);
    out[end..end + TRAILER_LEN].copy_from_slice(&crc.to_le_bytes());
    Ok(end + TRAILER_LEN)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{State, forecast, step};

    const ONE: [u8; 4] = 1.0f32.to_le_bytes();
    const ZERO: [u8; 4] = 0.0f32.to_le_bytes();
    const HALF: [u8; 4] = 0.5f32.to_le_bytes();
    const PROJ: [u8; 8] = [0x00, 0x00, 0x80, 0x3e, 0x00, 0x00, 0x00, 0xbf]; // [0.25, −0.5]
    const LO: [u8; 4] = (-10.0f32).to_le_bytes();
    const HI: [u8; 4] = 10.0f32.to_le_bytes();

    fn tiny_map() -> MapWire<'static> {
        MapWire {
            num_freqs: 1,
            stream: 1,
            sigma: 2.0,
            offset: &ZERO,
            inv_scale: &ONE,
            freqs: &HALF,
            proj: WeightWire {
                data: &PROJ,
                scales: &[],
            },
        }
    }

    /// The smallest model: every dimension 1, one frequency, f32 weights.
    fn tiny_payload() -> Payload<'static> {
        let w = WeightWire {
            data: &ONE,
            scales: &[],
        };
        Payload {
            dims: [1; 11],
            lambda: 1e-3,
            state_norm_clamp: None,
            seed: 7,
            obs_map: tiny_map(),
            act_map: tiny_map(),
            fut_act_map: tiny_map(),
            weights: [w; 7],
            vectors: [&ONE, &ZERO, &ONE, &LO, &HI],
        }
    }

    /// The exact bytes of the tiny blob: a format change must change this test on purpose.
    #[rustfmt::skip]
    const GOLDEN: [u8; 209] = [
        0x50, 0x53, 0x43, 0x4d, 0x01, 0x00, 0x00, 0x00, 0xc1, 0x00, 0x00, 0x00, 0x01, 0x01, 0x01, 0x01,
        0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0xfc, 0xa9, 0xf1, 0xd2, 0x4d, 0x62, 0x50, 0x3f, 0x00,
        0x07, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, 0x04, 0x00, 0x00, 0x00, 0x00,
        0x04, 0x00, 0x00, 0x80, 0x3f, 0x04, 0x00, 0x00, 0x00, 0x3f, 0x08, 0x00, 0x00, 0x80, 0x3e, 0x00,
        0x00, 0x00, 0xbf, 0x00, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, 0x04, 0x00,
        0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x04, 0x00, 0x00, 0x00, 0x3f, 0x08, 0x00, 0x00,
        0x80, 0x3e, 0x00, 0x00, 0x00, 0xbf, 0x00, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x40, 0x04, 0x00, 0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x04, 0x00, 0x00, 0x00, 0x3f,
        0x08, 0x00, 0x00, 0x80, 0x3e, 0x00, 0x00, 0x00, 0xbf, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x00,
        0x04, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x04, 0x00, 0x00, 0x80,
        0x3f, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x04, 0x00,
        0x00, 0x80, 0x3f, 0x00, 0x04, 0x00, 0x00, 0x80, 0x3f, 0x04, 0x00, 0x00, 0x00, 0x00, 0x04, 0x00,
        0x00, 0x80, 0x3f, 0x04, 0x00, 0x00, 0x20, 0xc1, 0x04, 0x00, 0x00, 0x20, 0x41, 0x77, 0xec, 0x88,
        0x3c,
    ];

    #[test]
    fn golden_blob_bytes() {
        let mut out = [0u8; 512];
        let n = encode(
            &tiny_payload(),
            None,
            None,
            None,
            WeightType::F32,
            false,
            false,
            &mut out,
        )
        .unwrap();
        assert_eq!(&out[..n], &GOLDEN[..]);
        assert_eq!(
            crc32(&GOLDEN[..n - 4]),
            u32::from_le_bytes([GOLDEN[n - 4], GOLDEN[n - 3], GOLDEN[n - 2], GOLDEN[n - 1]])
        );
    }

    #[test]
    fn golden_blob_loads_filters_and_forecasts() {
        let model = load(&GOLDEN).unwrap();
        assert_eq!(model.dims().p, 1);
        let header = parse_header(&GOLDEN).unwrap();
        assert_eq!(
            (header.weights, header.regenerated, header.payload_len),
            (WeightType::F32, false, GOLDEN.len() - 16)
        );
        let mut state: State<f32, 4, 64> = State::initial(&model).unwrap();
        assert_eq!(state.as_slice(), &[1.0]);
        step(&model, &mut state, &[0.3], &[-0.2]).unwrap();
        let q = state.as_slice()[0];
        assert!(q.is_finite() && q != 1.0);
        let mut out = [0.0f32; 1];
        forecast(&model, &state, &[0.1], &mut out).unwrap();
        assert!((-10.0..=10.0).contains(&out[0]));
        // The same blob with the frequencies left out loads with regenerated ones.
        let mut p = tiny_payload();
        for m in [&mut p.obs_map, &mut p.act_map, &mut p.fut_act_map] {
            m.freqs = &[];
        }
        let mut buf = [0u8; 512];
        let n = encode(&p, None, None, None, WeightType::F32, true, false, &mut buf).unwrap();
        assert_eq!(n, GOLDEN.len() - 3 * 4);
        let regen = load(&buf[..n]).unwrap();
        let f = regen.parts().obs_map.freqs;
        assert_eq!(f.get::<f64>(0), crate::rng::standard_normal(7, 1, 0) / 2.0);
    }

    #[test]
    fn header_errors_are_distinct() {
        let mut b = GOLDEN;
        b[0] = b'X';
        assert_eq!(parse_header(&b), Err(Error::BadMagic));
        let mut b = GOLDEN;
        for v in [0, 9] {
            b[4] = v;
            assert_eq!(
                parse_header(&b),
                Err(Error::UnsupportedVersion {
                    found: v as u16,
                    supported: 8
                })
            );
        }
        let mut b = GOLDEN;
        b[6] = 0x10;
        assert_eq!(parse_header(&b), Err(Error::BadFlags { found: 0x10 }));
        // Weight type 3 (q15) passes the flags with both of its layouts' bits (the changed
        // byte then fails the CRC), and without either is refused: a q15 blob of a layout
        // before; those bits with another weight type are refused too.
        b[6] = 3 | 0x30;
        assert!(matches!(parse_header(&b), Err(Error::Crc { .. })));
        for (flags, names) in [(3, "bit 4"), (3 | 0x10, "bit 5"), (3 | 0x20, "bit 4")] {
            b[6] = flags;
            let err = parse_header(&b).unwrap_err();
            assert_eq!(
                err,
                Error::BadFlags {
                    found: flags as u16
                }
            );
            extern crate std;
            let msg = std::format!("{err}");
            assert!(msg.contains(names), "{msg}");
            assert!(msg.contains("export the model again"), "{msg}");
        }
        for flags in [1 | 0x10, 1 | 0x20, 0x30] {
            b[6] = flags;
            assert_eq!(
                parse_header(&b),
                Err(Error::BadFlags {
                    found: flags as u16
                })
            );
        }
        assert_eq!(
            Header::flags(WeightType::Q15, false, false),
            3 | FLAG_Q15_INTERLEAVED | FLAG_Q15_FACTORS_BY_OUTPUT
        );
        assert_eq!(
            parse_header(&GOLDEN[..20]),
            Err(Error::Length {
                expected: GOLDEN.len(),
                found: 20
            })
        );
        let mut b = GOLDEN;
        b[40] ^= 1;
        assert!(matches!(parse_header(&b), Err(Error::Crc { .. })));
        assert_eq!(
            parse_header(&GOLDEN[..3]),
            Err(Error::Length {
                expected: 16,
                found: 3
            })
        );
    }

    const QUARTER: [u8; 4] = 0.25f32.to_le_bytes();
    const M_QUARTER: [u8; 4] = (-0.25f32).to_le_bytes();

    /// A policy over the tiny model: x = q, one hidden unit, μ = 0.5·lrelu(q), |a| ≤ 0.25.
    fn tiny_policy() -> PolicyWire<'static> {
        PolicyWire {
            input: InputLayout::State,
            hidden: 1,
            leak: 0.01,
            w1: WeightWire {
                data: &ONE,
                scales: &[],
            },
            w2: WeightWire {
                data: &HALF,
                scales: &[],
            },
            vectors: [&ZERO, &ONE, &ZERO, &ZERO, &ZERO, &M_QUARTER, &QUARTER],
        }
    }

    /// The policy section of the tiny agent, exactly: format 2 is the format-1 payload with
    /// this appended (and the version, length and CRC that follow from it). `Some`, layout
    /// `State`, hidden 1, leak 0.01 (f64), W₁ = [1], W₂ = [0.5] (no scales), then m, s⁻¹, b₁,
    /// b₂, ℓ, a_lo, a_hi.
    #[rustfmt::skip]
    const GOLDEN_AGENT_TAIL: [u8; 58] = [
        0x01, 0x00, 0x01, 0x7b, 0x14, 0xae, 0x47, 0xe1, 0x7a, 0x84, 0x3f, 0x04, 0x00, 0x00, 0x80, 0x3f,
        0x00, 0x04, 0x00, 0x00, 0x00, 0x3f, 0x00, 0x04, 0x00, 0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x80,
        0x3f, 0x04, 0x00, 0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x00, 0x00, 0x04, 0x00, 0x00, 0x00, 0x00,
        0x04, 0x00, 0x00, 0x80, 0xbe, 0x04, 0x00, 0x00, 0x80, 0x3e,
    ];

    fn tiny_agent() -> ([u8; 512], usize) {
        let mut out = [0u8; 512];
        let n = encode(
            &tiny_payload(),
            Some(&tiny_policy()),
            None,
            None,
            WeightType::F32,
            false,
            false,
            &mut out,
        )
        .unwrap();
        (out, n)
    }

    #[test]
    fn golden_agent_bytes_are_the_model_then_the_policy() {
        let (out, n) = tiny_agent();
        assert_eq!(u16_at(&out, 4), 2, "a blob with a policy is format 2");
        let model_end = GOLDEN.len() - TRAILER_LEN;
        assert_eq!(&out[..4], &GOLDEN[..4]);
        assert_eq!(&out[12..model_end], &GOLDEN[12..model_end]);
        assert_eq!(&out[model_end..n - TRAILER_LEN], &GOLDEN_AGENT_TAIL[..]);
        assert_eq!(n, GOLDEN.len() + GOLDEN_AGENT_TAIL.len());
        assert_eq!(parse_header(&out[..n]).unwrap().version, 2);
    }

    /// The environment record of format 3, exactly: `Some`, the name as a byte string
    /// (length 8, `pendulum`), the observed indices as a byte string (d_o = 1: index 0, u16).
    #[rustfmt::skip]
    const GOLDEN_ENVIRONMENT_TAIL: [u8; 13] = [
        0x01, 0x08, b'p', b'e', b'n', b'd', b'u', b'l', b'u', b'm', 0x02, 0x00, 0x00,
    ];

    #[test]
    fn golden_agent_bytes_with_its_environment_are_format_2_then_the_record() {
        let env = EnvironmentWire {
            name: "pendulum",
            observe: &[0, 0],
        };
        let mut out = [0u8; 512];
        let n = encode(
            &tiny_payload(),
            Some(&tiny_policy()),
            Some(&env),
            None,
            WeightType::F32,
            false,
            false,
            &mut out,
        )
        .unwrap();
        let (two, n2) = tiny_agent();
        assert_eq!(
            u16_at(&out, 4),
            3,
            "an agent with its environment is format 3"
        );
        assert_eq!(&out[12..n2 - TRAILER_LEN], &two[12..n2 - TRAILER_LEN]);
        assert_eq!(
            &out[n2 - TRAILER_LEN..n - TRAILER_LEN],
            &GOLDEN_ENVIRONMENT_TAIL[..]
        );
        let read = environment(&out[..n]).unwrap().unwrap();
        assert_eq!(
            (read.name, read.observed_len(), read.observed(0)),
            ("pendulum", 1, Some(0))
        );
        assert!(load(&out[..n]).unwrap().parts().policy.is_some());
        // Format 2 and format 1 name none, and still load.
        assert_eq!(environment(&two[..n2]).unwrap(), None);
        assert_eq!(environment(&GOLDEN).unwrap(), None);
        // A record that does not fit the model is refused, writing and reading.
        let long = "x".repeat(MAX_ENVIRONMENT_NAME + 1);
        for (bad, tensor) in [
            (
                EnvironmentWire {
                    name: "pendulum",
                    observe: &[0, 0, 1, 0],
                },
                "environment observe",
            ),
            (
                EnvironmentWire {
                    name: &long,
                    observe: &[0, 0],
                },
                "environment name",
            ),
            (
                EnvironmentWire {
                    name: "",
                    observe: &[0, 0],
                },
                "environment name",
            ),
        ] {
            let e = encode(
                &tiny_payload(),
                Some(&tiny_policy()),
                Some(&bad),
                None,
                WeightType::F32,
                false,
                false,
                &mut [0u8; 512],
            );
            assert!(
                matches!(e, Err(Error::Dimension { tensor: t, .. }) if t == tensor),
                "{e:?}"
            );
        }
        let mut wrong = out;
        wrong[n - TRAILER_LEN - 3] = 0x04; // observe claims 4 bytes: the record overruns
        let body = n - TRAILER_LEN;
        let crc = crate::crc32::crc32(&wrong[..body]);
        wrong[body..n].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(load(&wrong[..n]).err(), Some(Error::Payload));
        // An environment without a policy is not written.
        assert_eq!(
            encode(
                &tiny_payload(),
                None,
                Some(&env),
                None,
                WeightType::F32,
                false,
                false,
                &mut [0u8; 512]
            ),
            Err(Error::NoPolicy)
        );
    }

    /// W_lin of the tiny model's linear path (lags 1: rows z(o_{t−1}), z(a_{t−1}), z(a_t), 1).
    const W_LIN: [f32; 4] = [0.5, -0.25, 2.0, 0.125];

    fn w_lin_bytes() -> [u8; 16] {
        let mut b = [0u8; 16];
        for (i, w) in W_LIN.iter().enumerate() {
            b[4 * i..4 * i + 4].copy_from_slice(&w.to_le_bytes());
        }
        b
    }

    /// What format 4 appends to the tiny model's payload: no policy (0), no environment (0),
    /// then `Some` linear path: lags 1, W_lin as a byte string of 16 bytes.
    #[rustfmt::skip]
    const GOLDEN_LINEAR_TAIL: [u8; 21] = [
        0x00, 0x00, 0x01, 0x01, 0x10,
        0x00, 0x00, 0x00, 0x3f, 0x00, 0x00, 0x80, 0xbe, 0x00, 0x00, 0x00, 0x40, 0x00, 0x00, 0x00, 0x3e,
    ];

    fn tiny_linear() -> ([u8; 512], usize) {
        let w = w_lin_bytes();
        let lin = LinearWire {
            lags: 1,
            w: &w,
            recursive: None,
            form: StepForm::Levels,
            affine: false,
        };
        let mut out = [0u8; 512];
        let n = encode(
            &tiny_payload(),
            None,
            None,
            Some(&lin),
            WeightType::F32,
            false,
            false,
            &mut out,
        )
        .unwrap();
        (out, n)
    }

    #[test]
    fn golden_linear_bytes_are_format_4_the_model_then_the_linear_path() {
        let (out, n) = tiny_linear();
        assert_eq!(u16_at(&out, 4), 4, "a model with a linear path is format 4");
        let model_end = GOLDEN.len() - TRAILER_LEN;
        assert_eq!(&out[12..model_end], &GOLDEN[12..model_end]);
        assert_eq!(&out[model_end..n - TRAILER_LEN], &GOLDEN_LINEAR_TAIL[..]);
        assert_eq!(n, GOLDEN.len() + GOLDEN_LINEAR_TAIL.len());
        let model = load(&out[..n]).unwrap();
        let lin = model.parts().linear.unwrap();
        assert_eq!((lin.lags, lin.w.rows, lin.w.cols), (1, 4, 1));
        // Format 4 announces a linear path: one without it is refused, as is a W_lin of
        // another length.
        let mut body = [0u8; 512];
        let plain = &GOLDEN[12..model_end];
        body[..plain.len()].copy_from_slice(plain);
        body[plain.len()..plain.len() + 3].copy_from_slice(&[0, 0, 0]);
        let (refused, r) = rewrap(4, &body[..plain.len() + 3]);
        assert_eq!(load(&refused[..r]).err(), Some(Error::Payload));
        // The same bytes as format 3 are a forecasting model (no policy, no environment).
        let (three, r) = rewrap(3, &body[..plain.len() + 2]);
        assert!(load(&three[..r]).unwrap().parts().linear.is_none());
        let short = [0u8; 12];
        let (mut bad, mut m) = ([0u8; 512], 0);
        if let Ok(k) = encode(
            &tiny_payload(),
            None,
            None,
            Some(&LinearWire {
                lags: 1,
                w: &short,
                recursive: None,
                form: StepForm::Levels,
                affine: false,
            }),
            WeightType::F32,
            false,
            false,
            &mut bad,
        ) {
            m = k;
        }
        assert!(matches!(
            load(&bad[..m]),
            Err(Error::Dimension {
                tensor: "w_lin",
                ..
            })
        ));
        let none = LinearWire {
            lags: 0,
            w: &[],
            recursive: None,
            form: StepForm::Levels,
            affine: false,
        };
        let k = encode(
            &tiny_payload(),
            None,
            None,
            Some(&none),
            WeightType::F32,
            false,
            false,
            &mut bad,
        )
        .unwrap();
        assert!(matches!(load(&bad[..k]), Err(Error::Capacity { .. })));
    }

    /// W_1 of the tiny recursive path (lags 1: rows z(o_{t−1}), z(a_{t−1}), z(a_t), 1).
    const W_ONE: [f32; 4] = [0.75, -0.5, 0.25, 0.125];
    /// Its map: one frequency over the 3 regressors, U_r = [0.5, −1].
    const R_FREQS: [f32; 3] = [0.5, -1.0, 2.0];
    const R_PROJ: [f32; 2] = [0.5, -1.0];
    const R_OFFSET: [f32; 3] = [0.0, 0.0, 0.0];
    const R_INV: [f32; 3] = [1.0, 1.0, 1.0];

    fn le<const N: usize, const B: usize>(v: [f32; N]) -> [u8; B] {
        let mut b = [0u8; B];
        for (i, w) in v.iter().enumerate() {
            b[4 * i..4 * i + 4].copy_from_slice(&w.to_le_bytes());
        }
        b
    }

    /// What format 5 appends to the tiny model's payload: no policy, no environment, the
    /// linear section (lags 1, W_1's 16 bytes), then `Some` map: 1 frequency, stream 5,
    /// σ = 1 (f64), offset, inverse scale and frequencies (12 bytes each), U_r (8 bytes, no
    /// scales, then the empty scales).
    #[rustfmt::skip]
    const GOLDEN_RECURSIVE_TAIL: [u8; 81] = [
        0x00, 0x00, 0x01, 0x01, 0x10,
        0x00, 0x00, 0x40, 0x3f, 0x00, 0x00, 0x00, 0xbf, 0x00, 0x00, 0x80, 0x3e, 0x00, 0x00, 0x00, 0x3e,
        0x01, 0x01, 0x05, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0x3f,
        0x0c, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x0c, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x80, 0x3f,
        0x0c, 0x00, 0x00, 0x00, 0x3f, 0x00, 0x00, 0x80, 0xbf, 0x00, 0x00, 0x00, 0x40,
        0x08, 0x00, 0x00, 0x00, 0x3f, 0x00, 0x00, 0x80, 0xbf, 0x00,
    ];

    /// The little-endian bytes of the golden recursive path: W_1, and its map's frequencies,
    /// U_r, offsets and inverse scales.
    struct RecursiveBytes {
        w1: [u8; 16],
        freqs: [u8; 12],
        proj: [u8; 8],
        offset: [u8; 12],
        inv: [u8; 12],
    }

    impl RecursiveBytes {
        fn new() -> Self {
            RecursiveBytes {
                w1: le(W_ONE),
                freqs: le(R_FREQS),
                proj: le(R_PROJ),
                offset: le(R_OFFSET),
                inv: le(R_INV),
            }
        }

        /// The one-frequency map of stream 5 over these bytes.
        fn map(&self) -> MapWire<'_> {
            MapWire {
                num_freqs: 1,
                stream: 5,
                sigma: 1.0,
                offset: &self.offset,
                inv_scale: &self.inv,
                freqs: &self.freqs,
                proj: WeightWire {
                    data: &self.proj,
                    scales: &[],
                },
            }
        }
    }

    #[test]
    fn golden_recursive_bytes_are_format_5_and_the_path_rolls_its_step_out() {
        let bytes = RecursiveBytes::new();
        let (w1, proj) = (bytes.w1, bytes.proj);
        let map = bytes.map();
        let lin = LinearWire {
            lags: 1,
            w: &w1,
            recursive: Some(map),
            form: StepForm::Levels,
            affine: false,
        };
        let mut out = [0u8; 600];
        let n = encode(
            &tiny_payload(),
            None,
            None,
            Some(&lin),
            WeightType::F32,
            false,
            false,
            &mut out,
        )
        .unwrap();
        assert_eq!(u16_at(&out, 4), 5, "a recursive linear path is format 5");
        let model_end = GOLDEN.len() - TRAILER_LEN;
        assert_eq!(&out[12..model_end], &GOLDEN[12..model_end]);
        let tail = &out[model_end..n - TRAILER_LEN];
        assert_eq!(tail, &GOLDEN_RECURSIVE_TAIL[..]);
        let model = load(&out[..n]).unwrap();
        let plain = load(&GOLDEN).unwrap();
        let l = model.parts().linear.unwrap();
        assert_eq!((l.lags, l.w.rows, l.w.cols), (1, 4, 1));
        // k = 1: one step of z(ô) = z(o_{t−1}) + W_1ᵀ[r ; 1] + cos(ωᵀr)·U_r[0] + sin(ωᵀr)·U_r[1],
        // r = [z(o_{t−1}), z(a_{t−1}), z(a_t)] (every z the identity here), D^{−1/2} = 1.
        let mut s_rec: State<f32, 4, 64, 2> = State::initial(&model).unwrap();
        let mut s_plain: State<f32, 4, 64> = State::initial(&plain).unwrap();
        let mut history = [0.0f32; 2];
        for (a, o) in [(0.0f32, 0.0f32), (0.3, -0.2), (-0.1, 0.6)] {
            if a != 0.0 {
                step(&model, &mut s_rec, &[a], &[o]).unwrap();
                step(&plain, &mut s_plain, &[a], &[o]).unwrap();
                history = [o, a];
            }
            let plan = 0.4f32;
            let r = [history[0], history[1], plan];
            let u: f32 = (0..3).map(|i| r[i] * R_FREQS[i]).sum();
            let dz = (0..3).map(|i| W_ONE[i] * r[i]).sum::<f32>()
                + W_ONE[3]
                + libm::cosf(u) * R_PROJ[0]
                + libm::sinf(u) * R_PROJ[1];
            let (mut fr, mut fp) = ([0.0f32], [0.0f32]);
            forecast(&model, &s_rec, &[plan], &mut fr).unwrap();
            forecast(&plain, &s_plain, &[plan], &mut fp).unwrap();
            let expected = history[0] + dz;
            assert!(
                (fr[0] - fp[0] - expected).abs() < 1e-5,
                "{} {} {expected}",
                fr[0],
                fp[0]
            );
        }
        // Format 5 announces the map: the same bytes without it are refused, and so is a map
        // whose weights carry scales (U_r is f32 in every weight type).
        let body_end = n - TRAILER_LEN;
        let mut body = [0u8; 600];
        // The model and the linear section: everything before the map's `Some`.
        let len = body_end - 12 - (GOLDEN_RECURSIVE_TAIL.len() - 21);
        body[..len].copy_from_slice(&out[12..12 + len]);
        body[len] = 0;
        let (refused, r) = rewrap(5, &body[..len + 1]);
        assert_eq!(load(&refused[..r]).err(), Some(Error::Payload));
        let (four, r) = rewrap(4, &body[..len]);
        // Without the map section the bytes are format 4's: a direct path (k = 1 gives W_1 its shape).
        assert!(
            load(&four[..r])
                .unwrap()
                .parts()
                .linear
                .unwrap()
                .recursive
                .is_none()
        );
        let scaled = LinearWire {
            recursive: Some(MapWire {
                proj: WeightWire {
                    data: &proj,
                    scales: &ONE,
                },
                ..map
            }),
            ..lin
        };
        let k = encode(
            &tiny_payload(),
            None,
            None,
            Some(&scaled),
            WeightType::F32,
            false,
            false,
            &mut out,
        )
        .unwrap();
        assert!(matches!(load(&out[..k]), Err(Error::Dimension { .. })));
    }

    /// The differences form is format 6: format 5's bytes and one code byte (1) after the
    /// map. Format 6 with the levels' code (which format 5 holds) or an unknown code is
    /// refused; at L = 1 there is no difference to take, so the forecast is format 5's. A
    /// control-affine step is format 7 (bit 1 of the byte; its map's projection `2D ×
    /// (1 + L·d_a)·d_o`); either format with the other's byte is refused.
    #[test]
    fn golden_differences_bytes_are_format_6_with_the_form_after_the_map() {
        let bytes = RecursiveBytes::new();
        let w1 = bytes.w1;
        let map = bytes.map();
        let levels = LinearWire {
            lags: 1,
            w: &w1,
            recursive: Some(map),
            form: StepForm::Levels,
            affine: false,
        };
        let differences = LinearWire {
            form: StepForm::Differences,
            ..levels
        };
        let enc = |l: &LinearWire<'_>, out: &mut [u8; 600]| {
            encode(
                &tiny_payload(),
                None,
                None,
                Some(l),
                WeightType::F32,
                false,
                false,
                out,
            )
            .unwrap()
        };
        let (mut five, mut six) = ([0u8; 600], [0u8; 600]);
        let (n5, n6) = (enc(&levels, &mut five), enc(&differences, &mut six));
        assert_eq!((u16_at(&five, 4), u16_at(&six, 4)), (5, 6));
        let model_end = GOLDEN.len() - TRAILER_LEN;
        assert_eq!(&six[12..model_end], &GOLDEN[12..model_end]);
        assert_eq!(
            &six[model_end..n6 - TRAILER_LEN - 1],
            &GOLDEN_RECURSIVE_TAIL[..]
        );
        assert_eq!(six[n6 - TRAILER_LEN - 1], 1, "the form's code");
        let (m5, m6) = (load(&five[..n5]).unwrap(), load(&six[..n6]).unwrap());
        assert_eq!(m6.parts().linear.unwrap().form, StepForm::Differences);
        assert_eq!(m5.parts().linear.unwrap().form, StepForm::Levels);
        let mut s5: State<f32, 4, 64, 2> = State::initial(&m5).unwrap();
        let mut s6: State<f32, 4, 64, 2> = State::initial(&m6).unwrap();
        for (a, o) in [(0.3f32, -0.2f32), (-0.1, 0.6)] {
            step(&m5, &mut s5, &[a], &[o]).unwrap();
            step(&m6, &mut s6, &[a], &[o]).unwrap();
            let (mut f5, mut f6) = ([0.0f32], [0.0f32]);
            forecast(&m5, &s5, &[0.4], &mut f5).unwrap();
            forecast(&m6, &s6, &[0.4], &mut f6).unwrap();
            assert_eq!(f5[0].to_bits(), f6[0].to_bits());
        }
        let body = &six[12..n6 - TRAILER_LEN];
        let mut edited = [0u8; 600];
        edited[..body.len()].copy_from_slice(body);
        for code in [0u8, 4, 255] {
            edited[body.len() - 1] = code;
            let (b, r) = rewrap(6, &edited[..body.len()]);
            assert_eq!(load(&b[..r]).err(), Some(Error::Payload), "code {code}");
        }
        // The control-affine bit is format 7's: in format 6 it is `Payload`; in format 7 on a
        // map of the plain step's width, its dimensions are refused.
        edited[body.len() - 1] = 2;
        let (b, r) = rewrap(6, &edited[..body.len()]);
        assert_eq!(load(&b[..r]).err(), Some(Error::Payload));
        let (b, r) = rewrap(7, &edited[..body.len()]);
        assert!(matches!(load(&b[..r]), Err(Error::Dimension { .. })));
        // A control-affine step (L = 1: U_0 and U_1 of a_t side by side, 2 × 2): code 2 | form.
        let proj2: [u8; 16] = {
            let mut p = [0u8; 16];
            for (c, v) in p.chunks_exact_mut(4).zip([0.5f32, -0.25, 0.125, 0.75]) {
                c.copy_from_slice(&v.to_le_bytes());
            }
            p
        };
        let affine = LinearWire {
            recursive: Some(MapWire {
                proj: WeightWire {
                    data: &proj2,
                    scales: &[],
                },
                ..map
            }),
            affine: true,
            ..differences
        };
        let mut out = [0u8; 600];
        let na = enc(&affine, &mut out);
        assert_eq!(u16_at(&out, 4), 7);
        assert_eq!(out[na - TRAILER_LEN - 1], 3, "differences | affine");
        // Format 7 without the affine bit is `Payload`.
        let body = &out[12..na - TRAILER_LEN];
        let mut plain = [0u8; 600];
        plain[..body.len()].copy_from_slice(body);
        plain[body.len() - 1] = 1;
        let (b, r) = rewrap(7, &plain[..body.len()]);
        assert_eq!(load(&b[..r]).err(), Some(Error::Payload));
        let ma = load(&out[..na]).unwrap();
        let l = ma.parts().linear.unwrap();
        assert!(l.affine && l.form == StepForm::Differences);
        // Format 6 without the code byte, and format 5 with it, are refused too.
        let (b, r) = rewrap(6, &body[..body.len() - 1]);
        assert_eq!(load(&b[..r]).err(), Some(Error::Payload));
        let (b, r) = rewrap(5, body);
        assert_eq!(load(&b[..r]).err(), Some(Error::Payload));
    }

    /// A blob of `version` around an already encoded body (header and CRC recomputed).
    fn rewrap(version: u16, body: &[u8]) -> ([u8; 600], usize) {
        let mut out = [0u8; 600];
        out[..4].copy_from_slice(&MAGIC);
        out[4..6].copy_from_slice(&version.to_le_bytes());
        out[8..12].copy_from_slice(&(body.len() as u32).to_le_bytes());
        let end = HEADER_LEN + body.len();
        out[HEADER_LEN..end].copy_from_slice(body);
        let crc = crc32(&out[..end]);
        out[end..end + TRAILER_LEN].copy_from_slice(&crc.to_le_bytes());
        (out, end + TRAILER_LEN)
    }

    /// The forecast adds W_linᵀx_t to the PSCM's, x_t = [z(o_{t−1}), z(a_{t−1}), z(a_t), 1]
    /// with z the maps' standardisation (offset 0, inverse scale 1 here), the history zeros
    /// before the first step; the state's update is the PSCM's alone.
    #[test]
    fn the_linear_path_adds_its_equation_to_the_forecast() {
        let (out, n) = tiny_linear();
        let linear = load(&out[..n]).unwrap();
        let plain = load(&GOLDEN).unwrap();
        let mut s_lin: State<f32, 4, 64, 2> = State::initial(&linear).unwrap();
        let mut s_plain: State<f32, 4, 64> = State::initial(&plain).unwrap();
        let forecast_both = |sl: &State<f32, 4, 64, 2>, sp: &State<f32, 4, 64>, plan: f32| {
            let (mut fl, mut fp) = ([0.0f32], [0.0f32]);
            forecast(&linear, sl, &[plan], &mut fl).unwrap();
            forecast(&plain, sp, &[plan], &mut fp).unwrap();
            (fl[0], fp[0])
        };
        let (fl, fp) = forecast_both(&s_lin, &s_plain, 0.4);
        assert!(
            (fl - fp - (W_LIN[2] * 0.4 + W_LIN[3])).abs() < 1e-6,
            "{fl} {fp}"
        );
        for (a, o) in [(0.3f32, -0.2f32), (-0.1, 0.6)] {
            step(&linear, &mut s_lin, &[a], &[o]).unwrap();
            step(&plain, &mut s_plain, &[a], &[o]).unwrap();
            assert_eq!(s_lin.as_slice(), s_plain.as_slice());
            assert_eq!(s_lin.history(&linear), &[o, a]);
            let (fl, fp) = forecast_both(&s_lin, &s_plain, 0.4);
            let expected = W_LIN[0] * o + W_LIN[1] * a + W_LIN[2] * 0.4 + W_LIN[3];
            assert!((fl - fp - expected).abs() < 1e-6, "{fl} {fp} {expected}");
        }
        // A failed step leaves the history too; step_features cannot feed it.
        let before = s_lin;
        assert!(step(&linear, &mut s_lin, &[f32::NAN], &[0.0]).is_err());
        assert_eq!(s_lin, before);
        assert_eq!(
            crate::step_features(&linear, &mut s_lin, &[0.0], &[0.0]),
            Err(Error::NeedsRawInputs)
        );
        // A state without room for the history is refused, naming it.
        assert_eq!(
            State::<f32, 4, 64, 1>::initial(&linear).err(),
            Some(Error::Capacity {
                what: "linear path history",
                needed: 2,
                available: 1,
            })
        );
    }

    #[test]
    fn a_format_1_blob_loads_and_acting_on_it_is_a_clear_error() {
        let model = load(&GOLDEN).unwrap();
        assert_eq!(parse_header(&GOLDEN).unwrap().version, 1);
        assert!(model.parts().policy.is_none());
        let state: State<f32, 4, 64> = State::initial(&model).unwrap();
        let mut a = [7.0f32];
        assert_eq!(
            crate::act(&model, &state, &[], &mut a),
            Err(Error::NoPolicy)
        );
        assert_eq!(a, [7.0], "the action is left as it was");
        extern crate std;
        let msg = std::format!("{}", Error::NoPolicy);
        assert!(
            msg.contains("has no policy") && msg.contains("control --out"),
            "{msg}"
        );
    }

    #[test]
    fn the_tiny_agent_acts_by_its_equation() {
        let (out, n) = tiny_agent();
        let model = load(&out[..n]).unwrap();
        let mut state: State<f64, 4, 64> = State::initial(&model).unwrap();
        // q = 1: h = 1, μ = 0.5, clipped to 0.25.
        let mut a = [0.0f64];
        crate::act(&model, &state, &[], &mut a).unwrap();
        assert_eq!(a, [0.25]);
        // q = −2: h = 0.01·(−2), μ = −0.01, inside the bounds.
        state.set(&[-2.0]).unwrap();
        crate::act(&model, &state, &[], &mut a).unwrap();
        assert!((a[0] + 0.01).abs() < 1e-9, "{a:?}");
        // Sampled: μ + e^0·n = −0.01 + 0.1.
        crate::act_sampled(&model, &state, &[], &[0.1], &mut a).unwrap();
        assert!((a[0] - 0.09).abs() < 1e-9, "{a:?}");
        crate::act_sampled(&model, &state, &[], &[-5.0], &mut a).unwrap();
        assert_eq!(a, [-0.25]);
    }

    #[test]
    fn acting_refuses_bad_inputs_and_leaves_the_action() {
        let (out, n) = tiny_agent();
        let model = load(&out[..n]).unwrap();
        let state: State<f32, 4, 64> = State::initial(&model).unwrap();
        // μ = 0.5·3e38: finite, but e^0·f32::MAX on top of it is not.
        let mut huge = state;
        huge.set(&[3e38]).unwrap();
        let mut a = [3.0f32];
        let cases = [
            (
                crate::act(&model, &state, &[1.0], &mut a),
                Error::InputLength {
                    input: "recent observations",
                    expected: 0,
                    found: 1,
                },
            ),
            (
                crate::act(&model, &state, &[], &mut [0.0f32; 2]),
                Error::InputLength {
                    input: "action output",
                    expected: 1,
                    found: 2,
                },
            ),
            (
                crate::act_sampled(&model, &state, &[], &[f32::NAN], &mut a),
                Error::NonFinite {
                    input: "normals",
                    index: 0,
                },
            ),
            (
                crate::act_sampled(&model, &huge, &[], &[f32::MAX], &mut a),
                Error::NonFinite {
                    input: "sampled action",
                    index: 0,
                },
            ),
        ];
        for (got, want) in cases {
            assert_eq!(got, Err(want));
        }
        assert_eq!(a, [3.0]);
        // A state made for another model (p = 2) is refused too.
        let mut p2 = tiny_payload();
        p2.dims[3] = 2;
        assert!(matches!(
            model_from_payload(&parse_header(&GOLDEN).unwrap(), &p2, None, None, None),
            Err(Error::Dimension { .. })
        ));
    }

    #[test]
    fn a_bad_policy_section_is_refused_at_load() {
        let header = Header {
            version: 2,
            ..parse_header(&GOLDEN).unwrap()
        };
        let p = tiny_payload();
        let load_with =
            |pw: PolicyWire<'_>| model_from_payload(&header, &p, Some(&pw), None, None).err();
        let big = PolicyWire {
            hidden: 65,
            ..tiny_policy()
        };
        assert!(matches!(load_with(big), Some(Error::Capacity { .. })));
        let short = PolicyWire {
            hidden: 2,
            ..tiny_policy()
        };
        assert!(matches!(
            load_with(short),
            Some(Error::Dimension {
                tensor: "policy.w1",
                ..
            })
        ));
        let leaky = PolicyWire {
            leak: 2.0,
            ..tiny_policy()
        };
        assert!(matches!(
            load_with(leaky),
            Some(Error::InvalidParameter { .. })
        ));
        let mut crossed = tiny_policy();
        crossed.vectors.swap(5, 6);
        assert!(matches!(
            load_with(crossed),
            Some(Error::InvalidParameter { .. })
        ));
        let mut negative = tiny_policy();
        negative.vectors[1] = &M_QUARTER;
        assert!(matches!(
            load_with(negative),
            Some(Error::InvalidParameter { .. })
        ));
        const NAN: [u8; 4] = f32::NAN.to_le_bytes();
        let mut nan = tiny_policy();
        nan.vectors[4] = &NAN;
        assert!(matches!(
            load_with(nan),
            Some(Error::NonFiniteParameter {
                tensor: "policy.log_std",
                ..
            })
        ));
        // A format-2 blob whose policy section is cut short does not decode.
        let (out, n) = tiny_agent();
        let mut cut = [0u8; 512];
        let body = n - TRAILER_LEN - 3;
        cut[..body].copy_from_slice(&out[..body]);
        cut[8..12].copy_from_slice(&((body - HEADER_LEN) as u32).to_le_bytes());
        let crc = crc32(&cut[..body]);
        cut[body..body + 4].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(load(&cut[..body + 4]).err(), Some(Error::Payload));
    }

    /// f32 bytes of a few numbers, for the bilinear tests' tensors.
    fn f32s<const N: usize>(x: [f32; N]) -> [[u8; 4]; N] {
        x.map(f32::to_le_bytes)
    }

    /// The tiny bilinear model's tensors: p = 2, p_o = p_a = p_fa = 1, R = 2; U_q, U_o, U_a,
    /// U_out, W_h (2 × 1), q_0.
    struct BilinearBytes {
        u_q: [[u8; 4]; 4],
        u_o: [[u8; 4]; 2],
        u_a: [[u8; 4]; 2],
        u_out: [[u8; 4]; 4],
        w_h: [[u8; 4]; 2],
        q0: [[u8; 4]; 2],
    }

    impl BilinearBytes {
        const U_Q: [f32; 4] = [1.0, 0.5, -0.5, 1.0];
        const U_O: [f32; 2] = [2.0, -1.0];
        const U_A: [f32; 2] = [0.5, 1.0];
        const U_OUT: [f32; 4] = [1.0, 0.0, 0.3, -1.0];
        const RADIUS: f64 = 1.5;

        fn new() -> Self {
            BilinearBytes {
                u_q: f32s(Self::U_Q),
                u_o: f32s(Self::U_O),
                u_a: f32s(Self::U_A),
                u_out: f32s(Self::U_OUT),
                w_h: f32s([0.7, -0.2]),
                q0: f32s([0.6, 0.8]),
            }
        }

        /// Encodes it (format 8) into `out`; returns the length.
        fn encode(&self, out: &mut [u8]) -> usize {
            fn flat(x: &[[u8; 4]]) -> &[u8] {
                x.as_flattened()
            }
            fn f32w(data: &[u8]) -> WeightWire<'_> {
                WeightWire { data, scales: &[] }
            }
            let empty = f32w(&[]);
            let mut p = tiny_payload();
            p.dims = [1, 1, 1, 2, 1, 1, 0, 1, 0, 0, 0];
            p.weights = [
                empty,
                empty,
                empty,
                empty,
                empty,
                empty,
                f32w(flat(&self.w_h)),
            ];
            p.vectors[0] = flat(&self.q0);
            let b = BilinearWire {
                rank: 2,
                radius: Self::RADIUS,
                factors: [
                    f32w(flat(&self.u_q)),
                    f32w(flat(&self.u_o)),
                    f32w(flat(&self.u_a)),
                    f32w(flat(&self.u_out)),
                ],
            };
            encode_with_filter(
                &p,
                None,
                None,
                None,
                Some(&b),
                WeightType::F32,
                false,
                false,
                out,
            )
            .unwrap()
        }
    }

    /// What format 8 appends to its payload: no policy, environment, linear path or map,
    /// step byte 0, then `Some` and the filter's rank, radius and four factors.
    #[rustfmt::skip]
    const GOLDEN_BILINEAR_TAIL: [u8; 71] = [
        0x00, 0x00, 0x00, 0x00, 0x00, 0x01, 0x02, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, 0x10,
        0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0x3f, 0x00, 0x00, 0x00, 0xbf, 0x00, 0x00, 0x80, 0x3f,
        0x00, 0x08, 0x00, 0x00, 0x00, 0x40, 0x00, 0x00, 0x80, 0xbf, 0x00, 0x08, 0x00, 0x00, 0x00, 0x3f,
        0x00, 0x00, 0x80, 0x3f, 0x00, 0x10, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0x00, 0x9a, 0x99,
        0x99, 0x3e, 0x00, 0x00, 0x80, 0xbf, 0x00,
    ];

    /// The bilinear filter is format 8, its section after the step byte (pinned bytes); a
    /// step is `q' = ρ·v/‖v‖`, `v = U_outᵀ((U_qᵀq) ⊙ (U_oᵀφo) ⊙ (U_aᵀφa))` by hand; the
    /// blob without its section, with kernel-Bayes-rule dimensions or with a zero radius is
    /// refused.
    #[test]
    fn golden_bilinear_bytes_are_format_8_and_step_by_their_equation() {
        let bytes = BilinearBytes::new();
        let mut out = [0u8; 600];
        let n = bytes.encode(&mut out);
        assert_eq!(u16_at(&out, 4), BILINEAR_VERSION);
        let tail = &out[n - TRAILER_LEN - GOLDEN_BILINEAR_TAIL.len()..n - TRAILER_LEN];
        assert_eq!(tail, &GOLDEN_BILINEAR_TAIL[..], "{tail:02x?}");
        let model = load(&out[..n]).unwrap();
        let b = model.bilinear().unwrap();
        assert_eq!((b.rank, b.radius), (2, BilinearBytes::RADIUS));
        // Scratch: φa, φo, z, one factor's product, q'.
        assert_eq!(model.step_scratch(), 1 + 1 + 2 + 2 + 2);
        let mut state: State<f32, 4, 8> = State::initial(&model).unwrap();
        let mut q = [0.6f32, 0.8];
        let (u_q, u_o, u_a, u_out) = (
            BilinearBytes::U_Q,
            BilinearBytes::U_O,
            BilinearBytes::U_A,
            BilinearBytes::U_OUT,
        );
        for (a, o) in [(0.3f32, -0.2f32), (-1.0, 0.9), (0.05, 0.4)] {
            let (mut phi_a, mut phi_o) = ([0.0f32], [0.0f32]);
            let [act_map, obs_map, _] = model.feature_maps();
            act_map.apply(&[a], &mut phi_a);
            obs_map.apply(&[o], &mut phi_o);
            let z: [f32; 2] = core::array::from_fn(|r| {
                (q[0] * u_q[r] + q[1] * u_q[2 + r]) * (phi_o[0] * u_o[r]) * (phi_a[0] * u_a[r])
            });
            let v: [f32; 2] = core::array::from_fn(|i| z[0] * u_out[i] + z[1] * u_out[2 + i]);
            let norm = libm::sqrtf(v[0] * v[0] + v[1] * v[1]);
            q = v.map(|x| x * (1.5 / norm));
            step(&model, &mut state, &[a], &[o]).unwrap();
            for (x, y) in state.as_slice().iter().zip(&q) {
                assert!((x - y).abs() < 1e-6, "{:?} {q:?}", state.as_slice());
            }
            let norm = libm::sqrtf(state.as_slice().iter().map(|x| x * x).sum());
            assert!((norm - 1.5).abs() < 1e-6);
            // The forecast is W_hᵀ(q ⊗ ψa), as the other filter's.
            let mut f = [0.0f32];
            forecast(&model, &state, &[0.2], &mut f).unwrap();
            assert!(f[0].is_finite());
        }
        // Format 8 announces the filter: without its section (a `None`) it is refused.
        let body_end = n - TRAILER_LEN;
        let cut = body_end - GOLDEN_BILINEAR_TAIL.len() + 1;
        let mut body = [0u8; 600];
        body[..cut - HEADER_LEN].copy_from_slice(&out[HEADER_LEN..cut]);
        body[cut - HEADER_LEN - 1] = 0;
        let (refused, r) = rewrap(8, &body[..cut - HEADER_LEN]);
        assert_eq!(load(&refused[..r]).err(), Some(Error::Payload));
        // Format 7 does not hold it: the same bytes as format 7 have a section too many.
        let (seven, r) = rewrap(7, &out[HEADER_LEN..body_end]);
        assert_eq!(load(&seven[..r]).err(), Some(Error::Payload));
    }

    /// A bilinear filter's model with a kernel-Bayes-rule dimension, a zero radius or a
    /// zero rank is refused, each error naming it.
    #[test]
    fn a_bilinear_model_with_kbr_dimensions_or_a_bad_radius_is_refused() {
        let bytes = BilinearBytes::new();
        let mut out = [0u8; 600];
        let n = bytes.encode(&mut out);
        let model = load(&out[..n]).unwrap();
        let mut parts = *model.parts();
        parts.dims.p_oo = 1;
        assert!(matches!(
            ModelRef::new(parts).err(),
            Some(Error::Dimension { .. })
        ));
        let mut parts = *model.parts();
        let mut b = *model.bilinear().unwrap();
        b.radius = 0.0;
        parts.bilinear = Some(b);
        assert_eq!(
            ModelRef::new(parts).err(),
            Some(Error::InvalidParameter {
                name: "bilinear radius"
            })
        );
        let mut parts = *model.parts();
        b.radius = 1.0;
        b.rank = 0;
        parts.bilinear = Some(b);
        assert!(matches!(
            ModelRef::new(parts).err(),
            Some(Error::Capacity { .. })
        ));
        // Without the filter, its zero dimensions are refused as before.
        let mut parts = *model.parts();
        parts.bilinear = None;
        assert_eq!(
            ModelRef::new(parts).err(),
            Some(Error::ZeroDimension { name: "p_fo" })
        );
    }
}
