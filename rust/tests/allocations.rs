//! The hot loops allocate nothing per step: a counting global allocator (this test binary's
//! only), and closed loops of 20 and 400 steps of three trajectories that must make the same
//! number of allocations, up to `POOL_SLACK`. Each loop runs on a pool of its own (one thread):
//! rayon's global pool queues jobs in blocks it allocates as they fill, which would count some
//! runs' jobs and not others'; a pool's own thread still allocates a little as it starts and
//! exits, when the scheduler lets it. One allocation per trajectory and step would add 1140.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use common::{rldk, rldk_matrices, RLDK_LIFTED};
use koopfast::{
    closed_loop_model, closed_loop_plant, CondensedMpc, KoopmanModel, LinearFeedback, MpcLaw,
    MpcSettings, Pendulum, PlantOptions, Predictor, PredictorState, Reference, Rollout,
    RolloutOptions,
};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations a run may differ by without allocating per step (its pool thread's start and exit).
const POOL_SLACK: usize = 8;

/// Whether a loop of 400 steps made no more allocations than one of 20, up to `POOL_SLACK`.
fn same_count(short: usize, long: usize) -> bool {
    long.abs_diff(short) <= POOL_SLACK
}

/// The allocations `run` makes.
fn allocations<T>(run: impl FnOnce() -> T) -> (usize, T) {
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    let out = run();
    (ALLOCATIONS.load(Ordering::SeqCst) - before, out)
}

/// A lifted MPC on `model` with every kind of bound (input, rate, soft output), so its QPs
/// add and drop constraints.
fn mpc(model: &KoopmanModel) -> MpcLaw {
    let (k, b) = rldk_matrices();
    let p = RLDK_LIFTED;
    let mut output = vec![0.0; 2 * p];
    output[0] = 1.0;
    output[p + 1] = 1.0;
    let predictor = Predictor {
        a: k,
        b,
        c: vec![0.0; p],
        output,
        output_offset: vec![0.0; 2],
        sizes: (p, 1, 2),
        state: PredictorState::Lifted,
    };
    let settings = MpcSettings {
        horizon: 20,
        q: vec![10.0, 0.0, 0.0, 1.0],
        r: vec![0.01],
        terminal: vec![10.0, 0.0, 0.0, 1.0],
        u_ref: vec![0.0],
        u_path: None,
        u_min: Some(vec![-1.0]),
        u_max: Some(vec![1.0]),
        du_max: Some(vec![0.3]),
        y_min: Some(vec![-0.5, -2.0]),
        y_max: Some(vec![0.5, 2.0]),
        slack_weight: 1e3,
        max_iterations: 500,
    };
    // A reference trajectory, so the plan changes at every step.
    let reference: Vec<f64> = (0..500)
        .flat_map(|k| [0.4 * (f64::from(k) * 0.05).sin(), 0.0])
        .collect();
    let condensed = CondensedMpc::new(predictor, settings, Reference::Trajectory(reference))
        .expect("a valid MPC");
    MpcLaw::new(condensed, model, vec![0.0]).expect("the MPC fits the model")
}

const X0: [f64; 6] = [0.3, -0.2, -0.6, 0.4, 0.1, 0.9];

fn plant_loop<F: koopfast::FeedbackLaw>(model: &KoopmanModel, law: &F, steps: usize) -> Rollout {
    closed_loop_plant(
        model,
        law,
        &Pendulum::default(),
        &X0,
        &[3, 2],
        steps,
        &PlantOptions {
            threads: Some(1),
            ..PlantOptions::new(0.05)
        },
    )
    .expect("a valid loop")
}

fn model_loop<F: koopfast::FeedbackLaw>(model: &KoopmanModel, law: &F, steps: usize) -> Rollout {
    let opts = RolloutOptions {
        threads: Some(1),
        ..RolloutOptions::default()
    };
    closed_loop_model(model, law, &X0, &[3, 2], steps, &opts).expect("a valid loop")
}

#[test]
fn closed_loops_allocate_nothing_per_step() {
    let model = rldk();
    let mpc = mpc(&model);
    let gain: Vec<f64> = (0..RLDK_LIFTED).map(|i| 0.5 / (1.0 + i as f64)).collect();
    let lqr = LinearFeedback::new(
        &model,
        &gain,
        &[1, RLDK_LIFTED],
        &[0.0, 0.0],
        &[0.0],
        Some(&[-1.0]),
        Some(&[1.0]),
    )
    .expect("a valid gain");
    // A first run starts rayon's pool and anything else made once per process.
    plant_loop(&model, &mpc, 5);

    let (short, _) = allocations(|| plant_loop(&model, &mpc, 20));
    let (long, out) = allocations(|| plant_loop(&model, &mpc, 400));
    assert!(
        same_count(short, long),
        "the MPC's plant loop allocates per step: {short} against {long}"
    );
    // The bounds were reached, so the QPs did add constraints, and none failed.
    assert!(out.inputs.iter().any(|u| (u.abs() - 1.0).abs() < 1e-12));
    for inputs in out.inputs.chunks(400) {
        assert!(inputs
            .windows(2)
            .all(|w| (w[1] - w[0]).abs() <= 0.3 + 1e-12));
    }
    assert_eq!(out.solver_failures, vec![0; 3]);

    let (short, _) = allocations(|| model_loop(&model, &mpc, 20));
    let (long, _) = allocations(|| model_loop(&model, &mpc, 400));
    assert!(
        same_count(short, long),
        "the MPC's model loop allocates per step: {short} against {long}"
    );

    let (short, _) = allocations(|| plant_loop(&model, &lqr, 20));
    let (long, _) = allocations(|| plant_loop(&model, &lqr, 400));
    assert!(
        same_count(short, long),
        "the LQR's plant loop allocates per step: {short} against {long}"
    );
}
