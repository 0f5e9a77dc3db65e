"""LQR design against python-control's `lqr`/`dlqr` and the Riccati equation in numpy,
stabilisability checks, and the Rust closed loops (true plant and model) against plain numpy
loops."""

import control
import numpy as np
import pytest
from reference import closed_loop as numpy_closed_loop
from reference import pendulum_f, random_model

import koopfast
from koopfast import ControlDesignError, InvalidInputError, KoopmanModel, Pendulum

STARTS = np.array([[1.4021, -1.013], [1, 0], [-1.5, 1], [0.5, 1.5], [2, 2], [-2, -0.5]])


def pendulum_linearisation(dt=0.01, g_over_l=9.81 / 5) -> KoopmanModel:
    """Exact discretisation of the pendulum linearised at the origin (a 'linear' model)."""
    from scipy.linalg import expm

    A = np.array([[0.0, 1.0], [-g_over_l, 0.0]])
    M = expm(np.block([[A, np.array([[0.0], [1.0]])], [np.zeros((1, 3))]]) * dt)
    return KoopmanModel("linear", 2, 1, dt, M[:2, :2].copy(), M[:2, 2:].copy(), np.zeros(2), np.zeros(2), np.ones(2))


def controllable_model(kind="rldk", activation="tanh"):
    model = random_model(kind, activation, n_observables=3)
    model.K = model.K + 0.02 * np.eye(model.n_lifted)  # some unstable modes to stabilise
    return model


def test_the_default_method_keeps_the_continuous_design_where_dt_is_small():
    from koopfast.baselines import fit_dmdc

    model = fit_dmdc(koopfast.generate_dataset(n_trajectories=100, n_steps=100, seed=0))
    for Q in ([1.0, 1.0], [40.0, 4.0]):
        auto, cont = koopfast.design_lqr(model, Q=Q), koopfast.design_lqr(model, Q=Q, method="continuous")
        assert auto.method == "continuous" and auto.info["method"].startswith("auto: continuous")
        np.testing.assert_array_equal(auto.gain, cont.gain)
        assert np.abs(auto.closed_loop_eigenvalues - 1).max() <= koopfast.control.EULER_REACH


def test_the_default_method_never_returns_an_unstable_sampled_loop():
    # An inverted pendulum (unstable mode at 5 rad/s) sampled at dt = 0.05 s: a fast continuous
    # design is unstable when sampled, the discrete design of the same weights is not.
    model = pendulum_linearisation(dt=0.05, g_over_l=-25.0)
    K, B = model.K, model.B
    switched = 0
    for q in (0.1, 1.0, 10.0, 100.0, 1000.0):
        for r in (1e-3, 1e-2, 0.1, 1.0, 10.0):
            Q, R = np.diag([q, q / 10]), np.array([[r]])
            lqr = koopfast.design_lqr(model, Q=[q, q / 10], R=r)
            assert np.abs(lqr.closed_loop_eigenvalues).max() < 1, (q, r, lqr.info)
            try:
                cont = koopfast.design_lqr(model, Q=[q, q / 10], R=r, method="continuous")
                kept = np.abs(cont.closed_loop_eigenvalues - 1).max() <= koopfast.control.EULER_REACH
            except ControlDesignError:
                kept = False
            assert lqr.method == ("continuous" if kept else "discrete"), (q, r, lqr.info)
            if lqr.method == "discrete":
                switched += 1
                np.testing.assert_allclose(lqr.gain, control.dlqr(K, B, Q, R)[0], rtol=1e-6, atol=1e-9)
    assert switched >= 5  # the grid reaches fast designs the continuous method cannot sample
    with pytest.raises(ControlDesignError, match="continuous design is not stable"):
        koopfast.design_lqr(model, Q=[1000.0, 100.0], R=1e-3, method="continuous")


@pytest.mark.parametrize("kind", ["rldk", "autoencoder", "linear"])
def test_gains_match_python_control(kind):
    model = controllable_model(kind)
    p, dt = model.n_lifted, model.dt
    Q = np.diag(np.r_[np.ones(model.n_states), np.zeros(p - model.n_states)]) if kind != "autoencoder" else np.eye(p)
    R = np.array([[0.5]])
    cont = koopfast.design_lqr(model, Q=Q, R=R, design="lifted", method="continuous")
    A, Bc = (model.K - np.eye(p)) / dt, model.B / dt
    gain, P, _ = control.lqr(A, Bc, Q, R)
    np.testing.assert_allclose(cont.gain, gain, rtol=1e-6, atol=1e-8)
    # The Riccati equation itself, in plain numpy: AᵀP + PA − P B R⁻¹ Bᵀ P + Q = 0.
    residual = A.T @ cont.riccati + cont.riccati @ A - cont.riccati @ Bc @ np.linalg.solve(R, Bc.T @ cont.riccati) + Q
    np.testing.assert_allclose(residual, 0.0, atol=1e-8 * np.abs(cont.riccati).max())
    disc = koopfast.design_lqr(model, Q=Q, R=R, method="discrete", design="lifted")
    np.testing.assert_allclose(disc.gain, control.dlqr(model.K, model.B, Q, R)[0], rtol=1e-6, atol=1e-8)
    for c in (cont, disc):
        assert np.all(np.abs(np.linalg.eigvals(model.K - model.B @ c.gain)) < 1)
        np.testing.assert_allclose(
            np.sort_complex(c.closed_loop_eigenvalues), np.sort_complex(np.linalg.eigvals(model.K - model.B @ c.gain))
        )


def test_default_weights_are_the_state_block():
    model = controllable_model()
    lifted = koopfast.design_lqr(model, design="lifted")
    np.testing.assert_array_equal(np.diag(lifted.Q), np.r_[1.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(lifted.R, np.eye(1))
    # The default design is the linearised one: Q = I on the state, no gain on the observables.
    default = koopfast.design_lqr(model)
    assert default.info["design"] == "linearised"
    np.testing.assert_array_equal(default.Q, np.eye(2))
    np.testing.assert_array_equal(default.gain[:, 2:], 0.0)
    assert koopfast.design_lqr(controllable_model("autoencoder")).info["design"] == "lifted"


def test_unstabilisable_pairs_are_refused_with_the_mode():
    unstable_uncontrollable = KoopmanModel(
        "linear", 2, 1, 0.01, np.diag([1.05, 0.5]), np.array([[0.0], [1.0]]), np.zeros(2), np.zeros(2), np.ones(2)
    )
    # The mode x₁⁺ = 1.05 x₁ (input-free): λ = (1.05 − 1)/dt = 5 in continuous time, 1.05 in discrete.
    for method, mode in (("continuous", r"Re λ >= 0: 5 \(PBH"), ("discrete", r"\|λ\| >= 1: 1\.05 \(PBH")):
        with pytest.raises(ControlDesignError, match=r"not stabilisable: 1 uncontrollable mode\(s\) with " + mode):
            koopfast.design_lqr(unstable_uncontrollable, method=method)
    # An uncontrollable but stable mode is fine.
    stable = KoopmanModel(
        "linear", 2, 1, 0.01, np.diag([0.9, 1.01]), np.array([[0.0], [1.0]]), np.zeros(2), np.zeros(2), np.ones(2)
    )
    koopfast.design_lqr(stable, Q=np.eye(2))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "hinf"}, "method: expected one of"),
        ({"Q": np.eye(3), "design": "lifted"}, "Q: expected a scalar, 5 diagonal entries"),
        ({"Q": np.eye(3)}, "Q: expected a scalar, 2 diagonal entries"),
        (
            {"Q": np.eye(5)},
            "Q: 5 rows weigh the lifted state, but the linearised "
            "design weighs the state alone .* pass design='lifted'",
        ),
        ({"Q": -np.eye(5), "design": "lifted"}, "Q: must be positive semidefinite"),
        ({"R": 0.0}, "R: must be positive definite"),
        ({"Q": np.triu(np.ones((5, 5))), "design": "lifted"}, "Q: must be finite and symmetric"),
    ],
)
def test_bad_weights_are_named(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        koopfast.design_lqr(controllable_model(), **kwargs)


def test_a_numpy_edmdc_model_is_refused_by_name_where_a_controller_needs_the_engine():
    from koopfast.baselines import fit_edmdc

    data = koopfast.generate_dataset(Pendulum(), n_trajectories=20, n_steps=50, seed=0, threads=1)
    edmdc = fit_edmdc(data, degree=2)
    assert edmdc.rollout(data.x[:2, 0], data.u[:2]).shape == data.x[:2].shape  # it predicts
    for design in (koopfast.design_lqr, koopfast.design_mpc):
        with pytest.raises(InvalidInputError, match=f"model: {design.__name__} needs a KoopmanModel.*EDMDcModel"):
            design(edmdc)
    lqr = koopfast.design_lqr(controllable_model())
    with pytest.raises(InvalidInputError, match="model: closed_loop needs a KoopmanModel"):
        koopfast.closed_loop(edmdc, lqr, data.x[:2, 0], 10)


@pytest.mark.parametrize("kind, activation", [("rldk", "tanh"), ("autoencoder", "selu"), ("linear", "identity")])
def test_plant_loop_matches_numpy(kind, activation):
    model = controllable_model(kind, activation)
    c = koopfast.design_lqr(model, Q=np.eye(model.n_lifted), design="lifted")
    x_ref = np.array([0.3, 0.0])
    for batch in (6, 40):
        x0 = np.resize(STARTS, (batch, 2)) * 0.5
        got = koopfast.closed_loop(model, c, x0, 300, system=Pendulum(), u_max=2.0, x_ref=x_ref, on_diverge="ignore")
        # u_ref defaults to the input that holds x_ref on the model (`KoopmanModel.steady_input`).
        u_ref = model.steady_input(x_ref)
        xs, us = numpy_closed_loop(
            model, c.gain, x0, 300, f=pendulum_f, dt=model.dt, x_ref=x_ref, u_ref=u_ref, u_max=2.0
        )
        np.testing.assert_allclose(got.states, xs, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.inputs, us, rtol=0, atol=1e-10)
        assert np.abs(got.inputs).max() <= 2.0


@pytest.mark.parametrize("correct", [False, True])
def test_model_loop_matches_numpy(correct):
    model = controllable_model()
    c = koopfast.design_lqr(model)
    got = koopfast.closed_loop(model, c, STARTS, 400, correct=correct)
    xs, us = numpy_closed_loop(model, c.gain, STARTS, 400, x_ref=model.x_eq, correct=correct)  # x_ref defaults to x_eq
    np.testing.assert_allclose(got.states, xs, rtol=0, atol=1e-10)
    np.testing.assert_allclose(got.inputs, us, rtol=0, atol=1e-10)
    assert got.on == "model"


def test_lqr_on_the_linearised_pendulum_settles_on_the_true_plant():
    model = pendulum_linearisation()
    c = koopfast.design_lqr(model, Q=[10.0, 1.0])
    r = koopfast.closed_loop(model, c, STARTS * 0.5, 1500, system=Pendulum())
    assert np.all(r.settling_time < 5.0)
    assert np.abs(r.states[:, -1]).max() < 1e-3
    # Settling time and cost agree with a direct computation from the returned arrays.
    inside = np.all(np.abs(r.states) < 0.05, axis=-1)
    first = np.array([len(row) - np.argmax(~row[::-1]) for row in inside])
    np.testing.assert_allclose(r.settling_time, first * model.dt)
    cost = (np.sum(r.states[:, :-1] ** 2, axis=(1, 2)) + np.sum(r.inputs**2, axis=(1, 2))) * model.dt
    np.testing.assert_allclose(r.cost, cost, rtol=1e-12)
    np.testing.assert_allclose(r.t[-1], 15.0)


def test_noise_is_reproducible_and_thread_invariant():
    model = pendulum_linearisation()
    c = koopfast.design_lqr(model, Q=[10.0, 1.0])
    x0 = np.resize(STARTS, (70, 2)) * 0.3

    def run(**kw):
        noise = {"measurement_noise_var": 1e-4, "process_noise_var": 1e-6}
        return koopfast.closed_loop(model, c, x0, 200, system=Pendulum(), **noise, **kw)

    a, b = run(threads=1, seed=5), run(threads=2, seed=5)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    assert not np.array_equal(a.states, run(seed=6).states)
    clean = koopfast.closed_loop(model, c, x0, 200, system=Pendulum())
    assert 1e-4 < np.abs(a.states - clean.states).max() < 0.5


def test_a_diverging_closed_loop_is_reported():
    model = pendulum_linearisation()
    c = koopfast.design_lqr(model)
    c.gain = -1e6 * c.gain  # positive feedback: blows up
    with pytest.warns(koopfast.NonFiniteWarning):
        r = koopfast.closed_loop(model, c, STARTS, 400, system=Pendulum())
    assert np.all(r.diverged > 0) and np.all(np.isinf(r.cost)) and np.all(np.isnan(r.settling_time))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"gain": np.zeros((1, 3))}, r"gain: expected shape \(n_inputs=1, n_lifted=5\)"),
        ({"gain": np.full((1, 5), np.nan)}, "gain holds a non-finite value"),
    ],
)
def test_bad_controllers_are_named(change, match):
    model = controllable_model()
    c = koopfast.design_lqr(model)
    for k, v in change.items():
        setattr(c, k, v)
    with pytest.raises(InvalidInputError, match=match):
        koopfast.closed_loop(model, c, STARTS, 10, system=Pendulum())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"x_ref": [0.0, 0.0, 1.0]}, "x_ref: expected a scalar or 2 finite values"),
        ({"u_max": -1.0}, "u_max: expected values >= 0"),
        ({"n_steps": -1}, "n_steps: expected an integer >= 0"),
        ({"settle_tol": 0.0}, "settle_tol: expected a finite number > 0"),
        ({"system": koopfast.CartPole()}, "system: cart_pole has 4 states"),
        ({"measurement_noise_var": -1.0}, "measurement_noise_var: variances must be finite and >= 0"),
        ({"x0": np.zeros((2, 3))}, "x0: expected shape"),
    ],
)
def test_bad_closed_loop_arguments_are_named(kwargs, match):
    model = controllable_model()
    c = koopfast.design_lqr(model)
    args = {"x0": STARTS, "n_steps": 10, "system": Pendulum(), **kwargs}
    with pytest.raises(InvalidInputError, match=match):
        koopfast.closed_loop(model, c, args.pop("x0"), args.pop("n_steps"), **args)


class ConstantInput(koopfast.Controller):
    """A second kind of controller, written the way a user would: u = u_ref whatever the state
    (the linear law with a zero gain). It goes through the loops, Monte Carlo and the model file
    with nothing in koopfast knowing it."""

    kind = "test_constant"

    def __init__(self, model, u_ref, u_max=None):
        self.model, self.dt, self.R = model, model.dt, np.eye(model.n_inputs)
        self.x_ref, self.u_ref, self.u_max = None, np.atleast_1d(np.asarray(u_ref, float)), u_max

    def native_law(self, model, targets):
        u_max = None if targets.u_max is None else targets.u_max.tolist()
        return model.native().linear_law(
            np.zeros((model.n_inputs, model.n_lifted)),
            targets.x_ref.tolist(),
            targets.u_ref.tolist(),
            None if u_max is None else [-v for v in u_max],
            u_max,
        )

    def to_file(self):
        return {"u_ref": self.u_ref}, {}

    @classmethod
    def from_file(cls, model, arrays, meta):
        return cls(model, arrays["u_ref"])


def test_any_controller_kind_runs_in_the_loops_and_the_model_file(tmp_path):
    from koopfast.feedback import KINDS, register
    from koopfast.montecarlo import monte_carlo

    model = pendulum_linearisation()
    register(ConstantInput)
    try:
        push = ConstantInput(model, 0.3)
        x0 = np.array([[0.2, 0.0], [-0.4, 0.1]])
        np.testing.assert_array_equal(push(x0), [[0.3], [0.3]])
        run = koopfast.closed_loop(model, push, x0, 50, system=Pendulum())
        np.testing.assert_array_equal(run.inputs, 0.3)
        np.testing.assert_allclose(run.states, koopfast.simulate(Pendulum(), x0, np.full((2, 50, 1), 0.3), 0.01))
        capped = koopfast.closed_loop(model, push, x0, 5, u_max=0.1)  # the loop's bound overrides
        np.testing.assert_array_equal(capped.inputs, 0.1)
        mc = monte_carlo(model, push, Pendulum(), 50, x0=x0)
        np.testing.assert_array_equal(mc.cost, run.cost)  # the same runs, rated the same way
        back = koopfast.load_controller(model.save(tmp_path / "m.npz", controller=push))
        assert isinstance(back, ConstantInput) and back.model.kind == "linear"
        np.testing.assert_array_equal(back(x0), push(x0))
    finally:
        KINDS.pop(ConstantInput.kind)
    with pytest.raises(koopfast.FileFormatError, match="controller kind 'test_constant'"):
        koopfast.load_controller(tmp_path / "m.npz")


def test_the_model_file_holds_no_controller_unless_given_one(tmp_path):
    model = pendulum_linearisation()
    path = model.save(tmp_path / "plain.npz")
    assert koopfast.load_controller(path) is None and not hasattr(koopfast.load(path), "controller")
    other = controllable_model()  # 5 lifted states: its gain does not fit the linear model
    with pytest.raises(InvalidInputError, match="gain: expected shape"):
        model.save(tmp_path / "wrong.npz", controller=koopfast.design_lqr(other))
    with pytest.raises(InvalidInputError, match="controller: expected a koopfast controller"):
        model.save(tmp_path / "wrong.npz", controller="lqr")


def test_a_law_run_names_bad_trajectory_indices():
    model = pendulum_linearisation()
    native = model.native()
    lqr = koopfast.design_lqr(model)
    law = lqr.native_law(model, lqr.targets(model))
    run = native.law_run(law, 2)
    x = np.zeros((2, 2))
    np.testing.assert_array_equal(native.law_run_inputs(law, run, x, [1, 0], 0, None), lqr(x))
    for indices in ([0, 0], [0, 2], [0]):
        with pytest.raises(InvalidInputError, match="trajectories"):
            native.law_run_inputs(law, run, x, indices, 0, None)
    other = koopfast.design_mpc(model)
    with pytest.raises(InvalidInputError, match="run: built for another kind of law"):
        native.law_run_inputs(other.native_law(model, other.targets(model)), run, x, [0, 1], 0, None)


def test_the_plant_linearisation_is_the_exact_discretisation():
    # The pendulum at rest: RK4 over 0.01 s agrees with the exact discretisation to O(dt⁵).
    lin = koopfast.plant_linearisation(Pendulum(), 0.01)
    exact = pendulum_linearisation(0.01)
    np.testing.assert_allclose(lin.K, exact.K, atol=1e-8)
    np.testing.assert_allclose(lin.B, exact.B, atol=1e-8)
    assert lin.system["name"] == "pendulum" and lin.kind == "linear"
    # A linear plant in Python, about an off-origin equilibrium with a held input: RK4's matrix is
    # the degree-4 Taylor polynomial of exp(A dt), exactly.
    A, Bc, dt = np.array([[0.0, 1.0], [4.0, -0.5]]), np.array([[0.0], [2.0]]), 0.05
    x_eq, u_eq = np.array([0.5, 0.0]), np.array([-1.0])
    plant = koopfast.PythonSystem(lambda x, u: (x - x_eq) @ A.T + (u - u_eq) @ Bc.T, 2, 1, name="affine")
    lin = koopfast.plant_linearisation(plant, dt, x_eq, u_eq)
    M = np.block([[A, Bc], [np.zeros((1, 3))]]) * dt
    taylor = sum(np.linalg.matrix_power(M, k) / np.prod(np.arange(1, k + 1)) for k in range(5))
    np.testing.assert_allclose(lin.K, taylor[:2, :2], atol=1e-8)
    np.testing.assert_allclose(lin.B, taylor[:2, 2:], atol=1e-8)
    np.testing.assert_array_equal(lin.x_eq, x_eq)
    lqr = koopfast.design_lqr(lin, Q=[10.0, 1.0], u_ref=u_eq)
    run = koopfast.closed_loop(lin, lqr, [[0.8, 0.0]], 200, system=plant)
    assert np.isfinite(run.settling_time[0])
    assert np.abs(lin.info["drift"]).max() < 1e-15
    off = koopfast.plant_linearisation(plant, dt, [0.0, 0.3], u_eq)
    np.testing.assert_allclose(off.K, lin.K, atol=1e-8)  # the same matrices: the plant is affine
    expected = koopfast.simulate(plant, [[0.0, 0.3]], [[u_eq]], dt)[0, 1] - [0.0, 0.3]
    np.testing.assert_allclose(off.info["drift"], expected, rtol=1e-12)
    assert np.abs(expected).max() > 0.01
