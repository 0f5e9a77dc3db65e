//! Criterion benches of the MPC in the Rust loop: one trajectory of 200 steps on the true pendulum
//! through an RLDK of 34 lifted states (two 64-64-16 members), one input, |u| ≤ 5 and a soft bound
//! on θ̇, horizons 20 and 50; the time per step is the reported time / 200.
//! - `lifted`: the lifted predictor, condensed once, one warm-started QP per step;
//! - `corrected`: the time-varying corrected predictor, each step linearising the model at the
//!   horizon's points (the lifting's Jacobian), condensing and solving one QP.
use std::hint::black_box;

mod common;

use common::model;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use koopfast::{
    closed_loop_plant, Activation, CondensedMpc, Linearisation, LtvMpc, MpcLaw, MpcSettings,
    Pendulum, PlantOptions, Predictor, PredictorState, Reference, StepModel,
};

fn settings(horizon: usize) -> MpcSettings {
    MpcSettings {
        horizon,
        q: vec![40.0, 0.0, 0.0, 4.0],
        r: vec![1.0],
        terminal: vec![400.0, 0.0, 0.0, 40.0],
        u_ref: vec![0.0],
        u_path: None,
        u_min: Some(vec![-5.0]),
        u_max: Some(vec![5.0]),
        du_max: None,
        y_min: Some(vec![f64::NEG_INFINITY, -3.0]),
        y_max: Some(vec![f64::INFINITY, 3.0]),
        slack_weight: 1e4,
        max_iterations: 500,
    }
}

fn mpc_law(model: &koopfast::KoopmanModel, horizon: usize) -> MpcLaw {
    let (p, n) = (model.n_lifted(), 2);
    let (a, b) = model.dynamics();
    let mut output = vec![0.0; n * p];
    output[0] = 1.0;
    output[p + 1] = 1.0;
    let predictor = Predictor {
        a,
        b,
        c: vec![0.0; p],
        output,
        output_offset: vec![0.0; n],
        sizes: (p, 1, n),
        state: PredictorState::Lifted,
    };
    let mpc = CondensedMpc::new(
        predictor,
        settings(horizon),
        Reference::Fixed(vec![0.0, 0.0]),
    )
    .unwrap();
    MpcLaw::new(mpc, model, vec![0.0]).unwrap()
}

fn corrected_law(model: &koopfast::KoopmanModel, horizon: usize) -> MpcLaw {
    let mpc = LtvMpc::new(
        StepModel::corrected(model).unwrap(),
        settings(horizon),
        Reference::Fixed(vec![0.0, 0.0]),
        Linearisation::AlongPlan,
    )
    .unwrap();
    MpcLaw::time_varying(mpc, model, vec![0.0]).unwrap()
}

fn bench_mpc(c: &mut Criterion) {
    let model = model(&[64, 64], 16, Activation::Tanh, 2);
    let mut group = c.benchmark_group("mpc_34_200_steps");
    group.sample_size(10);
    for (name, horizon) in [
        ("lifted", 20usize),
        ("lifted", 50),
        ("corrected", 20),
        ("corrected", 50),
    ] {
        let law = if name == "lifted" {
            mpc_law(&model, horizon)
        } else {
            corrected_law(&model, horizon)
        };
        let opts = PlantOptions {
            threads: Some(1),
            ..PlantOptions::new(0.01)
        };
        group.bench_with_input(BenchmarkId::new(name, horizon), &horizon, |bench, _| {
            bench.iter(|| {
                black_box(
                    closed_loop_plant(
                        &model,
                        &law,
                        &Pendulum::default(),
                        &[1.0, 0.0],
                        &[1, 2],
                        200,
                        &opts,
                    )
                    .unwrap(),
                )
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench_mpc);
criterion_main!(benches);
