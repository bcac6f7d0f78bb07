//! Environments end to end: `collect` on the built-ins, the built-ins against Gymnasium's own
//! Pendulum-v1 and CartPole-v1 code, and MuJoCo environments through the adapter process —
//! including an adapter killed mid-episode, a parent killed mid-collection and an interpreter
//! without Gymnasium.
//!
//! The tests that need Python take `PSCM_PYTHON`, else the virtual environment that
//! `scripts/test-tools` makes at `target/pyenv`; without either they skip with a message,
//! except under `CI=true`, where they fail.

use pscm_train::control::adapter::AdapterOptions;
use pscm_train::control::cartpole::CartPole;
use pscm_train::control::gym::GymEnv;
use pscm_train::control::pendulum::Pendulum;
use pscm_train::control::{self, Env, EnvError, Environment};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pscm-train"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The interpreter with the pinned packages, or `None` (skip) outside CI.
fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PSCM_PYTHON") {
        return Some(PathBuf::from(p));
    }
    // The target folder: .../target/<profile>/pscm-train → .../target.
    let exe = Path::new(env!("CARGO_BIN_EXE_pscm-train"));
    let venv = exe
        .parent()
        .and_then(Path::parent)
        .map(|t| t.join("pyenv/bin/python"));
    if let Some(p) = venv.filter(|p| p.exists()) {
        return Some(p);
    }
    let msg = "no Python with the adapter's packages: set PSCM_PYTHON or run scripts/test-tools";
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{msg} (CI=true: the adapter tests may not skip)");
    }
    // Straight to stderr: the harness would capture `eprintln!` of a passing test.
    let _ = std::io::Write::write_fmt(&mut std::io::stderr(), format_args!("skipped: {msg}\n"));
    None
}

fn adapter(python: &Path) -> AdapterOptions {
    AdapterOptions {
        python: Some(python.to_path_buf()),
        timeout: Duration::from_secs(60),
    }
}

fn collect(dir: &Path, name: &str, env: &str, extra: &[&str], python: Option<&Path>) -> PathBuf {
    let out = dir.join(name);
    let mut args = vec!["collect", "--env", env, "--out", out.to_str().unwrap()];
    args.extend(extra);
    let mut cmd = bin();
    cmd.args(&args);
    if let Some(p) = python {
        cmd.env("PSCM_PYTHON", p);
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

/// `--obs-noise σ`: the same episodes (actions, start states) seen through Gaussian sensor
/// noise of that σ; the same bytes twice; a bad σ is refused before anything is written.
#[test]
fn collect_with_obs_noise_sees_the_same_episodes_through_noise() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["--trajectories", "4", "--steps", "100", "--seed", "2"];
    let plain = collect(dir.path(), "plain.csv", "pendulum", &args, None);
    let noisy_args = [&args[..], &["--obs-noise", "0.05"]].concat();
    let a = collect(dir.path(), "a.csv", "pendulum", &noisy_args, None);
    let b = collect(dir.path(), "b.csv", "pendulum", &noisy_args, None);
    let (plain, a) = (
        std::fs::read_to_string(plain).unwrap(),
        std::fs::read_to_string(a).unwrap(),
    );
    assert_eq!(a, std::fs::read_to_string(b).unwrap());
    let rows = |t: &str| -> Vec<Vec<f64>> {
        t.lines()
            .skip(1)
            .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
            .collect()
    };
    let (p, n) = (rows(&plain), rows(&a));
    assert_eq!(p.len(), n.len());
    let mut sq = 0.0;
    for (p, n) in p.iter().zip(&n) {
        assert_eq!((p[0], p[3]), (n[0], n[3]), "the trajectory and its action");
        sq += (n[1] - p[1]).powi(2) + (n[2] - p[2]).powi(2);
    }
    let sd = (sq / (2 * p.len()) as f64).sqrt();
    assert!((sd - 0.05).abs() < 0.005, "the noise's spread: {sd}");
    for bad in ["-0.1", "nan", "inf"] {
        let out = dir.path().join(format!("bad{bad}.csv"));
        let o = run(&[
            "collect",
            "--env",
            "pendulum",
            "--trajectories",
            "1",
            "--obs-noise",
            bad,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("--obs-noise"), "{}", stderr(&o));
        assert!(!out.exists());
    }
}

#[test]
fn collect_on_pendulum_writes_1000_rows_and_the_same_bytes_twice() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["--trajectories", "5", "--steps", "200", "--seed", "0"];
    let a = collect(dir.path(), "a.csv", "pendulum", &args, None);
    let b = collect(dir.path(), "b.csv", "pendulum", &args, None);
    let text = std::fs::read_to_string(&a).unwrap();
    assert_eq!(text, std::fs::read_to_string(&b).unwrap());
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("traj,obs_0,obs_1,act_0"));
    assert_eq!(lines.count(), 1000);
    // Every forecasting command reads it: a short bench on it succeeds.
    let o = run(&[
        "bench",
        "--data",
        a.to_str().unwrap(),
        "--train",
        "0-2",
        "--test",
        "3-4",
        "--models",
        "last-obs,pscm-joint",
        "--num-freqs",
        "200",
        "--p",
        "8",
        "--json",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let other = collect(
        dir.path(),
        "c.csv",
        "pendulum",
        &["--trajectories", "5", "--seed", "1"],
        None,
    );
    assert_ne!(text, std::fs::read_to_string(other).unwrap());
}

#[test]
fn collect_refuses_bad_settings_in_words_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.csv");
    let o = out.to_str().unwrap();
    let cases: [(&[&str], &str); 8] = [
        (&["--env", "pendulm"], "unknown environment `pendulm`"),
        (
            &["--env", "pendulum", "--observe", "0,3"],
            "--observe index 3 is out of range",
        ),
        (
            &["--env", "cartpole", "--observe", "2,2"],
            "--observe lists index 2 twice",
        ),
        (
            &["--env", "pendulum", "--action-std", "-1"],
            "--action-std must be a positive number",
        ),
        (&["--env", "pendulum", "--trajectories", "0"], "at least 1"),
        (
            &["--env", "pendulum", "--adapter-timeout", "0"],
            "--adapter-timeout must be",
        ),
        (
            &[
                "--env",
                "gym:Swimmer-v5",
                "--python",
                "/nonexistent/python3",
            ],
            "cannot start the Python interpreter `/nonexistent/python3`",
        ),
        (
            &["--env", "pendulum", "--out", "/nonexistent/dir/x.csv"],
            "does not exist",
        ),
    ];
    for (args, expected) in cases {
        let mut all = vec!["collect"];
        all.extend(args);
        if !args.contains(&"--out") {
            all.extend(["--out", o]);
        }
        let r = run(&all);
        assert!(!r.status.success(), "{args:?}");
        assert!(stderr(&r).contains(expected), "{args:?}: {}", stderr(&r));
        assert!(!stderr(&r).contains("panicked"), "{}", stderr(&r));
        assert!(!out.exists());
    }
}

/// Runs Gymnasium's own environment `id` from `state`, applying `actions` (as that
/// environment takes them), and returns its states after each step as JSON.
fn gymnasium_replay(python: &Path, id: &str, state: &[f64], actions: &str) -> Vec<Vec<f64>> {
    let script = format!(
        r#"
import json, numpy as np, gymnasium as gym
env = gym.make("{id}").unwrapped
env.reset(seed=0)
env.state = np.array({state:?}, dtype=np.float64)
out = []
for a in {actions}:
    _, _, terminated, _, _ = env.step(a)
    out.append([float(v) for v in env.state])
    if terminated:
        break
print(json.dumps(out))
"#
    );
    let o = Command::new(python).arg("-c").arg(script).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn the_built_ins_replay_gymnasiums_own_pendulum_and_cartpole_to_1e_9() {
    let Some(python) = python() else { return };
    // Pendulum: 150 torques, some beyond the bound (both sides clip them).
    let torques: Vec<f64> = (0..150).map(|t| 2.6 * (0.21 * t as f64).sin()).collect();
    let actions = format!("[np.array([u]) for u in {:?}]", torques);
    let reference = gymnasium_replay(&python, "Pendulum-v1", &[1.3, -0.7], &actions);
    let mut p = Pendulum::default();
    p.set_state([1.3, -0.7]);
    let mut obs = [0.0; 3];
    for (u, want) in torques.iter().zip(&reference) {
        p.step(&[u.clamp(-2.0, 2.0)], &mut obs).unwrap();
        for (got, want) in p.state().iter().zip(want) {
            assert!((got - want).abs() < 1e-9, "pendulum {got} vs {want}");
        }
    }
    assert_eq!(reference.len(), 150);
    // CartPole: Gymnasium's discrete pushes are a = ±1 of the continuous force 10·a.
    let pushes: Vec<i32> = (0..500).map(|t| i32::from((t * 7 / 3) % 5 < 2)).collect();
    let start = [0.02, 0.1, -0.03, 0.05];
    let reference = gymnasium_replay(&python, "CartPole-v1", &start, &format!("{pushes:?}"));
    let mut cp = CartPole::default();
    cp.set_state(start);
    let mut obs = [0.0; 4];
    let mut steps = 0;
    for &push in &pushes {
        steps += 1;
        let a = if push == 1 { 1.0 } else { -1.0 };
        let t = cp.step(&[a], &mut obs).unwrap();
        for (got, want) in cp.state().iter().zip(&reference[steps - 1]) {
            assert!(
                (got - want).abs() < 1e-9,
                "cartpole step {steps}: {got} vs {want}"
            );
        }
        if t.terminated {
            break;
        }
    }
    assert_eq!(steps, reference.len(), "both terminate on the same step");
    assert!(steps > 10);
}

#[test]
fn collect_through_the_adapter_on_swimmer_and_inverted_pendulum() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let args = ["--trajectories", "3", "--steps", "120", "--seed", "5"];
    let a = collect(dir.path(), "a.csv", "gym:Swimmer-v5", &args, Some(&python));
    let b = collect(dir.path(), "b.csv", "gym:Swimmer-v5", &args, Some(&python));
    let text = std::fs::read_to_string(&a).unwrap();
    assert_eq!(
        text,
        std::fs::read_to_string(&b).unwrap(),
        "same seed, same bytes"
    );
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("traj,obs_0,obs_1,obs_2,act_0,act_1"));
    assert_eq!(lines.count(), 360);
    // The swimmer's angles move under random torques.
    let ds = pscm_train::data::Dataset::load(&a).unwrap();
    let t = &ds.trajectories[0];
    assert!(t.obs.iter().any(|v| v.abs() > 0.05), "angles move");
    assert!(t.act.iter().all(|v| v.abs() <= 1.0));

    // InvertedPendulum-v5 observes (cart position, pole angle); random pushes topple it.
    let ip = collect(
        dir.path(),
        "ip.csv",
        "gym:InvertedPendulum-v5",
        &["--trajectories", "4", "--seed", "1"],
        Some(&python),
    );
    let ds = pscm_train::data::Dataset::load(&ip).unwrap();
    assert_eq!((ds.d_o, ds.d_a), (2, 1));
    assert_eq!(ds.trajectories.len(), 4);
    assert!(ds.trajectories.iter().all(|t| t.len(2) < 1000));

    // Through the library: the spec of the make reply and a full observation by --observe.
    let mut env = control::open(
        "gym:Swimmer-v5",
        Some(&[0, 1, 2, 3, 4, 5, 6, 7]),
        &adapter(&python),
    )
    .unwrap();
    assert_eq!(env.spec().obs_dim, 8);
    assert_eq!(env.spec().act_low, [-1.0, -1.0]);
    assert_eq!(env.spec().max_steps, Some(1000));
    let e = control::open("gym:Swimmer-v5", Some(&[8]), &adapter(&python))
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("--observe index 8 is out of range"),
        "{e}"
    );
    let mut obs = [0.0; 8];
    env.reset(3, &mut obs).unwrap();
    let e = env.step(&[f64::NAN, 0.0], &mut obs).unwrap_err();
    assert!(matches!(e, EnvError::NonFiniteAction { .. }), "{e}");
    env.step(&[0.3, -0.3], &mut obs).unwrap();
}

#[test]
fn gymnasium_errors_carry_the_python_exception() {
    let Some(python) = python() else { return };
    let e = GymEnv::open("NoSuchEnv-v0", &adapter(&python))
        .err()
        .unwrap();
    let msg = e.to_string();
    assert!(
        msg.contains("NameNotFound") || msg.contains("Error"),
        "{msg}"
    );
    assert!(msg.contains("NoSuchEnv"), "{msg}");
    let e = GymEnv::open("CartPole-v1", &adapter(&python))
        .err()
        .unwrap();
    assert!(e.to_string().contains("not continuous"), "{e}");
}

#[test]
fn an_adapter_killed_mid_episode_is_an_error_not_a_hang() {
    let Some(python) = python() else { return };
    let mut gym = GymEnv::open("Swimmer-v5", &adapter(&python)).unwrap();
    let pid = gym.adapter().pid();
    let mut env = Env::new(Box::new(gym), None).unwrap();
    let mut obs = [0.0; 3];
    env.reset(0, &mut obs).unwrap();
    env.step(&[0.5, 0.5], &mut obs).unwrap();
    let killed = Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let start = Instant::now();
    let e = env.step(&[0.5, 0.5], &mut obs).unwrap_err();
    assert!(start.elapsed() < Duration::from_secs(20));
    let msg = e.to_string();
    assert!(msg.contains("was killed by signal 9"), "{msg}");
    // Reaped, and the episode is over: a further step is refused, not attempted.
    assert!(!Path::new(&format!("/proc/{pid}")).exists());
    assert!(matches!(
        env.step(&[0.0, 0.0], &mut obs),
        Err(EnvError::EpisodeOver(_))
    ));
}

#[test]
fn an_interpreter_without_gymnasium_says_what_to_install() {
    let Some(python) = python() else { return };
    // The same interpreter, isolated from its site-packages: Gymnasium is not importable.
    let dir = tempfile::tempdir().unwrap();
    let bare = dir.path().join("python");
    // A `sh` child writes the script: were this multi-threaded test process to hold it open
    // for writing, a concurrent test's fork could inherit the descriptor and the exec of the
    // script would fail with "Text file busy" (ETXTBSY), as it once did in CI.
    let status = Command::new("sh")
        .args([
            "-c",
            "printf '%s' \"$1\" > \"$2\" && chmod 755 \"$2\"",
            "sh",
        ])
        .arg(format!(
            "#!/bin/sh\nexec '{}' -I -S \"$@\"\n",
            python.display()
        ))
        .arg(&bare)
        .status()
        .unwrap();
    assert!(status.success());
    let r = run(&[
        "collect",
        "--env",
        "gym:Swimmer-v5",
        "--python",
        bare.to_str().unwrap(),
        "--out",
        dir.path().join("s.csv").to_str().unwrap(),
    ]);
    assert!(!r.status.success());
    let msg = stderr(&r);
    assert!(msg.contains("lacks the package `gymnasium`"), "{msg}");
    assert!(
        msg.contains("pip install -r pscm-train/adapter/requirements.txt"),
        "{msg}"
    );
    assert!(!dir.path().join("s.csv").exists());
}

/// The children of process `pid` (Linux).
fn children(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect()
}

#[test]
fn killing_collect_takes_its_adapter_with_it() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.csv");
    let mut parent = bin()
        .args([
            "collect",
            "--env",
            "gym:Swimmer-v5",
            "--trajectories",
            "100000",
            "--quiet",
        ])
        .args(["--steps", "1000", "--out", out.to_str().unwrap()])
        .env("PSCM_PYTHON", &python)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let until = Instant::now() + Duration::from_secs(30);
    let child = loop {
        if let Some(&c) = children(parent.id()).first() {
            break c;
        }
        assert!(Instant::now() < until, "the adapter did not start");
        std::thread::sleep(Duration::from_millis(20));
    };
    std::thread::sleep(Duration::from_millis(1500)); // mid-collection
    parent.kill().unwrap();
    parent.wait().unwrap();
    // Its stdin closed with the parent: the adapter ends by itself.
    let until = Instant::now() + Duration::from_secs(10);
    while Path::new(&format!("/proc/{child}")).exists()
        && !std::fs::read_to_string(format!("/proc/{child}/stat")).is_ok_and(|s| s.contains(") Z "))
    {
        assert!(
            Instant::now() < until,
            "the adapter {child} outlived its parent"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!out.exists(), "nothing half-written");
}
