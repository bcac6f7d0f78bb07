//! The device blob from a trained model: export → load → the same parameters, and the decoder
//! and filter under hostile input — an error every time, never a panic, the state untouched.

use proptest::prelude::*;
use pscm_core::blob::{self, Payload, WeightType};
use pscm_core::{Error, State, forecast, step};
use pscm_train::data::synth::{SynthConfig, generate};
use pscm_train::device::export::{f32_weight, to_blob};
use pscm_train::fit::config::Config;
use pscm_train::fit::model::Model;
use pscm_train::fit::two_stage;
use std::sync::OnceLock;

type DevState = State<f32, 16, 1024, 64>;

/// A small model (blob of a few kilobytes, so every bit flip can be tried), with the linear
/// path `linear` if any.
fn fit_small(linear: Option<pscm_train::fit::config::LinearConfig>) -> Model {
    let ds = generate(&SynthConfig {
        trajectories: 4,
        steps: 60,
        ..Default::default()
    });
    let cfg = Config {
        num_freqs: 12,
        p: 3,
        past: 4,
        horizon: 3,
        linear,
        ..Config::default()
    };
    two_stage::fit(&ds.select("0-3").unwrap(), 1, 1, &cfg, &|_| {}).unwrap()
}

/// The small trained model.
fn model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| fit_small(None))
}

/// The small model with a linear path of 3 lags beside its state.
fn linear_model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| {
        fit_small(Some(pscm_train::fit::config::LinearConfig {
            lags: 3,
            lambda: 1e-3,
            recursive: None,
        }))
    })
}

/// The small model with a recursive linear path (2 lags, 8 random features, the history's
/// differences; format 6).
fn recursive_model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| {
        fit_small(Some(pscm_train::fit::config::LinearConfig {
            lags: 2,
            lambda: 1e-3,
            recursive: Some(pscm_train::fit::config::RecursiveConfig {
                form: Some(pscm_core::linear::StepForm::Differences),
                ..pscm_train::fit::config::RecursiveConfig::new(8)
            }),
        }))
    })
}

fn blob_of(kind: WeightType, regenerate: bool) -> Vec<u8> {
    to_blob(model(), kind, regenerate).unwrap()
}

fn crc_fixed(mut b: Vec<u8>) -> Vec<u8> {
    let n = b.len();
    let crc = pscm_core::crc32::crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&crc.to_le_bytes());
    b
}

/// The blob of an agent: the small model with a random policy over its state and the last
/// two observations.
fn agent_blob(kind: WeightType) -> Vec<u8> {
    use pscm_train::control::agent::DevicePolicy;
    use pscm_train::control::policy::MlpPolicy;
    let n_in = model().dims.p + 2;
    let mut k = 0.0;
    let mlp = MlpPolicy::new(n_in, 4, 1, vec![0.1; n_in], vec![2.0; n_in], || {
        k += 0.37;
        (k * 7.0f64).sin()
    });
    let policy = DevicePolicy::from_mlp(
        &mlp,
        pscm_core::policy::InputLayout::StateAndLastTwoObservations,
        &[Some(-2.0)],
        &[Some(2.0)],
    );
    // Format 3: the environment record after the policy, covered by the tests below too.
    let environment = pscm_train::control::agent::AgentEnvironment {
        name: "gym:Swimmer-v5",
        observe: &[2],
    };
    pscm_train::device::export::to_agent_blob(model(), &policy, Some(environment), kind, false)
        .unwrap()
}

/// Loads and, if it loads, runs a step, a forecast and (for an agent) both `act`s: must
/// never panic.
fn exercise(bytes: &[u8]) -> Result<(), Error> {
    let m = blob::load(bytes)?;
    let mut s: DevState = State::initial(&m)?;
    let d = m.dims();
    let a = vec![0.1f32; d.d_a];
    let o = vec![-0.2f32; d.d_o];
    let _ = step(&m, &mut s, &a, &o);
    let mut out = vec![0.0f32; d.k * d.d_o];
    let _ = forecast(&m, &s, &vec![0.0f32; d.k * d.d_a], &mut out);
    let mut action = vec![0.0f32; d.d_a];
    let recent = vec![0.3f32; 2 * d.d_o];
    let _ = pscm_core::act(&m, &s, &recent, &mut action);
    let _ = pscm_core::act_sampled(&m, &s, &recent, &vec![0.5f32; d.d_a], &mut action);
    Ok(())
}

#[test]
fn export_load_gives_the_same_parameters() {
    let m = model();
    for (kind, regenerate) in [
        (WeightType::F32, false),
        (WeightType::F32, true),
        (WeightType::I16, false),
        (WeightType::Q15, true),
        (WeightType::Q15, false),
        (WeightType::I8, true),
    ] {
        let bytes = blob_of(kind, regenerate);
        let dev = blob::load(&bytes).unwrap();
        let p = dev.parts();
        assert_eq!(dev.dims(), m.as_core().unwrap().dims());
        let tensors = [
            (&p.w_ex, &m.w_ex),
            (&p.w_oo, &m.w_oo),
            (&p.u_xa, &m.u_xa),
            (&p.u_oo, &m.u_oo),
            (&p.u_xo, &m.u_xo),
            (&p.u_st, &m.u_st),
            (&p.w_h, &m.w_h),
        ];
        for (i, (t, w)) in tensors.into_iter().enumerate() {
            let tensor_max = w.iter().fold(0.0f64, |a, x| a.max(x.abs()));
            // A q15 blob stores W_h transposed, one row and scale an output (BLOB.md "q15").
            let w = if kind == WeightType::Q15 && i == 6 {
                let outputs = m.dims.k * m.dims.d_o;
                assert_eq!((t.rows, t.cols), (outputs, w.len() / outputs));
                (0..outputs)
                    .flat_map(|c| w.iter().skip(c).step_by(outputs).copied())
                    .collect()
            } else {
                w.clone()
            };
            for (r, row) in w.chunks(t.cols).enumerate() {
                let amax = row.iter().fold(0.0f64, |a, x| a.max(x.abs()));
                let tol = match kind {
                    WeightType::F32 => 0.0,
                    WeightType::I16 | WeightType::Q15 => amax / 32767.0 * 0.5 + amax * 1e-7,
                    WeightType::I8 => amax / 127.0 * 0.5 + amax * 1e-7,
                };
                for (c, &x) in row.iter().enumerate() {
                    let got = t.get::<f64>(r * t.cols + c);
                    if kind == WeightType::F32 {
                        // The exact cast, numerically-zero residue flushed to 0.
                        assert_eq!(got, f32_weight(x, tensor_max) as f64);
                    } else {
                        assert!((got - x).abs() <= tol, "{kind:?} {got} vs {x} (tol {tol})");
                    }
                }
            }
        }
        let mut integer_maps = 0;
        for (map, host) in [
            (&p.obs_map, &m.obs_map),
            (&p.act_map, &m.act_map),
            (&p.fut_act_map, &m.fut_act_map),
        ] {
            // A q15 blob's maps of d ≥ 2 store i16 frequencies with one scale per row.
            let d = host.input_dim();
            let integer = blob::integer_frequencies(kind, regenerate, d);
            assert_eq!(integer, kind == WeightType::Q15 && !regenerate && d >= 2);
            integer_maps += integer as usize;
            if !regenerate {
                let bytes = if integer {
                    2 * host.freqs.len() + 4 * host.num_freqs
                } else {
                    4 * host.freqs.len()
                };
                assert_eq!(map.freqs.stored_bytes(), bytes, "d = {d}");
            }
            // The projection: a q15 blob's output-major with each frequency's cosine and
            // sine weight side by side, one scale (BLOB.md "q15").
            let (outs, nf) = (host.out_dim, host.num_freqs);
            assert_eq!(map.out_dim(), outs);
            if kind == WeightType::Q15 {
                assert_eq!((map.proj.rows, map.proj.cols), (outs, 2 * nf));
                let amax = host.proj.iter().fold(0.0f64, |a, x| a.max(x.abs()));
                let tol = amax / 32767.0 * 0.5 + amax * 1e-7;
                for (i, &u) in host.proj.iter().enumerate() {
                    let (row, k) = (i / outs, i % outs);
                    let got = map.proj.get::<f64>(k * 2 * nf + 2 * (row % nf) + row / nf);
                    assert!((got - u).abs() <= tol, "U {got} vs {u} (tol {tol})");
                }
            } else {
                assert_eq!((map.proj.rows, map.proj.cols), (2 * nf, outs));
            }
            for (i, &f) in host.freqs.iter().enumerate() {
                let got = map.freqs.get::<f64>(i);
                if integer {
                    let row = &host.freqs[i / d * d..(i / d + 1) * d];
                    let amax = row.iter().fold(0.0f64, |a, x| a.max(x.abs()));
                    let tol = amax / 32767.0 * 0.5 + amax * 1e-7;
                    assert!((got - f).abs() <= tol, "ω {got} vs {f} (tol {tol})");
                } else if regenerate {
                    assert_eq!(
                        got.to_bits(),
                        f.to_bits(),
                        "regenerated frequencies are the trainer's, bit for bit"
                    );
                } else {
                    assert_eq!(got, f as f32 as f64);
                }
            }
        }
        let future_map = usize::from(kind == WeightType::Q15 && !regenerate);
        assert_eq!(
            integer_maps, future_map,
            "the future actions' map (k·d_a ≥ 2)"
        );
        assert_eq!(p.q0.get::<f64>(0), m.q0[0] as f32 as f64);
        assert_eq!(p.lambda, m.config.lambda_filter);
    }
    // Regeneration saves exactly the stored frequencies.
    let saved = blob_of(WeightType::F32, false).len() - blob_of(WeightType::F32, true).len();
    let freqs: usize = [&m.obs_map, &m.act_map, &m.fut_act_map]
        .iter()
        .map(|f| 4 * f.freqs.len())
        .sum();
    assert!(
        saved >= freqs && saved <= freqs + 6,
        "saved {saved}, frequencies {freqs} bytes"
    );
}

#[test]
fn every_truncation_and_every_bit_flip_is_refused() {
    for kind in [WeightType::F32, WeightType::Q15, WeightType::I8] {
        let good = blob_of(kind, false);
        exercise(&good).unwrap();
        for len in 0..good.len() {
            assert!(blob::load(&good[..len]).is_err(), "truncated to {len}");
        }
        let mut padded = good.clone();
        padded.push(0);
        assert!(matches!(blob::load(&padded), Err(Error::Length { .. })));
        let mut b = good.clone();
        for bit in 0..8 * good.len() {
            b[bit / 8] ^= 1 << (bit % 8);
            assert!(blob::load(&b).is_err(), "bit {bit} flipped was accepted");
            b[bit / 8] ^= 1 << (bit % 8);
        }
    }
}

#[test]
fn an_agent_blob_round_trips_and_every_bit_flip_of_it_is_refused() {
    for kind in [
        WeightType::F32,
        WeightType::I16,
        WeightType::Q15,
        WeightType::I8,
    ] {
        let b = agent_blob(kind);
        let m = blob::load(&b).unwrap();
        assert_eq!(blob::parse_header(&b).unwrap().version, 3);
        let env = blob::environment(&b)
            .unwrap()
            .expect("the environment record");
        assert_eq!((env.name, env.observed(0)), ("gym:Swimmer-v5", Some(2)));
        let p = m.parts().policy.expect("the policy section");
        assert_eq!(
            (p.hidden(), p.input_dim(&m.dims())),
            (4, model().dims.p + 2)
        );
        exercise(&b).unwrap();
        // Without a policy the same model is the format-1 blob, byte for byte a prefix-less
        // match of the agent's model part.
        let plain = blob_of(kind, false);
        assert_eq!(blob::parse_header(&plain).unwrap().version, 1);
        assert_eq!(&b[12..plain.len() - 4], &plain[12..plain.len() - 4]);
    }
    let b = agent_blob(WeightType::I8);
    for i in 0..b.len() {
        for bit in [0, 5] {
            let mut c = b.clone();
            c[i] ^= 1 << bit;
            assert!(
                blob::load(&c).is_err(),
                "flip at byte {i} bit {bit} accepted"
            );
        }
    }
}

#[test]
fn oversized_and_inconsistent_dimensions_are_refused() {
    let good = blob_of(WeightType::F32, false);
    let payload_bytes = &good[blob::HEADER_LEN..good.len() - blob::TRAILER_LEN];
    let payload: Payload<'_> = postcard::from_bytes(payload_bytes).unwrap();
    let reencode = |p: &Payload<'_>| {
        let mut out = vec![0u8; good.len() + 256];
        let n = blob::encode(p, None, None, None, WeightType::F32, false, false, &mut out).unwrap();
        out.truncate(n);
        out
    };
    let mut p = payload;
    p.dims[3] = 1_000_000;
    assert!(matches!(
        blob::load(&reencode(&p)),
        Err(Error::Capacity {
            what: "blob dimension",
            needed: 1_000_000,
            ..
        })
    ));
    let mut p = payload;
    p.dims[3] = 64;
    assert!(matches!(
        blob::load(&reencode(&p)),
        Err(Error::Dimension { .. })
    ));
    let mut p = payload;
    p.obs_map.num_freqs = u32::MAX;
    assert!(matches!(
        blob::load(&reencode(&p)),
        Err(Error::Capacity {
            what: "num_freqs",
            ..
        })
    ));
    // A model that loads but exceeds the device's capacities is refused naming the dimension.
    let m = blob::load(&good).unwrap();
    assert!(matches!(
        State::<f32, 2, 1024>::initial(&m),
        Err(Error::Capacity {
            what: "p",
            needed: 3,
            available: 2
        })
    ));
}

/// A NaN or infinity anywhere among the floats of a blob with a valid CRC is refused at load,
/// naming the tensor; a zero dimension is named in words.
#[test]
fn non_finite_parameters_and_zero_dimensions_are_refused_by_name() {
    let good = blob_of(WeightType::I16, false);
    let payload_bytes = &good[blob::HEADER_LEN..good.len() - blob::TRAILER_LEN];
    let payload: Payload<'_> = postcard::from_bytes(payload_bytes).unwrap();
    let encode = |p: &Payload<'_>| {
        let mut out = vec![0u8; good.len() + 256];
        let n = blob::encode(p, None, None, None, WeightType::I16, false, false, &mut out).unwrap();
        out.truncate(n);
        out
    };
    // Every f32 field of the payload, with its first element replaced.
    let poison = |bytes: &[u8], bad: f32| {
        let mut v = bytes.to_vec();
        v[..4].copy_from_slice(&bad.to_le_bytes());
        v
    };
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut checks: Vec<(&str, Vec<u8>)> = Vec::new();
        let w = poison(payload.weights[0].scales, bad);
        let mut p = payload;
        p.weights[0].scales = &w;
        checks.push(("w_ex", encode(&p)));
        let v = poison(payload.vectors[0], bad);
        let mut p = payload;
        p.vectors[0] = &v;
        checks.push(("q0", encode(&p)));
        let v = poison(payload.vectors[4], bad);
        let mut p = payload;
        p.vectors[4] = &v;
        checks.push(("obs_max", encode(&p)));
        let f = poison(payload.obs_map.freqs, bad);
        let mut p = payload;
        p.obs_map.freqs = &f;
        checks.push(("obs_map", encode(&p)));
        let o = poison(payload.act_map.offset, bad);
        let mut p = payload;
        p.act_map.offset = &o;
        checks.push(("act_map", encode(&p)));
        let s = poison(payload.fut_act_map.proj.scales, bad);
        let mut p = payload;
        p.fut_act_map.proj.scales = &s;
        checks.push(("fut_act_map", encode(&p)));
        for (tensor, bytes) in checks {
            let e = blob::load(&bytes).unwrap_err();
            assert!(
                matches!(e, Error::NonFiniteParameter { tensor: t, index: 0 } if t == tensor),
                "{tensor}: {e:?}"
            );
            assert!(e.to_string().contains(tensor), "{e}");
        }
    }
    let mut p = payload;
    p.lambda = f64::NAN;
    assert_eq!(
        blob::load(&encode(&p)).err(),
        Some(Error::InvalidParameter { name: "lambda" })
    );
    let mut p = payload;
    p.dims[0] = 0;
    let e = blob::load(&encode(&p)).unwrap_err();
    assert_eq!(e, Error::ZeroDimension { name: "d_o" });
    assert_eq!(
        e.to_string(),
        "dimension `d_o` is 0; every dimension must be at least 1"
    );
}

/// Planned actions at the edge of f32 make the products overflow: the forecast is an error,
/// never `Ok` with a non-finite value.
#[test]
fn a_forecast_is_finite_or_an_error() {
    for kind in [
        WeightType::F32,
        WeightType::I16,
        WeightType::Q15,
        WeightType::I8,
    ] {
        let b = blob_of(kind, false);
        let m = blob::load(&b).unwrap();
        let s: DevState = State::initial(&m).unwrap();
        let d = m.dims();
        for x in [3e38f32, -3e38, 1e30, 1e20] {
            let mut out = vec![0.0f32; d.k * d.d_o];
            match forecast(&m, &s, &vec![x; d.k * d.d_a], &mut out) {
                Ok(()) => assert!(out.iter().all(|v| v.is_finite()), "{kind:?} {x}: {out:?}"),
                Err(e) => assert!(
                    matches!(
                        e,
                        Error::NonFinite {
                            input: "forecast",
                            ..
                        }
                    ),
                    "{e:?}"
                ),
            }
        }
    }
}

/// The small model's f32 blob with declared dimension `which` set to `value`, re-encoded
/// (`None` when it already has that value), and the dimensions it declares.
fn with_dimension(which: usize, value: u32) -> (Option<Vec<u8>>, [u32; 11]) {
    let good = blob_of(WeightType::F32, false);
    let mut p: Payload<'_> =
        postcard::from_bytes(&good[blob::HEADER_LEN..good.len() - blob::TRAILER_LEN]).unwrap();
    if p.dims[which] == value {
        return (None, p.dims);
    }
    p.dims[which] = value;
    let mut out = vec![0u8; good.len() + 256];
    let n = blob::encode(
        &p,
        None,
        None,
        None,
        WeightType::F32,
        false,
        false,
        &mut out,
    )
    .unwrap();
    out.truncate(n);
    (Some(out), p.dims)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, .. ProptestConfig::default() })]

    /// Any declared dimension above the limit is refused before a tensor is touched; any
    /// other value that disagrees with the tensors is refused by the shape checks.
    #[test]
    fn wrong_dimensions_are_refused(which in 0usize..11, value in any::<u32>()) {
        let (bytes, dims) = with_dimension(which, value);
        prop_assume!(bytes.is_some());
        let r = blob::load(bytes.as_deref().unwrap_or(&[]));
        if value > blob::MAX_DIM {
            prop_assert!(matches!(r, Err(Error::Capacity { what: "blob dimension", .. })), "{:?}", r);
        } else if value == 0 {
            prop_assert!(matches!(r, Err(Error::ZeroDimension { .. })), "{:?}", r);
        } else if which <= 2 && r.as_ref().is_err_and(|e| matches!(e, Error::Capacity { .. })) {
            // d_o, d_a and k size the feature maps' inputs: one above the maps' bound (128)
            // is refused naming the map, before the shapes are compared.
            let d = dims;
            let inputs = [d[0], d[1], d[2].saturating_mul(d[1])];
            prop_assert!(
                inputs.iter().any(|&x| x as usize > pscm_core::features::MAX_FEATURE_INPUT),
                "{:?}", r
            );
            prop_assert!(matches!(r, Err(Error::Capacity { what: "obs_map" | "act_map" | "fut_act_map", .. })), "{:?}", r);
        } else {
            prop_assert!(matches!(r, Err(Error::Dimension { .. })), "{:?}", r);
        }
    }

    /// The case proptest found: d_o = 129, one above the maps' input bound.
    #[test]
    fn a_map_input_above_its_bound_is_refused_naming_the_map(which in 0usize..3) {
        let (bytes, _) = with_dimension(which, 129);
        let r = blob::load(bytes.as_deref().unwrap_or(&[]));
        prop_assert!(matches!(r, Err(Error::Capacity { needed, available: 128, .. }) if needed >= 129), "{:?}", r);
    }

    #[test]
    fn random_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        prop_assert!(blob::load(&bytes).is_err());
    }

    #[test]
    fn wrong_magic_or_version_is_refused(magic in any::<[u8; 4]>(), version in any::<u16>()) {
        let mut b = blob_of(WeightType::I16, false);
        b[4..6].copy_from_slice(&version.to_le_bytes());
        let b = crc_fixed(b);
        if !(1..=blob::FORMAT_VERSION).contains(&version) {
            prop_assert_eq!(blob::load(&b).err(), Some(Error::UnsupportedVersion { found: version, supported: blob::FORMAT_VERSION }));
        } else if version >= 2 {
            // A format-1 payload read as format 2 to 5 lacks the policy section's tag.
            prop_assert_eq!(blob::load(&b).err(), Some(Error::Payload));
        }
        let mut c = b.clone();
        c[0..4].copy_from_slice(&magic);
        if magic != blob::MAGIC {
            prop_assert_eq!(blob::load(&c).err(), Some(Error::BadMagic));
        }
    }

    /// Past the CRC: corrupt payload bytes with a valid checksum reach the decoder and the
    /// shape checks; whatever loads must also step and forecast without panicking (an i8
    /// blob, or a q15 one, whose scales and weights then reach the integer path).
    #[test]
    fn corrupt_payloads_with_valid_crc_never_panic(edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8), q15 in any::<bool>()) {
        let mut b = blob_of(if q15 { WeightType::Q15 } else { WeightType::I8 }, false);
        let n = b.len();
        for (at, v) in edits {
            let i = blob::HEADER_LEN + at.index(n - blob::HEADER_LEN - blob::TRAILER_LEN);
            b[i] = v;
        }
        let _ = exercise(&crc_fixed(b));
    }

    /// The same for an agent's blob: the policy section's bytes reach the decoder too.
    #[test]
    fn corrupt_agent_payloads_with_valid_crc_never_panic(edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>(), any::<bool>()), 1..8)) {
        let mut b = agent_blob(WeightType::I16);
        let n = b.len();
        let span = n - blob::HEADER_LEN - blob::TRAILER_LEN;
        for (at, v, in_policy) in edits {
            // Half the edits land in the last 200 payload bytes, where the policy sits.
            let i = if in_policy {
                n - blob::TRAILER_LEN - 1 - at.index(200.min(span))
            } else {
                blob::HEADER_LEN + at.index(span)
            };
            b[i] = v;
        }
        let _ = exercise(&crc_fixed(b));
    }

    /// The same for a model with a linear path (format 4): its section's bytes too.
    #[test]
    fn corrupt_linear_payloads_with_valid_crc_never_panic(edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>(), any::<bool>()), 1..8), recursive in any::<bool>()) {
        // Either form: format 4's direct path or format 6's recursive one, its map and form.
        let m = if recursive { recursive_model() } else { linear_model() };
        let mut b = to_blob(m, WeightType::I8, false).unwrap();
        let n = b.len();
        let span = n - blob::HEADER_LEN - blob::TRAILER_LEN;
        for (at, v, in_linear) in edits {
            // Half the edits land in the last 200 payload bytes, where the linear path sits.
            let i = if in_linear {
                n - blob::TRAILER_LEN - 1 - at.index(200.min(span))
            } else {
                blob::HEADER_LEN + at.index(span)
            };
            b[i] = v;
        }
        let _ = exercise(&crc_fixed(b));
    }

    #[test]
    fn random_payloads_with_valid_header_never_panic(payload in proptest::collection::vec(any::<u8>(), 0..400), flags in 0u16..8) {
        let mut b = Vec::new();
        b.extend_from_slice(&blob::MAGIC);
        b.extend_from_slice(&blob::FORMAT_VERSION.to_le_bytes());
        b.extend_from_slice(&flags.to_le_bytes());
        b.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        b.extend_from_slice(&payload);
        b.extend_from_slice(&[0; 4]);
        let _ = exercise(&crc_fixed(b));
    }

    #[test]
    fn non_finite_samples_are_refused_and_the_state_kept(
        bad in prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY)],
        in_obs in any::<bool>(),
        warmup in proptest::collection::vec(-0.5f32..0.5, 0..20),
    ) {
        let b = blob_of(WeightType::F32, true);
        let m = blob::load(&b).unwrap();
        let mut s: DevState = State::initial(&m).unwrap();
        for &x in &warmup {
            step(&m, &mut s, &[x], &[x]).unwrap();
        }
        let before = s.as_slice().to_vec();
        let r = if in_obs { step(&m, &mut s, &[0.1], &[bad]) } else { step(&m, &mut s, &[bad], &[0.1]) };
        let input = if in_obs { "observation" } else { "action" };
        prop_assert_eq!(r, Err(Error::NonFinite { input, index: 0 }));
        prop_assert_eq!(s.as_slice(), &before[..]);
    }
}

/// A model with a linear path exports as format 4 whatever its weight type, W_lin in f32
/// (the model's weights rounded once), and the f32 device path forecasts as the f64
/// reference does; a non-finite W_lin and every bit flip are refused.
#[test]
fn a_linear_path_exports_in_f32_as_format_4_and_forecasts_as_the_reference() {
    let m = linear_model();
    let lin = m.linear.as_ref().unwrap();
    let d = m.dims;
    assert_eq!(
        lin.w.len(),
        (3 * (d.d_o + d.d_a) + d.k * d.d_a + 1) * d.k * d.d_o
    );
    let reference = m.as_core().unwrap();
    for kind in [
        WeightType::F32,
        WeightType::I16,
        WeightType::Q15,
        WeightType::I8,
    ] {
        let bytes = to_blob(m, kind, false).unwrap();
        assert_eq!(blob::parse_header(&bytes).unwrap().version, 4);
        let dev = blob::load(&bytes).unwrap();
        let w = dev.parts().linear.unwrap();
        assert_eq!(w.lags, 3);
        for (i, &x) in lin.w.iter().enumerate() {
            assert_eq!(w.w.get::<f32>(i), x as f32, "w_lin[{i}]");
        }
        if kind != WeightType::F32 {
            continue;
        }
        let mut sd: DevState = State::initial(&dev).unwrap();
        let mut sr: Box<pscm_core::HostState> =
            Box::new(pscm_core::HostState::initial(&reference).unwrap());
        let traj = &generate(&SynthConfig {
            trajectories: 1,
            steps: 30,
            seed: 9,
            ..Default::default()
        })
        .trajectories[0];
        for t in 0..20 {
            let (a, o) = (traj.act[t], traj.obs[t]);
            step(&dev, &mut sd, &[a as f32], &[o as f32]).unwrap();
            step(&reference, &mut *sr, &[a], &[o]).unwrap();
        }
        let plan = &traj.act[20..20 + d.k];
        let plan32: Vec<f32> = plan.iter().map(|&x| x as f32).collect();
        let (mut fd, mut fr) = (vec![0.0f32; d.k], vec![0.0f64; d.k]);
        forecast(&dev, &sd, &plan32, &mut fd).unwrap();
        forecast(&reference, &*sr, plan, &mut fr).unwrap();
        for (a, b) in fd.iter().zip(&fr) {
            assert!((*a as f64 - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} {b}");
        }
        // Without the linear path the forecast differs: the path is used.
        let mut plain = m.clone();
        plain.linear = None;
        let pc = plain.as_core().unwrap();
        let mut fp = vec![0.0f64; d.k];
        forecast(&pc, &*sr, plan, &mut fp).unwrap();
        assert!(fp.iter().zip(&fr).any(|(a, b)| (a - b).abs() > 1e-3));
    }
    let mut poisoned = m.clone();
    poisoned.linear.as_mut().unwrap().w[2] = f64::NAN;
    let bytes = to_blob(&poisoned, WeightType::F32, false).unwrap();
    assert!(matches!(
        blob::load(&bytes),
        Err(Error::NonFiniteParameter {
            tensor: "w_lin",
            index: 2
        })
    ));
    let b = to_blob(m, WeightType::I16, false).unwrap();
    for i in 0..b.len() {
        let mut c = b.clone();
        c[i] ^= 1 << 3;
        assert!(blob::load(&c).is_err(), "flip at byte {i} accepted");
    }
}
