//! Fuzz harnesses: each takes arbitrary bytes, must return without panicking, and asserts the
//! promises of the code it drives (an error leaves the state as it was; an `Ok` forecast is
//! finite). The cargo-fuzz targets in `fuzz/` run them under libFuzzer; `cargo test` replays
//! the committed corpus `fuzz/corpus/<target>/` through them (`tests/tests/fuzz_corpus.rs`).

use pscm_core::blob::{HEADER_LEN, TRAILER_LEN};
use pscm_core::crc32::crc32;
use pscm_core::filter::{HOST_HISTORY_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_STATE_CAPACITY};
use pscm_core::{ModelRef, State, blob, forecast, step};
use pscm_firmware_sim::firmware::Firmware;
use pscm_train::data::Dataset;
use std::path::Path;

/// The smoke firmware's model (p = 4): a valid blob for the firmware harness.
pub static SMOKE_BLOB: &[u8] = include_bytes!("../../pscm-core/golden/agent.pscm");

/// The device precision with the host's capacities.
type DeviceState = State<f32, HOST_STATE_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_HISTORY_CAPACITY>;

/// Values a sample takes: ordinary, extreme, subnormal and non-finite.
const SAMPLES: [f32; 10] = [
    0.1,
    -0.25,
    1.5,
    0.0,
    3e38,
    -3e38,
    1e-40,
    f32::NAN,
    f32::INFINITY,
    1e6,
];

/// Samples drawn from `bytes` (each byte picks one of [`SAMPLES`]).
fn samples(bytes: &[u8], n: usize, from: &mut usize) -> Vec<f32> {
    (0..n)
        .map(|_| {
            let b = bytes.get(*from % bytes.len().max(1)).copied().unwrap_or(0);
            *from += 1;
            SAMPLES[b as usize % SAMPLES.len()]
        })
        .collect()
}

/// Steps and a forecast on a loaded model with samples from `bytes`; asserts that a refused
/// step leaves the state bit for bit as it was and that an `Ok` forecast is finite.
fn drive(model: &ModelRef<'_>, bytes: &[u8]) {
    // f32, as on a device, with the host's capacities (boxed: they are large).
    let Ok(state) = DeviceState::initial(model) else {
        return;
    };
    let mut state = Box::new(state);
    let d = model.dims();
    let mut at = 0;
    for _ in 0..3 {
        let a = samples(bytes, d.d_a, &mut at);
        let o = samples(bytes, d.d_o, &mut at);
        let before: Vec<u32> = state.as_slice().iter().map(|x| x.to_bits()).collect();
        if step(model, &mut state, &a, &o).is_err() {
            let after: Vec<u32> = state.as_slice().iter().map(|x| x.to_bits()).collect();
            assert_eq!(before, after, "a refused step changed the state");
        }
        let plan = samples(bytes, d.k * d.d_a, &mut at);
        let mut out = vec![0.0f32; d.k * d.d_o];
        if forecast(model, &state, &plan, &mut out).is_ok() {
            assert!(
                out.iter().all(|v| v.is_finite()),
                "an Ok forecast holds a non-finite value"
            );
        }
    }
}

/// `blob::load` on arbitrary bytes, then steps and a forecast on whatever loads. The first
/// byte is a mode: with bit 0 set, the rest has its length field and CRC repaired first, so
/// that mutations reach the payload decoder and the shape and value checks behind the CRC.
pub fn blob_then_filter(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let mut bytes = rest.to_vec();
    if mode & 1 == 1 && bytes.len() >= HEADER_LEN + TRAILER_LEN {
        let n = bytes.len();
        let payload = (n - HEADER_LEN - TRAILER_LEN) as u32;
        bytes[8..12].copy_from_slice(&payload.to_le_bytes());
        let crc = crc32(&bytes[..n - TRAILER_LEN]);
        bytes[n - TRAILER_LEN..].copy_from_slice(&crc.to_le_bytes());
    }
    if let Ok(model) = blob::load(&bytes) {
        drive(&model, data);
    }
}

/// The CSV loader on arbitrary bytes; on whatever loads, the selections, checks and summary
/// that commands run.
pub fn csv_loader(data: &[u8]) {
    let Ok(ds) = Dataset::parse(Path::new("fuzz.csv"), data) else {
        return;
    };
    let all: Vec<_> = ds.trajectories.iter().collect();
    let _ = ds.summary(&all).to_string();
    let _ = ds.check_min_len(&all, 31, "fuzzing");
    if let (Ok(a), Ok(b)) = (ds.select("0-2"), ds.select("2-5")) {
        let _ = ds.check_disjoint(&[("training", "0-2", &a), ("test", "2-5", &b)], false);
    }
    for t in &all {
        let inc = t.increments(ds.d_o);
        assert_eq!(inc.obs.len(), t.obs.len());
    }
}

/// The firmware tick on arbitrary samples: the smoke model booted, then per 1 + 4·(d_a + d_o)
/// bytes a flag byte (bit 0: the observation is missing; bit 1: forecast after the tick) and
/// the raw f32 bits of the action and the observation. A refused tick must leave the state as
/// it was, and an `Ok` forecast must be finite.
pub fn firmware_tick(data: &[u8]) {
    let mut fw: Firmware<'_, f32> =
        Firmware::boot(SMOKE_BLOB, usize::MAX).expect("the smoke blob boots");
    let d = fw.model().dims();
    let width = 1 + 4 * (d.d_a + d.d_o);
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let mut fc = vec![0.0f32; d.k * d.d_o];
    for chunk in data.chunks_exact(width) {
        let flags = chunk[0];
        let a = f32s(&chunk[1..1 + 4 * d.d_a]);
        let o = f32s(&chunk[1 + 4 * d.d_a..]);
        let before: Vec<u32> = fw.state().iter().map(|x| x.to_bits()).collect();
        if fw.tick(&a, (flags & 1 == 0).then_some(&o[..])).is_err() {
            let after: Vec<u32> = fw.state().iter().map(|x| x.to_bits()).collect();
            assert_eq!(before, after, "a refused tick changed the state");
        }
        if flags & 2 != 0 {
            let plan: Vec<f32> = (0..d.k * d.d_a).map(|i| a[i % d.d_a]).collect();
            if fw.forecast(&plan, &mut fc).is_ok() {
                assert!(
                    fc.iter().all(|v| v.is_finite()),
                    "an Ok forecast is not finite"
                );
            }
        }
    }
}
