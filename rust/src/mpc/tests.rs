//! The MPC's unit tests: the condensing, the QP's plans against references, the time-varying
//! predictors against the fixed one, the plant's Jacobian.

use nalgebra::{DMatrix, DVector};

use super::*;
use crate::error::Error;
use crate::koopman::{KoopmanModel, Lifting};
use crate::layers::{Activation, Dense, Mlp};
use crate::systems::{AnySystem, Duffing};

fn settings(horizon: usize, q: usize, m: usize) -> MpcSettings {
    let eye = |k: usize| DMatrix::<f64>::identity(k, k).as_slice().to_vec();
    MpcSettings {
        horizon,
        q: eye(q),
        r: eye(m).iter().map(|v| 0.5 * v).collect(),
        terminal: eye(q),
        u_ref: vec![0.0; m],
        u_path: None,
        u_min: None,
        u_max: None,
        du_max: None,
        y_min: None,
        y_max: None,
        slack_weight: 1e4,
        max_iterations: 500,
    }
}

fn row_major(m: &DMatrix<f64>) -> Vec<f64> {
    m.transpose().as_slice().to_vec()
}

/// A damped oscillator with a drift and two outputs.
fn predictor() -> Predictor {
    let a = DMatrix::from_row_slice(3, 3, &[1.0, 0.1, 0.0, -0.2, 0.97, 0.05, 0.0, 0.0, 0.9]);
    let b = DMatrix::from_row_slice(3, 1, &[0.0, 0.1, 0.05]);
    let c = DMatrix::from_row_slice(2, 3, &[1.0, 0.0, 0.0, 0.0, 0.5, 1.0]);
    Predictor {
        a: row_major(&a),
        b: row_major(&b),
        c: vec![0.01, -0.02, 0.0],
        output: row_major(&c),
        output_offset: vec![0.3, -0.1],
        sizes: (3, 1, 2),
        state: PredictorState::Measured,
    }
}

#[test]
fn the_condensed_prediction_is_the_simulated_one() {
    let pr = predictor();
    let mpc = CondensedMpc::new(
        pr.clone(),
        settings(7, 2, 1),
        Reference::Fixed(vec![0.0; 2]),
    )
    .unwrap();
    let (a, b, c) = (
        DMatrix::from_row_slice(3, 3, &pr.a),
        DMatrix::from_row_slice(3, 1, &pr.b),
        DMatrix::from_row_slice(2, 3, &pr.output),
    );
    let u = DVector::from_fn(7, |k, _| (k as f64 * 0.7).sin());
    let z0 = [0.4, -0.3, 0.2];
    let want_all = mpc.predicted_outputs(&z0, &u);
    let mut z = DVector::from_column_slice(&z0);
    for k in 0..7 {
        z = &a * &z + &b * u[k] + DVector::from_column_slice(&pr.c);
        let y = &c * &z + DVector::from_column_slice(&pr.output_offset);
        assert!((y - want_all.rows(2 * k, 2)).amax() < 1e-13, "step {k}");
    }
}

#[test]
fn without_bounds_and_with_the_riccati_terminal_weight_it_is_lqr() {
    // Output = state, no drift: the first input of every horizon is the LQR input −G z₀.
    let mut pr = predictor();
    pr.output = row_major(&DMatrix::identity(3, 3));
    pr.output_offset = vec![0.0; 3];
    pr.c = vec![0.0; 3];
    pr.sizes = (3, 1, 3);
    let (a, b) = (
        DMatrix::from_row_slice(3, 3, &pr.a),
        DMatrix::from_row_slice(3, 1, &pr.b),
    );
    let (q, r) = (
        DMatrix::<f64>::identity(3, 3),
        DMatrix::from_element(1, 1, 0.5),
    );
    let mut p = q.clone();
    for _ in 0..20_000 {
        let gain = (&r + b.transpose() * &p * &b).try_inverse().unwrap() * b.transpose() * &p * &a;
        p = &q + a.transpose() * &p * &a - a.transpose() * &p * &b * &gain;
    }
    let gain = (&r + b.transpose() * &p * &b).try_inverse().unwrap() * b.transpose() * &p * &a;
    for horizon in [1, 5, 30] {
        let mut s = settings(horizon, 3, 1);
        s.terminal = row_major(&p);
        let mpc = CondensedMpc::new(pr.clone(), s, Reference::Fixed(vec![0.0; 3])).unwrap();
        let z0 = [0.5, -0.2, 0.1];
        let (plan, active) = mpc.plan(&z0, 0, &[0.0], &[]).unwrap();
        let want = -(&gain * DVector::from_column_slice(&z0))[0];
        assert!(
            (plan[0] - want).abs() < 1e-9,
            "horizon {horizon}: {} against {want}",
            plan[0]
        );
        assert!(active.is_empty());
    }
}

#[test]
fn input_rate_and_soft_output_bounds_hold() {
    let mut s = settings(10, 2, 1);
    s.u_min = Some(vec![-0.2]);
    s.u_max = Some(vec![0.3]);
    s.du_max = Some(vec![0.05]);
    // An output bound the inputs cannot keep at once: the slack takes the rest, no failure.
    s.y_min = Some(vec![-0.05, f64::NEG_INFINITY]);
    s.y_max = Some(vec![0.05, f64::INFINITY]);
    let mpc = CondensedMpc::new(predictor(), s, Reference::Fixed(vec![1.0, 0.0])).unwrap();
    let (plan, _) = mpc.plan(&[0.4, 0.0, 0.0], 0, &[0.1], &[]).unwrap();
    let mut prev = 0.1;
    for k in 0..10 {
        assert!(
            plan[k] >= -0.2 - 1e-12 && plan[k] <= 0.3 + 1e-12,
            "u[{k}] = {}",
            plan[k]
        );
        assert!((plan[k] - prev).abs() <= 0.05 + 1e-12, "step {k}");
        prev = plan[k];
    }
    // Feasible output bounds are kept exactly (the slack's linear penalty makes it exact):
    // from the origin, with no output offset, tracking 1.0 within y₀ ≤ 0.05.
    let mut s = settings(10, 2, 1);
    s.y_max = Some(vec![0.05, f64::INFINITY]);
    let mut pr = predictor();
    pr.output_offset = vec![0.0, 0.0];
    let mpc = CondensedMpc::new(pr, s, Reference::Fixed(vec![1.0, 0.0])).unwrap();
    let (plan, _) = mpc.plan(&[0.0, 0.0, 0.0], 0, &[0.0], &[]).unwrap();
    let y = mpc.predicted_outputs(&[0.0, 0.0, 0.0], &plan);
    for k in 0..10 {
        assert!(y[2 * k] <= 0.05 + 1e-6, "y[{k}] = {}", y[2 * k]);
    }
}

#[test]
fn a_trajectory_reference_is_read_ahead_and_held_at_its_end() {
    let rows = vec![0.0, 0.0, 1.0, 0.0, 2.0, 0.0];
    let mpc =
        CondensedMpc::new(predictor(), settings(3, 2, 1), Reference::Trajectory(rows)).unwrap();
    let r = mpc.problem.references(0);
    assert_eq!(r.as_slice(), &[1.0, 0.0, 2.0, 0.0, 2.0, 0.0]);
    assert_eq!(
        mpc.problem.references(5).as_slice(),
        &[2.0, 0.0, 2.0, 0.0, 2.0, 0.0]
    );
}

#[test]
fn bad_settings_are_named() {
    let name = |s: MpcSettings, r: Reference| match CondensedMpc::new(predictor(), s, r) {
        Err(Error::Value { what, .. }) => what,
        other => panic!("expected an error, got {other:?}"),
    };
    let fixed = || Reference::Fixed(vec![0.0; 2]);
    assert_eq!(name(settings(0, 2, 1), fixed()), "horizon");
    let mut s = settings(3, 2, 1);
    s.u_min = Some(vec![1.0]);
    s.u_max = Some(vec![0.0]);
    assert_eq!(name(s, fixed()), "u_min");
    assert_eq!(
        name(settings(3, 2, 1), Reference::Fixed(vec![0.0; 3])),
        "reference"
    );
    let mut s = settings(3, 2, 1);
    s.r = vec![-1.0];
    assert_eq!(name(s, fixed()), "R");
}

fn linear_model(pr: &Predictor) -> KoopmanModel {
    let (p, m, _) = pr.sizes;
    KoopmanModel::new(
        Lifting::Linear,
        &pr.a,
        &[p, p],
        &pr.b,
        &[p, m],
        &vec![0.0; p],
        &vec![0.0; p],
        &vec![1.0; p],
    )
    .unwrap()
}

#[test]
fn the_time_varying_mpc_of_a_linear_model_is_the_linear_mpc() {
    let mut pr = predictor();
    pr.c = vec![0.0; 3];
    pr.output = row_major(&DMatrix::identity(3, 3));
    pr.output_offset = vec![0.0; 3];
    pr.sizes = (3, 1, 3);
    let mut s = settings(12, 3, 1);
    s.u_min = Some(vec![-0.3]);
    s.u_max = Some(vec![0.3]);
    s.du_max = Some(vec![0.1]);
    s.y_max = Some(vec![0.45, f64::INFINITY, f64::INFINITY]);
    s.u_path = Some(vec![0.1, 0.0, -0.1]);
    let reference = Reference::Trajectory(vec![0.5, 0.0, 0.0, 0.8, 0.1, 0.0]);
    let fixed = CondensedMpc::new(pr.clone(), s.clone(), reference.clone()).unwrap();
    let model = linear_model(&pr);
    let ltv = LtvMpc::new(
        StepModel::corrected(&model).unwrap(),
        s.clone(),
        reference.clone(),
        Linearisation::AlongPlan,
    )
    .unwrap();
    let z0 = [0.4, -0.3, 0.2];
    let (want, active) = fixed.plan(&z0, 1, &[0.05], &[]).unwrap();
    assert!(!active.is_empty(), "the bounds should bind");
    // Any nominal: the linearisation of a linear map is the map.
    let nominal: Vec<f64> = (0..12_u32).map(|k| f64::from(k).sin() * 0.2).collect();
    let (got, _) = ltv.plan(&z0, 1, &[0.05], &nominal, &[]).unwrap();
    assert!((&got - &want).amax() < 1e-9, "{got} against {want}");
    let local = LtvMpc::new(
        StepModel::corrected(&model).unwrap(),
        s,
        reference,
        Linearisation::AtCurrent,
    )
    .unwrap();
    let (got, _) = local.plan(&z0, 1, &[0.05], &nominal, &[]).unwrap();
    assert!((&got - &want).amax() < 1e-9, "{got} against {want}");
}

#[test]
fn the_corrected_linearisation_is_the_derivative_of_the_step() {
    let net = Mlp::new(
        "psi",
        vec![
            Dense::new(
                "l0",
                &[0.9, -0.4, 0.3, 1.1, -0.7, 0.2],
                &[3, 2],
                &[0.1, 0.0, -0.2],
            )
            .unwrap(),
            Dense::new(
                "l1",
                &[0.5, -0.3, 0.8, 0.2, 0.6, -0.9],
                &[2, 3],
                &[0.0, 0.1],
            )
            .unwrap(),
        ],
        Activation::Tanh,
    )
    .unwrap();
    let k: Vec<f64> = (0..16_u32)
        .map(|i| 0.3 * (f64::from(i) * 0.7).sin())
        .collect();
    let model = KoopmanModel::new(
        Lifting::Rldk {
            psi: vec![net],
            fixed: None,
        },
        &k,
        &[4, 4],
        &[0.0, 0.1, 0.2, -0.1],
        &[4, 1],
        &[0.2, -0.1],
        &[0.0, 0.1],
        &[1.2, 0.8],
    )
    .unwrap();
    let step = StepModel::corrected(&model).unwrap();
    let (x, u) = ([0.7, -0.4], [0.3]);
    let (next, a, b) = step.linearise(&x, &u);
    let h = 1e-6;
    for j in 0..2 {
        let (mut hi, mut lo) = (x, x);
        hi[j] += h;
        lo[j] -= h;
        let fd = (step.linearise(&hi, &u).0 - step.linearise(&lo, &u).0) / (2.0 * h);
        assert!((fd - a.column(j)).amax() < 1e-8, "column {j}");
    }
    let fd = (step.linearise(&x, &[u[0] + h]).0 - step.linearise(&x, &[u[0] - h]).0) / (2.0 * h);
    assert!((fd - b.column(0)).amax() < 1e-8);
    // The step itself is the model's one-step prediction [K Φ(x) + B u]_state + x_eq.
    let z = model.lift_one(&x).unwrap();
    for i in 0..2 {
        let want: f64 = (0..4).map(|c| k[i * 4 + c] * z[c]).sum::<f64>()
            + [0.0, 0.1][i] * u[0]
            + model.x_eq()[i];
        assert!((next[i] - want).abs() < 1e-14);
    }
}

#[test]
fn the_plant_linearisation_of_a_linear_plant_is_its_rk4_matrix() {
    // Duffing with β = 0: ẋ = M x + N u, whose RK4 step is exactly linear.
    let sys = Duffing::new(2.0, 0.0, 0.3).unwrap();
    let dt = 0.05;
    let step = StepModel::plant(AnySystem::Duffing(sys), dt).unwrap();
    let (_, a, b) = step.linearise(&[0.3, -1.1], &[0.7]);
    let mm = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -2.0, -0.3]) * dt;
    // A = Σₖ₌₀⁴ (dt M)ᵏ/k!, B = Σₖ₌₁⁴ (dt M)ᵏ⁻¹/k! · dt N
    let nn = DMatrix::from_row_slice(2, 1, &[0.0, dt]);
    let (mut want_a, mut want_b) = (DMatrix::identity(2, 2), DMatrix::zeros(2, 1));
    let mut power = DMatrix::identity(2, 2);
    for k in 1..=4 {
        let factorial = (1..=k).product::<usize>() as f64;
        want_b += &power * &nn / factorial;
        power = &power * &mm;
        want_a += &power / factorial;
    }
    assert!((&a - &want_a).amax() < 1e-9, "{a} against {want_a}");
    assert!((&b - &want_b).amax() < 1e-9, "{b} against {want_b}");
    assert!(StepModel::plant(AnySystem::Duffing(sys), 0.0).is_err());
}
