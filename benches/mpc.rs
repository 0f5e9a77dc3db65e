//! Criterion benches of the MPC in the Rust loop: one trajectory of 200 steps on the true pendulum
//! through an RLDK of 34 lifted states (two 64-64-16 members), one input, |u| ≤ 5 and a soft bound
//! on θ̇, the lifted predictor, horizons 20 and 50. Each step condenses nothing (that is done once)
//! and solves one warm-started QP; the time per step is the reported time / 200.
use std::hint::black_box;

mod common;

use common::model;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use koopfast::{
    closed_loop_plant, Activation, CondensedMpc, MpcLaw, MpcSettings, Pendulum, PlantOptions,
    Predictor, PredictorState, Reference,
};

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
    let settings = MpcSettings {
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
    };
    let mpc = CondensedMpc::new(predictor, settings, Reference::Fixed(vec![0.0, 0.0])).unwrap();
    MpcLaw::new(mpc, model, vec![0.0]).unwrap()
}

fn bench_mpc(c: &mut Criterion) {
    let model = model(&[64, 64], 16, Activation::Tanh, 2);
    let mut group = c.benchmark_group("mpc_lifted_34_200_steps");
    group.sample_size(10);
    for horizon in [20usize, 50] {
        let law = mpc_law(&model, horizon);
        let opts = PlantOptions {
            threads: Some(1),
            ..PlantOptions::new(0.01)
        };
        group.bench_with_input(
            BenchmarkId::new("closed_loop_plant", horizon),
            &horizon,
            |bench, _| {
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
            },
        );
    }
    group.finish();
}

criterion_group!(benches, bench_mpc);
criterion_main!(benches);
