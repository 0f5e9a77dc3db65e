//! Criterion benches of the simulation kernel: throughput in trajectory-steps per second for the
//! paper's pendulum (200 steps, process noise), batch swept over 1, 64, 4096 and 8000.
use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use koopfast::{simulate, Pendulum, PlantOptions, VanDerPol};

/// Deterministic inputs in the paper's ranges without pulling a RNG into the bench.
fn inputs(batch: usize, n_steps: usize) -> (Vec<f64>, Vec<f64>) {
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let x0 = (0..batch * 2).map(|_| 2.0 * next()).collect();
    let u = (0..batch * n_steps).map(|_| next()).collect();
    (x0, u)
}

fn bench_simulate(c: &mut Criterion) {
    let n_steps = 200;
    let mut group = c.benchmark_group("simulate_pendulum_noisy");
    group.sample_size(20);
    let pendulum = Pendulum::default();
    let opts = PlantOptions {
        process_noise_var: vec![1e-3],
        seed: 7,
        ..PlantOptions::new(0.01)
    };
    for batch in [1usize, 64, 4096, 8000] {
        let (x0, u) = inputs(batch, n_steps);
        group.throughput(Throughput::Elements((batch * n_steps) as u64));
        group.bench_with_input(BenchmarkId::from_parameter(batch), &batch, |b, &batch| {
            b.iter(|| {
                simulate(
                    &pendulum,
                    black_box(&x0),
                    &[batch, 2],
                    black_box(&u),
                    &[batch, n_steps, 1],
                    &opts,
                )
            });
        });
    }
    group.finish();

    let mut group = c.benchmark_group("simulate_noise_free");
    group.sample_size(20);
    let (x0, u) = inputs(8000, n_steps);
    let clean = PlantOptions::new(0.01);
    group.throughput(Throughput::Elements((8000 * n_steps) as u64));
    group.bench_function("pendulum/8000", |b| {
        b.iter(|| {
            simulate(
                &pendulum,
                black_box(&x0),
                &[8000, 2],
                black_box(&u),
                &[8000, n_steps, 1],
                &clean,
            )
        });
    });
    let vdp = VanDerPol::new(1.0).unwrap();
    group.bench_function("van_der_pol/8000", |b| {
        b.iter(|| {
            simulate(
                &vdp,
                black_box(&x0),
                &[8000, 2],
                black_box(&u),
                &[8000, n_steps, 1],
                &clean,
            )
        });
    });
    group.finish();
}

criterion_group!(benches, bench_simulate);
criterion_main!(benches);
