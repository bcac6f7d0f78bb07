//! The smoke firmware's embedded agent (a PSCM with its policy, format 2), input sequence and
//! expected outputs (`pscm-firmware-sim/smoke/*.bin`; the blob is `pscm-core/golden/agent.pscm`,
//! which pscm-core's crate example runs too; `agent_q15.pscm` the same agent on the integer
//! path, with `expected_q15.bin`) agree with the host core:
//! the firmware, built `no_std`, must reproduce them bit for bit — every state, every action
//! and the final forecast. Run with `PSCM_REGENERATE_SMOKE=1` to
//! rewrite the files after a deliberate format or arithmetic change.

use pscm_core::blob::{self, WeightType};
use pscm_core::policy::InputLayout;
use pscm_core::{State, forecast, step};
use pscm_train::control::agent::DevicePolicy;
use pscm_train::control::policy::MlpPolicy;
use pscm_train::data::synth::{SynthConfig, generate};
use pscm_train::device::export::to_agent_blob;
use pscm_train::fit::config::Config;
use pscm_train::fit::two_stage;
use std::path::Path;

const DIR: &str = "../pscm-firmware-sim/smoke";
/// The smoke firmware's blob, in pscm-core so that its crate example runs it.
const BLOB: &str = "../pscm-core/golden/agent.pscm";
/// The same agent in q15, the integer path's golden vector.
const BLOB_Q15: &str = "../pscm-core/golden/agent_q15.pscm";

/// After each step: q, then the policy's action from q and `[o_t, o_{t−1}]` (both the
/// first observation before the first step); at the end the forecast.
fn outputs(blob_bytes: &[u8], sequence: &[u8]) -> Vec<u8> {
    let model = blob::load(blob_bytes).unwrap();
    let d = model.dims();
    let mut state: State<f32, 16, 1024> = State::initial(&model).unwrap();
    let mut out = Vec::new();
    let f = |b: &[u8], i: usize| f32::from_le_bytes(b[4 * i..4 * i + 4].try_into().unwrap());
    let mut recent = [f(sequence, 1); 2];
    for t in 0..sequence.len() / 8 {
        let o = f(sequence, 2 * t + 1);
        step(&model, &mut state, &[f(sequence, 2 * t)], &[o]).unwrap();
        state
            .as_slice()
            .iter()
            .for_each(|q| out.extend_from_slice(&q.to_le_bytes()));
        recent = [o, recent[0]];
        let mut a = [0.0f32];
        pscm_core::act(&model, &state, &recent, &mut a).unwrap();
        out.extend_from_slice(&a[0].to_le_bytes());
    }
    let mut fc = vec![0.0f32; d.k * d.d_o];
    forecast(&model, &state, &vec![0.1f32; d.k * d.d_a], &mut fc).unwrap();
    fc.iter()
        .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
    out
}

#[test]
fn smoke_firmware_vectors_match_the_host_core() {
    let dir = Path::new(DIR);
    if std::env::var_os("PSCM_REGENERATE_SMOKE").is_some() {
        let ds = generate(&SynthConfig {
            trajectories: 4,
            steps: 80,
            ..Default::default()
        });
        let cfg = Config {
            num_freqs: 24,
            p: 5,
            past: 6,
            horizon: 4,
            ..Config::default()
        };
        let model = two_stage::fit(&ds.select("0-2").unwrap(), 1, 1, &cfg, &|_| {}).unwrap();
        // A policy with fixed pseudo-random weights over [q, o_t, o_{t−1}].
        let n_in = cfg.p + 2;
        let mut k = 0.0f64;
        let mut mlp = MlpPolicy::new(n_in, 8, 1, vec![0.0; n_in], vec![0.5; n_in], || 0.0);
        for w in &mut mlp.theta {
            k += 1.0;
            *w = (0.7 * k).sin();
        }
        let policy = DevicePolicy::from_mlp(
            &mlp,
            InputLayout::StateAndLastTwoObservations,
            &[Some(-1.0)],
            &[Some(1.0)],
        );
        let blob_bytes = to_agent_blob(&model, &policy, None, WeightType::I16, true).unwrap();
        let t = &ds.trajectories[3];
        let sequence: Vec<u8> = (0..40)
            .flat_map(|i| [t.act[i] as f32, t.obs[i] as f32])
            .flat_map(f32::to_le_bytes)
            .collect();
        std::fs::write(BLOB, &blob_bytes).unwrap();
        std::fs::write(dir.join("sequence.bin"), &sequence).unwrap();
        std::fs::write(dir.join("expected.bin"), outputs(&blob_bytes, &sequence)).unwrap();
        let q15 = to_agent_blob(&model, &policy, None, WeightType::Q15, true).unwrap();
        std::fs::write(BLOB_Q15, &q15).unwrap();
        std::fs::write(dir.join("expected_q15.bin"), outputs(&q15, &sequence)).unwrap();
    }
    // The integer path: its own pinned outputs, close to the i16 agent's (the same integers).
    let q15 = std::fs::read(BLOB_Q15).unwrap();
    let sequence = std::fs::read(dir.join("sequence.bin")).unwrap();
    let expected_q15 = std::fs::read(dir.join("expected_q15.bin")).unwrap();
    assert_eq!(outputs(&q15, &sequence), expected_q15);
    let header = blob::parse_header(&q15).unwrap();
    assert_eq!(
        (header.weights, header.regenerated),
        (WeightType::Q15, true)
    );
    let floats = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let i16_outputs = floats(&std::fs::read(dir.join("expected.bin")).unwrap());
    let q15_outputs = floats(&expected_q15);
    assert_eq!(i16_outputs.len(), q15_outputs.len());
    let worst = i16_outputs
        .iter()
        .zip(&q15_outputs)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst > 0.0 && worst < 0.05,
        "q15 against i16 outputs: {worst}"
    );
    let blob_bytes = std::fs::read(BLOB).unwrap();
    let sequence = std::fs::read(dir.join("sequence.bin")).unwrap();
    let expected = std::fs::read(dir.join("expected.bin")).unwrap();
    assert_eq!(outputs(&blob_bytes, &sequence), expected);
    let header = blob::parse_header(&blob_bytes).unwrap();
    assert_eq!(
        (header.version, header.weights, header.regenerated),
        (2, WeightType::I16, true)
    );
    // Some actions are clipped, some not: the golden vector covers both paths.
    let p = blob::load(&blob_bytes).unwrap().dims().p;
    let actions: Vec<f32> = expected
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .skip(p)
        .step_by(p + 1)
        .take(sequence.len() / 8)
        .collect();
    assert!(actions.iter().any(|a| a.abs() == 1.0), "{actions:?}");
    assert!(actions.iter().any(|a| a.abs() < 1.0), "{actions:?}");
}
