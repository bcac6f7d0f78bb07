//! `pscm-firmware-sim control`: an RPSP agent closes the loop on `pendulum` on the device,
//! next to its f64 reference and a random policy; the fault policy (a skipped tick holds the
//! state and repeats the action), `budget` with `act`, and the errors for blobs and
//! environments that do not go together.

use pscm_core::blob::WeightType;
use pscm_train::control::agent::{Agent, AgentFile, POLICY_FILE};
use pscm_train::control::rpsp;
use pscm_train::control::settings::{ControlConfig, Method, PolicyInput};
use pscm_train::device::export::{to_agent_blob, to_blob};
use pscm_train::fit::config::Config;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pscm-firmware-sim"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// An RPSP agent trained briefly on pendulum (its policy reads the state and the last two
/// observations), written as `control --out` writes it, and its f32, i16 blobs plus the
/// forecasting-only blob of the same PSCM.
struct Fixture {
    _dir: tempfile::TempDir,
    agent: PathBuf,
    f32: PathBuf,
    i16: PathBuf,
    plain: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut env = pscm_train::control::open("pendulum", None, &Default::default()).unwrap();
        let cfg = ControlConfig {
            iterations: 3,
            samples: 400,
            seed: 4,
            explore_trajectories: 10,
            explore_std: 1.0,
            pscm: Config {
                num_freqs: 60,
                p: 6,
                past: 5,
                horizon: 5,
                ..Config::default()
            },
            policy_input: PolicyInput::StateObs,
            hidden: 16,
            gru_hidden: 16,
            trpo: Default::default(),
            discount: Default::default(),
            pscm_learning_rate: 1e-4,
            pscm_steps: 1,
            pscm_policy_weight: 0.0,
        };
        let trained = rpsp::train(&mut env, Method::Rpsp, &cfg, &mut |_, _| {}).unwrap();
        let model = trained.model.clone().unwrap();
        let agent = dir.path().join("rpsp").join("seed-4");
        std::fs::create_dir_all(&agent).unwrap();
        std::fs::write(agent.join("model.json"), model.to_json()).unwrap();
        let spec = env.spec();
        let file = AgentFile {
            method: "rpsp".into(),
            env: "pendulum".into(),
            observe: env.observed().to_vec(),
            obs_noise: 0.0,
            policy_input: PolicyInput::StateObs,
            seed: 4,
            act_low: spec.act_low.iter().map(|&b| Some(b)).collect(),
            act_high: spec.act_high.iter().map(|&b| Some(b)).collect(),
            policy: trained.policy,
        };
        std::fs::write(
            agent.join(POLICY_FILE),
            serde_json::to_string(&file).unwrap(),
        )
        .unwrap();
        let loaded = Agent::load(&agent).unwrap();
        let (m, policy) = loaded.for_device().unwrap();
        let write = |name: &str, bytes: Vec<u8>| {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            p
        };
        // The f32 blob names its environment (format 3, as `export` writes it); the i16 one
        // does not (format 2, as before that record existed).
        Fixture {
            f32: write(
                "a32.pscm",
                to_agent_blob(
                    m,
                    &policy,
                    Some(loaded.environment()),
                    WeightType::F32,
                    false,
                )
                .unwrap(),
            ),
            i16: write(
                "a16.pscm",
                to_agent_blob(m, &policy, None, WeightType::I16, false).unwrap(),
            ),
            plain: write("m.pscm", to_blob(m, WeightType::F32, false).unwrap()),
            agent,
            _dir: dir,
        }
    })
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn control_json(blob: &Path, extra: &[&str]) -> serde_json::Value {
    let o = control_output(blob, extra);
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_slice(&o.stdout).expect("one JSON object")
}

fn control_output(blob: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "control",
        "--blob",
        p(blob),
        "--env",
        "pendulum",
        "--episodes",
        "3",
        "--seed",
        "2",
        "--json",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn the_device_closes_the_loop_like_its_f64_reference() {
    let f = fixture();
    let agent = p(&f.agent);
    for blob in [&f.f32, &f.i16] {
        let r = control_json(blob, &["--model", agent]);
        for key in [
            "env",
            "episodes",
            "return_mean",
            "reference_return_mean",
            "random_return_mean",
            "ratio",
        ] {
            assert!(r.get(key).is_some(), "{key} missing: {r}");
        }
        assert_eq!(
            (r["env"].as_str(), r["episodes"].as_u64()),
            (Some("pendulum"), Some(3))
        );
        let get = |k: &str| r[k].as_f64().unwrap();
        let (dev, refr, rnd) = (
            get("return_mean"),
            get("reference_return_mean"),
            get("random_return_mean"),
        );
        // The ratio is (device − random)/(reference − random), undefined (null) when the
        // briefly trained reference does no better than random.
        match r["ratio"].as_f64() {
            Some(ratio) => assert!((ratio - (dev - rnd) / (refr - rnd)).abs() < 1e-12, "{r}"),
            None => assert!(refr <= rnd + 1e-9 * rnd.abs(), "{r}"),
        }
        // The mean of the listed returns is the reported mean.
        let listed: Vec<f64> = r["returns"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(listed.len(), 3);
        assert!((listed.iter().sum::<f64>() / 3.0 - dev).abs() < 1e-9);
        // 200-step episodes: 199 ticks each after the first action, all taken.
        assert_eq!(r["ticks_by_status"], serde_json::json!({"ok": 597}), "{r}");
        // f32 and i16 arithmetic of the same agent: within 1 % of the reference's return.
        assert!((dev - refr).abs() <= 0.01 * refr.abs(), "{r}");
        assert!(r["reference"].as_str().unwrap().starts_with("agent "));
    }
    // Same seed, same bits.
    let again = control_json(&f.i16, &["--model", agent]);
    assert_eq!(again, control_json(&f.i16, &["--model", agent]));
    // Without the agent, the reference is the blob itself in f64.
    let r = control_json(&f.f32, &[]);
    assert_eq!(r["reference"], "blob in f64");
    let (dev, refr) = (
        r["return_mean"].as_f64().unwrap(),
        r["reference_return_mean"].as_f64().unwrap(),
    );
    assert!((dev - refr).abs() <= 0.01 * refr.abs(), "{r}");
}

#[test]
fn a_skipped_tick_holds_the_state_and_repeats_the_action() {
    let f = fixture();
    // Every tick dropped: the report is printed, and the run fails — a device that took no
    // observation did not control, whatever its return.
    let o = control_output(&f.f32, &["--inject", "drop:1", "--min-ratio", "0.95"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("FAIL: 597 of 597 ticks faulted (100.000 %; allowed 50.000 %)"),
        "{}",
        stderr(&o)
    );
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["ticks_by_status"], serde_json::json!({"dropped": 597}));
    assert_eq!(r["fault_share"], 1.0);
    // Every tick dropped: the device applies its first action a_0 = clip(μ(q_0, o_0, o_0))
    // for the whole episode, which differs from the reference's.
    assert_ne!(r["return_mean"], r["reference_return_mean"]);
    let some = control_json(&f.f32, &["--inject", "nan:0.2,stuck:0.05"]);
    let counts = some["ticks_by_status"].as_object().unwrap();
    assert!(
        counts.contains_key("non-finite") && counts.contains_key("ok"),
        "{some}"
    );
    assert_eq!(
        counts.values().map(|v| v.as_u64().unwrap()).sum::<u64>(),
        597
    );
    let ok = counts["ok"].as_u64().unwrap() as f64;
    assert!((some["fault_share"].as_f64().unwrap() - (1.0 - ok / 597.0)).abs() < 1e-12);
    // A fifth of the ticks faulting passes the default bound (half), not a bound of 10 %.
    let o = control_output(
        &f.f32,
        &["--inject", "nan:0.2,stuck:0.05", "--max-fault-share", "0.1"],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("allowed 10.000 %"), "{}", stderr(&o));
}

#[test]
fn blobs_and_environments_that_do_not_go_together_are_refused() {
    let f = fixture();
    let cases: [(Vec<&str>, &str); 9] = [
        // A pendulum agent (actions ±2) on cart-pole (±1, the same dimensions): by the
        // environment its blob names, and for a format-2 blob by its action bounds.
        (
            vec!["--blob", p(&f.f32), "--env", "cartpole"],
            "a32.pscm: the agent was trained on pendulum observing [0, 1], this run is cartpole observing [0, 2]",
        ),
        (
            vec!["--blob", p(&f.i16), "--env", "cartpole"],
            "a16.pscm: the agent's policy clips action 0 to [-2, 2], but cartpole takes [-1, 1]",
        ),
        (
            vec!["--blob", p(&f.plain), "--env", "pendulum"],
            "has no policy",
        ),
        (
            vec!["--blob", p(&f.f32), "--env", "pendulum", "--observe", "0"],
            "the blob takes d_o = 2",
        ),
        (
            vec![
                "--blob",
                p(&f.f32),
                "--env",
                "cartpole",
                "--model",
                p(&f.agent),
            ],
            "the agent was trained on pendulum",
        ),
        (
            vec!["--blob", p(&f.f32), "--env", "pendulum", "--episodes", "0"],
            "--episodes must be at least 1",
        ),
        (
            vec![
                "--blob",
                p(&f.f32),
                "--env",
                "pendulum",
                "--episodes",
                "2",
                "--min-ratio",
                "2",
            ],
            // Below 2, or undefined: either way the requirement fails.
            "--min-ratio 2",
        ),
        (
            vec![
                "--blob",
                p(&f.f32),
                "--env",
                "pendulum",
                "--min-ratio",
                "NaN",
            ],
            "--min-ratio NaN: expected a finite number",
        ),
        (
            vec![
                "--blob",
                p(&f.f32),
                "--env",
                "pendulum",
                "--max-fault-share",
                "2",
            ],
            "--max-fault-share 2: must be a share of ticks in [0, 1]",
        ),
    ];
    for (args, want) in cases {
        let o = run(&[&["control", "--quiet"][..], &args].concat());
        assert!(!o.status.success(), "{args:?} succeeded");
        let e = stderr(&o);
        assert!(e.contains(want), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{e}");
    }
}

#[test]
fn budget_counts_act_with_step_per_tick() {
    let f = fixture();
    let o = run(&[
        "budget",
        "--blob",
        p(&f.i16),
        "--profile",
        "cortex-m4f",
        "--rate",
        "20",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let act = &r["budget"]["act"];
    // n_in = p + 2·d_o = 10 inputs, 16 hidden units: at least n_in·16 + 16 multiply-adds.
    assert!(act["mul"].as_u64().unwrap() >= 10 * 16 + 16, "{act}");
    let fit = &r["profiles"][0];
    let (step, act_us) = (
        fit["step_us"].as_f64().unwrap(),
        fit["act_us"].as_f64().unwrap(),
    );
    assert!(act_us > 0.0);
    assert!((fit["cpu_share"].as_f64().unwrap() - (step + act_us) * 20.0 / 1e6).abs() < 1e-12);
    let o = run(&["budget", "--blob", p(&f.plain), "--json"]);
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(r["budget"]["act"].is_null());
    let text = String::from_utf8(run(&["budget", "--blob", p(&f.i16)]).stdout).unwrap();
    assert!(
        text.contains("one step and one act per tick") && text.contains("µs/act"),
        "{text}"
    );
}

#[test]
fn an_agent_file_one_parameter_short_is_refused_in_words() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("agent");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::copy(f.agent.join("model.json"), bad.join("model.json")).unwrap();
    let mut pf: serde_json::Value =
        serde_json::from_slice(&std::fs::read(f.agent.join(POLICY_FILE)).unwrap()).unwrap();
    let theta = pf["policy"]["Mlp"]["theta"].as_array_mut().unwrap();
    let n = theta.len();
    theta.pop();
    std::fs::write(bad.join(POLICY_FILE), pf.to_string()).unwrap();
    let o = run(&[
        "control",
        "--quiet",
        "--blob",
        p(&f.f32),
        "--env",
        "pendulum",
        "--model",
        p(&bad),
    ]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    let want = format!(
        "policy.json: policy.Mlp.theta has {} elements, expected {n} (too short)",
        n - 1
    );
    assert!(e.contains(&want) && !e.contains("panicked"), "{e}");
}
