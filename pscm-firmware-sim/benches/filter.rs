#![allow(missing_docs)] // criterion_group! generates undocumented functions
//! Filter step and k-step forecast time of the core, for the f64 reference and the device
//! paths (f32, i16, i8 weights), at p ∈ {10, 20, 30} and D ∈ {100, 1000}.
//!
//! Each benchmark's throughput is set to the multiply-adds of one call, counted on the device
//! path by `pscm-firmware-sim`'s instrumented f32, so criterion's `elem/s` is multiply-adds
//! per second. Models are trained on the project's synthetic system (seed 1).
//!
//! `cargo bench -p pscm-firmware-sim --bench filter` (here, not in pscm-core: it trains its
//! models with the trainer, which pscm-core's own tests must not build)

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pscm_core::blob::{self, WeightType};
use pscm_core::filter::{HOST_SCRATCH_CAPACITY, HOST_STATE_CAPACITY};
use pscm_core::{ModelRef, Real, State, forecast, step};
use pscm_train::data::Trajectory;
use pscm_train::data::synth::{self, SynthConfig};
use pscm_train::fit::config::Config;
use std::hint::black_box;

type BenchState<S> = State<S, HOST_STATE_CAPACITY, HOST_SCRATCH_CAPACITY>;

/// Steps `core` along `traj` in precision `S`, restarting from q_0 at the end of the data.
fn bench_step<S: Real>(
    c: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    id: BenchmarkId,
    core: &ModelRef<'_>,
    traj: &Trajectory,
) {
    let d = core.dims();
    let obs: Vec<S> = traj.obs.iter().map(|&v| S::from_f64(v)).collect();
    let act: Vec<S> = traj.act.iter().map(|&v| S::from_f64(v)).collect();
    let len = traj.obs.len() / d.d_o;
    let mut state: Box<BenchState<S>> = Box::new(State::initial(core).expect("q_0"));
    let mut t = 0;
    c.bench_function(id, |b| {
        b.iter(|| {
            if t == len {
                *state = State::initial(core).expect("q_0");
                t = 0;
            }
            let r = step(
                core,
                &mut *state,
                &act[t * d.d_a..(t + 1) * d.d_a],
                &obs[t * d.d_o..(t + 1) * d.d_o],
            );
            t += 1;
            black_box(r).expect("step");
        })
    });
}

/// One k-step forecast from the state after 20 filtered steps.
fn bench_forecast<S: Real>(
    c: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    id: BenchmarkId,
    core: &ModelRef<'_>,
    traj: &Trajectory,
) {
    let d = core.dims();
    let mut state: Box<BenchState<S>> = Box::new(State::initial(core).expect("q_0"));
    for t in 0..20 {
        let a: Vec<S> = traj.act[t * d.d_a..(t + 1) * d.d_a]
            .iter()
            .map(|&v| S::from_f64(v))
            .collect();
        let o: Vec<S> = traj.obs[t * d.d_o..(t + 1) * d.d_o]
            .iter()
            .map(|&v| S::from_f64(v))
            .collect();
        step(core, &mut *state, &a, &o).expect("step");
    }
    let plan: Vec<S> = traj.act[20 * d.d_a..(20 + d.k) * d.d_a]
        .iter()
        .map(|&v| S::from_f64(v))
        .collect();
    let mut out = vec![S::ZERO; d.k * d.d_o];
    c.bench_function(id, |b| {
        b.iter(|| black_box(forecast(core, &*state, &plan, &mut out)).expect("forecast"))
    });
}

fn filter(c: &mut Criterion) {
    let ds = synth::generate(&SynthConfig {
        seed: 1,
        ..Default::default()
    });
    let train: Vec<&Trajectory> = ds.trajectories[..10].iter().collect();
    let traj = &ds.trajectories[20];
    for p in [10usize, 20, 30] {
        for num_freqs in [100usize, 1000] {
            let cfg = Config {
                p,
                num_freqs,
                seed: 1,
                ..Config::default()
            };
            let model =
                pscm_train::fit::two_stage::fit(&train, 1, 1, &cfg, &|_| {}).expect("training");
            let blobs: Vec<(&str, Vec<u8>)> = [
                ("f32", WeightType::F32),
                ("i16", WeightType::I16),
                ("i8", WeightType::I8),
            ]
            .into_iter()
            .map(|(n, w)| {
                (
                    n,
                    pscm_train::device::export::to_blob(&model, w, false).expect("export"),
                )
            })
            .collect();
            // The f64 reference runs the same arithmetic as the f32 path: same counts.
            let f32_budget = pscm_firmware_sim::sim::budget(&blobs[0].1).expect("budget");
            let param = format!("p={p}/D={num_freqs}");
            let mut g = c.benchmark_group("step");
            g.throughput(Throughput::Elements(f32_budget.step.mac()));
            let reference = model.as_core().expect("model");
            bench_step::<f64>(&mut g, BenchmarkId::new("f64", &param), &reference, traj);
            for (name, bytes) in &blobs {
                let budget = pscm_firmware_sim::sim::budget(bytes).expect("budget");
                eprintln!(
                    "{param} {name}: {} multiply-adds per step, {} per forecast",
                    budget.step.mac(),
                    budget.forecast.mac()
                );
                g.throughput(Throughput::Elements(budget.step.mac()));
                let core = blob::load(bytes).expect("blob");
                bench_step::<f32>(&mut g, BenchmarkId::new(*name, &param), &core, traj);
            }
            g.finish();
            let mut g = c.benchmark_group("forecast");
            g.throughput(Throughput::Elements(f32_budget.forecast.mac()));
            bench_forecast::<f64>(&mut g, BenchmarkId::new("f64", &param), &reference, traj);
            let core = blob::load(&blobs[0].1).expect("blob");
            bench_forecast::<f32>(&mut g, BenchmarkId::new("f32", &param), &core, traj);
            g.finish();
        }
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(20)
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2));
    targets = filter
}
criterion_main!(benches);
