//! Train on the host, filter and forecast on the core: quality on the paper's benchmark and
//! on generated data, exact save/load, and the core's refusal of bad samples.

use pscm_core::{Error, State, forecast, step, step_features};
use pscm_tests::benchmark::benchmark;
use pscm_train::data::Dataset;
use pscm_train::data::synth::{SynthConfig, generate};
use pscm_train::eval::baselines::LastObs;
use pscm_train::eval::protocol::Protocol;
use pscm_train::fit::config::{Config, Stage1Method};
use pscm_train::fit::model::Model;
use pscm_train::fit::two_stage;

fn fit(ds: &Dataset, ids: &str, cfg: &Config) -> Model {
    two_stage::fit(&ds.select(ids).unwrap(), ds.d_o, ds.d_a, cfg, &|_| {}).unwrap()
}

/// The paper's protocol on the authors' synth data, paper defaults, joint, no refinement.
#[test]
fn paper_synth_joint_meets_the_published_accuracy() {
    let Some([ds]) = benchmark(
        "paper_synth_joint_meets_the_published_accuracy",
        ["synth.csv"],
    ) else {
        return;
    };
    let train = ds.select("0-9").unwrap();
    let test = ds.select("15-24").unwrap();
    let model = fit(&ds, "0-9", &Config::default());
    let protocol = Protocol::from_training(&train, 1, 10);
    let mse = protocol.mse(&model, &test).unwrap();
    let last = protocol.mse(&LastObs { d_o: 1, k: 10 }, &test).unwrap();
    assert!(mse[0] <= 0.09, "horizon 1: {}", mse[0]);
    assert!(mse[9] <= 0.12, "horizon 10: {}", mse[9]);
    for h in 2..10 {
        assert!(
            mse[h] < last[h],
            "horizon {}: {} vs last-obs {}",
            h + 1,
            mse[h],
            last[h]
        );
    }
}

/// Generated data (the embedded default): the joint method beats last-obs from horizon 3 on,
/// the conditional one (420 regressors on 700 windows at λ = 1e-3: it overfits) from 5 on.
#[test]
fn generated_synth_both_methods_beat_last_observation() {
    let ds = generate(&SynthConfig::default());
    let train = ds.select("0-9").unwrap();
    let test = ds.select("15-24").unwrap();
    let protocol = Protocol::from_training(&train, 1, 10);
    let last = protocol.mse(&LastObs { d_o: 1, k: 10 }, &test).unwrap();
    for method in [Stage1Method::Joint, Stage1Method::Conditional] {
        let model = fit(
            &ds,
            "0-9",
            &Config {
                method,
                ..Config::default()
            },
        );
        let mse = protocol.mse(&model, &test).unwrap();
        let from = if method == Stage1Method::Joint { 3 } else { 5 };
        for h in from - 1..10 {
            assert!(
                mse[h] < last[h],
                "{method:?} horizon {}: {} vs {}",
                h + 1,
                mse[h],
                last[h]
            );
        }
    }
}

fn small_model() -> (Dataset, Model) {
    let ds = generate(&SynthConfig {
        trajectories: 4,
        steps: 80,
        ..Default::default()
    });
    let cfg = Config {
        num_freqs: 100,
        p: 6,
        past: 8,
        horizon: 5,
        ..Config::default()
    };
    let m = fit(&ds, "0-2", &cfg);
    (ds, m)
}

#[test]
fn model_json_roundtrip_is_exact() {
    let (_, m) = small_model();
    let dir = tempfile_dir();
    let path = dir.join("model.json");
    std::fs::write(&path, m.to_json()).unwrap();
    let loaded = Model::load(&path).unwrap();
    assert_eq!(
        loaded, m,
        "every tensor, frequencies included, must round-trip bit for bit"
    );
    let _ = std::fs::remove_dir_all(dir);
}

fn tempfile_dir() -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!(
        "pscm-test-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

type SmallState<S> = State<S, 16, 2048>;

#[test]
fn core_rejects_bad_samples_and_keeps_the_state() {
    let (ds, m) = small_model();
    let core = m.as_core().unwrap();
    let d = core.dims();
    let mut state: SmallState<f64> = State::initial(&core).unwrap();
    let t = &ds.trajectories[3];
    for i in 0..10 {
        step(&core, &mut state, &t.act[i..i + 1], &t.obs[i..i + 1]).unwrap();
    }
    let before = *state.as_slice().first().unwrap();
    let q_before: Vec<f64> = state.as_slice().to_vec();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        assert_eq!(
            step(&core, &mut state, &[0.1], &[bad]),
            Err(Error::NonFinite {
                input: "observation",
                index: 0
            })
        );
        assert_eq!(
            step(&core, &mut state, &[bad], &[0.1]),
            Err(Error::NonFinite {
                input: "action",
                index: 0
            })
        );
        assert_eq!(state.as_slice(), &q_before[..]);
    }
    assert_eq!(
        step(&core, &mut state, &[0.1, 0.2], &[0.1]),
        Err(Error::InputLength {
            input: "action",
            expected: 1,
            found: 2
        })
    );
    assert_eq!(state.as_slice()[0], before);
    let mut out = vec![0.0; d.k * d.d_o];
    assert!(matches!(
        forecast(&core, &state, &[0.0; 3], &mut out),
        Err(Error::InputLength { .. })
    ));
    assert!(matches!(
        forecast(&core, &state, &vec![f64::NAN; d.k], &mut out),
        Err(Error::NonFinite { .. })
    ));
    forecast(&core, &state, &vec![0.1; d.k], &mut out).unwrap();
    for (i, v) in out.iter().enumerate() {
        assert!(
            *v >= m.obs_min[0] && *v <= m.obs_max[0],
            "forecast {i} = {v} outside the training range"
        );
    }
    // A model larger than the capacities is refused, naming the dimension.
    assert!(matches!(
        State::<f64, 4, 2048>::initial(&core),
        Err(Error::Capacity {
            what: "p",
            needed: 6,
            available: 4
        })
    ));
    assert!(matches!(
        State::<f64, 16, 10>::initial(&core),
        Err(Error::Capacity {
            what: "step scratch",
            ..
        })
    ));
}

#[test]
fn step_from_features_is_step_bit_for_bit_and_refuses_bad_features() {
    // The host filters with features it keeps (RPSP's update re-reads them): step_features
    // on φ_a(a_t), φ_o(o_t) must be step on (a_t, o_t), to the bit.
    let (ds, m) = small_model();
    let core = m.as_core().unwrap();
    let d = core.dims();
    let mut whole: SmallState<f64> = State::initial(&core).unwrap();
    let mut split: SmallState<f64> = State::initial(&core).unwrap();
    let (mut phi_a, mut phi_o) = (vec![0.0; d.p_a], vec![0.0; d.p_o]);
    let t = &ds.trajectories[3];
    for i in 0..t.obs.len() {
        step(&core, &mut whole, &t.act[i..i + 1], &t.obs[i..i + 1]).unwrap();
        core.parts().act_map.apply(&t.act[i..i + 1], &mut phi_a);
        core.parts().obs_map.apply(&t.obs[i..i + 1], &mut phi_o);
        step_features(&core, &mut split, &phi_a, &phi_o).unwrap();
        let bits =
            |s: &SmallState<f64>| s.as_slice().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&whole), bits(&split), "step {i}");
    }
    let q_before = split.as_slice().to_vec();
    assert_eq!(
        step_features(&core, &mut split, &phi_a[1..], &phi_o),
        Err(Error::InputLength {
            input: "action features",
            expected: d.p_a,
            found: d.p_a - 1
        })
    );
    phi_o[2] = f64::NAN;
    assert_eq!(
        step_features(&core, &mut split, &phi_a, &phi_o),
        Err(Error::NonFinite {
            input: "observation features",
            index: 2
        })
    );
    assert_eq!(split.as_slice(), &q_before[..]);
}

#[test]
fn f32_core_tracks_the_f64_reference() {
    // The same core code in f32 compute (weights read from f64 storage) stays close to f64.
    let (ds, m) = small_model();
    let core = m.as_core().unwrap();
    let mut s64: SmallState<f64> = State::initial(&core).unwrap();
    let mut s32: SmallState<f32> = State::initial(&core).unwrap();
    let t = &ds.trajectories[3];
    let mut worst = 0.0f64;
    for i in 0..t.obs.len() {
        step(&core, &mut s64, &t.act[i..i + 1], &t.obs[i..i + 1]).unwrap();
        step(&core, &mut s32, &[t.act[i] as f32], &[t.obs[i] as f32]).unwrap();
        let norm: f64 = s64.as_slice().iter().map(|x| x * x).sum::<f64>().sqrt();
        let diff: f64 = s64
            .as_slice()
            .iter()
            .zip(s32.as_slice())
            .map(|(a, &b)| (a - b as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        worst = worst.max(diff / norm);
    }
    assert!(worst < 1e-3, "max relative state error {worst}");
}
