"""A sweep's results: a row per trial, results.csv, the best model, report.md and the figure."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from .._io import atomic_write
from .spec import metric_names, swept_value


def row(spec: dict, result) -> dict:
    """A results.csv row of a Tune result: the swept values, status, scores, error."""
    sections = result.config["sections"]
    swept = {key: swept_value(spec, sections, key) for key in (*spec["grid"], *spec["random"])}
    metrics = result.metrics or {}
    # "unfinished": no scores yet, because the sweep was interrupted (--resume runs it) or, with
    # ASHA, because the scheduler stopped it.
    status = "failed" if result.error is not None else "ok" if metrics.get("scored") else "unfinished"
    kept = {
        k: v for k, v in metrics.items() if k in METRIC_KEYS or k.startswith(("corrected_", "lifted_", "separatrix_"))
    }
    error = "" if result.error is None else (str(result.error).strip().splitlines() or [""])[-1][:300]
    return {"trial": Path(result.path).name, "status": status, **swept, **kept, "error": error}


METRIC_KEYS = ("epoch", "validation_rmse", "one_step", "spectral_radius", "lqr_settled", "lqr_median_settling_s",
               "lqr_error", "training_s", "model_file")  # fmt: skip


def write_results(spec: dict, rows: list[dict], out: Path) -> None:
    """results.csv, best_model.npz (the finished trial with the lowest spec metric), report.md and
    sweep.png (the metric against the first swept field, median and range over the rest)."""
    columns = list(dict.fromkeys(k for row in rows for k in row))

    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(out / "results.csv", lambda f: f.write(table.getvalue().encode()))
    metric = spec["search"]["metric"]
    done = [r for r in rows if r["status"] == "ok" and isinstance(r.get(metric), (int, float))]
    pick = min if spec["search"]["mode"] == "min" else max
    best = pick(done, key=lambda r: r[metric]) if done else None
    if best is not None and best["model_file"]:
        atomic_write(out / "best_model.npz", lambda f: f.write(Path(best["model_file"]).read_bytes()))
    swept = [*spec["grid"], *spec["random"]]
    lines = [f"# Sweep {spec.get('name', '')}".rstrip(), "",
             f"{len(rows)} trials: " + ", ".join(f"{n} {s}" for s, n in _counts(rows).items()) + ".", ""]  # fmt: skip
    if best is not None:
        where = "its model is best_model.npz" if best["model_file"] else "a fitted dictionary, it has no model file"
        lines += [f"Best by {metric}: trial {best['trial']} ({', '.join(f'{k} = {best[k]}' for k in swept)}), "
                  f"{metric} = {best[metric]:.4g}; {where}.", ""]  # fmt: skip
    if done:
        lines += _table(spec, done, metric)
        if swept and _figure(spec, done, metric, out / "sweep.png"):
            lines += ["", "![sweep](sweep.png)"]
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        lines += ["", "Failed trials:", *(f"- {r['trial']}: {r['error']}" for r in failed)]
    atomic_write(out / "report.md", lambda f: f.write(("\n".join(lines) + "\n").encode()))


def _table(spec: dict, rows: list[dict], metric: str) -> list[str]:
    """The report's table: a row per combination of the grid fields but the last, each score's
    median [min, max] over the last (e.g. the seeds) and over random draws."""
    grid = list(spec["grid"])
    by, over = grid[:-1], grid[-1:] + list(spec["random"])
    scores = [metric] + [
        k for k in metric_names(spec["evaluate"])
        if k != metric and k.startswith(("corrected_", "separatrix_misses_")) and any(k in r for r in rows)
    ]  # fmt: skip
    longest = f"{max(spec['evaluate']['horizons_s']):g}s"
    scores += [k for k in (f"lifted_{longest}_u0", "lqr_settled") if k != metric and any(k in r for r in rows)]
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r[k]) for k in by), []).append(r)
    spread = f"median [min, max] over {', '.join(over)}" if over else "the one trial"
    lines = [f"Each score: {spread}.", "", "| " + " | ".join([*by, "trials", *scores]) + " |",
             "|" + "---|" * (len(by) + 1 + len(scores))]  # fmt: skip
    for key, got in groups.items():
        cells = [str(json.loads(v)) for v in key] + [str(len(got))]
        for score_name in scores:
            values = [r[score_name] for r in got if isinstance(r.get(score_name), (int, float))]
            values = [v for v in values if math.isfinite(v)]
            cells.append(f"{np.median(values):.4g} [{min(values):.4g}, {max(values):.4g}]" if values else "–")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _counts(rows: list[dict]) -> dict:
    counts: dict = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return counts


def _by_value(rows: list[dict], key: str, metric: str) -> list[tuple]:
    """(value, the metric of the rows with it) for each value of `key`: numbers in order, other
    values in the order of the trials (the grid's)."""
    values = list(dict.fromkeys(json.dumps(r[key]) for r in rows))
    if all(isinstance(json.loads(v), (int, float)) for v in values):
        values.sort(key=json.loads)
    return [(v, [r[metric] for r in rows if json.dumps(r[key]) == v]) for v in values]


def _figure(spec: dict, rows: list[dict], metric: str, path: Path) -> bool:
    """The metric against the first swept field: a line per combination of the grid fields between
    the first and the last, the median and range over the rest at each value; False without
    matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    swept = [*spec["grid"], *spec["random"]]
    key, between = swept[0], list(spec["grid"])[1:-1]
    ticks = [v for v, _ in _by_value(rows, key, metric)]
    series: dict = {}
    for r in rows:
        series.setdefault(", ".join(str(r[k]) for k in between), []).append(r)
    fig, ax = plt.subplots(figsize=(6, 4))
    for n, (label, members) in enumerate(series.items()):
        groups = _by_value(members, key, metric)
        xs = np.array([ticks.index(v) for v, _ in groups]) + 0.08 * (n - (len(series) - 1) / 2)
        med = np.array([np.median(g) for _, g in groups])
        lo, hi = med - np.array([min(g) for _, g in groups]), np.array([max(g) for _, g in groups]) - med
        ax.errorbar(xs, med, yerr=[lo, hi], fmt="o-", capsize=4, label=label or None)
    values = [r[metric] for r in rows if isinstance(r[metric], (int, float)) and r[metric] > 0]
    if values and max(values) > 20 * min(values):
        ax.set_yscale("log")
    ax.set_xticks(np.arange(len(ticks)), [str(json.loads(v)) for v in ticks])
    ax.set_xlabel(key)
    ax.set_ylabel(f"{metric} (median, range)")
    if len(series) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=120, format="png"))
    plt.close(fig)
    return True
