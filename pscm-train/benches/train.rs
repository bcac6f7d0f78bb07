#![allow(missing_docs)] // criterion_group! generates undocumented functions
//! Training time against the number of training steps N: the synthetic system at 1×, 2×, …,
//! 64× the paper's training set (10 trajectories × 100 steps each), joint two-stage
//! regression at the paper's defaults (L=20, k=10, D=1000, p=20). Throughput is N, so
//! criterion's `elem/s` is training steps per second and linear scaling shows as a constant.
//! Also the paper's setting at D = 5000, for the comparison with the authors' code, on every
//! core and on one (`joint_jobs1`), and one refinement epoch on 1 and 2 threads (the model is
//! the same bits on both), and the random features' sine and cosine (`sin_cos`: libm's pair
//! against `fit::trig`'s blocks).
//!
//! `cargo bench -p pscm-train --bench train`

use criterion::{BatchSize, BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pscm_train::data::Trajectory;
use pscm_train::data::synth::{self, SynthConfig};
use pscm_train::fit::config::Config;
use pscm_train::parallel::with_jobs;
use pscm_train::refine::RefineRun;
use std::hint::black_box;
use std::ops::ControlFlow;

fn training_time_vs_n(c: &mut Criterion) {
    let mut g = c.benchmark_group("train_vs_n");
    g.sample_size(10);
    for m in [1usize, 2, 4, 8, 16, 32, 64] {
        let ds = synth::generate(&SynthConfig {
            trajectories: 10 * m,
            steps: 100,
            seed: 1,
            ..Default::default()
        });
        let train: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let n: usize = train.iter().map(|t| t.obs.len()).sum();
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &train, |b, train| {
            b.iter(|| {
                black_box(pscm_train::fit::two_stage::fit(
                    train,
                    1,
                    1,
                    &Config::default(),
                    &|_| {},
                ))
                .expect("training")
            })
        });
    }
    g.finish();
}

fn paper_setting(c: &mut Criterion) {
    let ds = pscm_train::data::Dataset::load(std::path::Path::new("../../shared/data/synth.csv"))
        .or_else(|_| {
            pscm_train::data::Dataset::load(std::path::Path::new("../shared/data/synth.csv"))
        });
    let Ok(ds) = ds else {
        eprintln!("../shared/data/synth.csv not found: skipping the paper-setting benchmark");
        return;
    };
    let train = ds.select("0-9").expect("ids 0-9");
    let mut g = c.benchmark_group("paper_synth");
    g.sample_size(10);
    for num_freqs in [1000usize, 5000] {
        let cfg = Config {
            num_freqs,
            ..Config::default()
        };
        g.bench_with_input(BenchmarkId::new("joint", num_freqs), &cfg, |b, cfg| {
            b.iter(|| {
                black_box(pscm_train::fit::two_stage::fit(&train, 1, 1, cfg, &|_| {}))
                    .expect("training")
            })
        });
        g.bench_with_input(
            BenchmarkId::new("joint_jobs1", num_freqs),
            &cfg,
            |b, cfg| {
                b.iter(|| {
                    with_jobs(1, || {
                        black_box(pscm_train::fit::two_stage::fit(&train, 1, 1, cfg, &|_| {}))
                            .expect("training")
                    })
                })
            },
        );
    }
    g.finish();
}

/// One epoch of refinement (a gradient step on all 10 training trajectories of the synthetic
/// system, then the training loss) of the paper's model, on 1 and on 2 threads.
fn refinement_epoch(c: &mut Criterion) {
    let ds = synth::generate(&SynthConfig {
        trajectories: 10,
        steps: 100,
        seed: 1,
        ..Default::default()
    });
    let train: Vec<&Trajectory> = ds.trajectories.iter().collect();
    let model = pscm_train::fit::two_stage::fit(&train, 1, 1, &Config::default(), &|_| {})
        .expect("training");
    let cfg = pscm_train::fit::config::RefineConfig::default();
    let mut g = c.benchmark_group("refine");
    g.sample_size(10);
    for jobs in [1usize, 2] {
        g.bench_function(BenchmarkId::new("epoch_jobs", jobs), |b| {
            b.iter_batched(
                || RefineRun::new(&model, &train, &[], &cfg).expect("a refinement"),
                |mut run| {
                    with_jobs(jobs, || run.run_to(1, &|_, _, _| ControlFlow::Continue(())));
                    run
                },
                BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

/// Multiply-add throughput of this machine for code built like ours (x86-64 baseline, no
/// `target-cpu`): 16 independent chains `acc = acc·x + y` in f64 and f32, enough to hide the
/// latency, so the loop runs at the issue rate of the vector units the baseline target uses.
fn peak(c: &mut Criterion) {
    const CHAINS: usize = 16;
    const ITERS: usize = 100_000;
    let mut g = c.benchmark_group("peak");
    g.throughput(Throughput::Elements((CHAINS * ITERS) as u64));
    g.bench_function("f64_mul_add", |b| {
        b.iter(|| {
            let mut acc = [1.0f64; CHAINS];
            let (x, y) = (black_box(0.999_999f64), black_box(1e-7f64));
            for _ in 0..ITERS {
                for a in acc.iter_mut() {
                    *a = *a * x + y;
                }
            }
            black_box(acc)
        })
    });
    g.bench_function("f32_mul_add", |b| {
        b.iter(|| {
            let mut acc = [1.0f32; CHAINS * 2];
            let (x, y) = (black_box(0.999_99f32), black_box(1e-6f32));
            for _ in 0..ITERS / 2 {
                for a in acc.iter_mut() {
                    *a = *a * x + y;
                }
            }
            black_box(acc)
        })
    });
    g.finish();
}

/// The random features' sine and cosine: libm's `sincos` one call a pair (what the fit used)
/// against the batch form of `fit::trig`, over 4,096 arguments of a feature's range.
fn sin_cos(c: &mut Criterion) {
    use pscm_train::fit::trig::scaled_sin_cos;
    let x: Vec<f64> = (0..4096)
        .map(|i| ((i * 7919) % 4096) as f64 * 0.01 - 20.0)
        .collect();
    let (mut s, mut co) = (vec![0.0; x.len()], vec![0.0; x.len()]);
    let mut g = c.benchmark_group("sin_cos");
    g.throughput(Throughput::Elements(x.len() as u64));
    g.bench_function("libm", |b| {
        b.iter(|| {
            for ((&x, s), co) in black_box(&x).iter().zip(s.iter_mut()).zip(co.iter_mut()) {
                let (sx, cx) = pscm_core::Real::sin_cos(x);
                *s = 0.5 * sx;
                *co = 0.5 * cx;
            }
            black_box((&s, &co));
        })
    });
    g.bench_function("batch", |b| {
        b.iter(|| {
            scaled_sin_cos(black_box(&x), 0.5, &mut s, &mut co);
            black_box((&s, &co));
        })
    });
    g.finish();
}

criterion_group!(
    benches,
    peak,
    sin_cos,
    paper_setting,
    refinement_epoch,
    training_time_vs_n
);
criterion_main!(benches);
