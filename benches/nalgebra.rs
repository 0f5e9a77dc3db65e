//! Would nalgebra help the small-batch path? One trajectory of the 64-wide RLDK (2→64→64→30,
//! tanh) rolled out 1000 steps with per-step correction: koopfast's engine against the same
//! computation written with nalgebra matrices (`DMatrix · DVector`, `f64::tanh`). Both get the
//! same weights and are checked to agree first.
use std::hint::black_box;

#[allow(dead_code)] // it uses the generator, not the shared model
mod common;

use common::Xorshift;
use criterion::{criterion_group, criterion_main, Criterion};
use koopfast::{rollout, Activation, Dense, KoopmanModel, Lifting, Mlp, RolloutOptions};
use nalgebra::{DMatrix, DVector};

/// Row-major weights (out, in) and biases of each layer, and K (p, p), B (p, 1).
struct Weights {
    layers: Vec<(Vec<f64>, usize, usize, Vec<f64>)>,
    k: Vec<f64>,
    b: Vec<f64>,
    p: usize,
}

fn weights() -> Weights {
    let mut rng = Xorshift(0x9E37_79B9_7F4A_7C15);
    let sizes = [2, 64, 64, 30];
    let layers = sizes
        .windows(2)
        .map(|w| {
            let weight = (0..w[0] * w[1])
                .map(|_| rng.next() / (w[0] as f64).sqrt())
                .collect();
            let bias = (0..w[1]).map(|_| 0.1 * rng.next()).collect();
            (weight, w[1], w[0], bias)
        })
        .collect();
    let p = 32;
    let mut k: Vec<f64> = (0..p * p)
        .map(|i| {
            if i % (p + 1) == 0 {
                0.95
            } else {
                0.01 * rng.next()
            }
        })
        .collect();
    k[..2].copy_from_slice(&[1.0, 0.01]);
    k[p..p + 2].copy_from_slice(&[-9.81 / 5.0 * 0.01, 1.0]);
    let mut b = vec![0.0; p];
    b[1] = 0.01;
    Weights { layers, k, b, p }
}

fn koopfast_model(w: &Weights) -> KoopmanModel {
    let layers = w
        .layers
        .iter()
        .map(|(weight, out, inp, bias)| Dense::new("layer", weight, &[*out, *inp], bias).unwrap())
        .collect();
    let psi = vec![Mlp::new("encoder", layers, Activation::Tanh).unwrap()];
    let (k, b, p) = (&w.k, &w.b, w.p);
    KoopmanModel::new(
        Lifting::Rldk { psi, fixed: None },
        k,
        &[p, p],
        b,
        &[p, 1],
        &[0.0; 2],
        &[0.0; 2],
        &[1.0; 2],
    )
    .unwrap()
}

/// The corrected rollout of one trajectory with nalgebra.
struct Nalgebra {
    layers: Vec<(DMatrix<f64>, DVector<f64>)>,
    k: DMatrix<f64>,
    b: DVector<f64>,
    psi0: DVector<f64>,
}

impl Nalgebra {
    fn new(w: &Weights) -> Self {
        let layers = w
            .layers
            .iter()
            .map(|(weight, out, inp, bias)| {
                (
                    DMatrix::from_row_slice(*out, *inp, weight),
                    DVector::from_column_slice(bias),
                )
            })
            .collect();
        let mut this = Self {
            layers,
            k: DMatrix::from_row_slice(w.p, w.p, &w.k),
            b: DVector::from_column_slice(&w.b),
            psi0: DVector::zeros(0),
        };
        this.psi0 = this.psi(&DVector::zeros(2));
        this
    }

    fn psi(&self, x: &DVector<f64>) -> DVector<f64> {
        let last = self.layers.len() - 1;
        let mut v = x.clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            v = w * v + b;
            if i < last {
                v.apply(|e| *e = e.tanh());
            }
        }
        v
    }

    fn rollout(&self, x0: &[f64], u: &[f64]) -> Vec<f64> {
        let mut x = DVector::from_column_slice(x0);
        let mut out = x0.to_vec();
        for uk in u {
            let z = DVector::from_iterator(
                2 + self.psi0.len(),
                x.iter()
                    .copied()
                    .chain((self.psi(&x) - &self.psi0).iter().copied()),
            );
            let next = &self.k * z + &self.b * *uk;
            x = next.rows(0, 2).into_owned();
            out.extend(x.iter());
        }
        out
    }
}

fn bench(c: &mut Criterion) {
    let w = weights();
    let (model, nalg) = (koopfast_model(&w), Nalgebra::new(&w));
    let n_steps = 1000;
    let x0 = [1.0, 0.0];
    let u: Vec<f64> = (0..n_steps).map(|k| (k as f64 * 0.01).sin()).collect();
    let opts = RolloutOptions {
        correct: true,
        ..Default::default()
    };
    let ours = rollout(&model, &x0, &[1, 2], &u, &[1, n_steps, 1], &opts)
        .unwrap()
        .states;
    let theirs = nalg.rollout(&x0, &u);
    let gap = ours
        .iter()
        .zip(&theirs)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(gap < 1e-9, "the two rollouts differ by {gap}");
    let mut group = c.benchmark_group("one_trajectory_64_wide_1000_steps");
    group.bench_function("koopfast", |bench| {
        bench.iter(|| {
            rollout(
                &model,
                black_box(&x0),
                &[1, 2],
                black_box(&u),
                &[1, n_steps, 1],
                &opts,
            )
            .unwrap()
        });
    });
    group.bench_function("nalgebra", |bench| {
        bench.iter(|| nalg.rollout(black_box(&x0), black_box(&u)));
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
