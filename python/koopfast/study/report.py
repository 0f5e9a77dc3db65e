"""``results.json`` and ``report.md`` of the reproduction: plain JSON values, and the Markdown
tables, one function per section."""

from __future__ import annotations

import numpy as np


def _fmt(v, spec=".3g") -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and not np.isfinite(v):
        return "diverged" if np.isinf(v) or np.isnan(v) else str(v)
    return format(v, spec)


def _design_words(spec: dict) -> str:
    return (
        f"{spec['design']}, Q = diag({spec['Q'][0]:g}, {spec['Q'][1]:g}) on the state, |u| <= {spec['u_max'] or '∞'}"
        + (f", design radius {spec['design_radius']:g}" if spec["design_radius"] else "")
    )


def _table(header: list[str], rows: list[list]) -> list[str]:
    """A Markdown table: the header, the rule, then one line per row."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(str(c) for c in row) + " |" for row in rows
    ]


def _accuracy(results: dict) -> list[str]:
    header = ["model", "training time", "epochs", "10 s corrected, u = 0", "10 s corrected, random u",
              "10 s pure lifted, u = 0", "2 s corrected, u = 0", "one-step θ̇ RMSE", "max abs eig K",
              "separatrix misses, u = 0", "10 s corrected, u = 0, without the misses"]  # fmt: skip
    rows = []
    for name, acc in results["accuracy"].items():
        s, tr = acc["summary"], results["training"][name]
        label = f"{name} (kept {tr['kept']})" if "kept" in tr else name
        rows.append([label, f"{tr['wall_time_s']:.1f} s", tr["epochs"], _fmt(s["corrected_10s_u0"]),
                     _fmt(s["corrected_10s_urand"]), _fmt(s["lifted_10s_u0"]), _fmt(s["corrected_2s_u0"]),
                     _fmt(s["one_step_theta_dot"]), f"{acc['max_abs_eig_K']:.4f}", s["separatrix_misses_u0"],
                     _fmt(s["corrected_10s_u0_rest"])])  # fmt: skip
    title = (
        "## Accuracy on fresh test starts (10 s, noise-free truth, bounded trajectories; a separatrix miss is "
        "a bounded start the corrected rollout sends over the top)\n"
    )
    return [title, *_table(header, rows)]


def _training_speed(speed: dict) -> list[str]:
    bar = speed["autoencoder_best_validation_rmse"]
    rows = []
    for name, row in speed["models"].items():
        reach = row["time_to_autoencoder_best_s"]
        rows.append([name, f"{row['best_validation_rmse']:.3g}", f"{row['time_to_own_best_s']:.1f} s",
                     f"{reach:.1f} s" if reach is not None else "never"])  # fmt: skip
    title = f"\n## Training speed (equal budgets; the bar is the autoencoder's best validation RMSE, {bar:.3g})\n"
    return [title, *_table(["network", "best validation RMSE", "time to its best", "time to reach the bar"], rows)]


def _lqr(lqr: dict) -> list[str]:
    lines = []
    for design, block in lqr["designs"].items():
        lines.append(
            f"\n## LQR on the true pendulum, {design} design ({_design_words(block['spec'])}, R = {lqr['R']}; "
            f"{lqr['method']} time, {lqr['seconds']:g} s; settled = |θ|, |θ̇| < {lqr['settle_band']} to the end)\n"
        )
        rows = []
        for name, st in block["models"].items():
            if "error" in st:
                rows.append([name, f"design refused: {st['error']}", "", ""])
                continue
            times = ", ".join(_fmt(t, ".2f") if t is not None else "not settled" for t in st["settling_time_s"])
            rows.append([name, times, _fmt(max(st["final_abs_error"])), _fmt(max(st["max_abs_u"]))])
        lines += _table(["model", "settling time per start", "worst final abs error", "max abs u"], rows)
    return lines


def _control_seeds(cs: dict) -> list[str]:
    title = (
        f"\n## LQR over training seeds (RLDK seeds {', '.join(map(str, cs['seeds']))}, {cs['budget']} each; "
        f"the paper's six starts and {cs['random_starts']} random starts in [-2, 2]², true pendulum)\n"
    )
    rows = []
    for name, block in cs["designs"].items():
        for model_name, per_seed in (("RLDK", block["RLDK"]), ("DMDc", {"-": block["DMDc"]})):
            ok = [r for r in per_seed.values() if "error" not in r]
            refused = len(per_seed) - len(ok)
            medians = ", ".join(_fmt(r["random_median_settling_s"], ".2f") for r in ok)
            medians += f"; {refused} design(s) refused" if refused else ""
            within = sum(r["six_within_4s"] == 6 for r in ok)
            rows.append(
                [f"{name} ({_design_words(block['spec'])})", model_name, f"{within} of {len(per_seed)}", medians]
            )
    header = ["design", "model", "seeds with all six starts settled within 4 s",
              "random-start median settling time per seed (s)"]  # fmt: skip
    return [title, *_table(header, rows)]


def _dataset_seeds(ds: dict) -> list[str]:
    title = (
        "\n## RLDK and train_default against the tuned dictionaries over dataset seeds "
        f"({', '.join(map(str, ds['seeds']))}; {ds['test_starts']} test starts, bounded ones scored; RLDK and "
        f"train_default {ds['budget']}; median [min, max] over seeds)\n"
    )
    seeds_of: dict[str, list[str]] = {}
    for seed, name in ds["default_kept"].items():
        seeds_of.setdefault(name, []).append(seed)
    kept = "; ".join(f"{name} on seed(s) {', '.join(seeds)}" for name, seeds in seeds_of.items())
    title += f"\ntrain_default kept {kept}.\n"
    keys = ("corrected_10s_u0", "corrected_10s_urand", "lifted_10s_u0", "separatrix_misses_u0", "corrected_10s_u0_rest")
    rows = [
        [name, *(f"{_fmt(sp[k]['median'])} [{_fmt(sp[k]['min'])}, {_fmt(sp[k]['max'])}]" for k in keys)]
        for name, sp in ds["spread"].items()
    ]
    header = ["model", "10 s corrected, u = 0", "10 s corrected, random u", "10 s pure lifted, u = 0",
              "separatrix misses, u = 0", "10 s corrected, u = 0, without the misses"]  # fmt: skip
    return [title, *_table(header, rows)]


def _efficiency(ef: dict) -> list[str]:
    title = (
        f"\n## Training efficiency on the clock (seeds {', '.join(map(str, ef['seeds']))}, {ef['budget']} each, "
        f"each model at its own defaults; corrected RMSE, u = 0, {ef['test_starts']} bounded test starts; "
        "median [min, max] over seeds)\n"
    )

    def spread(values) -> str:
        got = [v for v in values if v is not None]
        if not got:
            return "never"
        text = f"{_fmt(float(np.median(got)))} [{_fmt(min(got))}, {_fmt(max(got))}]"
        return text + (f" ({len(values) - len(got)} never)" if len(got) < len(values) else "")

    rows = []
    for name, runs in ef["runs"].items():
        r = list(runs.values())
        final = [next(p for p in x["points"] if p.get("final")) for x in r]
        rows.append([name, spread([x["epochs"] for x in r]), spread([x["seconds_per_epoch_median"] for x in r]),
                     *(spread([x["time_to_2s"][f"{lv:g}"] for x in r]) for lv in ef["levels"]),
                     spread([f["2s"] for f in final]), spread([f["10s"] for f in final]),
                     spread([x["peak_memory_growth_mib"] for x in r])])  # fmt: skip
    header = ["model", "epochs", "s per epoch", *(f"time to 2 s RMSE {lv:g} (s)" for lv in ef["levels"]),
              "final 2 s RMSE", "final 10 s RMSE", "peak memory growth (MiB)"]  # fmt: skip
    return [title, *_table(header, rows)]


def _noise_sweep(sw: dict) -> list[str]:
    names = list(next(iter(sw["rmse"].values())))
    title = f"\n## Noise sweep ({sw['metric']}; {sw['n_trajectories']} trajectories, {sw['limit']} per network)\n"
    rows = [[var, *(_fmt(row[n]) for n in names)] for var, row in sw["rmse"].items()]
    return [title, *_table(["process-noise variance", *names], rows)]


def _upright(up: dict) -> list[str]:
    lines = [f"\n## Upright stabilisation (RLDK trained around θ = π, LQR, |u| <= {up['u_max']:g}, true plant)\n"]
    if "error" in up:
        return [*lines, f"Design refused: {up['error']}"]
    rows = [
        [f"{d:+.2f}", "yes" if held else "no", _fmt(t, ".2f") + " s" if t is not None else "—", _fmt(umax)]
        for d, held, t, umax in zip(up["offsets_rad"], up["held"], up["settling_time_s"], up["max_abs_u"])
    ]
    return lines + _table(["offset from vertical (rad)", "held", "settling time", "max abs u"], rows)


def _mpc_tracking(mt: dict) -> list[str]:
    lines = [
        f"\n## MPC tracking θ_ref = {mt['amplitude']} sin {mt['omega']}t (|u| <= {mt['u_max']}, horizon "
        f"{mt['horizon']}, Q = diag{tuple(mt['Q'])}, R = {mt['R']}, six starts, {mt['seconds']:g} s, true pendulum)\n"
    ]
    rows = [
        [label, _fmt(r["rmse"], ".4f"), _fmt(r["rmse_whole"], ".4f"), r["violations"], _fmt(r["us_per_step"], ".0f")]
        for label, r in mt["rows"].items()
    ]
    header = ["controller", f"θ RMSE after {mt['settle_s']:g} s", "θ RMSE, whole run", "bound violations", "µs / step"]
    return lines + _table(header, rows)


def render_report(results: dict) -> str:
    """The tables of ``results.json`` as Markdown, one section per stage that ran."""
    ds, versions = results["dataset"], results["versions"]
    lines = [
        "# koopfast reproduction of the pendulum study\n",
        f"Command: `{results['command']}`; koopfast {versions['koopfast']}, torch {versions['torch']}; "
        f"total {results['timings_s'].get('total', 0):.0f} s.\n",
        f"Dataset: {ds['n_trajectories']} trajectories x {ds['n_steps']} steps (dt {ds['dt']}), split {ds['split']}.\n",
        *_accuracy(results),
    ]
    sections = {"training_speed": _training_speed, "lqr": _lqr, "control_seeds": _control_seeds,
                "dataset_seeds": _dataset_seeds, "efficiency": _efficiency, "noise_sweep": _noise_sweep,
                "upright": _upright, "mpc_tracking": _mpc_tracking}  # fmt: skip
    for key, section in sections.items():
        if results.get(key):
            lines += section(results[key])
    timings = [[k, f"{v:.1f}"] for k, v in results["timings_s"].items()]
    lines += ["\n## Timings\n", *_table(["stage", "seconds"], timings)]
    lines.append("\nFigures: " + ", ".join(f"`{f}`" for f in results.get("figures", [])))
    return "\n".join(lines) + "\n"
