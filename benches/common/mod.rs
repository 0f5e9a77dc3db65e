//! What the Rust benches share: a small deterministic generator for their fixed random weights, and
//! the RLDK models they run.

use koopfast::{Activation, Dense, KoopmanModel, Lifting, Mlp};

/// Xorshift64; speed does not depend on what the weights are, only that every run gets the same.
pub struct Xorshift(pub u64);

impl Xorshift {
    /// Uniform in [−1, 1).
    pub fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

/// An RLDK of `members` random networks 2 → hidden → n_observables (each), with a pendulum-like K.
pub fn model(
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
        Lifting::Rldk { psi, fixed: None },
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
