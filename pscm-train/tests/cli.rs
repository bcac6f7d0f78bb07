//! The `pscm-train` binary end to end: bad input gives a clear error, a non-zero exit and no
//! output; good input gives reproducible models and reports.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pscm-train"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Writes a small valid synthetic CSV (`n` trajectories × `steps`) via `generate`.
fn generated(dir: &Path, n: usize, steps: usize, seed: u64) -> PathBuf {
    let path = dir.join(format!("synth_{n}_{steps}_{seed}.csv"));
    let o = run(&[
        "generate",
        "--out",
        path.to_str().unwrap(),
        "--trajectories",
        &n.to_string(),
        "--steps",
        &steps.to_string(),
        "--seed",
        &seed.to_string(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    path
}

/// The models `demo` trains, in report order.
const DEMO_MODELS: [&str; 7] = [
    "last-obs",
    "arx",
    "rff-arx",
    "n4sid",
    "gru",
    "pscm-joint",
    "pscm-cond",
];

/// The models `bench` trains without `--refine`, in report order: the demo's and
/// `pscm-defaults`.
const UNREFINED_MODELS: [&str; 8] = [
    "last-obs",
    "arx",
    "rff-arx",
    "n4sid",
    "gru",
    "pscm-joint",
    "pscm-cond",
    "pscm-defaults",
];

/// Fast settings for tests that only exercise plumbing.
const SMALL: [&str; 6] = ["--num-freqs", "200", "--p", "8", "--past", "10"];

/// `pscm-train train --data DATA --train IDS [extra] --out OUT` at the SMALL settings and
/// the paper's preset (the plumbing of `bench`'s `pscm-joint`; `extra` may add levers).
fn train_small(data: &Path, ids: &str, extra: &[&str], out: &Path) -> Output {
    let mut args = vec![
        "train",
        "--data",
        data.to_str().unwrap(),
        "--train",
        ids,
        "--preset",
        "paper",
    ];
    args.extend(extra);
    args.extend(["--out", out.to_str().unwrap()]);
    args.extend(SMALL);
    run(&args)
}

/// `pscm-train bench --data DATA --train 0-1 --val 2 --test 3 --json [extra]` at the SMALL
/// settings.
fn bench_small(data: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "bench",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-1",
        "--val",
        "2",
        "--test",
        "3",
        "--json",
    ];
    args.extend(extra);
    args.extend(SMALL);
    run(&args)
}

#[test]
fn bad_inputs_fail_cleanly_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let good = generated(dir.path(), 3, 60, 0);
    let good_text = std::fs::read_to_string(&good).unwrap();
    let mut lines: Vec<&str> = good_text.lines().collect();
    let header = lines.remove(0);
    let body = lines.join("\n");
    let cases: Vec<(&str, String, &str, &str)> = vec![
        ("empty", String::new(), "0-2", "the file is empty"),
        ("no_header", body.clone(), "0-2", "bad header"),
        (
            "ragged",
            format!("{header}\n0,0.1\n{body}"),
            "0-2",
            ":2: row has 2 columns, the header has 3",
        ),
        (
            "non_numeric",
            format!("{header}\n0,abc,0.1\n{body}"),
            "0-2",
            ":2: column 2 (`obs_0`): `abc` is not a number",
        ),
        (
            "nan",
            format!("{header}\n0,NaN,0.1\n{body}"),
            "0-2",
            "`NaN` is not a finite number",
        ),
        (
            "short",
            format!("{header}\n{body}\n7,0.1,0.2\n7,0.1,0.2"),
            "0-2,7",
            "trajectory 7 has 2 steps; training with L=10, k=10 needs at least 21",
        ),
        (
            "empty_selection",
            good_text.clone(),
            "40-45",
            "names ids 40-45 that the file does not have",
        ),
    ];
    for (name, text, ids, want) in cases {
        let csv = dir.path().join(format!("{name}.csv"));
        std::fs::write(&csv, text).unwrap();
        let out = dir.path().join(format!("out_{name}"));
        let o = train_small(&csv, ids, &[], &out);
        assert!(!o.status.success(), "{name}: should fail");
        let e = stderr(&o);
        assert!(e.contains(want), "{name}: stderr `{e}` lacks `{want}`");
        assert!(
            e.contains(csv.to_str().unwrap()),
            "{name}: stderr `{e}` does not name the file"
        );
        assert!(!out.exists(), "{name}: output was written");
    }
    // A selection syntax error and an unknown model in bench.
    let o = run(&[
        "bench",
        "--data",
        good.to_str().unwrap(),
        "--train",
        "2-0",
        "--test",
        "1",
        "--json",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("runs backwards"));
    assert!(o.stdout.is_empty());
    let o = run(&[
        "bench",
        "--data",
        good.to_str().unwrap(),
        "--train",
        "0",
        "--test",
        "1",
        "--models",
        "gpt",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("unknown model `gpt`"));
}

#[test]
fn same_seed_same_bits_other_seed_other_features() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 4, 80, 3);
    let plots = dir.path().join("plots");
    let train = |seed: &str, out: &str| {
        let out = dir.path().join(out);
        let o = train_small(&data, "0-2", &["--seed", seed], &out);
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read(out.join("model.json")).unwrap()
    };
    let a = train("5", "a");
    let b = train("5", "b");
    let c = train("6", "c");
    assert_eq!(a, b, "same seed must give identical model bytes");
    assert_ne!(a, c);
    let proj = |bytes: &[u8]| {
        let v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
        v["obs_map"]["proj"].clone()
    };
    assert_ne!(proj(&a), proj(&c), "another seed must give other features");
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("a/config.json")).unwrap()).unwrap();
    assert_eq!(config["seed"], 5);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.path().join("a/model.json"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o644, "artefacts are ordinary readable files");
    }
    assert_eq!(config["num_freqs"], 200);

    // eval of a saved model equals eval of the same model again (and bench's JSON is one object).
    let eval = |m: &str| {
        let o = run(&[
            "eval",
            "--model",
            dir.path().join(m).to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--test",
            "3",
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        o.stdout
    };
    assert_eq!(eval("a"), eval("b"));
    let o = run(&[
        "bench",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-2",
        "--test",
        "3",
        "--json",
        "--num-freqs",
        "200",
        "--p",
        "8",
        "--past",
        "10",
        "--gru-hidden",
        "3",
        "--gru-epochs",
        "3",
        "--plot",
        plots.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = v["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, UNREFINED_MODELS);
    assert_eq!(v["horizons"].as_array().unwrap().len(), 10);
    for m in v["models"].as_array().unwrap() {
        assert_eq!(m["mse"].as_array().unwrap().len(), 10);
        assert!(m["train_seconds"].as_f64().unwrap() >= 0.0);
    }
    // The plots are PNG files of the drawn size; their CSVs hold what they show.
    for (file, size) in [("mse.png", (960, 600)), ("traces.png", (1440, 420))] {
        let bytes = std::fs::read(plots.join(file)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{file}");
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert_eq!((w, h), size, "{file}");
    }
    let mse_csv = std::fs::read_to_string(plots.join("mse.csv")).unwrap();
    assert_eq!(mse_csv.lines().count(), 1 + UNREFINED_MODELS.len() * 10);
    let first = v["models"][1]["mse"][0].as_f64().unwrap();
    assert!(mse_csv.contains(&format!("arx,1,{first:?},")), "{mse_csv}");
    // `plot --dir` redraws the same images from report.json and traces.csv.
    let before: Vec<Vec<u8>> = ["mse.png", "traces.png"]
        .iter()
        .map(|f| std::fs::read(plots.join(f)).unwrap())
        .collect();
    for f in ["mse.png", "traces.png"] {
        std::fs::remove_file(plots.join(f)).unwrap();
    }
    let o = run(&["plot", "--dir", plots.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    for (f, b) in ["mse.png", "traces.png"].iter().zip(&before) {
        assert_eq!(
            &std::fs::read(plots.join(f)).unwrap(),
            b,
            "{f} redrawn differently"
        );
    }
    let traces = std::fs::read_to_string(plots.join("traces.csv")).unwrap();
    // One test trajectory of 80 steps, horizons 1 and 10: truth rows plus the models' forecasts.
    assert!(traces.contains("\"trajectory 3, obs_0, horizon 10\",gru,"));
    assert_eq!(
        traces
            .lines()
            .filter(|l| l.starts_with("\"trajectory 3, obs_0, horizon 1\",observed,"))
            .count(),
        80
    );
}

#[test]
fn every_command_has_help() {
    for cmd in [
        "demo",
        "train",
        "eval",
        "bench",
        "generate",
        "synth-check",
        "summary",
        "plot",
    ] {
        let o = run(&[cmd, "--help"]);
        assert!(o.status.success(), "{cmd} --help");
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("Usage"),
            "{cmd}"
        );
    }
}

#[test]
fn demo_writes_report_and_models() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = run(&["demo", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("pscm-joint") && table.contains("last-obs"),
        "{table}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let models = report["models"].as_array().unwrap();
    let names: Vec<&str> = models.iter().map(|m| m["name"].as_str().unwrap()).collect();
    assert_eq!(names, DEMO_MODELS);
    // The joint PSCM beats last-observation from horizon 3 on (the demo's point).
    let mse = |i: usize| -> Vec<f64> {
        models[i]["mse"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let (last, joint) = (mse(0), mse(5));
    assert!((2..10).all(|h| joint[h] < last[h]), "{joint:?} vs {last:?}");
    for name in ["pscm-joint", "pscm-cond"] {
        assert!(
            out.join(name).join("model.json").is_file()
                && out.join(name).join("config.json").is_file()
        );
    }
    assert!(
        std::fs::read_to_string(out.join("report.md"))
            .unwrap()
            .contains("MSE at horizon")
    );
    // The plots, and what the table means and where the files are.
    for png in ["mse.png", "traces.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }
    assert!(
        table.contains("lower is better")
            && table.contains("mse.png")
            && table.contains("traces.png"),
        "{table}"
    );
    // An existing regular file as --out fails before any training.
    let file = dir.path().join("f");
    std::fs::write(&file, b"").unwrap();
    let o = run(&["demo", "--out", file.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("exists and is not a folder"));
}

#[test]
fn export_and_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 3, 60, 1);
    let model = dir.path().join("m");
    assert!(train_small(&data, "0-1", &[], &model).status.success());
    let blob = dir.path().join("m.pscm");
    let o = run(&[
        "export",
        "--model",
        model.to_str().unwrap(),
        "--weights",
        "i16",
        "--out",
        blob.to_str().unwrap(),
        "--check-data",
        data.to_str().unwrap(),
        "--check-test",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    let flash: usize = text
        .lines()
        .find_map(|l| l.strip_prefix("flash: "))
        .and_then(|l| l.split_whitespace().next())
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(flash as u64, std::fs::metadata(&blob).unwrap().len());
    assert!(
        text.contains("MSE device (f32, I16)") && text.contains("state error"),
        "{text}"
    );
    let o = run(&["inspect", blob.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        text.contains("format version 1, I16 weights, frequencies stored") && text.contains("p=8"),
        "{text}"
    );
    // A corrupted blob is refused with the core's error; a missing model names the file.
    let mut bytes = std::fs::read(&blob).unwrap();
    bytes[100] ^= 0x10;
    let bad = dir.path().join("bad.pscm");
    std::fs::write(&bad, &bytes).unwrap();
    let o = run(&["inspect", bad.to_str().unwrap()]);
    assert!(
        !o.status.success() && stderr(&o).contains("CRC-32 mismatch"),
        "{}",
        stderr(&o)
    );
    let o = run(&[
        "export",
        "--model",
        dir.path().join("nope").to_str().unwrap(),
        "--out",
        dir.path().join("x.pscm").to_str().unwrap(),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("nope/model.json"));
    assert!(!dir.path().join("x.pscm").exists());
}

#[test]
fn refine_writes_the_learning_curve_and_bench_reports_refined_models() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 4, 60, 2);
    let out = dir.path().join("r");
    let o = train_small(&data, "0-1", &["--val", "2", "--refine", "4"], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(out.join("learning_curve.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows[0], "iteration,train_loss,val_loss,learning_rate");
    assert!(rows.len() >= 3 && rows.len() <= 6, "{csv}");
    assert!(
        std::fs::read_to_string(out.join("learning_curve.svg"))
            .unwrap()
            .starts_with("<svg")
    );
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["refine"]["iterations"], 4);
    // Without --refine, config.json has no refine entry at all.
    let plain = dir.path().join("p");
    assert!(train_small(&data, "0-1", &[], &plain).status.success());
    assert!(
        !std::fs::read_to_string(plain.join("config.json"))
            .unwrap()
            .contains("refine")
    );

    let o = bench_small(
        &data,
        &["--refine", "3", "--models", "pscm-joint,pscm-joint-refined"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = v["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["pscm-joint", "pscm-joint-refined"]);
    let o = run(&[
        "bench",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-1",
        "--test",
        "3",
        "--models",
        "pscm-cond-refined",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("needs --refine N"));
}

#[test]
fn restarts_keep_the_best_seed_on_validation_and_it_exports() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 4, 60, 3);
    let out = dir.path().join("best");
    let o = train_small(&data, "0-1", &["--val", "2-3", "--restarts", "3"], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(out.join("restarts.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 3, "{csv}");
    let score = |r: &Vec<&str>| r[2].parse::<f64>().unwrap();
    let kept: Vec<&Vec<&str>> = rows.iter().filter(|r| r[4] == "true").collect();
    assert_eq!(kept.len(), 1, "{csv}");
    assert!(rows.iter().all(|r| score(kept[0]) <= score(r)), "{csv}");
    assert_eq!(rows[0][1], "0", "restart 0 is the configured seed");
    // The model records the kept seed, so its frequencies regenerate on export.
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["seed"].to_string(), kept[0][1]);
    let o = run(&[
        "export",
        "--model",
        out.to_str().unwrap(),
        "--regenerate-features",
        "--out",
        dir.path().join("best.pscm").to_str().unwrap(),
        "--check-data",
        data.to_str().unwrap(),
        "--check-test",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The kept restart scores on validation what restarts.csv says.
    let o = run(&[
        "eval",
        "--model",
        out.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--test",
        "2-3",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let mse: Vec<f64> = v["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"].as_str().unwrap().starts_with("pscm"))
        .unwrap()["mse"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let mean = mse.iter().sum::<f64>() / mse.len() as f64;
    assert!(
        (mean - score(kept[0])).abs() <= 1e-12 * mean,
        "{mean} vs {csv}"
    );

    // Several restarts with nothing to choose on: refused, nothing written.
    let none = dir.path().join("none");
    let o = train_small(&data, "0-1", &["--restarts", "2"], &none);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("need validation trajectories"),
        "{}",
        stderr(&o)
    );
    assert!(!none.exists());
    let o = bench_small(&data, &["--restarts", "2", "--models", "pscm-joint"]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// The MSE table of `eval` on a saved model is the one `bench` reports for the same model on
/// the same split: for a plain model and for a model of increments (whose forecasts are
/// clamped to the observations' training range, not the increments').
#[test]
fn eval_and_bench_agree_for_plain_and_increments_models() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 6, 60, 3);
    let d = data.to_str().unwrap();
    for extra in [&[][..], &["--increments"][..]] {
        let out = dir.path().join(format!("m{}", extra.len()));
        let o = train_small(&data, "0-3", extra, &out);
        assert!(o.status.success(), "{}", stderr(&o));
        let o = run(&[
            "eval",
            "--model",
            out.to_str().unwrap(),
            "--data",
            d,
            "--test",
            "4-5",
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let eval: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let mut args = vec![
            "bench",
            "--data",
            d,
            "--train",
            "0-3",
            "--test",
            "4-5",
            "--models",
            "last-obs,pscm-joint",
            "--json",
        ];
        args.extend(extra);
        args.extend(SMALL);
        let o = run(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let bench: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        for i in 0..2 {
            let (e, b) = (&eval["models"][i], &bench["models"][i]);
            assert_eq!(e["name"], b["name"]);
            let (e, b) = (e["mse"].as_array().unwrap(), b["mse"].as_array().unwrap());
            for (x, y) in e.iter().zip(b) {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                assert!(
                    (x - y).abs() <= 1e-12 * y.abs(),
                    "{extra:?}: eval {x} bench {y}"
                );
            }
        }
    }
}

/// The repros of the "every figure right" issue: each is a clear error (exit 1, never 101),
/// and nothing is written.
#[test]
fn mismatched_overlapping_and_out_of_range_inputs_are_refused_before_any_output() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 5, 60, 1);
    let d = data.to_str().unwrap();
    let model = dir.path().join("m");
    assert!(train_small(&data, "0-2", &[], &model).status.success());
    let m = model.to_str().unwrap();
    // A check file of other dimensions: the error names both, and no blob is written.
    let wide = dir.path().join("wide.csv");
    let mut csv = String::from("traj,obs_0,obs_1,act_0\n");
    for t in 0..40 {
        csv.push_str(&format!("0,{t},1,0.5\n"));
    }
    std::fs::write(&wide, csv).unwrap();
    let blob = dir.path().join("y.pscm");
    let b = blob.to_str().unwrap();
    for cmd in [
        vec!["export", "--model", m, "--out", b, "--weights", "i16"],
        vec!["eval", "--model", m, "--test", "0"],
    ] {
        let mut args = cmd.clone();
        if cmd[0] == "export" {
            args.extend(["--check-data", wide.to_str().unwrap(), "--check-test", "0"]);
        } else {
            args.extend(["--data", wide.to_str().unwrap()]);
        }
        let o = run(&args);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{cmd:?}: {e}");
        assert!(
            e.contains("dimensions differ: d_o=2, d_a=1 versus d_o=1, d_a=1"),
            "{cmd:?}: {e}"
        );
        assert!(!blob.exists(), "{cmd:?} wrote the blob");
    }
    // Overlapping ids of one file.
    let out = dir.path().join("overlap");
    let o = train_small(&data, "0-2", &["--val", "2-3"], &out);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("share trajectories 2"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    let o = train_small(&data, "0-2", &["--val", "2-3", "--allow-overlap"], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("WARNING"), "{}", stderr(&o));
    let o = run(&[
        "bench", "--data", d, "--train", "0-1", "--test", "1", "--models", "last-obs",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("the training ids `0-1` and the test ids `1` share trajectories 1"),
        "{}",
        stderr(&o)
    );
    // An existing regular file as --out fails before training.
    let file = dir.path().join("a_file");
    std::fs::write(&file, b"keep").unwrap();
    let o = train_small(&data, "0-2", &[], &file);
    assert!(
        stderr(&o).contains("exists and is not a folder"),
        "{}",
        stderr(&o)
    );
    assert!(!stderr(&o).contains("trained"));
    assert_eq!(std::fs::read(&file).unwrap(), b"keep");
    // Negative numbers reach the range checks.
    let o = train_small(&data, "0-2", &["--lambda", "-1"], &dir.path().join("neg"));
    assert!(
        stderr(&o).contains("invalid setting `lambda` = -1"),
        "{}",
        stderr(&o)
    );
    // Refinement with a state-norm clamp.
    let o = train_small(
        &data,
        "0-2",
        &["--refine", "2", "--state-norm-clamp", "5"],
        &dir.path().join("clamp"),
    );
    assert!(stderr(&o).contains("cannot be combined with refinement"));
    // A finite but huge cell is refused with its line and column.
    let text = std::fs::read_to_string(&data).unwrap();
    let huge = dir.path().join("huge.csv");
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[2] = "0,1e300,0.1".into();
    std::fs::write(&huge, lines.join("\n")).unwrap();
    let o = run(&["summary", "--data", huge.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o)
            .contains(":3: column 2 (`obs_0`): `1e300` is not a number of magnitude at most 1e15"),
        "{}",
        stderr(&o)
    );
    // Output piped into a reader that goes away: a quiet exit, no panic.
    let mut child = bin()
        .args(["summary", "--data", d])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert_ne!(o.status.code(), Some(101), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
}

/// `train --out DIR` whose `model.json` is a folder: refused before the fit, and nothing
/// (no temporary file holding the model) is left in DIR.
#[test]
fn train_refuses_an_output_file_that_is_a_folder_before_fitting() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 4, 60, 2);
    let out = dir.path().join("m");
    std::fs::create_dir_all(out.join("model.json")).unwrap();
    let o = run(&[
        "train",
        "--preset",
        "paper",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-3",
        "--num-freqs",
        "40",
        "--p",
        "4",
        "--past",
        "5",
        "--horizon",
        "3",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("model.json: is a folder, expected a file name"),
        "{e}"
    );
    let left: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, ["model.json"], "{left:?}");
}

/// Every D `train` takes exports: the authors' D = 5000 (above the core's former bound of
/// 4096, which `export` then refused) trains, exports and loads in the core; a D above the
/// blob's bound is refused before the fit, with the limit and why.
#[test]
fn every_number_of_frequencies_train_takes_exports() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 4, 40, 5);
    let train = |d: &str, out: &Path| {
        run(&[
            "train",
            "--preset",
            "paper",
            "--data",
            data.to_str().unwrap(),
            "--train",
            "0-3",
            "--num-freqs",
            d,
            "--p",
            "3",
            "--past",
            "4",
            "--horizon",
            "2",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let model = dir.path().join("d5000");
    let o = train("5000", &model);
    assert!(o.status.success(), "{}", stderr(&o));
    let blob = dir.path().join("d5000.pscm");
    let o = run(&[
        "export",
        "--model",
        model.to_str().unwrap(),
        "--out",
        blob.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&blob).unwrap();
    let loaded = pscm_core::blob::load(&bytes).unwrap();
    assert_eq!(loaded.parts().obs_map.num_freqs(), 5000);
    let too_many = dir.path().join("too-many");
    let o = train("65537", &too_many);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("num_freqs") && e.contains("must be at most 65536"),
        "{e}"
    );
    assert!(!too_many.exists());
}

/// `train` makes pscm's defaults unless told otherwise — a recursive linear path of 2 lags
/// and 2000 features, and the refinement of the filter — and `--preset paper` the paper's
/// PSCM; `--recursive 0` the direct path of 5 lags; `control` refuses a linear path,
/// `export --regenerate-features` orthogonal features, and `train` a recursive path given
/// without lags or with increments, each saying why.
#[test]
fn train_defaults_to_the_pscm_preset_and_the_paper_is_one_flag_away() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 5, 60, 4);
    let config = |out: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap()
    };
    let (pscm, paper) = (dir.path().join("pscm"), dir.path().join("paper"));
    // Three epochs given explicitly (the preset's 300 take longer than a test should).
    let o = run(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-3",
        "--val",
        "4",
        "--num-freqs",
        "40",
        "--p",
        "4",
        "--past",
        "5",
        "--horizon",
        "3",
        "--refine",
        "3",
        "--quiet",
        "--out",
        pscm.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let c = config(&pscm);
    assert_eq!(c["linear"]["lags"], 2, "{c}");
    assert_eq!(c["linear"]["recursive"]["features"], 2000, "{c}");
    assert_eq!(c["linear"]["recursive"]["refine"], 60, "{c}");
    assert_eq!(c["refine"]["scope"], "filter", "{c}");
    assert_eq!(c["refine"]["iterations"], 3, "{c}");
    let small = [
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-3",
        "--num-freqs",
        "40",
        "--p",
        "4",
        "--past",
        "5",
        "--horizon",
        "3",
        "--refine",
        "0",
        "--quiet",
    ];
    let direct = dir.path().join("direct");
    let o = run(&[
        &["train"],
        &small[..],
        &["--recursive", "0", "--out", direct.to_str().unwrap()],
    ]
    .concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let c = config(&direct);
    assert_eq!(c["linear"]["lags"], 5, "{c}");
    assert!(c["linear"].get("recursive").is_none(), "{c}");
    let refused = dir.path().join("refused");
    for (extra, says) in [
        (
            &["--linear", "0", "--recursive", "100"][..],
            "give it lags with --linear L",
        ),
        (
            &["--increments", "--recursive", "100"][..],
            "drop --increments",
        ),
        (
            &["--recursive", "8000", "--recursive-block", "5000"][..],
            "linear.recursive.block",
        ),
        (&["--recursive", "40000"][..], "must be in 1..=32768"),
    ] {
        let o = run(&[
            &["train"],
            &small[..],
            extra,
            &["--out", refused.to_str().unwrap()],
        ]
        .concat());
        assert_eq!(o.status.code(), Some(1), "{extra:?}");
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
        assert!(!refused.exists());
    }
    let o = run(&[
        "train",
        "--preset",
        "paper",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-3",
        "--num-freqs",
        "40",
        "--p",
        "4",
        "--past",
        "5",
        "--horizon",
        "3",
        "--quiet",
        "--orthogonal-features",
        "--out",
        paper.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let c = config(&paper);
    assert!(
        c.get("linear").is_none() && c.get("refine").is_none(),
        "{c}"
    );
    assert_eq!(c["orthogonal_features"], true, "{c}");
    let blob = dir.path().join("m.pscm");
    let o = run(&[
        "export",
        "--model",
        paper.to_str().unwrap(),
        "--weights",
        "i8",
        "--regenerate-features",
        "--out",
        blob.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("not the seed's Gaussian draws"),
        "{}",
        stderr(&o)
    );
    assert!(!blob.exists());
    let o = run(&[
        "export",
        "--model",
        pscm.to_str().unwrap(),
        "--weights",
        "i8",
        "--regenerate-features",
        "--out",
        blob.to_str().unwrap(),
    ]);
    assert!(
        o.status.success(),
        "the filter scope keeps the seed's frequencies: {}",
        stderr(&o)
    );
    let o = run(&[
        "control",
        "--env",
        "pendulum",
        "--methods",
        "rpsp",
        "--iterations",
        "1",
        "--samples",
        "100",
        "--seeds",
        "0",
        "--linear",
        "5",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("the linear path (direct or recursive) is a forecasting lever"),
        "{}",
        stderr(&o)
    );
}
