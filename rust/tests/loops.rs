//! The crate's loops through its public API: rollouts, closed loops on the plant, scoring and
//! feedback laws (what sits on top of every module, so it lives outside them).

mod common;

use common::{linear, rldk};
use koopfast::{
    closed_loop_plant, lift, rollout, score, simulate, Dictionary, KoopmanModel, Lifting,
    LinearFeedback, Pendulum, PlantOptions, Rollout, RolloutOptions, Scoring,
};

fn inputs(batch: usize, steps: usize) -> (Vec<f64>, Vec<f64>) {
    let x0 = (0..batch * 2).map(|i| ((i as f64) * 0.37).sin()).collect();
    let u = (0..batch * steps)
        .map(|i| ((i as f64) * 0.11).cos())
        .collect();
    (x0, u)
}

#[test]
fn a_linear_model_iterates_k_and_b() {
    let model = linear(&[0.9, 0.1, -0.2, 0.95], &[0.0, 0.5]);
    let (x0, u) = inputs(3, 20);
    for correct in [false, true] {
        let out = rollout(
            &model,
            &x0,
            &[3, 2],
            &u,
            &[3, 20, 1],
            &RolloutOptions {
                correct,
                ..Default::default()
            },
        )
        .unwrap();
        for t in 0..3 {
            let mut x = [x0[2 * t], x0[2 * t + 1]];
            for k in 0..20 {
                let uk = u[t * 20 + k];
                x = [
                    0.9 * x[0] + 0.1 * x[1],
                    -0.2 * x[0] + 0.95 * x[1] + 0.5 * uk,
                ];
                let got = &out.states[(t * 21 + k + 1) * 2..][..2];
                assert!((got[0] - x[0]).abs() < 1e-14 && (got[1] - x[1]).abs() < 1e-14);
            }
        }
    }
}

/// z⁺ = K z + B u + c: an offset model's rollouts add c every step, in both rollout kinds, and a
/// bad c is refused by name.
#[test]
fn the_offset_enters_every_step() {
    let (k, b, c) = ([0.9, 0.1, -0.2, 0.8], [0.5, -1.0], [0.3, -0.7]);
    let model = linear(&k, &b).with_offset(&c).unwrap();
    assert_eq!(model.offset(), &c);
    let (x0, u) = ([1.0, -2.0], [0.4, -0.1, 0.25]);
    for correct in [false, true] {
        let opts = RolloutOptions {
            correct,
            ..Default::default()
        };
        let out = rollout(&model, &x0, &[1, 2], &u, &[1, 3, 1], &opts).unwrap();
        let mut x = x0;
        for (step, uk) in u.iter().enumerate() {
            x = [
                k[0] * x[0] + k[1] * x[1] + b[0] * uk + c[0],
                k[2] * x[0] + k[3] * x[1] + b[1] * uk + c[1],
            ];
            let got = &out.states[(step + 1) * 2..][..2];
            assert!((got[0] - x[0]).abs() < 1e-14 && (got[1] - x[1]).abs() < 1e-14);
        }
    }
    for bad in [&[1.0][..], &[1.0, f64::NAN][..]] {
        let err = linear(&k, &b).with_offset(bad).unwrap_err().to_string();
        assert!(
            err.starts_with("c: expected shape") || err.starts_with("c holds a non-finite"),
            "{err}"
        );
    }
}

#[test]
fn results_do_not_depend_on_threads_or_blocks() {
    let model = rldk();
    let (x0, u) = inputs(70, 50);
    let run = |batch: usize, threads| {
        rollout(
            &model,
            &x0[..batch * 2],
            &[batch, 2],
            &u[..batch * 50],
            &[batch, 50, 1],
            &RolloutOptions {
                correct: true,
                return_lifted: true,
                threads,
            },
        )
        .unwrap()
    };
    let (one, two, small) = (run(70, Some(1)), run(70, Some(2)), run(5, None));
    assert_eq!(one, two);
    assert_eq!(&small.states[..], &one.states[..small.states.len()]);
    assert_eq!(&small.lifted[..], &one.lifted[..small.lifted.len()]);
}

#[test]
fn divergence_is_reported_per_trajectory() {
    let model = linear(&[1e200, 0.0, 0.0, 0.5], &[0.0, 1.0]);
    let mut x0 = vec![0.0; 80];
    x0[10] = 1.0; // trajectory 5 overflows at step 2
    let u = vec![0.0; 40 * 5];
    let out = rollout(
        &model,
        &x0,
        &[40, 2],
        &u,
        &[40, 5, 1],
        &RolloutOptions::default(),
    )
    .unwrap();
    assert_eq!(out.diverged_step[5], Some(2));
    assert!(out
        .diverged_step
        .iter()
        .enumerate()
        .all(|(i, d)| i == 5 || d.is_none()));
    assert!(out.states[5 * 12 + 4..6 * 12].iter().all(|v| v.is_nan()));
    assert!(out.states[..5 * 12].iter().all(|v| v.is_finite()));
}

#[test]
fn zero_feedback_on_the_plant_is_the_plain_simulation() {
    let model = rldk();
    let sys = Pendulum::default();
    let feedback =
        LinearFeedback::new(&model, &[0.0; 5], &[1, 5], &[0.0; 2], &[0.0], None, None).unwrap();
    let (x0, _) = inputs(40, 0);
    let opts = PlantOptions {
        dt: 0.01,
        process_noise_var: vec![1e-4],
        measurement_noise_var: vec![],
        seed: 3,
        threads: None,
    };
    let looped = closed_loop_plant(&model, &feedback, &sys, &x0, &[40, 2], 100, &opts).unwrap();
    let plain = simulate(&sys, &x0, &[40, 2], &vec![0.0; 4000], &[40, 100, 1], &opts).unwrap();
    assert_eq!(looped.states, plain.states);
    assert!(looped.inputs.iter().all(|u| *u == 0.0));
}

#[test]
fn scores_count_cost_and_settling() {
    let result = Rollout {
        states: vec![1.0, 0.0, 0.5, 0.0, 0.01, 0.0, 0.02, 0.0],
        lifted: vec![],
        inputs: vec![2.0, 1.0, 0.0],
        diverged_step: vec![None],
        solver_failures: vec![0],
        batch: 1,
        n_steps: 3,
    };
    let scoring = Scoring {
        state_weight: vec![1.0, 0.0, 0.0, 1.0],
        input_weight: vec![1.0],
        x_ref: vec![0.0; 2],
        u_ref: vec![0.0],
        settle_tol: 0.05,
    };
    let s = score(&result, 2, 1, &scoring, None).unwrap();
    assert_eq!(s.settled_step, vec![Some(2)]);
    assert!((s.cost[0] - (1.0 + 0.25 + 0.0001 + 4.0 + 1.0)).abs() < 1e-15);
    let bad = Scoring {
        settle_tol: 0.0,
        ..scoring
    };
    assert!(score(&result, 2, 1, &bad, None)
        .unwrap_err()
        .to_string()
        .contains("settle_tol"));
}

#[test]
fn bad_feedback_is_named() {
    let model = rldk();
    let err =
        LinearFeedback::new(&model, &[0.0; 4], &[1, 4], &[0.0; 2], &[0.0], None, None).unwrap_err();
    assert!(err.to_string().starts_with("gain: expected shape"), "{err}");
    let err = LinearFeedback::new(
        &model,
        &[0.0; 5],
        &[1, 5],
        &[0.0; 2],
        &[0.0],
        Some(&[1.0]),
        Some(&[-1.0]),
    )
    .unwrap_err();
    assert!(err.to_string().contains("exceeds u_max"), "{err}");
    let err = LinearFeedback::new(
        &model,
        &[0.0; 5],
        &[1, 5],
        &[f64::NAN, 0.0],
        &[0.0],
        None,
        None,
    )
    .unwrap_err();
    assert!(err.to_string().starts_with("x_ref"), "{err}");
}

/// An EDMDc model on three random Fourier features, one of whose frequencies puts some states
/// beyond the fast sine's range (so a block mixes the vector path and libm's fallback).
fn fourier_edmdc() -> KoopmanModel {
    let features = Dictionary::fourier(
        &[0.7, -1.3, 2.0e6, 0.5, 0.4, 0.9],
        &[3, 2],
        &[0.3, 1.1, 2.9],
    )
    .unwrap();
    let p = 5;
    let k: Vec<f64> = (0..p * p)
        .map(|i| if i % (p + 1) == 0 { 0.99 } else { 0.0 })
        .collect();
    KoopmanModel::new(
        Lifting::Edmdc { features },
        &k,
        &[p, p],
        &[0.01; 5],
        &[p, 1],
        &[0.0; 2],
        &[0.0; 2],
        &[1.0; 2],
    )
    .unwrap()
}

#[test]
fn lift_is_the_rollouts_first_lifted_state_for_any_batch_and_threads() {
    for model in [fourier_edmdc(), rldk()] {
        let p = model.n_lifted();
        for batch in [3usize, 45] {
            let x: Vec<f64> = (0..batch * 2)
                .map(|i| (i as f64 * 0.37).sin() * 2.0)
                .collect();
            let opts = RolloutOptions {
                correct: true,
                return_lifted: true,
                threads: Some(1),
            };
            let first = rollout(&model, &x, &[batch, 2], &[], &[batch, 0, 1], &opts).unwrap();
            for threads in [Some(1), Some(2)] {
                let z = lift(&model, &x, &[batch, 2], threads).unwrap();
                assert_eq!(z, first.lifted, "batch {batch}, threads {threads:?}");
            }
            // The same bits as each state lifted alone (one-by-one path).
            let z = lift(&model, &x, &[batch, 2], None).unwrap();
            for t in 0..batch {
                let alone = lift(&model, &x[2 * t..2 * t + 2], &[1, 2], None).unwrap();
                assert_eq!(alone, z[t * p..(t + 1) * p], "state {t}");
            }
        }
    }
    let err = lift(&rldk(), &[0.0, f64::NAN], &[1, 2], None).unwrap_err();
    assert!(err.to_string().contains('x'), "{err}");
    assert!(lift(&rldk(), &[0.0; 3], &[1, 3], None).is_err());
    assert!(lift(&rldk(), &[], &[0, 2], None).unwrap().is_empty());
}

#[test]
fn a_corrected_rollout_predicts_the_same_bits_whether_or_not_it_returns_the_lifted_states() {
    // Without the lifted states a corrected rollout advances only K's state rows; with them, all
    // of K. The states must not tell the two apart.
    for model in [fourier_edmdc(), rldk()] {
        for batch in [3usize, 45] {
            let (x0, u) = inputs(batch, 30);
            let run = |return_lifted| {
                let opts = RolloutOptions {
                    correct: true,
                    return_lifted,
                    threads: Some(1),
                };
                rollout(&model, &x0, &[batch, 2], &u, &[batch, 30, 1], &opts).unwrap()
            };
            let (with, without) = (run(true), run(false));
            assert!(without.lifted.is_empty());
            assert_eq!(with.states, without.states, "batch {batch}");
            assert_eq!(with.diverged_step, without.diverged_step, "batch {batch}");
        }
    }
}
