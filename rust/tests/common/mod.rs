//! Models shared by the integration tests.

// Each test binary compiles this module and uses a part of it.
#![allow(dead_code)]

use koopfast::{Activation, Dense, KoopmanModel, Lifting, Mlp};

/// A linear model (no lifting) of 2 states and 1 input: x⁺ = K x + B u.
pub fn linear(k: &[f64], b: &[f64]) -> KoopmanModel {
    KoopmanModel::new(
        Lifting::Linear,
        k,
        &[2, 2],
        b,
        &[2, 1],
        &[0.0; 2],
        &[0.0; 2],
        &[1.0; 2],
    )
    .unwrap()
}

/// An RLDK model of 2 states and 1 input, lifted by a small tanh MLP to 5 states.
pub fn rldk() -> KoopmanModel {
    let w1: Vec<f64> = (0..16).map(|i| (f64::from(i) * 0.7).sin()).collect();
    let w2: Vec<f64> = (0..24).map(|i| (f64::from(i) * 0.3).cos() * 0.3).collect();
    let psi = Mlp::new(
        "encoder",
        vec![
            Dense::new("l0", &w1, &[8, 2], &[0.1; 8]).unwrap(),
            Dense::new("l1", &w2, &[3, 8], &[0.0; 3]).unwrap(),
        ],
        Activation::Tanh,
    )
    .unwrap();
    let (k, b) = rldk_matrices();
    let p = RLDK_LIFTED;
    KoopmanModel::new(
        Lifting::Rldk {
            psi: vec![psi],
            fixed: None,
        },
        &k,
        &[p, p],
        &b,
        &[p, 1],
        &[0.0; 2],
        &[0.0; 2],
        &[1.0; 2],
    )
    .unwrap()
}

/// The lifted size of [`rldk`].
pub const RLDK_LIFTED: usize = 5;

/// [`rldk`]'s K `(5, 5)` and B `(5, 1)`, C order.
pub fn rldk_matrices() -> (Vec<f64>, Vec<f64>) {
    let p = RLDK_LIFTED;
    let k = (0..p * p)
        .map(|i| {
            if i % (p + 1) == 0 {
                0.98
            } else {
                0.01 * ((i as f64).sin())
            }
        })
        .collect();
    let b = (0..p).map(|i| 0.01 * (i as f64 + 1.0)).collect();
    (k, b)
}
