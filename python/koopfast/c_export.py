"""A designed controller written out as dependency-free C99 (`export_c`, ``koopfast export``): a
header and a source file that need only ``<math.h>``, allocate nothing, and keep every step's
memory in a state struct the caller owns.

The numbers are the Rust core's own (`NativeModel.lifting_tables`, the laws' ``tables``), so the
generated step computes what a `ControllerSession` computes: the lifting Φ, then the LQR law, or
the condensed MPC's linear term and bounds and the same dual active-set QP solve (Goldfarb–Idnani,
warm-started from the last step's active set shifted by one step), the first input applied and
held within the input bounds.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import re
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from ._core import __version__
from ._io import atomic_write
from ._types import ArrayLike, PathLike
from .errors import InvalidInputError
from .feedback import Controller
from .koopman_model import KoopmanModel

PRECISIONS = ("float64", "float32")
# The QP's tolerances (the violation test and the test for a normal in the active set's span):
# the core's 1e-12 in float64; in float32 the same few hundred units of rounding.
TOLERANCE = {"float64": "1e-12", "float32": "1e-5f"}
STATUS = ("OK", "ITERATION_LIMIT", "INFEASIBLE", "NON_FINITE")
# How `compile_c` builds: strict C99 with every warning an error, as the generated code promises.
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2")


@dataclass(frozen=True)
class ExportedController:
    """What `export_c` wrote.

    Parameters
    ----------
    header, source : Path
        ``<name>.h`` and ``<name>.c``.
    name : str
        The C prefix of every symbol.
    precision : str
        ``"float64"`` or ``"float32"``.
    model_sha256 : str
        The model's identity, also in the code (``<NAME>_MODEL_SHA256``).
    n_states, n_inputs : int
        The sizes of ``x`` and ``u``.
    mpc : bool
        Whether it is an MPC (with ``step_reference``, ``applied`` and ``iterations``).
    """

    header: Path
    source: Path
    name: str
    precision: str
    model_sha256: str
    n_states: int
    n_inputs: int
    mpc: bool


def model_sha256(model: KoopmanModel) -> str:
    """SHA-256 of everything that defines `model`'s predictions: its kind, activations, sizes, dt
    and every array (float64 bytes, C order)."""
    h = hashlib.sha256()
    h.update(
        json.dumps(
            [model.kind, model.activation, model.fixed_activation, model.members, float(model.dt)], sort_keys=True
        ).encode()
    )
    arrays = [model.K, model.B, model.c, model.x_eq, model.norm_mean, model.norm_std]
    arrays += [a for part in (model.encoder, model.decoder, model.fixed) for layer in part for a in layer]
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=np.float64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class _Writer:
    """Formats arrays as C initialisers in one precision."""

    def __init__(self, precision: str) -> None:
        self.single = precision == "float32"

    def number(self, v: float) -> str:
        if np.isnan(v):
            return "NAN"
        if np.isinf(v):
            return ("-" if v < 0 else "") + ("HUGE_VALF" if self.single else "HUGE_VAL")
        if self.single:
            text = repr(float(np.float32(v)))
            return text + ("f" if ("." in text or "e" in text) else ".0f")
        return repr(float(v))

    def array(self, name: str, values: Any, *, integer: bool = False) -> str:
        flat = np.ravel(np.asarray(values))
        if integer:
            items = [str(int(v)) for v in flat]
            ctype = "int"
        else:
            items = [self.number(float(v)) for v in flat]
            ctype = "real"
        lines = [", ".join(items[i : i + 8]) for i in range(0, len(items), 8)]
        body = ",\n    ".join(lines)
        return f"static const {ctype} {name}[{len(items)}] = {{\n    {body}\n}};\n"


def _identifier(name: str) -> str:
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,40}", name):
        raise InvalidInputError(f"name: expected a C identifier (letters, digits, _; at most 41), got {name!r}")
    return name


def export_c(
    controller: Controller,
    directory: PathLike,
    *,
    name: str = "koopfast_controller",
    precision: str = "float64",
    x_ref: ArrayLike | None = None,
    u_ref: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
) -> ExportedController:
    """Write `controller` as C99: ``<name>.h`` and ``<name>.c`` in `directory`.

    The generated API (every symbol prefixed by `name`)::

        name_state s;                       /* the caller owns it: no allocation anywhere */
        name_init(&s);                      /* = name_reset: back to the first step */
        int status = name_step(&s, x, u);   /* u = the input at the measured state x */
        name_step_reference(&s, x, r, u);   /* MPC: the reference r (n_states) held over the horizon */
        name_applied(&s, u);                /* MPC: the input actually applied, if it differed */

    ``status`` is ``NAME_OK``, ``NAME_ITERATION_LIMIT``, ``NAME_INFEASIBLE`` or
    ``NAME_NON_FINITE``; on a failed solve the step holds the last input within the input bounds,
    as a `ControllerSession` does, and ``s.failures[status]`` counts it.

    Parameters
    ----------
    controller : Controller
        An `LQRController` (either design) or an `MPCController` with the ``"lifted"`` or
        ``"linearised"`` predictor, designed for ``controller.model``.
    directory : path
        Where to write the two files (created if missing; each written atomically).
    name : str
        The C prefix and file name (default ``"koopfast_controller"``).
    precision : {"float64", "float32"}
        The arithmetic of the generated code; float32 is for FPUs without double precision.
    x_ref, u_ref, u_max : array_like, optional
        As `Controller.session`'s: they override the controller's own.

    Returns
    -------
    ExportedController
        The paths written and the model's identity.

    Raises
    ------
    InvalidInputError
        A `name` that is not a C identifier, an unknown `precision`, or a controller that cannot
        be exported: an MPC with the ``"corrected"``, ``"exact"`` or ``"local"`` predictor
        builds a new QP at every step from a linearisation, which has no fixed numbers to bake.
    """
    name = _identifier(name)
    if precision not in PRECISIONS:
        raise InvalidInputError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
    if not isinstance(controller, Controller):
        raise InvalidInputError(f"controller: expected a koopfast Controller, got {type(controller).__name__}")
    model = controller.model
    if getattr(controller, "predictor", None) in ("corrected", "exact", "local"):
        raise InvalidInputError(
            f"controller: the {controller.predictor!r} predictor linearises and condenses a new QP at every step, "  # type: ignore[attr-defined]
            "which needs the model (or the plant) at run time; export an MPC with the 'lifted' or 'linearised' "
            "predictor, or an LQR"
        )
    law = controller.law(model, controller.targets(model, x_ref, u_ref, u_max))
    law_arrays, law_settings = law.tables()
    lift_arrays, lift_settings = model.native().lifting_tables()
    digest = model_sha256(model)
    is_mpc = "j0" in law_arrays
    code = _Code(name, precision, model, digest, controller, lift_arrays, lift_settings)
    if is_mpc:
        header, source = code.mpc(law_arrays, law_settings)
    else:
        header, source = code.lqr(law_arrays)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    h_path = atomic_write(out / f"{name}.h", lambda f: f.write(header.encode()))
    c_path = atomic_write(out / f"{name}.c", lambda f: f.write(source.encode()))
    return ExportedController(h_path, c_path, name, precision, digest, model.n_states, model.n_inputs, is_mpc)


class _Code:
    """The text of one export."""

    def __init__(self, name, precision, model, digest, controller, lift_arrays, lift_settings) -> None:
        self.name, self.upper = name, name.upper()
        self.precision = precision
        self.w = _Writer(precision)
        self.model, self.digest, self.controller = model, digest, controller
        self.lift_arrays, self.lift_settings = lift_arrays, lift_settings
        self.real = "float" if precision == "float32" else "double"
        suffix = "f" if precision == "float32" else ""
        self.fn = {f: f + suffix for f in ("tanh", "expm1", "sin", "log", "hypot", "sqrt", "fabs")}

    # --- the parts every export shares ----------------------------------------------------------
    def identity(self) -> str:
        m = self.model
        system = "unknown" if not m.system else json.dumps(m.system, sort_keys=True)
        describe = self.describe()
        text = (
            f"Controller: {describe}.\n"
            f"Model: {m.kind}, {m.n_states} states {m.state_names}, {m.n_inputs} inputs {m.input_names}, "
            f"{m.n_lifted} lifted, dt = {m.dt!r} s.\n"
            f"System: {system}.\n"
        )
        # Names and records are the user's text: nothing in them may end the comment (or, as a
        # trigraph, splice its lines).
        text = text.replace("*/", "* /").replace("??", "? ?").replace("\r", " ")
        return (
            f"/* Generated by koopfast {__version__}: do not edit; export the controller again instead.\n"
            + "".join(f" * {line}\n" for line in text.splitlines())
            + f" * Model SHA-256: {self.digest}.\n"
            f" * Arithmetic: {self.precision}. Needs only <math.h> (link with -lm); allocates nothing.\n"
            " */\n"
        )

    def describe(self) -> str:
        c = self.controller
        if getattr(c, "kind", "") == "mpc":
            return f"MPC, {c.predictor} predictor, horizon {c.horizon}, max {c.max_iterations} QP iterations per step"
        design = getattr(c, "info", {}).get("design", "given")
        return f"LQR ({design} design, {getattr(c, 'method', '')} method)"

    def header(self, extra_fields: str, extra_api: str, sizes: dict[str, int]) -> str:
        u, n = self.upper, self.name
        defines = "".join(f"#define {u}_{k} {v}\n" for k, v in sizes.items())
        status = "".join(f"#define {u}_{s} {i}\n" for i, s in enumerate(STATUS))
        m = self.model
        return (
            self.identity()
            + f"#ifndef {u}_H\n#define {u}_H\n\n"
            + f"typedef {self.real} {n}_real;\n\n"
            + f"#define {u}_N_STATES {m.n_states}\n#define {u}_N_INPUTS {m.n_inputs}\n"
            + f"#define {u}_DT {m.dt!r}\n"
            + defines
            + f'#define {u}_MODEL_SHA256 "{self.digest}"\n'
            + f"extern const char {n}_model_sha256[65];\n\n"
            + "/* What a step returns; on a failed solve the last input is held within the input bounds. */\n"
            + status
            + "\n/* Every step's memory and scratch: the caller owns it (static, on its stack, anywhere). */\n"
            + "typedef struct {\n"
            + "    long step;                 /* steps since init/reset */\n"
            + f"    unsigned long failures[4]; /* steps per status (failures[{u}_OK] counts the good ones) */\n"
            + extra_fields
            + f"}} {n}_state;\n\n"
            + "/* Back to the first step (init = reset). */\n"
            + f"void {n}_init({n}_state *s);\nvoid {n}_reset({n}_state *s);\n"
            + f"/* u[{u}_N_INPUTS] at the measured state x[{u}_N_STATES]; advances one step. */\n"
            + f"int {n}_step({n}_state *s, const {n}_real *x, {n}_real *u);\n"
            + extra_api
            + f"/* sizeof({n}_state), for a binding that allocates the state itself. */\n"
            + f"unsigned long {n}_state_size(void);\n"
            + f"\n#endif /* {u}_H */\n"
        )

    def prelude(self) -> str:
        n = self.name
        return (
            self.identity()
            + f'#include <math.h>\n#include "{n}.h"\n\n'
            + f"typedef {n}_real real;\n"
            + f'const char {n}_model_sha256[65] = "{self.digest}";\n\n'
            + f"unsigned long {n}_state_size(void) {{ return (unsigned long)sizeof({n}_state); }}\n\n"
        )

    def lifting(self) -> tuple[str, int]:
        """The arrays and `lift` (z = Φ(x)), and the scratch width it needs."""
        a, s, w, fn = self.lift_arrays, self.lift_settings, self.w, self.fn
        kind, n = s["lifting"], int(s["n_states"])
        if kind == "linear":
            return (
                "static void lift(const real *x, real *z, real *a, real *b) {\n    int i;\n    (void)a; (void)b;\n"
                "    for (i = 0; i < N_STATES; i++) z[i] = x[i];\n}\n\n"
            ), 1
        lead = 0 if kind == "autoencoder" else n  # z[:n] = x − x_eq before the encoder's part
        parts = [w.array("X_EQ", a["x_eq"])] if lead else []
        parts += [w.array("NORM_MEAN", a["norm_mean"]), w.array("NORM_STD", a["norm_std"])]
        parts.append(w.array("ENCODED_EQ", a["encoded_eq"]))
        width = n
        body = ["    int i, offset = 0;"]
        if lead:
            body.append("    for (i = 0; i < N_STATES; i++) z[i] = x[i] - X_EQ[i];")
        for k in range(int(s["nets"])):
            layers = int(s[f"net{k}.layers"])
            act = s[f"net{k}.activation"]
            body.append("    normalise(x, a);")
            for j in range(layers):
                wt = a[f"net{k}.{j}.weight"]
                width = max(width, *wt.shape)
                parts += [w.array(f"NET{k}_W{j}", wt.T), w.array(f"NET{k}_B{j}", a[f"net{k}.{j}.bias"])]
                last = j == layers - 1
                src, dst = ("a", "b") if j % 2 == 0 else ("b", "a")
                body.append(
                    f"    dense(NET{k}_W{j}, NET{k}_B{j}, {wt.shape[0]}, {wt.shape[1]}, {src}, {dst}, "
                    f"{'ACT_IDENTITY' if last else 'ACT_' + act.upper()});"
                )
            out = "b" if layers % 2 == 1 else "a"
            n_out = a[f"net{k}.{layers - 1}.weight"].shape[0]
            body.append(f"    for (i = 0; i < {n_out}; i++) z[{lead} + offset + i] = {out}[i];")
            body.append(f"    offset += {n_out};")
        if s["dictionary"] == "true":
            wt = a["dictionary.weight"]
            width = max(width, *wt.shape)
            parts += [w.array("DICT_W", wt.T), w.array("DICT_B", a["dictionary.bias"])]
            body.append("    normalise(x, a);")
            body.append(f"    dense(DICT_W, DICT_B, {wt.shape[0]}, {wt.shape[1]}, a, b, ACT_IDENTITY);")
            mapping = s["dictionary.map"]
            if mapping == "cos":
                body.append(f"    for (i = 0; i < {wt.shape[0]}; i++) b[i] = {fn['sin']}(b[i] + HALF_PI);")
            else:
                body.append("    {\n        real norm = 0;")
                body.append("        for (i = 0; i < N_STATES; i++) norm += a[i] * a[i];")
                if mapping == "gaussian":
                    parts.append(w.array("DICT_HALF_INV_SQ", a["dictionary.half_inv_sq"]))
                    body.append(
                        f"        for (i = 0; i < {wt.shape[0]}; i++) {{\n"
                        "            real e = b[i] - DICT_HALF_INV_SQ[i] * norm;\n"
                        f"            b[i] = {fn['expm1']}(e > 0 ? 0 : e) + 1;\n        }}"
                    )
                else:
                    body.append(
                        f"        for (i = 0; i < {wt.shape[0]}; i++) {{\n"
                        "            real sq = b[i] + norm;\n"
                        f"            b[i] = sq > 0 ? (real)0.5 * sq * {fn['log']}(sq) : 0;\n        }}"
                    )
                body.append("    }")
            body.append(f"    for (i = 0; i < {wt.shape[0]}; i++) z[{lead} + offset + i] = b[i];")
        body.append(f"    for (i = 0; i < {len(a['encoded_eq'])}; i++) z[{lead} + i] -= ENCODED_EQ[i];")
        helpers = (
            "#define ACT_IDENTITY 0\n#define ACT_TANH 1\n#define ACT_RELU 2\n#define ACT_ELU 3\n#define ACT_SELU 4\n"
            "#define HALF_PI ((real)1.57079632679489661923)\n"
            "#define SELU_ALPHA ((real)1.6732632423543773)\n#define SELU_SCALE ((real)1.0507009873554805)\n\n"
            "/* x̃ = (x − μ)/σ */\n"
            "static void normalise(const real *x, real *a) {\n    int i;\n"
            "    for (i = 0; i < N_STATES; i++) a[i] = (x[i] - NORM_MEAN[i]) / NORM_STD[i];\n}\n\n"
            "/* out = act(W in + bias) with Wᵀ (n_in, n_out) row-major: out accumulates Wᵀ's rows, the\n"
            " * terms in the core's order, and the inner loop runs over the outputs, so it vectorises. */\n"
            "static void dense(const real *wt, const real *bias, int n_out, int n_in, const real *in, real *out,\n"
            "                  int act) {\n"
            "    int o, i;\n    for (o = 0; o < n_out; o++) out[o] = bias[o];\n"
            "    for (i = 0; i < n_in; i++) {\n        const real *row = wt + i * n_out;\n        real v = in[i];\n"
            "        for (o = 0; o < n_out; o++) out[o] += row[o] * v;\n    }\n"
            "    for (o = 0; o < n_out; o++) {\n        real v = out[o];\n"
            "        switch (act) {\n"
            f"        case ACT_TANH: v = {fn['tanh']}(v); break;\n"
            "        case ACT_RELU: v = v < 0 ? 0 : v; break;\n"
            f"        case ACT_ELU: v = v > 0 ? v : {fn['expm1']}(v); break;\n"
            f"        case ACT_SELU: v = v > 0 ? SELU_SCALE * v : SELU_SCALE * SELU_ALPHA * {fn['expm1']}(v); break;\n"
            "        default: break;\n        }\n        out[o] = v;\n    }\n}\n\n"
        )
        lift = "/* z = Φ(x) */\nstatic void lift(const real *x, real *z, real *a, real *b) {\n"
        lift += "\n".join(body) + "\n}\n\n"
        return "".join(parts) + "\n" + helpers + lift, width

    def common_defines(self, extra: dict[str, int]) -> str:
        m = self.model
        d = {"N_STATES": m.n_states, "N_INPUTS": m.n_inputs, **extra}
        return "".join(f"#define {k} {v}\n" for k, v in d.items()) + "\n"

    # --- LQR ------------------------------------------------------------------------------------
    def lqr(self, arrays: dict[str, np.ndarray]) -> tuple[str, str]:
        m = self.model
        n, p = m.n_states, m.n_lifted
        weight, bias = arrays["law.weight"], arrays["law.bias"]
        # A gain on the state alone (the linearised design) reads z[:n] = x − x_eq only: no lifting.
        state_only = self.lift_settings["lifting"] != "autoencoder" and not np.any(weight[:, n:])
        name, w = self.name, self.w
        if state_only:
            width_p, scratch, weight = n, 1, weight[:, :n]
            linear = self.lift_settings["lifting"] == "linear"  # Φ(x) = x; else z[:n] = x − x_eq
            lifting = ("" if linear else w.array("X_EQ", self.lift_arrays["x_eq"])) + (
                "\nstatic void lift(const real *x, real *z, real *a, real *b) {\n    int i;\n    (void)a; (void)b;\n"
                f"    for (i = 0; i < N_STATES; i++) z[i] = {'x[i]' if linear else 'x[i] - X_EQ[i]'};\n}}\n\n"
            )
        else:
            width_p = p
            lifting, scratch = self.lifting()
        fields = f"    {name}_real z[{width_p}];          /* Φ(x) */\n    {name}_real scratch[2][{scratch}];\n"
        header = self.header(fields, "", {"N_LIFTED_READ": width_p})
        source = (
            self.prelude()
            + self.common_defines({"P": width_p})
            + lifting
            + w.array("LAW_W", weight)
            + w.array("LAW_B", bias)
            + w.array("U_MIN", arrays["u_min"])
            + w.array("U_MAX", arrays["u_max"])
            + Template(LQR_C).substitute(name=name)
        )
        return header, source

    # --- MPC ------------------------------------------------------------------------------------
    def mpc(self, a: dict[str, np.ndarray], s: dict[str, str]) -> tuple[str, str]:
        name, u, w = self.name, self.upper, self.w
        horizon, m, q, p, nv = (int(s[k]) for k in ("horizon", "n_inputs", "n_outputs", "n_predictor", "n_vars"))
        n_u = horizon * m
        rows = a["rows"].astype(int)
        n_rows = len(rows)
        soft = a["soft"].astype(int)
        n_soft = len(soft)
        lifted = s["predictor"] == "lifted"
        if lifted:
            lifting, scratch = self.lifting()
        else:
            lifting, scratch = "", 1
        trajectory = s["reference"] == "trajectory"
        theta_t_q = a["theta_t_q"]
        parts = [lifting]
        parts.append(w.array("J0", a["j0"].T))  # columns of J₀, as the solver reads them
        parts.append(w.array("TQP_T", a["theta_t_q_psi"].T))  # (p, N m): g accumulates its rows
        # g's reference term: ΘᵀQ̄ (Ξ − R). With one reference row r over the horizon it is
        # ΘᵀQ̄Ξ − (Σₖ ΘᵀQ̄ₖ) r, which needs (N m, q) numbers instead of (N m, N q).
        parts.append(w.array("TQXI", theta_t_q @ a["xi"]))
        parts.append(w.array("TQSUM", theta_t_q.reshape(n_u, horizon, q).sum(axis=1)))
        if trajectory:
            parts.append(w.array("TQ", theta_t_q))
        parts.append(w.array("REFERENCES", a["references"]))
        parts.append(w.array("R_W", a["r"]))
        u_path = a.get("u_path")
        parts.append(w.array("U_PATH", a["u_ref"] if u_path is None else u_path))
        for key, c_name in (("u_min", "U_MIN"), ("u_max", "U_MAX"), ("du_max", "DU_MAX"), ("u_start", "U_START")):
            parts.append(w.array(c_name, a[key]))
        if n_soft:
            idx = np.array([k * q + i for k in range(horizon) for i in soft])
            parts.append(w.array("PSI_SOFT", a["psi"][idx]))
            parts.append(w.array("XI_SOFT", a["xi"][idx]))
            parts.append(w.array("THETA_SOFT", a["theta"][idx]))
            parts.append(w.array("Y_MIN", a["y_min"]))
            parts.append(w.array("Y_MAX", a["y_max"]))
        parts.append(w.array("ROW_KIND", rows[:, 0], integer=True))
        parts.append(w.array("ROW_STEP", rows[:, 1], integer=True))
        parts.append(w.array("ROW_INDEX", rows[:, 2], integer=True))
        parts.append(w.array("ROW_SLACK", rows[:, 3], integer=True))
        parts.append(w.array("ROW_UPPER", rows[:, 4], integer=True))
        parts.append(w.array("ROW_AMAX", a["row_amax"]))
        parts.append(w.array("SHIFT", a["shift"], integer=True))
        defines = {
            "P": p,
            "Q": q,
            "M": m,
            "HORIZON": horizon,
            "N_U": n_u,
            "N_VARS": nv,
            "N_ROWS": n_rows,
            "N_SOFT": n_soft,
            "REFERENCE_ROWS": len(a["references"]),
            "U_PATH_ROWS": 1 if u_path is None else len(u_path),
            "MAX_ITERATIONS": int(s["max_iterations"]),
            "LIFTED": int(lifted),
            "TRAJECTORY": int(trajectory),
        }
        fields = (
            f"    {name}_real u_prev[{m}];     /* the last input applied (rate bounds, a failed step) */\n"
            f"    int active[{nv}], n_active;  /* the last plan's active constraints */\n"
            f"    int warm[{nv}], n_warm;\n"
            "    int iterations;            /* the last solve's additions and drops */\n"
            f"    {name}_real z[{p}];          /* the predictor's initial state */\n"
            f"    {name}_real scratch[2][{scratch}];\n"
            f"    {name}_real free_soft[{max(1, horizon * n_soft)}];\n"
            f"    {name}_real g[{nv}], b[{n_rows}], scale[{n_rows}];\n"
            f"    {name}_real x[{nv}], d[{nv}], dir[{nv}], dual[{nv}], mult[{nv}];\n"
            f"    int rows[{nv}];\n"
            f"    {name}_real J[{nv * nv}], R[{nv * nv}];\n"
        )
        api = (
            f"/* As {name}_step, with the output reference r[{u}_N_OUTPUTS] (a state) held over the horizon\n"
            " * instead of the exported one; the input reference stays the exported one. */\n"
            f"int {name}_step_reference({name}_state *s, const {name}_real *x, const {name}_real *r, {name}_real *u);\n"
            f"/* The input actually applied at the last step (a saturating plant, an override), where it\n"
            " * differed from the one returned: the rate bounds and the next step start from it. */\n"
            f"void {name}_applied({name}_state *s, const {name}_real *u);\n"
            f"/* The last step's QP iterations (constraints added and dropped; at most {u}_MAX_ITERATIONS). */\n"
            f"int {name}_iterations(const {name}_state *s);\n"
        )
        sizes = {"HORIZON": horizon, "N_OUTPUTS": q, "N_VARS": nv, "N_ROWS": n_rows}
        sizes["MAX_ITERATIONS"] = int(s["max_iterations"])
        header = self.header(fields, api, sizes)
        source = (
            self.prelude()
            + self.common_defines(defines)
            + f"#define TOL {TOLERANCE[self.precision]}\n"
            + f"#define SLACK_WEIGHT ((real){w.number(float(s['slack_weight']))})\n\n"
            + "".join(parts)
            + Template(MPC_C).substitute(name=name, **{f: self.fn[f] for f in ("hypot", "sqrt", "fabs")})
        )
        return header, source


LQR_C = """
#define STATUS_OK 0
#define STATUS_NON_FINITE 3

void ${name}_reset(${name}_state *s) {
    int i;
    s->step = 0;
    for (i = 0; i < 4; i++) s->failures[i] = 0;
}

void ${name}_init(${name}_state *s) { ${name}_reset(s); }

/* u = clamp(W Φ(x) + w, u_min, u_max); NaN passes through the clamp, as in the core. */
int ${name}_step(${name}_state *s, const real *x, real *u) {
    int j, i, status = STATUS_OK;
    lift(x, s->z, s->scratch[0], s->scratch[1]);
    for (j = 0; j < N_INPUTS; j++) {
        real v = LAW_B[j];
        for (i = 0; i < P; i++) v += LAW_W[j * P + i] * s->z[i];
        v = v < U_MIN[j] ? U_MIN[j] : (v > U_MAX[j] ? U_MAX[j] : v);
        if (!(v - v == 0)) status = STATUS_NON_FINITE;
        u[j] = v;
    }
    s->failures[status]++;
    s->step++;
    return status;
}
"""

MPC_C = """
#define STATUS_OK 0
#define STATUS_ITERATION_LIMIT 1
#define STATUS_INFEASIBLE 2
#define STATUS_NON_FINITE 3
#define KIND_INPUT 0
#define KIND_RATE 1
#define KIND_OUTPUT 2
#define KIND_SLACK 3

static int is_finite(real v) { return v - v == 0; }

void ${name}_reset(${name}_state *s) {
    int i;
    s->step = 0;
    for (i = 0; i < 4; i++) s->failures[i] = 0;
    /* u₋₁ of the first step: the input reference held within the input bounds */
    for (i = 0; i < M; i++) {
        real v = U_START[i];
        s->u_prev[i] = v < U_MIN[i] ? U_MIN[i] : (v > U_MAX[i] ? U_MAX[i] : v);
    }
    s->n_active = 0;
    s->n_warm = 0;
    s->iterations = 0;
}

void ${name}_init(${name}_state *s) { ${name}_reset(s); }

void ${name}_applied(${name}_state *s, const real *u) {
    int i;
    for (i = 0; i < M; i++) s->u_prev[i] = u[i];
}

/* aᵢ · v for row i of the constraints A x ≥ b, from the row's structure (an input or rate bound
 * touches one or two inputs, a soft output bound Θ's row and its slack). */
static real row_dot(int i, const real *v) {
    int k = ROW_STEP[i], j = ROW_INDEX[i];
    real sign = ROW_UPPER[i] ? -1 : 1;
    switch (ROW_KIND[i]) {
    case KIND_INPUT: return sign * v[k * M + j];
    case KIND_RATE: return sign * v[k * M + j] - (k > 0 ? sign * v[(k - 1) * M + j] : 0);
#if N_SOFT > 0
    case KIND_OUTPUT: {
        const real *theta = THETA_SOFT + (k * N_SOFT + ROW_SLACK[i]) * N_U;
        int c;
        real sum = 0;
        for (c = 0; c < N_U; c++) sum += sign * theta[c] * v[c];
        return sum + v[N_U + ROW_SLACK[i]];
    }
#endif
    default: return v[N_U + ROW_SLACK[i]];
    }
}

/* aᵢ · x − bᵢ */
static real slack(const ${name}_state *s, const real *x, int i) { return row_dot(i, x) - s->b[i]; }

/* d = Jᵀ aᵢ (J[k * N_VARS + r] = J(r, k): column k is contiguous), from row i's structure. */
static void project_row(${name}_state *s, int i) {
    int k, step = ROW_STEP[i], j = ROW_INDEX[i];
    real sign = ROW_UPPER[i] ? -1 : 1;
    for (k = 0; k < N_VARS; k++) {
        const real *col = s->J + k * N_VARS;
        real v;
        switch (ROW_KIND[i]) {
        case KIND_INPUT: v = sign * col[step * M + j]; break;
        case KIND_RATE: v = sign * col[step * M + j] - (step > 0 ? sign * col[(step - 1) * M + j] : 0); break;
        default: v = row_dot(i, col); break;
        }
        s->d[k] = v;
    }
}

static int violated(const ${name}_state *s, const real *x, int i) { return slack(s, x, i) < -TOL * s->scale[i]; }

static int is_active(const ${name}_state *s, int q, int i) {
    int k;
    for (k = 0; k < q; k++)
        if (s->rows[k] == i) return 1;
    return 0;
}

/* (c, s) with c·a + s·b = h ≥ 0 and −s·a + c·b = 0 */
static void givens(real a, real b, real *c, real *sn, real *h) {
    *h = ${hypot}(a, b);
    if (*h == 0) { *c = 1; *sn = 0; } else { *c = a / *h; *sn = b / *h; }
}

/* Columns i and k of J rotated */
static void rotate_columns(real *J, int i, int k, real c, real sn) {
    int r;
    for (r = 0; r < N_VARS; r++) {
        real a = J[i * N_VARS + r], b = J[k * N_VARS + r];
        J[i * N_VARS + r] = c * a + sn * b;
        J[k * N_VARS + r] = -sn * a + c * b;
    }
}

#define RR(i, col) s->R[(col) * N_VARS + (i)]

static void add_constraint(${name}_state *s, int *q, int row, real multiplier) {
    int k;
    real c, sn, h;
    for (k = N_VARS - 1; k > *q; k--) {
        givens(s->d[k - 1], s->d[k], &c, &sn, &h);
        s->d[k - 1] = h;
        s->d[k] = 0;
        rotate_columns(s->J, k - 1, k, c, sn);
    }
    for (k = 0; k <= *q; k++) RR(k, *q) = s->d[k];
    s->rows[*q] = row;
    s->mult[*q] = multiplier;
    (*q)++;
}

static void drop_constraint(${name}_state *s, int *q, int l) {
    int col, i, j, k;
    real c, sn, h;
    for (col = l; col < *q - 1; col++)
        for (i = 0; i < *q; i++) RR(i, col) = RR(i, col + 1);
    for (i = 0; i < *q; i++) RR(i, *q - 1) = 0;
    for (j = l; j < *q - 1; j++) {
        givens(RR(j, j), RR(j + 1, j), &c, &sn, &h);
        RR(j, j) = h;
        RR(j + 1, j) = 0;
        for (k = j + 1; k < *q - 1; k++) {
            real a = RR(j, k), b = RR(j + 1, k);
            RR(j, k) = c * a + sn * b;
            RR(j + 1, k) = -sn * a + c * b;
        }
        rotate_columns(s->J, j, j + 1, c, sn);
    }
    for (k = l; k < *q - 1; k++) {
        s->rows[k] = s->rows[k + 1];
        s->mult[k] = s->mult[k + 1];
    }
    (*q)--;
}

/* min ½ xᵀGx + gᵀx s.t. A x ≥ b by the dual active-set method (Goldfarb–Idnani), J₀ = L⁻ᵀ. */
static int solve_qp(${name}_state *s) {
    int i, k, r, q = 0, iterations = 0;
    real *x = s->x, *d = s->d, *z = s->dir;
    for (i = 0; i < N_VARS * N_VARS; i++) { s->J[i] = J0[i]; s->R[i] = 0; }
    for (k = 0; k < N_VARS; k++) {
        real v = 0;
        for (r = 0; r < N_VARS; r++) v += s->J[k * N_VARS + r] * s->g[r];
        d[k] = v;
    }
    for (r = 0; r < N_VARS; r++) {
        real v = 0;
        for (k = 0; k < N_VARS; k++) v += s->J[k * N_VARS + r] * d[k];
        x[r] = -v;
    }
    for (i = 0; i < N_ROWS; i++) {
        real bi = s->b[i];
        s->scale[i] = 1 + ${fabs}(bi) + ROW_AMAX[i];
    }
    for (;;) {
        int p = -1;
        real u_new = 0;
        for (k = 0; k < s->n_warm && p < 0; k++) {
            int w = s->warm[k];
            if (w < N_ROWS && !is_active(s, q, w) && violated(s, x, w)) p = w;
        }
        if (p < 0) {
            real worst = 0;
            for (i = 0; i < N_ROWS; i++) {
                if (is_active(s, q, i) || !violated(s, x, i)) continue;
                {
                    real v = slack(s, x, i) / s->scale[i];
                    if (p < 0 || v < worst) { p = i; worst = v; }
                }
            }
        }
        if (p < 0) break;
        for (;;) {
            real t1 = HUGE_VAL, t2, t, free_norm = 0, d_norm = 0;
            int drop = -1;
            if (++iterations > MAX_ITERATIONS) {
                s->n_active = q;
                s->iterations = MAX_ITERATIONS;
                return STATUS_ITERATION_LIMIT;
            }
            project_row(s, p);
            for (r = 0; r < N_VARS; r++) z[r] = 0;
            for (k = q; k < N_VARS; k++)
                for (r = 0; r < N_VARS; r++) z[r] += d[k] * s->J[k * N_VARS + r];
            for (i = q - 1; i >= 0; i--) {
                real v = d[i];
                for (k = i + 1; k < q; k++) v -= RR(i, k) * s->dual[k];
                s->dual[i] = v / RR(i, i);
            }
            for (k = 0; k < q; k++) {
                if (s->dual[k] > 0) {
                    real ratio = s->mult[k] / s->dual[k];
                    if (ratio < t1) { t1 = ratio; drop = k; }
                }
            }
            for (k = q; k < N_VARS; k++) free_norm += d[k] * d[k];
            for (k = 0; k < N_VARS; k++) d_norm += d[k] * d[k];
            if (${sqrt}(free_norm) > TOL * ${sqrt}(d_norm)) {
                t2 = -slack(s, x, p) / row_dot(p, z);
            } else {
                t2 = HUGE_VAL;
            }
            t = t1 < t2 ? t1 : t2;
            if (!is_finite(t)) { s->n_active = q; s->iterations = iterations; return STATUS_INFEASIBLE; }
            for (k = 0; k < q; k++) s->mult[k] -= t * s->dual[k];
            u_new += t;
            if (is_finite(t2))
                for (r = 0; r < N_VARS; r++) x[r] += t * z[r];
            if (t2 <= t1) { add_constraint(s, &q, p, u_new); break; }
            drop_constraint(s, &q, drop);
        }
    }
    s->n_active = q;
    s->iterations = iterations;
    return STATUS_OK;
}

/* The plan from z (s->z) at step s->step with the output references r₁ … r_N: rows of
 * REFERENCES from `ref_rows` on (the last held), or `one` over the whole horizon. */
static int plan(${name}_state *s, const real *one) {
    int i, k, j, c;
    real *g = s->g;
    for (i = 0; i < N_U; i++) g[i] = 0;
    for (c = 0; c < P; c++) {
        const real *row = TQP_T + c * N_U;
        real zc = s->z[c];
        for (i = 0; i < N_U; i++) g[i] += row[i] * zc;
    }
#if TRAJECTORY
    if (!one) {
        /* g −= ΘᵀQ̄ (R − Ξ) with R the rows step + 1 … step + N */
        for (k = 0; k < HORIZON; k++) {
            long row = s->step + k + 1;
            const real *ref = REFERENCES + (row < REFERENCE_ROWS ? row : REFERENCE_ROWS - 1) * Q;
            for (i = 0; i < N_U; i++) {
                real v = 0;
                for (c = 0; c < Q; c++) v += TQ[i * HORIZON * Q + k * Q + c] * ref[c];
                g[i] -= v;
            }
        }
        for (i = 0; i < N_U; i++) g[i] += TQXI[i];
    } else
#endif
    {
        const real *ref = one ? one : REFERENCES;
        for (i = 0; i < N_U; i++) {
            real v = 0;
            for (c = 0; c < Q; c++) v += TQSUM[i * Q + c] * ref[c];
            g[i] += TQXI[i] - v;
        }
    }
    /* − R̄ U_ref, the input references at steps step … step + N − 1 */
    for (k = 0; k < HORIZON; k++) {
        long row = s->step + k;
        const real *ur = U_PATH + (row < U_PATH_ROWS ? row : U_PATH_ROWS - 1) * M;
        for (j = 0; j < M; j++) {
            real v = 0;
            for (c = 0; c < M; c++) v += R_W[j * M + c] * ur[c];
            g[k * M + j] -= v;
        }
    }
    for (i = N_U; i < N_VARS; i++) g[i] = (real)0.5 * SLACK_WEIGHT; /* ½ρ(s² + s) */
#if N_SOFT > 0
    for (i = 0; i < HORIZON * N_SOFT; i++) {
        real v = XI_SOFT[i];
        for (c = 0; c < P; c++) v += PSI_SOFT[i * P + c] * s->z[c];
        s->free_soft[i] = v;
    }
#endif
    for (i = 0; i < N_ROWS; i++) {
        int jj = ROW_INDEX[i], up = ROW_UPPER[i];
        real v = 0;
        switch (ROW_KIND[i]) {
        case KIND_INPUT: v = up ? -U_MAX[jj] : U_MIN[jj]; break;
        case KIND_RATE: {
            real prev = ROW_STEP[i] == 0 ? s->u_prev[jj] : 0;
            v = up ? -prev - DU_MAX[jj] : prev - DU_MAX[jj];
            break;
        }
#if N_SOFT > 0
        case KIND_OUTPUT: {
            real y = s->free_soft[ROW_STEP[i] * N_SOFT + ROW_SLACK[i]];
            v = up ? y - Y_MAX[jj] : Y_MIN[jj] - y;
            break;
        }
#endif
        default: break;
        }
        s->b[i] = v;
    }
    for (i = 0; i < N_VARS; i++)
        if (!is_finite(g[i])) return STATUS_NON_FINITE;
    for (i = 0; i < N_ROWS; i++)
        if (s->b[i] != s->b[i] || s->b[i] == HUGE_VAL) return STATUS_NON_FINITE;
    {
        int status = solve_qp(s);
        if (status != STATUS_OK) return status;
    }
    for (i = 0; i < N_U; i++)
        if (!is_finite(s->x[i])) return STATUS_NON_FINITE;
    return STATUS_OK;
}

static int step_with(${name}_state *s, const real *x, const real *one, real *u) {
    int i, j, status;
    /* the last plan's active rows one step on: the warm start */
    s->n_warm = 0;
    for (i = 0; i < s->n_active; i++) {
        int w = SHIFT[s->active[i]];
        if (w >= 0) s->warm[s->n_warm++] = w;
    }
#if LIFTED
    lift(x, s->z, s->scratch[0], s->scratch[1]);
#else
    for (i = 0; i < P; i++) s->z[i] = x[i];
#endif
    status = plan(s, one);
    if (status == STATUS_OK) {
        for (i = 0; i < s->n_active; i++) s->active[i] = s->rows[i];
    } else {
        s->n_active = 0;
    }
    for (j = 0; j < M; j++) {
        real v = status == STATUS_OK ? s->x[j] : s->u_prev[j];
        v = v < U_MIN[j] ? U_MIN[j] : (v > U_MAX[j] ? U_MAX[j] : v);
        u[j] = v;
        s->u_prev[j] = v;
    }
    s->failures[status]++;
    s->step++;
    return status;
}

int ${name}_step(${name}_state *s, const real *x, real *u) { return step_with(s, x, 0, u); }

int ${name}_iterations(const ${name}_state *s) { return s->iterations; }

int ${name}_step_reference(${name}_state *s, const real *x, const real *r, real *u) { return step_with(s, x, r, u); }
"""


class CompiledController:
    """An exported controller compiled into a shared library and stepped from Python through
    ctypes (`compile_c`): the C code itself, to check against the session before it goes to the
    hardware.

    Parameters
    ----------
    exported : ExportedController
        What was compiled.
    library : Path
        The shared library (loaded with ctypes; its state struct allocated here).
    """

    def __init__(self, exported: ExportedController, library: Path) -> None:
        self.exported, self.library = exported, library
        self._lib = ctypes.CDLL(str(library))
        self._real = ctypes.c_float if exported.precision == "float32" else ctypes.c_double
        size = getattr(self._lib, f"{exported.name}_state_size")
        size.restype = ctypes.c_ulong
        self._state = ctypes.create_string_buffer(size())
        self._call("init")

    def _call(self, function: str, *args: Any) -> int:
        return int(getattr(self._lib, f"{self.exported.name}_{function}")(self._state, *args))

    def _vector(self, name: str, values: ArrayLike, size: int) -> Any:
        v = np.ascontiguousarray(values, dtype=np.float64)
        if v.shape != (size,):
            raise InvalidInputError(f"{name}: expected shape ({size},), got {v.shape}")
        return (self._real * size)(*v)

    def reset(self) -> None:
        """Back to the first step (``<name>_reset``)."""
        self._call("reset")

    def step(self, x: ArrayLike, reference: ArrayLike | None = None) -> tuple[np.ndarray, int]:
        """One ``<name>_step`` at the measured state `x` (``<name>_step_reference`` with an MPC's
        output `reference`): the input as float64 and the status (an index of `STATUS`)."""
        e = self.exported
        u = (self._real * e.n_inputs)()
        xs = self._vector("x", x, e.n_states)
        if reference is None:
            status = self._call("step", xs, u)
        else:
            if not e.mpc:
                raise InvalidInputError("reference: only an exported MPC takes a reference per step")
            status = self._call("step_reference", xs, self._vector("reference", reference, e.n_states), u)
        return np.array(u[:], dtype=np.float64), status

    def applied(self, u: ArrayLike) -> None:
        """``<name>_applied``: the input actually applied at the last step (an MPC only)."""
        if not self.exported.mpc:
            raise InvalidInputError("u: only an exported MPC remembers its last input")
        self._call("applied", self._vector("u", u, self.exported.n_inputs))

    @property
    def iterations(self) -> int:
        """The last step's QP iterations (an MPC; 0 for an LQR)."""
        return self._call("iterations") if self.exported.mpc else 0


def compile_c(exported: ExportedController, directory: PathLike | None = None, *, cc: str = "cc") -> CompiledController:
    """Compile `exported` with ``cc -std=c99 -Wall -Wextra -Werror -O2`` into a shared library
    (in `directory`, default a new temporary folder) and load it.

    Parameters
    ----------
    exported : ExportedController
        What `export_c` wrote.
    directory : path, optional
        Where the library goes.
    cc : str
        The C compiler.

    Returns
    -------
    CompiledController

    Raises
    ------
    RuntimeError
        If the compiler fails (its messages included).
    """
    out = Path(tempfile.mkdtemp(prefix="koopfast-c-") if directory is None else directory)
    library = out / f"lib{exported.name}.so"
    command = [cc, *CFLAGS, "-fPIC", "-shared", str(exported.source), "-o", str(library), "-lm"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{done.stderr}")
    return CompiledController(exported, library)
