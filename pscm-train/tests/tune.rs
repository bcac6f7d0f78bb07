//! `pscm-train tune` and `bench --models pscm-tuned` end to end: the model folder and
//! tune.csv, the device constraint agreeing with `export`, and bad input refused before any
//! work.

use std::path::{Path, PathBuf};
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

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A small synthetic CSV: 6 trajectories of 70 steps.
fn generated(dir: &Path) -> PathBuf {
    let path = dir.join("synth.csv");
    let o = run(&[
        "generate",
        "--out",
        path.to_str().unwrap(),
        "--trajectories",
        "6",
        "--steps",
        "70",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    path
}

/// A quick plan: 4 structures, 2 arms, rungs of 1 and 3 epochs, horizon 3.
const QUICK: [&str; 10] = [
    "--screen",
    "4",
    "--arms",
    "2",
    "--max-epochs",
    "3",
    "--horizon",
    "3",
    "--jobs",
    "2",
];

fn tune(data: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "tune",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-3",
        "--val",
        "4-5",
        "--out",
        out.to_str().unwrap(),
    ];
    // The quick plan, less the flags the test sets itself.
    for pair in QUICK.chunks(2) {
        if !extra.contains(&pair[0]) {
            args.extend(pair);
        }
    }
    args.extend(extra);
    run(&args)
}

#[test]
fn tune_writes_the_best_model_and_one_row_per_trial() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let out = dir.path().join("tuned");
    let o = tune(&data, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("4 screened"), "{text}");
    assert!(text.contains("pscm-tuned"), "{text}");
    for f in ["model.json", "config.json", "tune.csv"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let csv = std::fs::read_to_string(out.join("tune.csv")).unwrap();
    let mut rows = csv::Reader::from_reader(csv.as_bytes());
    let header = rows.headers().unwrap().clone();
    for col in [
        "trial",
        "p",
        "lambda",
        "val_mse_mean",
        "val_mse_h3",
        "seconds",
        "chosen",
    ] {
        assert!(header.iter().any(|h| h == col), "{col} in {header:?}");
    }
    let records: Vec<csv::StringRecord> = rows.records().map(|r| r.unwrap()).collect();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let chosen: Vec<&csv::StringRecord> = records
        .iter()
        .filter(|r| &r[col("chosen")] == "true")
        .collect();
    assert_eq!(chosen.len(), 1);
    let mean = |r: &csv::StringRecord| {
        r[col("val_mse_mean")]
            .parse::<f64>()
            .unwrap_or(f64::INFINITY)
    };
    let lowest = records.iter().map(mean).fold(f64::INFINITY, f64::min);
    assert_eq!(mean(chosen[0]), lowest);
    // config.json holds the chosen settings; eval scores the folder like a trained model, and
    // its validation MSE is the chosen row's.
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["p"].to_string(), chosen[0][col("p")].to_string());
    let e = run(&[
        "eval",
        "--model",
        out.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--test",
        "4-5",
        "--json",
    ]);
    assert!(e.status.success(), "{}", stderr(&e));
    let report: serde_json::Value = serde_json::from_slice(&e.stdout).unwrap();
    let models = report["models"].as_array().unwrap();
    let tuned = models.iter().find(|m| m["name"] != "last-obs").unwrap();
    let mse: Vec<f64> = tuned["mse"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let val_mean = mse.iter().sum::<f64>() / mse.len() as f64;
    assert!(
        (val_mean - lowest).abs() <= 1e-9 * lowest,
        "{val_mean} vs {lowest}"
    );
    // Same seed, same bits.
    let again = dir.path().join("again");
    assert!(tune(&data, &again, &[]).status.success());
    assert_eq!(
        std::fs::read(out.join("model.json")).unwrap(),
        std::fs::read(again.join("model.json")).unwrap()
    );
}

#[test]
fn with_a_profile_the_chosen_model_fits_as_export_reports_it() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let out = dir.path().join("tuned");
    let o = tune(
        &data,
        &out,
        &[
            "--profile",
            "cortex-m4f",
            "--rate",
            "100",
            "--weights",
            "i16",
            "--screen",
            "8",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    let line = text
        .lines()
        .find(|l| l.starts_with("on cortex-m4f"))
        .expect(&text);
    let blob = dir.path().join("m.blob");
    let e = run(&[
        "export",
        "--model",
        out.to_str().unwrap(),
        "--weights",
        "i16",
        "--out",
        blob.to_str().unwrap(),
    ]);
    assert!(e.status.success(), "{}", stderr(&e));
    let flash = std::fs::metadata(&blob).unwrap().len();
    assert!(line.contains(&format!("flash {flash} B")), "{line}");
    let csv = std::fs::read_to_string(out.join("tune.csv")).unwrap();
    let mut rows = csv::Reader::from_reader(csv.as_bytes());
    let header = rows.headers().unwrap().clone();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let records: Vec<csv::StringRecord> = rows.records().map(|r| r.unwrap()).collect();
    let chosen = records
        .iter()
        .find(|r| &r[col("chosen")] == "true")
        .unwrap();
    assert_eq!(chosen[col("flash_bytes")], flash.to_string());
    // Every scored row fits; every row that does not fit is unscored and says why.
    for r in &records {
        match &r[col("status")] {
            "does-not-fit" => {
                assert_eq!(&r[col("val_mse_mean")], "");
                assert!(r[col("note")].contains('>'), "{r:?}");
            }
            _ => assert!(
                r[col("step_us")].parse::<f64>().unwrap() <= 10_000.0,
                "{r:?}"
            ),
        }
    }
}

#[test]
fn bench_runs_the_search_as_pscm_tuned() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let d = data.to_str().unwrap();
    let mut args = vec![
        "bench",
        "--data",
        d,
        "--train",
        "0-3",
        "--val",
        "4",
        "--test",
        "5",
        "--models",
        "last-obs,pscm-tuned",
        "--json",
    ];
    args.extend(QUICK);
    let o = run(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["models"][1]["name"], "pscm-tuned");
    assert_eq!(report["models"][1]["mse"].as_array().unwrap().len(), 3);
    // Without validation trajectories there is nothing to choose on.
    let o = run(&[
        "bench",
        "--data",
        d,
        "--train",
        "0-3",
        "--test",
        "5",
        "--models",
        "pscm-tuned",
        "--horizon",
        "3",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("give --val"), "{}", stderr(&o));
}

#[test]
fn bad_settings_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path());
    let out = dir.path().join("never");
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let cases: [(&[&str], &str); 6] = [
        (
            &["--time-limit", "-5"],
            "--time-limit -5: expected a positive number of seconds",
        ),
        (
            &["--time-limit", "NaN"],
            "expected a positive number of seconds",
        ),
        (&["--screen", "0"], "--screen 0"),
        (
            &["--profile", "z80"],
            "unknown profile `z80`; known: cortex-m4f",
        ),
        (&["--profile", "cortex-m4f", "--rate", "0"], "--rate 0"),
        (&["--rate", "50"], "--profile"),
    ];
    for (extra, expected) in cases {
        let o = tune(&data, &out, extra);
        assert!(!o.status.success(), "{extra:?}");
        assert!(stderr(&o).contains(expected), "{extra:?}: {}", stderr(&o));
        assert!(!out.exists(), "{extra:?} wrote output");
    }
    let o = tune(&data, &file, &[]);
    assert!(
        stderr(&o).contains("exists and is not a folder"),
        "{}",
        stderr(&o)
    );
    // Validation too short for the horizon; overlapping ids.
    let o = tune(&data, &out, &["--horizon", "65"]);
    assert!(!o.status.success());
    assert!(!out.exists());
    let o = run(&[
        "tune",
        "--data",
        data.to_str().unwrap(),
        "--train",
        "0-3",
        "--val",
        "3-4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("overlap"), "{}", stderr(&o));
}
