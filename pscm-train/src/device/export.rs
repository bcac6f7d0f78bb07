//! Export to the device blob (`pscm_core::blob`): weights as f32, or i16/i8 (and q15, the
//! bytes of i16 run by the device's integer path) with a symmetric per-row scale (`scale_r = max_c |W[r, c]| / q_max`, `q = round(W/scale_r)`), frequencies
//! stored as f32 or regenerated on the device from the seed.

use crate::control::agent::{AgentEnvironment, DevicePolicy};
use crate::fit::features::FeatureMap;
use crate::fit::model::Model;
use pscm_core::blob::{
    self, BilinearWire, EnvironmentWire, LinearWire, MapWire, Payload, PolicyWire, WeightType,
    WeightWire,
};
use pscm_core::linear::StepForm;
use pscm_core::{Error, ModelRef};

/// Owned bytes of one quantised tensor.
struct Quantised {
    data: Vec<u8>,
    scales: Vec<u8>,
}

fn f32_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|&x| (x as f32).to_le_bytes()).collect()
}

/// f32 weights below this fraction of their tensor's largest magnitude are written as 0.
///
/// They are the numerically-zero residue of the projections (seen: 71 % of `W_oo` below 1e-10
/// at p = 30, D = 100, the smallest 2e-32), below the f32 rounding of any sum they enter; kept,
/// their products underflow to subnormal f32, which x86 handles in microcode (that model's f32
/// step ran 2.4× slower than its i8 one).
pub const F32_FLUSH_RELATIVE: f64 = 1.0 / (1u64 << 30) as f64;

/// The f32 value written for weight `x` of a tensor whose largest magnitude is `amax`.
pub fn f32_weight(x: f64, amax: f64) -> f32 {
    if x.abs() < amax * F32_FLUSH_RELATIVE {
        0.0
    } else {
        x as f32
    }
}

/// Quantises a row-major `rows×cols` matrix.
fn quantise(w: &[f64], cols: usize, kind: WeightType) -> Quantised {
    let q_max = match kind {
        WeightType::F32 => {
            let amax = w.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            return Quantised {
                data: w
                    .iter()
                    .flat_map(|&x| f32_weight(x, amax).to_le_bytes())
                    .collect(),
                scales: Vec::new(),
            };
        }
        WeightType::I16 | WeightType::Q15 => i16::MAX as f64,
        WeightType::I8 => i8::MAX as f64,
    };
    let mut data = Vec::with_capacity(w.len() * kind.bytes());
    let mut scales = Vec::new();
    for row in w.chunks(cols.max(1)) {
        let amax = row.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let scale = if amax > 0.0 {
            (amax / q_max) as f32
        } else {
            1.0
        };
        scales.extend_from_slice(&scale.to_le_bytes());
        for &x in row {
            let q = (x / scale as f64).round().clamp(-q_max, q_max);
            match kind {
                WeightType::I16 | WeightType::Q15 => {
                    data.extend_from_slice(&(q as i16).to_le_bytes())
                }
                _ => data.push(q as i8 as u8),
            }
        }
    }
    Quantised { data, scales }
}

/// A q15 feature map's projection `U` (`2D×p` row-major: cosine rows, then sine rows)
/// quantised to i16 with one scale (`max |U| / 32767`) and stored output-major, each
/// frequency's two weights side by side: the stored `p×2D` matrix `P[k, 2j] = U[j, k]`,
/// `P[k, 2j+1] = U[D+j, k]`, each of its `p` rows' scale fields holding the one scale (BLOB.md
/// "q15"). The device's sum for output `k` then reads one word per frequency.
fn interleaved_q15(u: &[f64], num_freqs: usize, p: usize) -> Quantised {
    let amax = u.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let scale = if amax > 0.0 {
        (amax / i16::MAX as f64) as f32
    } else {
        1.0
    };
    let q_max = i16::MAX as f64;
    let q = |row: usize, k: usize| {
        let x = u.get(row * p + k).copied().unwrap_or(0.0);
        ((x / scale as f64).round().clamp(-q_max, q_max) as i16).to_le_bytes()
    };
    let data = (0..p)
        .flat_map(|k| (0..num_freqs).flat_map(move |j| [q(j, k), q(num_freqs + j, k)]))
        .flatten()
        .collect();
    let scales = (0..p).flat_map(|_| scale.to_le_bytes()).collect();
    Quantised { data, scales }
}

/// A q15 blob's bilinear factor or `W_h`, `U` (`input × output`, row-major, `outputs` columns):
/// stored as its transpose (`output × input`), each output's row quantised with its own scale
/// (BLOB.md "q15", flag bit 5), so the device sums each output over a contiguous row.
fn factor_q15(u: &[f64], outputs: usize) -> Quantised {
    let inputs = u.len().checked_div(outputs).unwrap_or(0);
    let transposed: Vec<f64> = (0..outputs)
        .flat_map(|k| (0..inputs).map(move |i| u[i * outputs + k]))
        .collect();
    quantise(&transposed, inputs, WeightType::Q15)
}

impl Quantised {
    fn wire(&self) -> WeightWire<'_> {
        WeightWire {
            data: &self.data,
            scales: &self.scales,
        }
    }
}

struct MapBytes {
    offset: Vec<u8>,
    inv_scale: Vec<u8>,
    freqs: Vec<u8>,
    proj: Quantised,
}

/// The bytes of map `m`; `filter` for the filter's three maps (the recursive linear path's map
/// keeps f32 frequencies).
fn map_bytes(m: &FeatureMap, kind: WeightType, regenerate: bool, filter: bool) -> MapBytes {
    MapBytes {
        offset: f32_bytes(&m.offset),
        inv_scale: f32_bytes(&m.inv_scale),
        freqs: if regenerate {
            Vec::new()
        } else if filter && blob::integer_frequencies(kind, false, m.input_dim()) {
            // The integer path's ωᵀs: i16 rows with their scales, the scales after the rows.
            let q = quantise(&m.freqs, m.input_dim(), WeightType::Q15);
            [q.data, q.scales].concat()
        } else {
            f32_bytes(&m.freqs)
        },
        proj: match kind {
            // The integer path multiplies a projection's integers by Q15 sines and cosines
            // directly: one scale for every row, stored output-major with each frequency's
            // cosine and sine weights side by side.
            WeightType::Q15 if filter => interleaved_q15(&m.proj, m.num_freqs, m.out_dim),
            _ => quantise(&m.proj, m.out_dim, kind),
        },
    }
}

fn map_wire<'a>(m: &FeatureMap, b: &'a MapBytes) -> MapWire<'a> {
    MapWire {
        num_freqs: m.num_freqs as u32,
        stream: m.stream,
        sigma: m.sigma,
        offset: &b.offset,
        inv_scale: &b.inv_scale,
        freqs: &b.freqs,
        proj: b.proj.wire(),
    }
}

/// The blob of `model` with the given weight type; `regenerate` leaves the frequencies out
/// (the device regenerates them from the seed). A format-1 blob (no policy).
pub fn to_blob(model: &Model, kind: WeightType, regenerate: bool) -> Result<Vec<u8>, Error> {
    encode_blob(model, None, kind, regenerate)
}

/// The blob of an agent: `model` with `policy` in its policy section, the policy's two
/// matrices in the same weight type as the model's, its vectors in f32; with `environment`,
/// the record of where it was trained after it (format 3; without, format 2).
pub fn to_agent_blob(
    model: &Model,
    policy: &DevicePolicy,
    environment: Option<AgentEnvironment<'_>>,
    kind: WeightType,
    regenerate: bool,
) -> Result<Vec<u8>, Error> {
    encode_blob(model, Some((policy, environment)), kind, regenerate)
}

/// Owned bytes of a policy section.
struct PolicyBytes {
    w1: Quantised,
    w2: Quantised,
    vectors: [Vec<u8>; 7],
}

impl PolicyBytes {
    fn of(p: &DevicePolicy, kind: WeightType) -> PolicyBytes {
        PolicyBytes {
            w1: quantise(&p.w1, p.hidden, kind),
            w2: quantise(&p.w2, p.b2.len(), kind),
            vectors: [
                &p.in_offset,
                &p.in_inv_scale,
                &p.b1,
                &p.b2,
                &p.log_std,
                &p.act_low,
                &p.act_high,
            ]
            .map(|v| f32_bytes(v)),
        }
    }

    fn len(&self) -> usize {
        [&self.w1, &self.w2]
            .iter()
            .map(|w| w.data.len() + w.scales.len())
            .sum::<usize>()
            + self.vectors.iter().map(Vec::len).sum::<usize>()
    }

    fn wire<'a>(&'a self, p: &DevicePolicy) -> PolicyWire<'a> {
        PolicyWire {
            input: p.input,
            hidden: p.hidden as u32,
            leak: p.leak,
            w1: self.w1.wire(),
            w2: self.w2.wire(),
            vectors: [0, 1, 2, 3, 4, 5, 6].map(|i| self.vectors[i].as_slice()),
        }
    }
}

fn encode_blob(
    model: &Model,
    agent: Option<(&DevicePolicy, Option<AgentEnvironment<'_>>)>,
    kind: WeightType,
    regenerate: bool,
) -> Result<Vec<u8>, Error> {
    let d = model.dims;
    if regenerate && model.has_trained_freqs() {
        // Refined or orthogonal frequencies are not the seed's Gaussian draws: a device
        // regenerating them would run another model (`pscm-train export` says so in words
        // before it gets here).
        return Err(Error::InvalidParameter {
            name: "regenerate_features (the frequencies are not the seed's draws: store them)",
        });
    }
    let maps: Vec<MapBytes> = [&model.obs_map, &model.act_map, &model.fut_act_map]
        .iter()
        .map(|m| map_bytes(m, kind, regenerate, true))
        .collect();
    let weights = [
        quantise(&model.w_ex, d.p_xo * d.p_xa, kind),
        quantise(&model.w_oo, d.p_oo * d.p_a, kind),
        quantise(&model.u_xa, d.p_xa, kind),
        quantise(&model.u_oo, d.p_oo, kind),
        quantise(&model.u_xo, d.p_xo, kind),
        quantise(&model.u_st, d.p, kind),
        // A q15 blob's W_h output-major, one scale per output (flag bit 5): the forecast's
        // each output one integer dot.
        match kind {
            WeightType::Q15 => factor_q15(&model.w_h, d.k * d.d_o),
            _ => quantise(&model.w_h, d.k * d.d_o, kind),
        },
    ];
    let vectors = [
        &model.q0,
        &model.obs_mean,
        &model.obs_scale,
        &model.obs_min,
        &model.obs_max,
    ]
    .map(|v| f32_bytes(v));
    let dims = [
        d.d_o, d.d_a, d.k, d.p, d.p_o, d.p_a, d.p_fo, d.p_fa, d.p_xo, d.p_xa, d.p_oo,
    ]
    .map(|x| x as u32);
    let payload = Payload {
        dims,
        lambda: model.lambda_filter(),
        state_norm_clamp: model.config.state_norm_clamp,
        seed: model.obs_map.seed,
        obs_map: map_wire(&model.obs_map, &maps[0]),
        act_map: map_wire(&model.act_map, &maps[1]),
        fut_act_map: map_wire(&model.fut_act_map, &maps[2]),
        weights: [0, 1, 2, 3, 4, 5, 6].map(|i| weights[i].wire()),
        vectors: [0, 1, 2, 3, 4].map(|i| vectors[i].as_slice()),
    };
    let bound = maps
        .iter()
        .map(|m| {
            m.offset.len()
                + m.inv_scale.len()
                + m.freqs.len()
                + m.proj.data.len()
                + m.proj.scales.len()
        })
        .sum::<usize>()
        + weights
            .iter()
            .map(|w| w.data.len() + w.scales.len())
            .sum::<usize>()
        + vectors.iter().map(Vec::len).sum::<usize>()
        + 1024;
    let policy_bytes = agent.map(|(p, _)| (PolicyBytes::of(p, kind), p));
    let policy_wire = policy_bytes.as_ref().map(|(b, p)| b.wire(p));
    let environment = agent.and_then(|(_, e)| e);
    let observe = match environment {
        Some(e) => e
            .observe
            .iter()
            .map(|&i| {
                u16::try_from(i).map_err(|_| Error::Capacity {
                    what: "observed index",
                    needed: i,
                    available: u16::MAX as usize,
                })
            })
            .collect::<Result<Vec<u16>, Error>>()?
            .into_iter()
            .flat_map(u16::to_le_bytes)
            .collect(),
        None => Vec::new(),
    };
    let environment_wire = environment.map(|e| EnvironmentWire {
        name: e.name,
        observe: &observe,
    });
    let bound = bound
        + policy_bytes.as_ref().map_or(0, |(b, _)| b.len() + 64)
        + environment.map_or(0, |e| e.name.len() + observe.len() + 16);
    // The linear path is few weights, kept in f32 whatever the weight type (BLOB.md).
    let linear_bytes = model
        .linear
        .as_ref()
        .map(|l| (l.lags as u32, f32_bytes(&l.w)));
    // The recursive form's map: its weights U_r in f32 too, its frequencies as the others'.
    let recursive = model
        .linear
        .as_ref()
        .and_then(|l| l.recursive.as_ref())
        .map(|m| (m, map_bytes(m, WeightType::F32, regenerate, false)));
    let linear_wire = linear_bytes.as_ref().map(|(lags, w)| LinearWire {
        lags: *lags,
        w,
        recursive: recursive.as_ref().map(|(m, b)| map_wire(m, b)),
        form: model.linear.as_ref().map_or(StepForm::Levels, |l| l.form),
        affine: model.linear.as_ref().is_some_and(|l| l.affine),
    });
    let bound = bound
        + linear_bytes.as_ref().map_or(0, |(_, w)| w.len() + 16)
        + recursive.as_ref().map_or(0, |(_, b)| {
            b.offset.len() + b.inv_scale.len() + b.freqs.len() + b.proj.data.len() + 64
        });
    // The bilinear filter's factors, in the blob's weight type as the filter's other weights
    // (a q15 blob's output-major, one scale per output: `factor_q15`).
    let factor = |u: &[f64], outputs: usize| match kind {
        WeightType::Q15 => factor_q15(u, outputs),
        _ => quantise(u, outputs, kind),
    };
    let factors = model.bilinear.as_ref().map(|b| {
        [
            factor(&b.u_q, b.rank),
            factor(&b.u_o, b.rank),
            factor(&b.u_a, b.rank),
            factor(&b.u_out, d.p),
        ]
    });
    let bilinear_wire = model
        .bilinear
        .as_ref()
        .zip(factors.as_ref())
        .map(|(b, f)| BilinearWire {
            rank: b.rank as u32,
            radius: b.radius,
            factors: [0, 1, 2, 3].map(|i| f[i].wire()),
        });
    let bound = bound
        + factors.as_ref().map_or(0, |f| {
            f.iter()
                .map(|w| w.data.len() + w.scales.len() + 16)
                .sum::<usize>()
                + 32
        });
    let mut out = vec![0u8; bound];
    let n = blob::encode_with_filter(
        &payload,
        policy_wire.as_ref(),
        environment_wire.as_ref(),
        linear_wire.as_ref(),
        bilinear_wire.as_ref(),
        kind,
        regenerate,
        model.config.increments,
        &mut out,
    )?;
    out.truncate(n);
    Ok(out)
}

/// What a model needs on a device with f32 compute.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Footprint {
    /// Blob bytes (flash).
    pub flash: usize,
    /// Bytes of the state vector q (`4p`).
    pub state: usize,
    /// Bytes of the step scratch (`4·step_scratch`).
    pub scratch: usize,
    /// Bytes of the smallest `State<f32, P, W, H>` that holds the model (`P` = largest
    /// feature/state dimension, `W` = step scratch, `H` = the linear path's history, plus the
    /// length field).
    pub state_struct: usize,
    /// Stack the core adds during a step or forecast (standardised input and one P-vector;
    /// a recursive linear path's rollout adds its regressor, the regressor in its form,
    /// one-step output and history range, five input-bound vectors, beside the map's
    /// standardised input; a q15 model's integer path adds `pscm_core::fixed::EXTRA_STACK`).
    pub stack: usize,
}

/// The smallest f32 state type that holds `model`, as firmware names it:
/// `State<f32, P, W>`, or `State<f32, P, W, H>` for a model with a linear path.
pub fn state_type(model: &ModelRef<'_>) -> String {
    let d = model.dims();
    match pscm_core::linear::model_history_len(model) {
        0 => format!("State<f32, {}, {}>", d.max_vector(), model.step_scratch()),
        h => format!(
            "State<f32, {}, {}, {h}>",
            d.max_vector(),
            model.step_scratch()
        ),
    }
}

impl Footprint {
    /// The footprint of a loaded blob.
    pub fn of(blob_len: usize, model: &ModelRef<'_>) -> Footprint {
        let d = model.dims();
        let p_cap = d.max_vector();
        // [S; MAX_FEATURE_INPUT] ×6 in `LinearRef::add_forecast`'s rollout (r, its form x,
        // the step's output, a control-affine map's output and the history's range).
        let rollout = match model
            .parts()
            .linear
            .as_ref()
            .and_then(|l| l.recursive.as_ref())
        {
            Some(_) => 6,
            None => 0,
        };
        let integer = matches!(model.parts().w_ex.storage, pscm_core::Storage::Q15 { .. });
        Footprint {
            flash: blob_len,
            state: 4 * d.p,
            scratch: 4 * model.step_scratch(),
            state_struct: 4
                * (p_cap + model.step_scratch() + pscm_core::linear::model_history_len(model))
                + std::mem::size_of::<usize>(),
            stack: 4 * (pscm_core::features::MAX_FEATURE_INPUT * (1 + rollout) + p_cap)
                + if integer {
                    pscm_core::fixed::EXTRA_STACK
                } else {
                    0
                },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantisation_is_symmetric_per_row_and_bounded() {
        let w = [0.5, -1.0, 0.25, 0.0, 0.0, 0.0];
        let q = quantise(&w, 3, WeightType::I8);
        let scale0 = f32::from_le_bytes(q.scales[0..4].try_into().unwrap());
        assert_eq!(scale0, (1.0f64 / 127.0) as f32);
        assert_eq!(q.data[1] as i8, -127);
        assert_eq!(q.data[0] as i8, 64); // round(0.5·127) = 64 (63.5 rounds away from zero)
        let scale1 = f32::from_le_bytes(q.scales[4..8].try_into().unwrap());
        assert_eq!(scale1, 1.0, "an all-zero row keeps a finite scale");
        let q16 = quantise(&w, 3, WeightType::I16);
        assert_eq!(i16::from_le_bytes([q16.data[2], q16.data[3]]), -32767);
    }

    /// A q15 bilinear factor (`input × output`) is stored transposed, each output's row with
    /// its own scale (BLOB.md "q15", flag bit 5); the model's factors load with those shapes.
    #[test]
    fn a_q15_bilinear_factor_is_stored_output_major_with_a_scale_per_output() {
        // U (3 inputs × 2 outputs), row-major.
        let u = [1.0, -8.0, 2.0, 4.0, -3.0, 0.5];
        let q = factor_q15(&u, 2);
        let scales: Vec<f32> = q
            .scales
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(
            scales,
            vec![(3.0f64 / 32767.0) as f32, (8.0f64 / 32767.0) as f32]
        );
        let got: Vec<i16> = q
            .data
            .chunks_exact(2)
            .map(|b| i16::from_le_bytes([b[0], b[1]]))
            .collect();
        // Row k of the stored matrix is column k of U.
        let want: Vec<i16> = [(0, 1.0), (0, 2.0), (0, -3.0), (1, -8.0), (1, 4.0), (1, 0.5)]
            .iter()
            .map(|&(k, x): &(usize, f64)| (x / scales[k] as f64).round() as i16)
            .collect();
        assert_eq!(got, want);
    }

    /// A q15 projection: one scale, output-major, each frequency's cosine and sine weight side
    /// by side (BLOB.md "q15"): `P[k, 2j] = U[j, k]`, `P[k, 2j+1] = U[D+j, k]`.
    #[test]
    fn a_q15_projection_is_interleaved_output_major_with_one_scale() {
        // U (2D × p, D = 2, p = 3): cosine rows 0–1, sine rows 2–3.
        let u = [
            1.0, 2.0, 3.0, //
            4.0, 5.0, 6.0, //
            -7.0, 8.0, 9.0, //
            10.0, 11.0, -12.0,
        ];
        let q = interleaved_q15(&u, 2, 3);
        let scale = (12.0f64 / 32767.0) as f32;
        assert_eq!(q.scales.len(), 3 * 4);
        for b in q.scales.chunks_exact(4) {
            assert_eq!(f32::from_le_bytes(b.try_into().unwrap()), scale);
        }
        let got: Vec<i16> = q
            .data
            .chunks_exact(2)
            .map(|b| i16::from_le_bytes([b[0], b[1]]))
            .collect();
        let want: Vec<i16> = [
            [1.0, -7.0, 4.0, 10.0],
            [2.0, 8.0, 5.0, 11.0],
            [3.0, 9.0, 6.0, -12.0],
        ]
        .iter()
        .flatten()
        .map(|&x: &f64| (x / scale as f64).round() as i16)
        .collect();
        assert_eq!(got, want);
        assert_eq!(got[11], -32767);
    }

    /// f32 export: the exact cast, except numerically-zero residue (below 2^-30 of the
    /// tensor's largest magnitude), which becomes 0 and so never makes a subnormal product.
    #[test]
    fn f32_export_flushes_only_numerically_zero_weights() {
        let w = [2.0, -1e-12, 3e-9, -5e-32, 1.0, 0.1];
        let q = quantise(&w, 3, WeightType::F32);
        let got: Vec<f32> = q
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        // 2·2^-30 ≈ 1.86e-9: 3e-9 stays, 1e-12 and 5e-32 go.
        assert_eq!(got, vec![2.0, 0.0, 3e-9f32, 0.0, 1.0, 0.1f32]);
        assert!(q.scales.is_empty());
    }
}
