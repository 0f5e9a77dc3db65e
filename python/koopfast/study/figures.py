"""PNG figures of the reproduction (matplotlib, headless), one function per figure. Each takes
the results and the stages' runs (`FigureData`) and returns a figure, or None when its stage did not run;
`write_figures` saves each atomically."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .._io import atomic_write

if TYPE_CHECKING:
    from ..loops import ClosedLoopResult
    from .stages import FigureData

OURS, AE = "RLDK", "autoencoder"
STATE_LABELS = ("θ (rad)", "θ̇ (rad/s)")


@dataclass
class _Shown:
    """What several figures share: the time axis, the u = 0 truth and the test starts drawn."""

    t: np.ndarray
    truth0: np.ndarray
    starts: np.ndarray

    @classmethod
    def of(cls, art: FigureData) -> _Shown:
        truth0 = art.rollouts.test["truth"]["u=0"]
        bounded = np.flatnonzero(art.rollouts.bounded)
        starts = bounded[:3] if len(bounded) else np.arange(min(3, len(truth0)))
        return cls(np.arange(truth0.shape[1]) * art.models[OURS].dt, truth0, starts)


def _state_panels(plt, title: str):
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    fig.suptitle(title)
    return fig, axes


def _label_states(axes, legend: bool = True) -> None:
    for s, ax in enumerate(axes):
        ax.set_ylabel(STATE_LABELS[s])
    if legend:
        axes[0].legend()
    axes[-1].set_xlabel("t (s)")


def one_step_prediction(plt, results: dict, art: FigureData, shown: _Shown):
    test = art.rollouts.test
    truth_u, u = test["truth"]["u~U(-1,1)"], test["u"]["u~U(-1,1)"]
    i, t = shown.starts[0], shown.t
    one = art.models[OURS].rollout(truth_u[i, :-1], u[i][:, None, :], correct=True, on_diverge="ignore")[:, 1]
    fig, axes = _state_panels(plt, "One-step prediction from the true state, u ~ U(−1, 1)")
    for s, ax in enumerate(axes):
        ax.plot(t[1:], truth_u[i, 1:, s], "k", lw=2, label="truth")
        ax.plot(t[1:], one[:, s], "C1--", lw=1.2, label="RLDK one-step prediction")
    _label_states(axes)
    return fig


def prediction_10s(plt, results: dict, art: FigureData, shown: _Shown):
    pred = art.rollouts.predictions[(OURS, "corrected")]
    fig, axes = _state_panels(plt, "10 s prediction vs truth, u = 0, fresh starts")
    for j, i in enumerate(shown.starts):
        for s, ax in enumerate(axes):
            first = j == 0
            ax.plot(shown.t, shown.truth0[i, :, s], color=f"C{j}", lw=2, alpha=0.5, label="truth" if first else None)
            ax.plot(shown.t, pred[i, :, s], "--", color=f"C{j}", lw=1.2, label="RLDK (corrected)" if first else None)
    _label_states(axes)
    return fig


def _tuned_lqr(art: FigureData) -> tuple[ClosedLoopResult, ClosedLoopResult | None] | None:
    """RLDK's tuned LQR loops on the plant and on the model, None where its design failed."""
    study = art.lqr.get(OURS)
    return None if study is None or study.plant is None else (study.plant, study.on_model)


def lqr_response(plt, results: dict, art: FigureData, shown: _Shown):
    loops = _tuned_lqr(art)
    if loops is None:
        return None
    plant, on_model = loops
    fig, axes = _state_panels(plt, "LQR on RLDK: true pendulum (solid) and the model itself (dotted), six starts")
    for j in range(len(plant.states)):
        for s, ax in enumerate(axes):
            ax.plot(plant.t, plant.states[j, :, s], color=f"C{j}", lw=1.4)
            if on_model is not None:
                ax.plot(plant.t, on_model.states[j, :, s], ":", color=f"C{j}", lw=1)
    for ax in axes:
        ax.axhspan(-0.05, 0.05, color="0.9")
    _label_states(axes, legend=False)
    return fig


def lqr_inputs(plt, results: dict, art: FigureData, shown: _Shown):
    loops = _tuned_lqr(art)
    if loops is None:
        return None
    plant = loops[0]
    fig, ax = plt.subplots(figsize=(8, 3))
    for j in range(len(plant.inputs)):
        ax.plot(plant.t[:-1], plant.inputs[j, :, 0], color=f"C{j}", lw=1.2)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("u")
    ax.set_title("LQR control inputs on the true pendulum")
    return fig


def training_trajectories(plt, results: dict, art: FigureData, shown: _Shown):
    tr = art.train_set
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for j in range(min(5, len(tr))):
        x = tr.trajectory(j)[0]
        axes[0].plot(np.arange(len(x)) * tr.dt, x[:, 0], lw=1)
        axes[1].plot(x[:, 0], x[:, 1], lw=1)
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel(STATE_LABELS[0])
    axes[1].set_xlabel(STATE_LABELS[0])
    axes[1].set_ylabel(STATE_LABELS[1])
    fig.suptitle("Five noisy training trajectories (process-noise variance 1e-3)")
    return fig


def training_loss(plt, results: dict, art: FigureData, shown: _Shown):
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name in [n for n in (OURS, "RLDK (one network)", "RLDK (paper size)", AE) if n in results["training"]]:
        hist = results["training"][name]["history"]
        # An ensemble's history runs through its members, then the merged model (no loss of its own).
        epochs = [h for h in hist if h["loss"] is not None]
        axes[0].semilogy([h["time_s"] for h in epochs], [h["loss"] for h in epochs], label=name)
        axes[1].semilogy([h["time_s"] for h in hist], [h["validation_rmse"] for h in hist], label=name)
    axes[0].set_ylabel("training loss")
    axes[1].set_ylabel("validation RMSE (normalised)")
    for ax in axes:
        ax.set_xlabel("wall time (s)")
        ax.legend()
    fig.suptitle("Training under equal budgets")
    return fig


def ours_vs_autoencoder(plt, results: dict, art: FigureData, shown: _Shown):
    i, preds = shown.starts[0], art.rollouts.predictions
    fig, axes = _state_panels(plt, "RLDK vs the autoencoder baseline vs truth (u = 0)")
    for s, ax in enumerate(axes):
        ax.plot(shown.t, shown.truth0[i, :, s], "k", lw=2, label="truth")
        ax.plot(shown.t, preds[(OURS, "corrected")][i, :, s], "C1--", label="RLDK")
        ax.plot(shown.t, preds[(AE, "corrected")][i, :, s], "C2:", label="autoencoder")
    _label_states(axes)
    return fig


def absolute_error(plt, results: dict, art: FigureData, shown: _Shown):
    i, preds = shown.starts[0], art.rollouts.predictions
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name, style in ((OURS, "C1-"), (AE, "C2-")):
        err = np.linalg.norm(preds[(name, "corrected")][i] - shown.truth0[i], axis=-1)
        ax.semilogy(shown.t[1:], np.maximum(err[1:], 1e-12), style, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|x̂ − x|")
    ax.legend()
    ax.set_title("Absolute prediction error, RLDK vs autoencoder")
    return fig


def error_vs_horizon(plt, results: dict, art: FigureData, shown: _Shown):
    t = shown.t
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, (name, modes) in enumerate(results["error_vs_horizon_u0"]["rmse"].items()):
        ax.semilogy(t[1:], np.maximum(modes["corrected"][1:], 1e-12), "-", color=f"C{j}", label=f"{name}, corrected")
        ax.semilogy(t[1:], np.clip(modes["lifted"][1:], 1e-12, 1e3), ":", color=f"C{j}", label=f"{name}, pure lifted")
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("RMSE at that time")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Error growth with horizon (u = 0, bounded fresh starts)")
    return fig


def noise_sweep(plt, results: dict, art: FigureData, shown: _Shown):
    if "noise_sweep" not in results:
        return None
    sw = results["noise_sweep"]
    variances = sw["variances"]
    x = np.arange(len(variances))
    fig, ax = plt.subplots(figsize=(7, 4))
    for j, name in enumerate(next(iter(sw["rmse"].values()))):
        ax.semilogy(x, [sw["rmse"][f"{v:g}"][name] for v in variances], "o-", color=f"C{j}", label=name)
    ax.set_xticks(x, [f"{v:g}" for v in variances])
    ax.set_xlabel("process-noise variance of the training data")
    ax.set_ylabel("10 s corrected RMSE, u = 0")
    ax.legend()
    ax.set_title("Noise sweep")
    return fig


def training_efficiency(plt, results: dict, art: FigureData, shown: _Shown):
    if "efficiency" not in results:
        return None
    ef = results["efficiency"]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey="row")
    for j, (name, runs) in enumerate(ef["runs"].items()):
        for k, run in enumerate(runs.values()):
            pts = run["points"]
            for row, horizon in enumerate(("2s", "10s")):
                for col, axis in enumerate(("time_s", "epoch")):
                    axes[row, col].loglog(
                        [p[axis] for p in pts], [p[horizon] for p in pts], "o-", color=f"C{j}", ms=3, lw=1,
                        label=name if k == 0 else None,
                    )  # fmt: skip
    for row, horizon in enumerate(("2 s", "10 s")):
        axes[row, 0].set_ylabel(f"{horizon} corrected RMSE, u = 0")
    axes[1, 0].set_xlabel("wall-clock time (s)")
    axes[1, 1].set_xlabel("epoch")
    axes[0, 0].legend()
    fig.suptitle(f"Test error while training (each model at its own defaults, seeds {ef['seeds']})")
    return fig


def upright_stabilisation(plt, results: dict, art: FigureData, shown: _Shown):
    if art.upright is None or art.upright.plant is None:
        return None
    plant = art.upright.plant
    fig, axes = _state_panels(plt, "Upright stabilisation on the true pendulum (RLDK trained around θ = π)")
    for j in range(len(plant.states)):
        axes[0].plot(plant.t, plant.states[j, :, 0] - np.pi, color=f"C{j % 10}", lw=1.2)
        axes[1].plot(plant.t[:-1], plant.inputs[j, :, 0], color=f"C{j % 10}", lw=1.2)
    axes[0].set_ylabel("θ − π (rad)")
    axes[1].set_ylabel("u (saturated)")
    axes[-1].set_xlabel("t (s)")
    return fig


def mpc_tracking(plt, results: dict, art: FigureData, shown: _Shown):
    if art.tracking is None:
        return None
    runs, reference = art.tracking.runs, art.tracking.reference
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    fig.suptitle("MPC tracking θ_ref = 1.2 sin 0.5t, |u| <= 2.5, true pendulum, start (1, 0)")
    start = 1  # LQR_STARTS[1] = (1.0, 0.0)
    first = next(iter(runs.values()))
    t = first.t
    axes[0].plot(t, reference[: len(t), 0], "k--", lw=1.5, label="reference")
    for i, (label, run) in enumerate(runs.items()):
        axes[0].plot(t, run.states[start, :, 0], color=f"C{i}", lw=1.1, label=label)
        axes[1].plot(t[:-1], run.inputs[start, :, 0], color=f"C{i}", lw=1.0)
    axes[0].set_ylabel("θ (rad)")
    axes[1].set_ylabel("u")
    axes[1].set_xlabel("t (s)")
    axes[0].legend(fontsize=7, ncol=2)
    return fig


FIGURES = {
    "one_step_prediction.png": one_step_prediction,
    "prediction_10s.png": prediction_10s,
    "lqr_response.png": lqr_response,
    "lqr_inputs.png": lqr_inputs,
    "training_trajectories.png": training_trajectories,
    "training_loss.png": training_loss,
    "ours_vs_autoencoder.png": ours_vs_autoencoder,
    "absolute_error.png": absolute_error,
    "error_vs_horizon.png": error_vs_horizon,
    "noise_sweep.png": noise_sweep,
    "training_efficiency.png": training_efficiency,
    "upright_stabilisation.png": upright_stabilisation,
    "mpc_tracking.png": mpc_tracking,
}


def write_figures(out: Path, results: dict, art: FigureData) -> list[str]:
    """Write every figure whose stage ran into `out`; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown, written = _Shown.of(art), []
    for name, draw in FIGURES.items():
        fig = draw(plt, results, art, shown)
        if fig is None:
            continue
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        atomic_write(out / name, lambda f: f.write(buf.getvalue()))  # noqa: B023  (called at once)
        written.append(name)
    return written
