//! Criterion benches of the rollout engine: rollout with per-step correction and the LQR-style
//! closed loop on the true pendulum, 1000 steps, batch 1 (per-step latency) and 10,000, for the
//! paper-size network (2→6×8 SELU→2) and a 64-wide one (2→64→64→30, tanh). Fixed pseudo-random
//! weights: speed does not depend on what they learned.
use std::hint::black_box;

mod common;

use common::Xorshift;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use koopfast::{
    closed_loop_plant, rollout, Activation, Dense, KoopmanModel, Lifting, LinearFeedback, Mlp,
    Pendulum, PlantOptions, RolloutOptions,
};

/// An RLDK of `members` random networks 2 → hidden → n_observables (each), with a pendulum-like K.
fn model(
    hidden: &[usize],
    n_observables: usize,
    activation: Activation,
    members: usize,
) -> KoopmanModel {
    let mut rng = Xorshift(0x9E37_79B9_7F4A_7C15);
    let mut sizes = vec![2];
    sizes.extend_from_slice(hidden);
    sizes.push(n_observables);
    let psi: Vec<Mlp> = (0..members)
        .map(|_| {
            let layers = sizes
                .windows(2)
                .map(|w| {
                    let weight: Vec<f64> = (0..w[0] * w[1])
                        .map(|_| rng.next() / (w[0] as f64).sqrt())
                        .collect();
                    let bias: Vec<f64> = (0..w[1]).map(|_| 0.1 * rng.next()).collect();
                    Dense::new("layer", &weight, &[w[1], w[0]], &bias).unwrap()
                })
                .collect();
            Mlp::new("encoder", layers, activation).unwrap()
        })
        .collect();
    let p = 2 + n_observables * members;
    let mut k = vec![0.0; p * p];
    for i in 0..p {
        for j in 0..p {
            k[i * p + j] = if i == j { 0.95 } else { 0.01 * rng.next() };
        }
    }
    let (dt, g_over_l) = (0.01, 9.81 / 5.0);
    k[..2].copy_from_slice(&[1.0, dt]);
    k[p..p + 2].copy_from_slice(&[-g_over_l * dt, 1.0]);
    let mut b = vec![0.0; p];
    b[1] = dt;
    KoopmanModel::new(
        Lifting::Rldk { psi },
        &k,
        &[p, p],
        &b,
        &[p, 1],
        &[0.0, 0.0],
        &[0.0, 0.0],
        &[1.0, 1.0],
    )
    .unwrap()
}

fn bench_rollouts(c: &mut Criterion) {
    let n_steps = 1000;
    let models = [
        ("paper_size", model(&[6; 8], 2, Activation::Selu, 1)),
        ("wide_64", model(&[64, 64], 30, Activation::Tanh, 1)),
        (
            "default_one_network",
            model(&[64, 64], 16, Activation::Tanh, 1),
        ),
        (
            "default_two_members",
            model(&[64, 64], 16, Activation::Tanh, 2),
        ),
    ];
    for (name, model) in &models {
        let p = model.n_lifted();
        let mut gain = vec![0.0; p];
        gain[..2].copy_from_slice(&[3.0, 2.5]);
        let feedback = LinearFeedback::new(
            model,
            &gain,
            &[1, p],
            &[0.0, 0.0],
            &[0.0],
            Some(&[-5.0]),
            Some(&[5.0]),
        )
        .unwrap();
        let mut group = c.benchmark_group(format!("{name}_1000_steps"));
        group.sample_size(10);
        for batch in [1usize, 10_000] {
            let mut rng = Xorshift(42);
            let x0: Vec<f64> = (0..batch * 2).map(|_| rng.next()).collect();
            let u: Vec<f64> = (0..batch * n_steps).map(|_| rng.next()).collect();
            let threads = if batch == 1 { Some(1) } else { None };
            group.throughput(Throughput::Elements((batch * n_steps) as u64));
            let opts = RolloutOptions {
                correct: true,
                return_lifted: false,
                threads,
            };
            group.bench_with_input(
                BenchmarkId::new("rollout_corrected", batch),
                &batch,
                |bench, &batch| {
                    bench.iter(|| {
                        rollout(
                            model,
                            black_box(&x0),
                            &[batch, 2],
                            black_box(&u),
                            &[batch, n_steps, 1],
                            &opts,
                        )
                        .unwrap()
                    });
                },
            );
            let plant = PlantOptions {
                dt: 0.01,
                process_noise_var: vec![],
                measurement_noise_var: vec![],
                seed: 0,
                threads,
            };
            group.bench_with_input(
                BenchmarkId::new("closed_loop_plant", batch),
                &batch,
                |bench, &batch| {
                    bench.iter(|| {
                        closed_loop_plant(
                            model,
                            &feedback,
                            &Pendulum::default(),
                            black_box(&x0),
                            &[batch, 2],
                            n_steps,
                            &plant,
                        )
                        .unwrap()
                    });
                },
            );
        }
        group.finish();
    }
}

criterion_group!(benches, bench_rollouts);
criterion_main!(benches);
