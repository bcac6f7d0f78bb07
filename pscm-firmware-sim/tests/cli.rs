//! The `pscm-firmware-sim` binary: budget, conform (exit code), run with faults, soak.

use pscm_core::blob::WeightType;
use pscm_train::data::synth::{SynthConfig, generate};
use pscm_train::device::export::to_blob;
use pscm_train::fit::config::Config;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pscm-firmware-sim"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A model trained on trajectories 0-3 of `trajectories` generated ones, written as a model
/// folder `m/`, an f32 blob `m.pscm` and the data as `d.csv` under `dir`.
fn fixture(
    dir: &std::path::Path,
    trajectories: usize,
    cfg: &Config,
) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    let ds = generate(&SynthConfig {
        trajectories,
        steps: 60,
        seed: 7,
        ..Default::default()
    });
    let model =
        pscm_train::fit::two_stage::fit(&ds.select("0-3").unwrap(), 1, 1, cfg, &|_| {}).unwrap();
    let mdir = dir.join("m");
    std::fs::create_dir(&mdir).unwrap();
    std::fs::write(mdir.join("model.json"), model.to_json()).unwrap();
    let csv = dir.join("d.csv");
    let mut text_csv = String::from("traj,obs_0,act_0\n");
    for t in &ds.trajectories {
        for (o, a) in t.obs.iter().zip(&t.act) {
            text_csv.push_str(&format!("{},{o:?},{a:?}\n", t.id));
        }
    }
    std::fs::write(&csv, text_csv).unwrap();
    let blob = dir.join("m.pscm");
    std::fs::write(&blob, to_blob(&model, WeightType::F32, false).unwrap()).unwrap();
    (mdir, blob, csv)
}

#[test]
fn budget_conform_run_and_soak() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config {
        num_freqs: 80,
        p: 6,
        past: 8,
        horizon: 5,
        ..Config::default()
    };
    let (mdir, blob, csv) = fixture(dir.path(), 6, &cfg);
    let (b, c) = (blob.to_str().unwrap(), csv.to_str().unwrap());

    let o = run(&["budget", "--blob", b, "--rate", "1000", "--with-forecast"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    for p in ["cortex-m4f", "cortex-m7", "cortex-m0plus", "esp32-s3"] {
        assert!(out.contains(p), "{out}");
    }
    let o = run(&["budget", "--blob", b, "--profile", "cortex-m4f", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["profiles"].as_array().unwrap().len(), 1);
    assert!(v["budget"]["step"]["mul"].as_u64().unwrap() > 0);
    assert!(
        !run(&["budget", "--blob", b, "--profile", "z80"])
            .status
            .success()
    );
    // The built-in profiles as a profile file: read back, the estimate is the built-in one's.
    let o = run(&["budget", "--print-profiles"]);
    assert!(o.status.success(), "{}", text(&o).1);
    let file = dir.path().join("profiles.json");
    std::fs::write(&file, &o.stdout).unwrap();
    let f = file.to_str().unwrap();
    let o = run(&[
        "budget",
        "--blob",
        b,
        "--profile-file",
        f,
        "--profile",
        "cortex-m4f",
        "--json",
    ]);
    let w: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(w["profiles"], v["profiles"]);
    assert!(!run(&["budget"]).status.success());
    assert!(
        !run(&["budget", "--print-profiles", "--blob", b])
            .status
            .success()
    );

    let o = run(&[
        "conform",
        "--blob",
        b,
        "--model",
        mdir.to_str().unwrap(),
        "--data",
        c,
        "--test",
        "4-5",
        "--json",
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["pass"], true);

    let o = run(&[
        "run",
        "--blob",
        b,
        "--data",
        c,
        "--test",
        "5",
        "--inject",
        "nan:0.1,drop:0.1,stuck:0.05,range:0.05,action:0.05",
        "--seed",
        "3",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 61, "header + one line per tick");
    assert!(lines[0].starts_with("traj,t,status,h1_obs_0"));
    for kind in ["non-finite", "dropped", "ok"] {
        assert!(err.contains(kind), "{err}");
    }
    // A corrupted blob: the firmware refuses to start.
    let mut bytes = std::fs::read(&blob).unwrap();
    bytes[50] ^= 1;
    let bad = dir.path().join("bad.pscm");
    std::fs::write(&bad, bytes).unwrap();
    let o = run(&["run", "--blob", bad.to_str().unwrap(), "--data", c]);
    assert!(
        !o.status.success()
            && text(&o)
                .1
                .contains("firmware refuses to start: blob refused: blob CRC-32 mismatch"),
        "{}",
        text(&o).1
    );

    let o = run(&[
        "soak",
        "--blob",
        b,
        "--model",
        mdir.to_str().unwrap(),
        "--ticks",
        "2000",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("2000 ticks")
            && out.contains("faults 0 {}, plant restarts 0, non-finite false"),
        "{out}"
    );
    assert!(err.contains("PASS: 0 of 2000 ticks faulted"), "{err}");

    // Too many faults: a summary line and a non-zero exit, for a share the user names.
    let o = run(&[
        "run",
        "--blob",
        b,
        "--data",
        c,
        "--test",
        "5",
        "--inject",
        "nan:0.3",
        "--max-fault-share",
        "0.1",
    ]);
    let err = text(&o).1;
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("FAIL: ") && err.contains("ticks faulted"),
        "{err}"
    );
    // Every tick faulting fails whatever the share allowed.
    let o = run(&[
        "run",
        "--blob",
        b,
        "--data",
        c,
        "--test",
        "5",
        "--inject",
        "drop:1",
        "--max-fault-share",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o).1);
    assert!(text(&o).1.contains("FAIL: 60 of 60 ticks faulted"));
    for share in ["-0.1", "1.5", "nan"] {
        let o = run(&["run", "--blob", b, "--data", c, "--max-fault-share", share]);
        assert_eq!(o.status.code(), Some(1), "{share}");
        assert!(text(&o).1.contains("must be a share of ticks in [0, 1]"));
    }
    for rate in ["0", "-5", "nan"] {
        let o = run(&["budget", "--blob", b, "--rate", rate]);
        assert_eq!(o.status.code(), Some(1), "{rate}");
        assert!(
            text(&o)
                .1
                .contains("must be a positive number of ticks per second"),
            "{}",
            text(&o).1
        );
    }
}

/// A data file of other dimensions than the model is an error naming both, before any tick.
#[test]
fn conform_refuses_data_of_other_dimensions_and_a_closed_pipe_is_quiet() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config {
        num_freqs: 40,
        p: 4,
        past: 6,
        horizon: 3,
        ..Config::default()
    };
    let (mdir, blob, data) = fixture(dir.path(), 40, &cfg);
    let wide = dir.path().join("wide.csv");
    let mut csv = String::from("traj,obs_0,obs_1,act_0\n");
    for t in 0..30 {
        csv.push_str(&format!("0,{t},1,0.5\n"));
    }
    std::fs::write(&wide, csv).unwrap();
    let (b, m) = (blob.to_str().unwrap(), mdir.to_str().unwrap());
    let conform = |data: &std::path::Path| {
        run(&[
            "conform",
            "--blob",
            b,
            "--model",
            m,
            "--data",
            data.to_str().unwrap(),
            "--test",
            "0",
        ])
    };
    let o = conform(&wide);
    let err = text(&o).1;
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("dimensions differ: d_o=2, d_a=1 versus d_o=1, d_a=1")
            && err.contains("the model"),
        "{err}"
    );
    // A sample the firmware refuses: the error says why in words (no debug dump).
    let far = dir.path().join("far.csv");
    let mut csv = String::from("traj,obs_0,act_0\n");
    for t in 0..30 {
        csv.push_str(&format!(
            "0,{},0.1\n",
            if t == 20 { 1e6 } else { 0.01 * t as f64 }
        ));
    }
    std::fs::write(&far, csv).unwrap();
    let o = conform(&far);
    let err = text(&o).1;
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains(
            "step 20: the device refused the sample: observation 0 leaves the plausible range"
        ),
        "{err}"
    );
    assert!(
        !err.contains("OutOfRange") && !err.contains("Core("),
        "{err}"
    );
    // `run … | head -1`: the stream stops quietly when its reader goes away.
    let mut child = Command::new(env!("CARGO_BIN_EXE_pscm-firmware-sim"))
        .args(["run", "--blob", b, "--data", data.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().unwrap()),
        &mut first,
    )
    .unwrap();
    assert!(first.starts_with("traj,t,status"));
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("panicked") && !err.contains("Broken pipe"),
        "{err}"
    );
    assert_ne!(o.status.code(), Some(101));
}
