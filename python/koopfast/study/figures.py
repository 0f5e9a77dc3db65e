"""PNG figures of the reproduction (matplotlib, headless). Each figure is written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .._io import atomic_write

OURS, AE = "RLDK", "autoencoder"
STATE_LABELS = ("θ (rad)", "θ̇ (rad/s)")


def _save(fig, out: Path, name: str, written: list) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write(out / name, lambda f: f.write(buf.getvalue()))
    written.append(name)


def _finish_state_panels(fig, axes, title: str, out: Path, name: str, written: list) -> None:
    for s, ax in enumerate(axes):
        ax.set_ylabel(STATE_LABELS[s])
    axes[0].legend()
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(title)
    _save(fig, out, name, written)


def write_figures(out: Path, results: dict, art: dict) -> list[str]:
    """Write every figure into `out`; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[str] = []
    test, models, preds = art["test"], art["models"], art["predictions"]
    dt = models[OURS].dt
    t = np.arange(1001) * dt
    truth0 = test["truth"]["u=0"]
    bounded = np.flatnonzero(art["bounded"])
    shown = bounded[:3] if len(bounded) else np.arange(min(3, len(truth0)))

    # 1. one-step prediction vs truth (random inputs, first test start)
    truth_u, u = test["truth"]["u~U(-1,1)"], test["u"]["u~U(-1,1)"]
    i = shown[0]
    one = models[OURS].rollout(truth_u[i, :-1], u[i][:, None, :], correct=True, on_diverge="ignore")[:, 1]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for s, ax in enumerate(axes):
        ax.plot(t[1:], truth_u[i, 1:, s], "k", lw=2, label="truth")
        ax.plot(t[1:], one[:, s], "C1--", lw=1.2, label="RLDK one-step prediction")
    _finish_state_panels(
        fig, axes, "One-step prediction from the true state, u ~ U(−1, 1)", out, "one_step_prediction.png", written
    )
    plt.close(fig)

    # 2. 10 s prediction vs truth (corrected rollout, u = 0)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for j, i in enumerate(shown):
        for s, ax in enumerate(axes):
            ax.plot(t, truth0[i, :, s], color=f"C{j}", lw=2, alpha=0.5, label="truth" if j == 0 else None)
            ax.plot(
                t,
                preds[(OURS, "corrected")][i, :, s],
                "--",
                color=f"C{j}",
                lw=1.2,
                label="RLDK (corrected)" if j == 0 else None,
            )
    _finish_state_panels(fig, axes, "10 s prediction vs truth, u = 0, fresh starts", out, "prediction_10s.png", written)
    plt.close(fig)

    # 3./4. LQR response and inputs on the true plant
    lqr = art["lqr"].get(OURS, {})
    if "_plant" in lqr:
        plant = lqr["_plant"]
        tl = plant.t
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        for j in range(len(plant.states)):
            for s, ax in enumerate(axes):
                ax.plot(tl, plant.states[j, :, s], color=f"C{j}", lw=1.4)
                if "_model" in lqr:
                    ax.plot(tl, lqr["_model"].states[j, :, s], ":", color=f"C{j}", lw=1)
        for s, ax in enumerate(axes):
            ax.axhspan(-0.05, 0.05, color="0.9")
            ax.set_ylabel(STATE_LABELS[s])
        axes[-1].set_xlabel("t (s)")
        fig.suptitle("LQR on RLDK: true pendulum (solid) and the model itself (dotted), six starts")
        _save(fig, out, "lqr_response.png", written)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(8, 3))
        for j in range(len(plant.inputs)):
            ax.plot(tl[:-1], plant.inputs[j, :, 0], color=f"C{j}", lw=1.2)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("u")
        ax.set_title("LQR control inputs on the true pendulum")
        _save(fig, out, "lqr_inputs.png", written)
        plt.close(fig)

    # 5. five noisy training trajectories
    tr = art["train_set"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ttr = np.arange(tr.n_steps + 1) * tr.dt
    for j in range(min(5, len(tr))):
        axes[0].plot(ttr, tr.x[j, :, 0], lw=1)
        axes[1].plot(tr.x[j, :, 0], tr.x[j, :, 1], lw=1)
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel(STATE_LABELS[0])
    axes[1].set_xlabel(STATE_LABELS[0])
    axes[1].set_ylabel(STATE_LABELS[1])
    fig.suptitle("Five noisy training trajectories (process-noise variance 1e-3)")
    _save(fig, out, "training_trajectories.png", written)
    plt.close(fig)

    # 6. training loss of both models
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
    _save(fig, out, "training_loss.png", written)
    plt.close(fig)

    # 7./8. ours vs autoencoder vs truth, and their absolute errors
    i = shown[0]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for s, ax in enumerate(axes):
        ax.plot(t, truth0[i, :, s], "k", lw=2, label="truth")
        ax.plot(t, preds[(OURS, "corrected")][i, :, s], "C1--", label="RLDK")
        ax.plot(t, preds[(AE, "corrected")][i, :, s], "C2:", label="autoencoder")
    _finish_state_panels(
        fig, axes, "RLDK vs the autoencoder baseline vs truth (u = 0)", out, "ours_vs_autoencoder.png", written
    )
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name, style in ((OURS, "C1-"), (AE, "C2-")):
        err = np.linalg.norm(preds[(name, "corrected")][i] - truth0[i], axis=-1)
        ax.semilogy(t[1:], np.maximum(err[1:], 1e-12), style, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|x̂ − x|")
    ax.legend()
    ax.set_title("Absolute prediction error, RLDK vs autoencoder")
    _save(fig, out, "absolute_error.png", written)
    plt.close(fig)

    # 9. error growth with horizon, corrected vs lifted, all models
    curves = results["error_vs_horizon_u0"]["rmse"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, (name, modes) in enumerate(curves.items()):
        ax.semilogy(t[1:], np.maximum(modes["corrected"][1:], 1e-12), "-", color=f"C{j}", label=f"{name}, corrected")
        ax.semilogy(t[1:], np.clip(modes["lifted"][1:], 1e-12, 1e3), ":", color=f"C{j}", label=f"{name}, pure lifted")
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("RMSE at that time")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Error growth with horizon (u = 0, bounded fresh starts)")
    _save(fig, out, "error_vs_horizon.png", written)
    plt.close(fig)

    # 10. noise sweep
    if "noise_sweep" in results:
        sw = results["noise_sweep"]
        variances = sw["variances"]
        x = np.arange(len(variances))
        fig, ax = plt.subplots(figsize=(7, 4))
        names = list(next(iter(sw["rmse"].values())))
        for j, name in enumerate(names):
            ax.semilogy(x, [sw["rmse"][f"{v:g}"][name] for v in variances], "o-", color=f"C{j}", label=name)
        ax.set_xticks(x, [f"{v:g}" for v in variances])
        ax.set_xlabel("process-noise variance of the training data")
        ax.set_ylabel("10 s corrected RMSE, u = 0")
        ax.legend()
        ax.set_title("Noise sweep")
        _save(fig, out, "noise_sweep.png", written)
        plt.close(fig)

    # 11. upright stabilisation
    up = art.get("upright", {})
    if "_plant" in up:
        plant = up["_plant"]
        fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
        for j in range(len(plant.states)):
            axes[0].plot(plant.t, plant.states[j, :, 0] - np.pi, color=f"C{j % 10}", lw=1.2)
            axes[1].plot(plant.t[:-1], plant.inputs[j, :, 0], color=f"C{j % 10}", lw=1.2)
        axes[0].set_ylabel("θ − π (rad)")
        axes[1].set_ylabel("u (saturated)")
        axes[-1].set_xlabel("t (s)")
        fig.suptitle("Upright stabilisation on the true pendulum (RLDK trained around θ = π)")
        _save(fig, out, "upright_stabilisation.png", written)
        plt.close(fig)
    return written
