//! Criterion benches of the rollout engine: the lifting of a batch of states (a Fourier dictionary
//! and the default RLDK), corrected rollouts of Fourier dictionaries, and rollout with per-step correction and the LQR-style
//! closed loop on the true pendulum, 1000 steps, batch 1 (per-step latency) and 10,000, for the
//! paper-size network (2→6×8 SELU→2) and a 64-wide one (2→64→64→30, tanh). Fixed pseudo-random
//! weights: speed does not depend on what they learned.
use std::hint::black_box;

mod common;

use common::{model, Xorshift};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use koopfast::{
    closed_loop_plant, lift, rollout, Activation, Dictionary, KoopmanModel, Lifting,
    LinearFeedback, Pendulum, PlantOptions, RolloutOptions,
};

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

/// An EDMDc model on `n_features` random Fourier features of the state, K = I.
fn fourier_edmdc(n_features: usize, rng: &mut Xorshift) -> KoopmanModel {
    let weight: Vec<f64> = (0..n_features * 2).map(|_| rng.next()).collect();
    let phase: Vec<f64> = (0..n_features).map(|_| 3.0 * rng.next()).collect();
    let features = Dictionary::fourier(&weight, &[n_features, 2], &phase).unwrap();
    let p = 2 + n_features;
    let mut k = vec![0.0; p * p];
    (0..p).for_each(|i| k[i * p + i] = 1.0);
    KoopmanModel::new(
        Lifting::Edmdc { features },
        &k,
        &[p, p],
        &vec![0.0; p],
        &[p, 1],
        &[0.0, 0.0],
        &[0.0, 0.0],
        &[1.0, 1.0],
    )
    .unwrap()
}

/// Φ of 10,000 states on one thread: the fitting of every fixed dictionary lifts each training state
/// this way, so its cost is that of the least-squares baselines' normal equations.
fn bench_lift(c: &mut Criterion) {
    let batch = 10_000;
    let mut rng = Xorshift(7);
    let x: Vec<f64> = (0..batch * 2).map(|_| 2.0 * rng.next()).collect();
    let mut group = c.benchmark_group("lift_10000_states");
    group.sample_size(20);
    group.throughput(Throughput::Elements(batch as u64));
    for n_features in [50usize, 200] {
        let model = fourier_edmdc(n_features, &mut rng);
        group.bench_with_input(
            BenchmarkId::new("fourier", n_features),
            &n_features,
            |bench, _| bench.iter(|| lift(&model, black_box(&x), &[batch, 2], Some(1)).unwrap()),
        );
    }
    let rldk = model(&[64, 64], 16, Activation::Tanh, 2);
    group.bench_function("default_two_members", |bench| {
        bench.iter(|| lift(&rldk, black_box(&x), &[batch, 2], Some(1)).unwrap());
    });
    group.finish();
}

/// Corrected rollouts of wide fixed dictionaries, 256 starts x 200 steps on one thread: what the
/// evaluation of every tuned EDMDc runs on its test starts.
fn bench_dictionary_rollouts(c: &mut Criterion) {
    let (batch, n_steps) = (256usize, 200usize);
    let mut rng = Xorshift(11);
    let x0: Vec<f64> = (0..batch * 2).map(|_| 2.0 * rng.next()).collect();
    let u: Vec<f64> = (0..batch * n_steps).map(|_| rng.next()).collect();
    let mut group = c.benchmark_group("fourier_256x200_steps");
    group.sample_size(10);
    group.throughput(Throughput::Elements((batch * n_steps) as u64));
    let opts = RolloutOptions {
        correct: true,
        return_lifted: false,
        threads: Some(1),
    };
    for n_features in [50usize, 200] {
        let model = fourier_edmdc(n_features, &mut rng);
        group.bench_with_input(
            BenchmarkId::new("rollout_corrected", n_features),
            &n_features,
            |bench, _| {
                bench.iter(|| {
                    let (x0, u) = (black_box(&x0), black_box(&u));
                    rollout(&model, x0, &[batch, 2], u, &[batch, n_steps, 1], &opts).unwrap()
                });
            },
        );
    }
    group.finish();
}

criterion_group!(
    benches,
    bench_rollouts,
    bench_lift,
    bench_dictionary_rollouts
);
criterion_main!(benches);
