//! Train → export (f32, i16, q15, i8) → simulated firmware → compare with the f64 reference, on
//! generated data and on the paper's synth and swimmer splits; the firmware's fault policy;
//! the operation counter.

use pscm_core::blob::WeightType;
use pscm_firmware_sim::counted::{Counted, counts};
use pscm_firmware_sim::firmware::{BootError, Fault, Firmware, Flash, STUCK_TICKS};
use pscm_firmware_sim::sim;
use pscm_tests::benchmark::benchmark;
use pscm_train::data::Dataset;
use pscm_train::data::synth::{SynthConfig, generate};
use pscm_train::device::export::to_blob;
use pscm_train::fit::config::Config;
use pscm_train::fit::model::Model;
use pscm_train::fit::two_stage;

const KINDS: [WeightType; 4] = [
    WeightType::F32,
    WeightType::I16,
    WeightType::Q15,
    WeightType::I8,
];

fn small() -> (Dataset, Model) {
    small_model(false)
}

/// A small model (p = 6, D = 60) trained on generated trajectories 0–3; of increments or not.
fn small_model(increments: bool) -> (Dataset, Model) {
    let ds = generate(&SynthConfig {
        trajectories: 6,
        steps: 80,
        seed: 4,
        ..Default::default()
    });
    let cfg = Config {
        num_freqs: 60,
        p: 6,
        past: 8,
        horizon: 5,
        increments,
        ..Config::default()
    };
    let m = two_stage::fit(&ds.select("0-3").unwrap(), 1, 1, &cfg, &|_| {}).unwrap();
    (ds, m)
}

/// f32 and i16 conform on generated data; i8 does not on this small model (p = 6, D = 60:
/// each quantised row is short, so its scale is coarse) and the check must say so.
#[test]
fn generated_data_conforms_in_f32_and_i16_and_the_check_catches_i8() {
    let (ds, m) = small();
    let test = ds.select("4-5").unwrap();
    for kind in KINDS {
        for regenerate in [false, true] {
            let blob = to_blob(&m, kind, regenerate).unwrap();
            let r = sim::conform(&blob, &m, &test).unwrap();
            assert_eq!(r.steps, 160);
            if kind == WeightType::I8 {
                assert!(!r.pass, "i8 unexpectedly within tolerance: {r:?}");
                assert!(
                    r.mse_relative_change
                        .iter()
                        .any(|c| c.abs() > r.mse_tolerance)
                );
            } else {
                assert!(r.pass, "{kind:?} regenerate={regenerate}: {r:?}");
            }
        }
    }
}

#[test]
fn paper_data_conforms_at_every_weight_type() {
    let Some([synth, swimmer_train, swimmer_test]) = benchmark(
        "paper_data_conforms_at_every_weight_type",
        ["synth.csv", "swimmer_blind1.0.csv", "swimmer_blind0.8.csv"],
    ) else {
        return;
    };
    let data = |f: &str| match f {
        "synth.csv" => &synth,
        "swimmer_blind1.0.csv" => &swimmer_train,
        _ => &swimmer_test,
    };
    // (train, ids, test, ids, model of increments)
    for (train_file, train_ids, test_file, test_ids, increments) in [
        ("synth.csv", "0-9", "synth.csv", "15-24", false),
        (
            "swimmer_blind1.0.csv",
            "0-19",
            "swimmer_blind0.8.csv",
            "15-24",
            false,
        ),
        (
            "swimmer_blind1.0.csv",
            "0-19",
            "swimmer_blind0.8.csv",
            "15-24",
            true,
        ),
    ] {
        let (a, b) = (data(train_file), data(test_file));
        let cfg = Config {
            increments,
            ..Config::default()
        };
        let m = two_stage::fit(&a.select(train_ids).unwrap(), a.d_o, a.d_a, &cfg, &|_| {}).unwrap();
        let test = b.select(test_ids).unwrap();
        for kind in KINDS {
            let r = sim::conform(&to_blob(&m, kind, false).unwrap(), &m, &test).unwrap();
            assert!(
                r.pass,
                "{train_file} {kind:?} increments {increments}: {r:?}"
            );
        }
    }
}

#[test]
fn faults_are_reported_the_state_held_and_the_loop_continues() {
    let (ds, m) = small();
    let blob = to_blob(&m, WeightType::F32, false).unwrap();
    let flash = Flash::program(1 << 20, &blob).unwrap();
    let mut fw: Firmware<'_, f32> = Firmware::boot(flash.blob(), 1 << 20).unwrap();
    let t = &ds.trajectories[5];
    let obs = |i: usize| [t.obs[i] as f32];
    let act = |i: usize| [t.act[i] as f32];
    for i in 0..10 {
        fw.tick(&act(i), Some(&obs(i))).unwrap();
    }
    let faults: [(Option<[f32; 1]>, [f32; 1], Fault); 6] = [
        (Some([f32::NAN]), act(10), Fault::NonFinite(0)),
        (Some([f32::INFINITY]), act(10), Fault::NonFinite(0)),
        (None, act(10), Fault::Dropped),
        (Some([1e6]), act(10), Fault::OutOfRange(0)),
        (Some(obs(10)), [f32::NAN], Fault::BadAction),
        (Some(obs(10)), [f32::NEG_INFINITY], Fault::BadAction),
    ];
    for (o, a, want) in faults {
        let before = fw.state().to_vec();
        assert_eq!(fw.tick(&a, o.as_ref().map(|x| &x[..])), Err(want));
        assert_eq!(fw.state(), &before[..], "{want:?} changed the state");
    }
    // A stuck sensor: the same reading STUCK_TICKS times in a row.
    let mut last = Ok(());
    for _ in 0..STUCK_TICKS {
        last = fw.tick(&act(11), Some(&obs(11)));
    }
    assert_eq!(last, Err(Fault::Stuck));
    // The loop continues with good data.
    for i in 12..20 {
        fw.tick(&act(i), Some(&obs(i))).unwrap();
    }
    let mut out = vec![0.0f32; 5];
    fw.forecast(&[0.1; 5], &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn a_corrupted_or_oversized_blob_stops_the_boot() {
    let (_, m) = small();
    let blob = to_blob(&m, WeightType::I16, false).unwrap();
    let mut flash = Flash::program(blob.len() + 64, &blob).unwrap();
    flash.bytes_mut()[200] ^= 0x40;
    let corrupt = flash.blob().to_vec();
    assert!(matches!(
        Firmware::<f32>::boot(&corrupt, 1 << 20),
        Err(BootError::Blob(pscm_core::Error::Crc { .. }))
    ));
    assert!(matches!(
        Flash::program(blob.len() - 1, &blob),
        Err(BootError::Flash { .. })
    ));
    assert!(matches!(
        Firmware::<f32>::boot(&blob, 100),
        Err(BootError::Ram { available: 100, .. })
    ));
}

#[test]
fn counted_arithmetic_is_the_f32_arithmetic_and_counts_are_data_independent() {
    let (ds, m) = small();
    let blob = to_blob(&m, WeightType::F32, false).unwrap();
    let mut a: Firmware<'_, f32> = Firmware::boot(&blob, 1 << 20).unwrap();
    let mut b: Firmware<'_, Counted> = Firmware::boot(&blob, 1 << 20).unwrap();
    let t = &ds.trajectories[4];
    let mut per_step = Vec::new();
    for i in 0..30 {
        let (act, obs) = ([t.act[i] as f32], [t.obs[i] as f32]);
        a.tick(&act, Some(&obs)).unwrap();
        let before = counts();
        b.tick(&act, Some(&obs)).unwrap();
        per_step.push(counts().since(&before));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let counted: Vec<f32> = b.state().iter().map(|c| c.0).collect();
        assert_eq!(bits(a.state()), bits(&counted), "step {i}");
    }
    assert!(
        per_step.windows(2).all(|w| w[0] == w[1]),
        "operation counts depend on the data"
    );
    // The featurisation alone is D·d + 2D·p multiplies per map, plus D cos/sin pairs.
    let d = a.model().dims();
    assert_eq!(per_step[0].trig, 2 * 2 * 60);
    assert!(per_step[0].mac() > (2 * (60 + 2 * 60 * d.p_o)) as u64);
    let budget = sim::budget(&blob).unwrap();
    assert_eq!(budget.step, per_step[0]);
}

/// The budget (`pscm_train::device::budget`, which `tune` checks) counts what the firmware
/// does: a tick and a forecast of a model of increments (its summing included).
#[test]
fn the_budget_counts_the_firmwares_tick_and_forecast_of_increments() {
    let (ds, m) = small_model(true);
    let blob = to_blob(&m, WeightType::I16, false).unwrap();
    let mut fw: Firmware<'_, Counted> = Firmware::boot(&blob, usize::MAX).unwrap();
    let t = &ds.trajectories[4];
    let before = counts();
    fw.tick(&[t.act[0] as f32], Some(&[t.obs[0] as f32]))
        .unwrap();
    let step = counts().since(&before);
    let before = counts();
    fw.forecast(&[0.0; 5], &mut [0.0; 5]).unwrap();
    let forecast = counts().since(&before);
    let budget = sim::budget(&blob).unwrap();
    assert_eq!((budget.step, budget.forecast), (step, forecast));
    assert_eq!(budget.flash, blob.len());
    assert_eq!(budget, pscm_train::device::budget(&blob).unwrap());
}

/// A model of increments on the firmware: no forecast before the first observation (there
/// is no level to sum onto); afterwards forecasts are the reference's increments summed onto
/// the last observation taken, and a skipped tick keeps that level.
#[test]
fn increments_firmware_sums_forecasts_onto_the_last_observation() {
    let (ds, m) = small_model(true);
    let blob = to_blob(&m, WeightType::F32, false).unwrap();
    let mut fw: Firmware<'_, f32> = Firmware::boot(&blob, usize::MAX).unwrap();
    let plan = [0.1f32; 5];
    let mut out = [0.0f32; 5];
    assert!(fw.forecast(&plan, &mut out).is_err());
    let t = &ds.trajectories[4];
    for i in 0..20 {
        fw.tick(&[t.act[i] as f32], Some(&[t.obs[i] as f32]))
            .unwrap();
    }
    fw.forecast(&plan, &mut out).unwrap();
    // The core's forecast of increments from the same state, summed by hand.
    let core = pscm_core::blob::load(&blob).unwrap();
    let mut state: Box<pscm_core::State<f32, 64, 12672>> =
        Box::new(pscm_core::State::initial(&core).unwrap());
    for i in 0..20 {
        let delta = if i == 0 {
            0.0
        } else {
            t.obs[i] as f32 - t.obs[i - 1] as f32
        };
        pscm_core::step(&core, &mut *state, &[t.act[i] as f32], &[delta]).unwrap();
    }
    let mut inc = [0.0f32; 5];
    pscm_core::forecast(&core, &*state, &plan, &mut inc).unwrap();
    let mut level = t.obs[19] as f32;
    for h in 0..5 {
        level += inc[h];
        assert_eq!(out[h].to_bits(), level.to_bits(), "horizon {}", h + 1);
    }
    // A dropped sample: state and level held, the forecast unchanged.
    assert_eq!(fw.tick(&[0.0], None), Err(Fault::Dropped));
    let mut again = [0.0f32; 5];
    fw.forecast(&plan, &mut again).unwrap();
    assert_eq!(again, out);
}
