//! `pscm-train control` end to end: a short run of every method on `pendulum` gives valid
//! JSON with the documented fields, the same returns for the same seeds, agent folders, and
//! clear errors for bad settings.

use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pscm-train"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Small, fast settings: 3 iterations of 400 samples, a small PSCM refined for 2 epochs
/// (`control`'s default is 300).
const SHORT: [&str; 15] = [
    "control",
    "--env",
    "pendulum",
    "--iterations",
    "3",
    "--explore",
    "10",
    "--num-freqs",
    "100",
    "--p",
    "8",
    "--past",
    "10",
    "--refine",
    "2",
];

#[test]
fn three_iterations_of_every_method_give_valid_json_and_repeat_with_the_seeds() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agents");
    let plot = dir.path().join("plot");
    let mut args = SHORT.to_vec();
    args.extend(["--samples", "400", "--seeds", "0-1", "--json", "--quiet"]);
    let with_files = [
        args.clone(),
        vec![
            "--out",
            out.to_str().unwrap(),
            "--plot",
            plot.to_str().unwrap(),
        ],
    ]
    .concat();
    let o = run(&with_files);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    assert_eq!(r["env"], "pendulum");
    assert_eq!(r["iterations"], 3);
    assert_eq!(r["samples_per_iteration"], 400);
    assert_eq!(r["seeds"], serde_json::json!([0, 1]));
    let methods = r["methods"].as_array().unwrap();
    let names: Vec<&str> = methods
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["rpsp", "rpsp-frozen", "fm1", "fm2", "fm5", "gru"]);
    for m in methods {
        let curve = m["mean_return"].as_array().unwrap();
        assert_eq!(curve.len(), 3);
        // 400 samples hold two whole 200-step episodes: every iteration has a mean return,
        // and pendulum returns are negative.
        assert!(
            curve.iter().all(|v| v.as_f64().is_some_and(|v| v < 0.0)),
            "{m}"
        );
        let auc = m["auc"].as_f64().unwrap();
        let mean = curve.iter().map(|v| v.as_f64().unwrap()).sum::<f64>() / 3.0;
        assert!((auc - mean).abs() < 1e-9 * mean.abs());
        assert!(m["final_return"].as_f64().is_some());
        assert_eq!(m["seconds"].as_array().unwrap().len(), 2);
        // Where an iteration's time goes: three non-negative parts within its whole; only
        // RPSP updates a PSCM.
        let phases = &m["phase_seconds_per_iteration"];
        let part = |k: &str| phases[k].as_f64().unwrap_or_else(|| panic!("{k} in {m}"));
        let (sampling, policy, pscm) =
            (part("sampling"), part("policy_update"), part("pscm_update"));
        assert!(sampling > 0.0 && policy > 0.0 && pscm >= 0.0, "{phases}");
        assert!(sampling + policy + pscm <= m["seconds_per_iteration"].as_f64().unwrap());
        assert_eq!(pscm > 0.0, m["name"] == "rpsp", "{phases}");
    }
    // Agents: the PSCM as `train` writes it for RPSP, and the policy for every method.
    for name in names {
        for seed in [0, 1] {
            let d = out.join(name).join(format!("seed-{seed}"));
            assert!(d.join("policy.json").is_file(), "{}", d.display());
            assert_eq!(
                d.join("model.json").is_file(),
                name.starts_with("rpsp"),
                "{name}"
            );
        }
    }
    let model = pscm_train::fit::model::Model::load(&out.join("rpsp/seed-0/model.json")).unwrap();
    assert_eq!(model.dims.p, 8);
    // An RPSP agent exports with its policy and its environment (format 3) and inspect shows
    // them; a baseline
    // without a PSCM is refused by name, and nothing is written.
    let blob = dir.path().join("agent.pscm");
    let agent_dir = out.join("rpsp/seed-0");
    let e = run(&[
        "export",
        "--model",
        agent_dir.to_str().unwrap(),
        "--weights",
        "i16",
        "--out",
        blob.to_str().unwrap(),
    ]);
    assert!(e.status.success(), "{}", stderr(&e));
    let said = String::from_utf8_lossy(&e.stdout).into_owned();
    assert!(
        said.contains(
            "policy: rpsp agent for pendulum, input StateAndLastTwoObservations (12 values), 16 hidden units, 1 actions"
        ),
        "{said}"
    );
    let i = run(&["inspect", blob.to_str().unwrap()]);
    let shown = String::from_utf8_lossy(&i.stdout).into_owned();
    assert!(
        shown.contains("format version 3")
            && shown.contains("action bounds [-2.0000] to [2.0000]")
            && shown.contains("trained on pendulum, observing indices [0, 1]"),
        "{shown}"
    );
    let fm1 = dir.path().join("fm1.pscm");
    let e = run(&[
        "export",
        "--model",
        out.join("fm1/seed-0").to_str().unwrap(),
        "--out",
        fm1.to_str().unwrap(),
    ]);
    assert!(
        !e.status.success() && stderr(&e).contains("the `fm1` agent has no PSCM"),
        "{}",
        stderr(&e)
    );
    assert!(!fm1.exists());
    // The policy file names the bounds the device clips to.
    let pf: serde_json::Value =
        serde_json::from_slice(&std::fs::read(agent_dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(
        (pf["act_low"].clone(), pf["act_high"].clone()),
        (serde_json::json!([-2.0]), serde_json::json!([2.0]))
    );
    assert!(plot.join("returns.png").is_file() && plot.join("returns.csv").is_file());
    // The same seeds again: the same returns, to the bit.
    let again = run(&args);
    assert!(again.status.success(), "{}", stderr(&again));
    let r2: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    for (a, b) in methods.iter().zip(r2["methods"].as_array().unwrap()) {
        assert_eq!(a["mean_return"], b["mean_return"], "{}", a["name"]);
    }
    // With the policy-gradient term in the PSCM update: the first batch (before any update)
    // and the frozen PSCM are as before, the updated RPSP moves.
    let mut weighted = args.clone();
    weighted.extend([
        "--methods",
        "rpsp,rpsp-frozen",
        "--pscm-policy-weight",
        "10",
    ]);
    let w = run(&weighted);
    assert!(w.status.success(), "{}", stderr(&w));
    let r3: serde_json::Value = serde_json::from_slice(&w.stdout).unwrap();
    let (rpsp, frozen) = (
        &r3["methods"][0]["mean_return"],
        &r3["methods"][1]["mean_return"],
    );
    assert_eq!(rpsp[0], methods[0]["mean_return"][0]);
    assert_ne!(rpsp[2], methods[0]["mean_return"][2]);
    assert_eq!(frozen, &methods[1]["mean_return"]);
}

#[test]
fn a_policy_weight_that_overflows_the_update_is_an_error_in_words() {
    let mut args = SHORT.to_vec();
    args.extend([
        "--samples",
        "400",
        "--methods",
        "rpsp",
        "--pscm-policy-weight",
        "1e308",
        "--quiet",
    ]);
    let o = run(&args);
    assert!(!o.status.success());
    let said = stderr(&o);
    assert!(
        said.contains("iteration 0: the PSCM update's gradient is not finite")
            && said.contains("lower --pscm-policy-weight")
            && !said.contains("panicked"),
        "{said}"
    );
}

#[test]
fn bad_settings_are_refused_before_any_work() {
    let cases: [(&[&str], &str); 6] = [
        (&["--methods", "rpsp,ppo"], "unknown method `ppo`"),
        (&["--seed", "3"], "a similar argument exists: '--seeds'"),
        (
            &["--samples", "0"],
            "--iterations and --samples must be at least 1",
        ),
        (&["--max-kl", "-1"], "--max-kl must be a positive number"),
        (
            &["--pscm-policy-weight", "-1"],
            "--pscm-policy-weight must be a number ≥ 0, found -1",
        ),
        (
            &["--gamma", "1.5"],
            "--gamma and --gae-lambda must lie in [0, 1]",
        ),
    ];
    for (extra, expected) in cases {
        let o = run(&[&SHORT[..], extra].concat());
        assert!(!o.status.success(), "{extra:?}");
        assert!(stderr(&o).contains(expected), "{extra:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"));
    }
    // Settings control would accept and ignore are refused: a method twice, and the flags of
    // a single fit that control does not take (it fits once per seed of --seeds).
    let cases: [(&[&str], &str); 3] = [
        (
            &["--methods", "fm1,rpsp,fm1"],
            "--methods lists `fm1` twice",
        ),
        (&["--restarts", "2"], "unexpected argument '--restarts'"),
        (&["--restarts", "0"], "unexpected argument '--restarts'"),
    ];
    for (extra, expected) in cases {
        let o = run(&[&SHORT[..], extra].concat());
        assert!(!o.status.success(), "{extra:?}");
        assert!(stderr(&o).contains(expected), "{extra:?}: {}", stderr(&o));
    }
    let help = String::from_utf8(run(&["control", "--help"]).stdout).unwrap();
    assert!(help.contains("--seeds"), "{help}");
    assert!(
        !help.contains("--seed ") && !help.contains("--restarts"),
        "control --help lists flags control refuses: {help}"
    );
}

/// A PSCM that cannot be fitted on the exploration is said before any method trains; a
/// batch shorter than an episode is said too, with the numbers.
#[test]
fn what_the_exploration_cannot_give_is_said_first() {
    let base = [
        "control",
        "--env",
        "pendulum",
        "--iterations",
        "2",
        "--explore",
        "4",
        "--num-freqs",
        "40",
        "--p",
        "4",
        "--quiet",
    ];
    // Pendulum episodes last 200 steps: L + k + 1 = 246 (`control`'s k = 5) cannot be had.
    let o = run(&[&base[..], &["--methods", "fm1,rpsp", "--past", "240"]].concat());
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("every one of the 4 exploration trajectories of seed 0 in pendulum is shorter than the L + k + 1 = 246 steps")
            && e.contains("the longest has 200 steps"),
        "{e}"
    );
    // 100 samples never finish a 200-step episode: warned before and counted after.
    let o = run(&[&base[..], &["--methods", "fm1", "--samples", "100"]].concat());
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(
        e.contains("--samples 100 is below the 200 steps of a pendulum episode")
            && e.contains("fm1: 2 of 2 iterations finished no episode"),
        "{e}"
    );
}

/// Every output path is checked before training, and a failure leaves nothing behind.
#[test]
fn a_bad_output_path_fails_before_training_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agents");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("fm1"), b"not a folder").unwrap();
    let plot = dir.path().join("plot");
    let o = run(&[
        &SHORT[..],
        &[
            "--methods",
            "rpsp,fm1",
            "--samples",
            "400",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
            "--plot",
            plot.to_str().unwrap(),
        ],
    ]
    .concat());
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("fm1: exists and is not a folder, so")
            && e.contains("fm1/seed-0/policy.json cannot be written"),
        "{e}"
    );
    let names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["fm1"], "nothing but what was there");
    assert!(!plot.exists());
    // An agent's model.json that is a folder: refused up front too, no temporary file left.
    let out2 = dir.path().join("agents2");
    std::fs::create_dir_all(out2.join("rpsp/seed-0/model.json")).unwrap();
    let o = run(&[
        &SHORT[..],
        &["--methods", "rpsp", "--samples", "400", "--quiet"],
        &["--out", out2.to_str().unwrap()],
    ]
    .concat());
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("model.json: is a folder, expected a file name"),
        "{e}"
    );
    let left: Vec<_> = std::fs::read_dir(out2.join("rpsp/seed-0"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, ["model.json"]);
}

#[test]
fn trpo_learns_to_swing_the_pendulum_with_five_observations() {
    // fm5 sees enough history to infer the angular velocity; 30 TRPO iterations take the
    // mean return from about −1,450 (the zero-mean start) well up.
    let o = run(&[
        "control",
        "--env",
        "pendulum",
        "--methods",
        "fm5",
        "--iterations",
        "30",
        "--samples",
        "2000",
        "--explore",
        "5",
        "--seeds",
        "0",
        "--json",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let curve: Vec<f64> = r["methods"][0]["mean_return"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let last5 = curve[25..].iter().sum::<f64>() / 5.0;
    assert!(last5 > curve[0] + 250.0, "{curve:?}");
}

/// Edits `policy.json` of a copy of `agent` with `edit`; returns the copy.
fn edited_agent(
    agent: &std::path::Path,
    root: &std::path::Path,
    name: &str,
    edit: impl FnOnce(&mut serde_json::Value),
) -> std::path::PathBuf {
    let copy = root.join(name);
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["model.json", "config.json"] {
        std::fs::copy(agent.join(f), copy.join(f)).unwrap();
    }
    let mut pf: serde_json::Value =
        serde_json::from_slice(&std::fs::read(agent.join("policy.json")).unwrap()).unwrap();
    edit(&mut pf);
    std::fs::write(copy.join("policy.json"), pf.to_string()).unwrap();
    copy
}

#[test]
fn an_agent_file_of_the_wrong_shape_is_refused_in_words_and_nothing_is_exported() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agents");
    let mut args = SHORT.to_vec();
    args.extend(["--samples", "400", "--methods", "rpsp"]);
    args.extend(["--quiet", "--out", out.to_str().unwrap()]);
    let o = run(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let agent = out.join("rpsp/seed-0");
    let theta = |pf: &mut serde_json::Value| -> Vec<serde_json::Value> {
        pf["policy"]["Mlp"]["theta"].as_array().unwrap().clone()
    };
    // `control`'s default input, the state and the last two observations: p + 2·d_o = 12
    // inputs, 16 hidden units, 1 action: 16·12 + 16 + 16 + 2 = 226 parameters.
    type Edit<'a> = Box<dyn FnOnce(&mut serde_json::Value) + 'a>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "short",
            Box::new(|pf| {
                let mut t = theta(pf);
                t.pop();
                pf["policy"]["Mlp"]["theta"] = t.into();
            }),
            "policy.Mlp.theta has 225 elements, expected 226 (too short)",
        ),
        (
            "long",
            Box::new(|pf| {
                let mut t = theta(pf);
                t.push(0.5.into());
                pf["policy"]["Mlp"]["theta"] = t.into();
            }),
            "policy.Mlp.theta has 227 elements, expected 226 (too long)",
        ),
        (
            "log-std",
            Box::new(|pf| {
                let mut t = theta(pf);
                *t.last_mut().unwrap() = 1e10.into();
                pf["policy"]["Mlp"]["theta"] = t.into();
            }),
            "the log-std ℓ[0] is 1e10, outside the range [-20, 20]",
        ),
        (
            "bound",
            Box::new(|pf| pf["act_high"] = serde_json::json!([1e38])),
            "act_high[0] is 1e38, outside the range [-1e6, 1e6]",
        ),
        (
            "scale",
            Box::new(|pf| pf["policy"]["Mlp"]["in_scale"][3] = (-1.0).into()),
            "policy.Mlp.in_scale[3] is -1, expected a positive scale",
        ),
        (
            "bounds",
            Box::new(|pf| pf["act_low"] = serde_json::json!([-2.0, -2.0])),
            "act_low has 2 entries, expected 1",
        ),
        (
            "name",
            Box::new(|pf| pf["env"] = "x".repeat(65).into()),
            "env is 65 bytes long, expected 1 to 64",
        ),
        (
            "observe",
            Box::new(|pf| pf["observe"] = serde_json::json!([0, 1, 2])),
            "policy.json observes 3 indices ([0, 1, 2]), the PSCM takes d_o = 2",
        ),
    ];
    for (name, edit, want) in cases {
        let bad = edited_agent(&agent, dir.path(), name, edit);
        let blob = dir.path().join(format!("{name}.pscm"));
        let o = run(&[
            "export",
            "--model",
            bad.to_str().unwrap(),
            "--out",
            blob.to_str().unwrap(),
        ]);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{name}: {e}");
        assert!(e.contains("policy.json") && e.contains(want), "{name}: {e}");
        assert!(!blob.exists(), "{name}");
    }
}
