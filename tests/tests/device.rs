//! The f32 device path (blob, quantised weights) against the f64 reference on the paper's
//! benchmark splits: k-step MSE within the named tolerance per weight type, states close.

use pscm_core::blob::WeightType;
use pscm_tests::benchmark::benchmark;
use pscm_train::device::export::to_blob;
use pscm_train::eval::protocol::{DeviceModel, Protocol, state_error};
use pscm_train::fit::config::Config;
use pscm_train::fit::two_stage;

/// The named tolerances of the firmware conformance check, per weight type: relative MSE
/// change (0.1 % f32, 1 % i16, 2 % q15 — the integer path; i8 is measured, bounded at 5 % as
/// a regression guard) and mean relative state error.
fn tolerances() -> [(WeightType, f64, f64); 4] {
    [
        WeightType::F32,
        WeightType::I16,
        WeightType::Q15,
        WeightType::I8,
    ]
    .map(|k| {
        let (mse, state) = pscm_firmware_sim::sim::tolerances(k);
        (k, mse, state)
    })
}

fn check(train_file: &str, train_ids: &str, test_file: &str, test_ids: &str, cfg: &Config) {
    let what = format!(
        "the device path on {train_file} (increments: {})",
        cfg.increments
    );
    let Some([train_ds, test_ds]) = benchmark(&what, [train_file, test_file]) else {
        return;
    };
    let train = train_ds.select(train_ids).unwrap();
    let test = test_ds.select(test_ids).unwrap();
    let model = two_stage::fit(&train, train_ds.d_o, train_ds.d_a, cfg, &|_| {}).unwrap();
    // The protocol of a saved model is the protocol bench scores with on the same split.
    let protocol = Protocol::for_model(&model);
    let bench = Protocol::from_training(&train, train_ds.d_o, 10);
    assert_eq!(
        (&protocol.obs_min, &protocol.obs_max),
        (&bench.obs_min, &bench.obs_max)
    );
    let reference = protocol.mse(&model, &test).unwrap();
    for (kind, mse_tol, state_tol) in tolerances() {
        for regenerate in [false, true] {
            let device = DeviceModel {
                blob: to_blob(&model, kind, regenerate).unwrap(),
            };
            let header = pscm_core::blob::parse_header(&device.blob).unwrap();
            assert_eq!(header.increments, cfg.increments);
            let mse = protocol.mse(&device, &test).unwrap();
            for (h, (r, d)) in reference.iter().zip(&mse).enumerate() {
                let rel = (d - r).abs() / r;
                assert!(
                    rel <= mse_tol,
                    "{train_file} {kind:?} horizon {}: {d} vs {r} ({:.4} %)",
                    h + 1,
                    100.0 * rel
                );
            }
            let (_, mean) = state_error(&model, &device, &test).unwrap();
            assert!(
                mean <= state_tol,
                "{train_file} {kind:?}: mean state error {mean}"
            );
        }
    }
}

#[test]
fn synth_device_path_within_tolerance() {
    check("synth.csv", "0-9", "synth.csv", "15-24", &Config::default());
}

#[test]
fn swimmer_device_path_within_tolerance() {
    check(
        "swimmer_blind1.0.csv",
        "0-19",
        "swimmer_blind0.8.csv",
        "15-24",
        &Config::default(),
    );
}

/// A model of observation increments: the blob says so and the device path sums its
/// forecasts onto the last observation as the reference does.
#[test]
fn swimmer_increments_device_path_within_tolerance() {
    check(
        "swimmer_blind1.0.csv",
        "0-19",
        "swimmer_blind0.8.csv",
        "15-24",
        &Config {
            increments: true,
            ..Config::default()
        },
    );
}
