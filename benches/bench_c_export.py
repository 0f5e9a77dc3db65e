"""The exported C controller (`koopfast.export_c`) in the numbers an embedded engineer asks for:
per-step time against the Rust loop's step, code and data size, stack, QP iterations, and the
float32 build's input error against float64.

The model: the default RLDK of `bench_session` (two merged 64×64 networks, trained `--budget`
seconds on the pendulum), or `--model PATH`. The controllers: bench_session's LQR and its lifted
MPC of T1 (with |u| <= 1, so that the bound is active) at horizons 20 and 50, and the linearised MPC
at horizon 20. Each is run once by
`closed_loop` on the Rust pendulum from one start for `--steps` steps; the compiled C (``cc -O2``)
is then stepped through that loop's states by a C driver that times one pass with
``clock_gettime`` and records each step's QP iterations. The Rust loop's whole step (the lift,
the law and the plant's RK4 step, one thread) is timed alternately with the driver, `--rounds`
rounds of each; medians are quoted.

- time: median per step, C and Rust loop, and their ratio;
- size: ``size`` of the object file compiled alone with ``-O2`` (text = code and constant
  arrays, data + bss), in float64 and float32, and the state struct the caller owns (``sizeof``);
- stack: ``-fstack-usage``'s frames summed over every function of the object (an upper bound on
  the deepest call chain: nothing recurses);
- iterations: median and largest per step over the loop, and ``max_iterations``, the bound;
- float32: the largest |u₃₂ − u₆₄| over the loop, the float32 build stepped on the same states.

    .venv/bin/python benches/bench_c_export.py [--model PATH | --budget 20] [--steps 1000] [--rounds 7]
"""

from __future__ import annotations

import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_session import model_and_reference

import koopfast
from koopfast.c_export import CFLAGS
from koopfast.feedback import scoring

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "@n@.h"
#include "states.h"

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

int main(void) {
    static @n@_state s;
    @n@_real x[@N@_N_STATES], u[@N@_N_INPUTS];
    int round, k, i, failed = 0;
    printf("{\"us_per_step\": [");
    for (round = 0; round < ROUNDS; round++) {
        double t0;
        @n@_init(&s);
        t0 = now();
        for (k = 0; k < STEPS; k++) {
            for (i = 0; i < @N@_N_STATES; i++) x[i] = (@n@_real)STATES[k * @N@_N_STATES + i];
            failed += @n@_step(&s, x, u) != @N@_OK;
        }
        printf("%s%.4f", round ? ", " : "", (now() - t0) / STEPS * 1e6);
    }
    printf("], \"failed\": %d, \"inputs\": [", failed);
    @n@_init(&s);
    for (k = 0; k < STEPS; k++) {
        for (i = 0; i < @N@_N_STATES; i++) x[i] = (@n@_real)STATES[k * @N@_N_STATES + i];
        @n@_step(&s, x, u);
        printf("%s%.17g", k ? ", " : "", (double)u[0]);
    }
    printf("], \"iterations\": [");
    @n@_init(&s);
    for (k = 0; k < STEPS; k++) {
        for (i = 0; i < @N@_N_STATES; i++) x[i] = (@n@_real)STATES[k * @N@_N_STATES + i];
        @n@_step(&s, x, u);
        printf("%s%d", k ? ", " : "", ITERATIONS);
    }
    printf("], \"state_bytes\": %lu}\n", (unsigned long)sizeof s);
    return 0;
}
"""


def run_driver(controller, states: np.ndarray, folder: Path, name: str, precision: str, rounds: int) -> dict:
    exported = koopfast.export_c(controller, folder, name=name, precision=precision)
    values = ", ".join(repr(float(v)) for v in states.ravel())
    (folder / "states.h").write_text(
        f"#define STEPS {len(states)}\n#define ROUNDS {rounds}\nstatic const double STATES[] = {{{values}}};\n"
    )
    iterations = f"{name}_iterations(&s)" if exported.mpc else "0"
    driver = DRIVER.replace("@n@", name).replace("@N@", name.upper()).replace("ITERATIONS", iterations)
    (folder / "driver.c").write_text(driver)
    binary = folder / f"driver_{name}"
    subprocess.run(["cc", "-O2", "-std=c99", str(folder / "driver.c"), str(exported.source), "-o", str(binary), "-lm"],
                   check=True)  # fmt: skip
    out = json.loads(subprocess.run([str(binary)], capture_output=True, text=True, check=True).stdout)
    out["binary"] = binary
    obj = folder / f"{name}.o"
    subprocess.run(["cc", *CFLAGS, "-fstack-usage", "-c", str(exported.source), "-o", str(obj)], check=True)
    text, data, bss = (int(v) for v in subprocess.run(["size", str(obj)], capture_output=True, text=True,
                                                       check=True).stdout.splitlines()[1].split()[:3])  # fmt: skip
    frames = [int(line.split("\t")[1]) for line in obj.with_suffix(".su").read_text().splitlines()]
    out.update(text=text, data=data + bss, stack=sum(frames))
    return out


def main() -> None:
    args, model, path = model_and_reference(__doc__)
    # T1's MPC with |u| <= 1, which the swing of 1.2 rad needs more than: the bound is active.
    mpc = dict(Q=[10.0, 0.1], R=0.1, u_max=1.0, reference=path)
    controllers = {
        "LQR (linearised)": koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, u_max=5.0),
        "lifted MPC, horizon 20": koopfast.design_mpc(model, horizon=20, **mpc),
        "lifted MPC, horizon 50": koopfast.design_mpc(model, horizon=50, **mpc),
        "linearised MPC, horizon 20": koopfast.design_mpc(model, horizon=20, predictor="linearised", **mpc),
    }
    x0 = np.array([[0.0, 0.6]])
    print(f"model: {model.kind}, {model.n_lifted} lifted states; {args.steps} steps, {args.rounds} rounds, one thread")
    print(
        "| controller | C step (µs) | Rust loop step (µs) | C / Rust | code + constants (KiB) | float32 (KiB) "
        "| data + bss (B) | state struct (B) | stack bound (B) | QP iterations: median, max (bound) "
        "| float32 max \\|Δu\\| |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    folder = Path(tempfile.mkdtemp(prefix="koopfast-bench-c-"))
    for i, (label, controller) in enumerate(controllers.items()):
        run = koopfast.closed_loop(model, controller, x0, args.steps, system=koopfast.Pendulum(), threads=1)
        states = run.states[0, :-1]
        c64 = run_driver(controller, states, folder, f"ctl{i}", "float64", 1)
        c32 = run_driver(controller, states, folder, f"ctl{i}f", "float32", 1)
        assert np.abs(np.array(c64["inputs"]) - run.inputs[0, :, 0]).max() <= 1e-9, "C must give the loop's inputs"
        targets = controller.targets(model)
        law, rating = controller.native_law(model, targets), scoring(model, controller, targets, None, 0.05)
        native, plant = model.native(), koopfast.Pendulum()
        loop, c_rounds = [], []
        for _ in range(args.rounds):  # alternating, one round of each at a time
            t0 = time.perf_counter()
            native.closed_loop_plant(plant, law, rating, x0, args.steps, model.dt, [0.0], [0.0], 0, 1)
            loop.append((time.perf_counter() - t0) / args.steps * 1e6)
            timed = subprocess.run([str(c64["binary"])], capture_output=True, text=True, check=True).stdout
            c_rounds.append(json.loads(timed)["us_per_step"][0])
        c_us, rust_us = np.median(c_rounds), np.median(loop)
        its = np.array(c64["iterations"])
        bound = getattr(controller, "max_iterations", None)
        iterations = f"{np.median(its):.0f}, {its.max()} ({bound})" if bound else "—"
        error = np.abs(np.array(c32["inputs"]) - np.array(c64["inputs"])).max()
        print(
            f"| {label} | {c_us:.2f} | {rust_us:.2f} | {c_us / rust_us:.2f} | {c64['text'] / 1024:.1f} | "
            f"{c32['text'] / 1024:.1f} | "
            f"{c64['data']} | {c64['state_bytes']} | {c64['stack']} | {iterations} | {error:.2g} |"
        )


if __name__ == "__main__":
    main()
