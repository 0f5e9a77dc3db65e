"""A controller exported as C (`koopfast.export_c`), compiled with ``cc -std=c99 -Wall -Wextra
-Werror -O2`` and called through ctypes (`compile_c`): the inputs and solver statuses of the
Python session on the states of closed loops, within 1e-9 in float64; no allocation; the
model's identity in the code; a clear error for what cannot be exported."""

import subprocess
import warnings
from dataclasses import replace

import numpy as np
import pytest
from reference import pendulum_f, random_model
from test_control import pendulum_linearisation

import koopfast
from koopfast import CartPole, InvalidInputError, Pendulum
from koopfast.baselines import fit_edmdc_features
from koopfast.c_export import STATUS, compile_c, export_c, model_sha256

N_STEPS = 150
PENDULUM_X0 = np.array([[1.0, 0.0], [-0.8, 0.3], [0.5, -0.5]])
CARTPOLE_X0 = np.array([[0.1, 0.0, 0.2, 0.0], [-0.2, 0.1, -0.15, 0.1]])
TOLERANCE = 1e-9


def _pendulum_cases():
    linear, lifted = pendulum_linearisation(), random_model(n_observables=5)
    t = np.arange(N_STEPS + 1) * linear.dt
    path = np.stack([0.3 * np.sin(2 * t), 0.6 * np.cos(2 * t)], axis=1)
    bounds = dict(Q=[10.0, 1.0], R=0.1, u_max=0.4, du_max=0.02)
    soft = dict(Q=[10.0, 1.0], R=0.1, u_max=1.0, x_min=[-0.5, -2.0], x_max=[1.2, 2.0])
    lqr = dict(Q=[10, 1], R=0.1, u_max=2.0)
    return {
        "linear lqr": (linear, koopfast.design_lqr(linear, **lqr)),
        "lifted lqr linearised": (lifted, koopfast.design_lqr(lifted, **lqr)),
        "lifted lqr lifted": (lifted, koopfast.design_lqr(lifted, design="lifted", method="discrete", **lqr)),
        "lifted mpc lifted tracking": (lifted, koopfast.design_mpc(lifted, horizon=20, reference=path, **bounds)),
        "lifted mpc lifted soft bounds": (lifted, koopfast.design_mpc(lifted, horizon=20, **soft)),
        "lifted mpc linearised": (lifted, koopfast.design_mpc(lifted, horizon=10, predictor="linearised", **bounds)),
        "linear mpc lifted": (linear, koopfast.design_mpc(linear, horizon=15, **bounds)),
        "linear mpc lifted one-sided range": (
            linear,
            koopfast.design_mpc(linear, horizon=15, Q=[10.0, 1.0], R=0.1, u_min=-0.3),
        ),
        "lifted mpc lifted range excluding zero": (
            lifted,
            koopfast.design_mpc(lifted, horizon=10, Q=[10.0, 1.0], R=0.1, u_min=0.1, u_max=0.6),
        ),
    }


def _cartpole_models():
    """A dictionary model of each kind fitted on cart-pole data, and random RLDKs with other
    activations and a fixed Fourier dictionary beside the network."""
    data = koopfast.generate_dataset(CartPole(), n_trajectories=200, seed=0)
    models = {f"edmdc {f}": fit_edmdc_features(data, f, n_features=30) for f in ("fourier", "rbf", "thinplate")}
    rng = np.random.default_rng(3)
    for activation in ("relu", "elu", "selu"):
        base = random_model(activation=activation, n=4, n_observables=3, seed=1)
        w, b = rng.normal(size=(12, 4)), rng.uniform(0, 2 * np.pi, 12)
        p = base.n_lifted + 12
        K = 0.97 * np.eye(p) + 0.01 * rng.normal(size=(p, p))
        B = 0.05 * rng.normal(size=(p, 1))
        models[f"rldk {activation} + fourier"] = replace(
            base, K=K, B=B, c=None, x_eq=np.zeros(4), fixed=[(w, b)], fixed_activation="cos", dt=data.dt
        )
    models["autoencoder"] = replace(random_model("autoencoder", n=4, n_observables=6, seed=2), dt=data.dt)
    return models


def _cartpole_cases():
    cases = {}
    Q = [10.0, 1.0, 10.0, 1.0]
    for name, model in _cartpole_models().items():
        if model.kind == "autoencoder":
            cases[f"{name} lqr lifted"] = (model, koopfast.design_lqr(model, R=0.1, u_max=20.0, method="discrete"))
            continue
        design = "linearised" if model.kind == "edmdc" else "lifted"
        cases[f"{name} lqr {design}"] = (
            model,
            koopfast.design_lqr(model, Q=Q, R=0.1, u_max=20.0, design=design, method="discrete"),
        )
        cases[f"{name} mpc lifted"] = (
            model,
            koopfast.design_mpc(model, horizon=20, Q=Q, R=0.1, u_max=20.0, x_min=[-0.4, -np.inf, -np.inf, -np.inf],
                                x_max=[0.4, np.inf, np.inf, np.inf]),
        )  # fmt: skip
    return cases


PENDULUM = _pendulum_cases()
CARTPOLE = _cartpole_cases()
_COMPILED: dict = {}


def compiled(key, controller, precision="float64", tmp_root=None):
    """The controller exported and compiled once per test session."""
    if (key, precision) not in _COMPILED:
        import tempfile

        folder = tempfile.mkdtemp(prefix="koopfast-test-c-")
        name = "ctl_" + "".join(c if c.isalnum() else "_" for c in key)[:30]
        exported = export_c(controller, folder, name=name, precision=precision)
        _COMPILED[(key, precision)] = compile_c(exported, folder)
    return _COMPILED[(key, precision)]


def session_and_c(controller, c, states):
    """Each trajectory's session inputs, per-step failure kinds, and the C inputs and statuses, on
    the given states (trajectories, steps, n)."""
    out = []
    for traj in states:
        session = controller.session(on_failure="ignore")
        c.reset()
        rows = []
        for x in traj:
            before = {k: int(v[0]) for k, v in session.failures.items()}
            u_py = session(x)
            failed = [k for k, v in session.failures.items() if int(v[0]) > before[k]]
            u_c, status = c.step(x)
            rows.append((u_py, failed, u_c, status))
        out.append(rows)
    return out


def assert_same(rows, tolerance=TOLERANCE):
    for traj in rows:
        for u_py, failed, u_c, status in traj:
            np.testing.assert_allclose(u_c, u_py, rtol=0, atol=tolerance)
            assert STATUS[status] == (failed[0].upper() if failed else "OK")


@pytest.mark.parametrize("plant", ["built-in", "python"])
@pytest.mark.parametrize("key", list(PENDULUM))
def test_the_compiled_controller_gives_the_session_inputs_on_the_pendulum(key, plant):
    model, controller = PENDULUM[key]
    system = Pendulum() if plant == "built-in" else koopfast.PythonSystem(pendulum_f, 2, 1, name="my_pendulum")
    run = koopfast.closed_loop(model, controller, PENDULUM_X0, N_STEPS, system=system, check_system=False)
    rows = session_and_c(controller, compiled(key, controller), run.states[:, :N_STEPS])
    assert_same(rows)
    # The loops' own inputs too, and a controller that did something (not a constant input).
    np.testing.assert_allclose(np.array([[r[2] for r in t] for t in rows]), run.inputs, rtol=0, atol=TOLERANCE)
    assert np.ptp(run.inputs) > 1e-3


@pytest.mark.parametrize("key", list(CARTPOLE))
def test_the_compiled_controller_gives_the_session_inputs_on_the_cart_pole(key):
    model, controller = CARTPOLE[key]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a random model's loop may leave the cart-pole's range
        run = koopfast.closed_loop(
            model, controller, CARTPOLE_X0, 100, system=CartPole(), check_system=False, on_diverge="ignore"
        )
    states = run.states[:, :100]
    assert np.all(np.isfinite(states))
    assert_same(session_and_c(controller, compiled(key, controller), states))


def test_the_reference_passed_per_step_is_the_sessions_reference():
    model, mpc = PENDULUM["lifted mpc lifted soft bounds"]
    c = compiled("lifted mpc lifted soft bounds", mpc)
    target = np.array([0.4, 0.0])
    session = mpc.session(x_ref=target, on_failure="ignore")
    run = koopfast.closed_loop(model, mpc, PENDULUM_X0[:1], 100, system=Pendulum(), x_ref=target, check_system=False)
    c.reset()
    for x in run.states[0, :100]:
        u_c, status = c.step(x, reference=target)
        np.testing.assert_allclose(u_c, session(x), rtol=0, atol=TOLERANCE)
        assert status == 0


def _failing_mpc(**changes):
    model = pendulum_linearisation()
    mpc = koopfast.design_mpc(model, Q=[10.0, 1.0], R=0.1, horizon=20, u_max=0.4, du_max=0.05)
    return model, replace(mpc, **changes)


def test_a_qp_at_its_iteration_limit_returns_that_status_where_the_session_counts_it():
    model, mpc = _failing_mpc(max_iterations=25)  # about half the steps need more here
    c = compile_c(export_c(mpc, compiled_dir(), name="limited"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = koopfast.closed_loop(model, mpc, PENDULUM_X0, 50, system=Pendulum(), check_system=False)
    rows = session_and_c(mpc, c, run.states[:, :50])
    assert_same(rows)
    statuses = [r[3] for t in rows for r in t]
    assert STATUS.index("ITERATION_LIMIT") in statuses and 0 in statuses


def test_an_infeasible_qp_and_a_non_finite_prediction_return_their_status_and_hold_the_input():
    _, mpc = _failing_mpc()
    c = compile_c(export_c(mpc, compiled_dir(), name="failing"))
    session = mpc.session(on_failure="ignore")
    for x, applied in (([0.1, 0.0], [2.0]), ([0.1, 0.0], None), ([0.1, 0.0], None)):
        u_py, (u_c, status) = session(x), c.step(x)
        np.testing.assert_allclose(u_c, u_py, rtol=0, atol=TOLERANCE)
        if applied is not None:  # outside |u| <= 0.4: with |du| <= 0.05 no input is feasible next
            session.applied(applied)
            c.applied(applied)
    assert session.failures["infeasible"].tolist() == [1]
    c.reset()
    session = mpc.session(on_failure="ignore")
    u_py, (u_c, status) = session([1e308, 1e308]), c.step([1e308, 1e308])
    assert STATUS[status] == "NON_FINITE" and session.failures["non_finite"].tolist() == [1]
    np.testing.assert_allclose(u_c, u_py, rtol=0, atol=TOLERANCE)
    u_nan, status = c.step([np.nan, 0.0])
    assert STATUS[status] == "NON_FINITE" and np.all(np.isfinite(u_nan))


def compiled_dir():
    import tempfile

    return tempfile.mkdtemp(prefix="koopfast-test-c-")


def test_float32_stays_close_to_float64_on_the_loops():
    """The float32 build on the float64 build's states: its inputs within 1e-4 of the input bound's
    scale, and the same statuses (the measured error is in docs/export.md)."""
    for key in ("lifted lqr lifted", "lifted mpc lifted soft bounds", "lifted mpc lifted tracking"):
        model, controller = PENDULUM[key]
        run = koopfast.closed_loop(model, controller, PENDULUM_X0, N_STEPS, system=Pendulum(), check_system=False)
        single = compiled(key, controller, "float32")
        for traj, inputs in zip(run.states[:, :N_STEPS], run.inputs):
            single.reset()
            got = np.array([single.step(x) for x in traj], dtype=object)
            u32 = np.stack(got[:, 0])
            assert set(got[:, 1]) == {0}
            np.testing.assert_allclose(u32, inputs, rtol=0, atol=1e-4 * max(1.0, np.abs(inputs).max()))


def test_the_object_file_allocates_nothing_and_includes_only_math_h(tmp_path):
    model, mpc = PENDULUM["lifted mpc lifted soft bounds"]
    exported = export_c(mpc, tmp_path, name="plain")
    obj = tmp_path / "plain.o"
    subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-c", str(exported.source), "-o", str(obj)],
                   check=True)  # fmt: skip
    undefined = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True, check=True).stdout.split()
    assert not {"malloc", "calloc", "realloc", "free"} & set(undefined)
    includes = [line for f in (exported.header, exported.source) for line in f.read_text().splitlines()
                if line.startswith("#include")]  # fmt: skip
    assert includes == ["#include <math.h>", '#include "plain.h"']


def test_the_code_carries_the_models_identity(tmp_path):
    base, _ = PENDULUM["lifted lqr lifted"]
    model = replace(base, state_names=["theta", "omega"], system={"name": "pendulum"})
    lqr = koopfast.design_lqr(model, Q=[10, 1], R=0.1, design="lifted", method="discrete")
    exported = export_c(lqr, tmp_path, name="identity")
    header = exported.header.read_text()
    digest = model_sha256(model)
    assert exported.model_sha256 == digest and f'#define IDENTITY_MODEL_SHA256 "{digest}"' in header
    assert "['theta', 'omega']" in header and "dt = 0.01 s" in header and '"name": "pendulum"' in header
    changed = replace(model, K=model.K * 1.0001)
    assert model_sha256(changed) != digest
    # Names are the user's text: one that would end the comment still compiles.
    odd = replace(model, state_names=["theta */ int x;", "omega??/"])
    lqr = koopfast.design_lqr(odd, Q=[10, 1], R=0.1, design="lifted", method="discrete")
    compile_c(export_c(lqr, tmp_path, name="odd"), tmp_path)


@pytest.mark.parametrize("predictor", ["corrected", "exact", "local"])
def test_a_time_varying_mpc_is_refused_naming_why(predictor, tmp_path):
    model = pendulum_linearisation()
    plant = Pendulum() if predictor != "corrected" else None
    mpc = koopfast.design_mpc(model, horizon=5, predictor=predictor, plant=plant, u_max=1.0)
    with pytest.raises(InvalidInputError, match=f"{predictor}.*new QP at every step"):
        export_c(mpc, tmp_path)
    assert not list(tmp_path.iterdir())


def test_bad_arguments_are_named(tmp_path):
    _, lqr = PENDULUM["linear lqr"]
    with pytest.raises(InvalidInputError, match="name: expected a C identifier"):
        export_c(lqr, tmp_path, name="2 bad")
    with pytest.raises(InvalidInputError, match="precision"):
        export_c(lqr, tmp_path, precision="float16")
    with pytest.raises(InvalidInputError, match="controller: expected a koopfast Controller"):
        export_c("lqr", tmp_path)
    c = compile_c(export_c(lqr, tmp_path, name="lqr"), tmp_path)
    with pytest.raises(InvalidInputError, match="x: expected shape"):
        c.step([1.0, 2.0, 3.0])
    with pytest.raises(InvalidInputError, match="reference"):
        c.step([1.0, 2.0], reference=[0.0, 0.0])


def test_the_command_line_exports_the_controller_saved_with_a_model(tmp_path, capsys):
    from koopfast.cli import main

    model, mpc = PENDULUM["lifted mpc lifted soft bounds"]
    bare, with_controller = tmp_path / "bare.npz", tmp_path / "ctl.npz"
    model.save(bare)
    model.save(with_controller, controller=mpc)
    assert main(["export", str(bare), "--to", str(tmp_path / "c")]) == 2
    assert "holds no controller" in capsys.readouterr().err
    assert main(["export", str(with_controller), "--to", str(tmp_path / "c"), "--name", "pend"]) == 0
    c = compile_c(koopfast.c_export.ExportedController(
        tmp_path / "c" / "pend.h", tmp_path / "c" / "pend.c", "pend", "float64", model_sha256(model), 2, 1, True
    ))  # fmt: skip
    session = mpc.session()
    for x in PENDULUM_X0:
        np.testing.assert_allclose(c.step(x)[0], session(x), rtol=0, atol=TOLERANCE)
    # `koopfast control --save` writes the file `koopfast export` reads.
    designed = tmp_path / "designed.npz"
    argv = ["control", str(bare), "--controller", "mpc", "--system", "pendulum", "--seconds", "0.5"]
    assert main([*argv, "--save", str(designed)]) == 0
    assert main(["export", str(designed), "--to", str(tmp_path / "c"), "--precision", "float32"]) == 0
    assert "float32" in (tmp_path / "c" / "koopfast_controller.h").read_text()


@pytest.mark.parametrize("predictor", ["lifted", "linearised", "corrected"])
def test_an_autoencoders_mpc_on_its_latent_is_refused_naming_why(predictor):
    autoencoder = random_model("autoencoder", n_observables=4)
    with pytest.raises(InvalidInputError, match="autoencoder's latent is not.*'exact' or 'local'"):
        koopfast.design_mpc(autoencoder, predictor=predictor, u_max=1.0)
