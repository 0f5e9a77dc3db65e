"""The `koopfast` command line: generate a dataset, train, evaluate, control, reproduce the paper.

Every subcommand has --help; outputs are written atomically; bad arguments or files exit with
status 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import sys

from . import commands
from ._core import InvalidInputError
from ._defaults import DEFAULT_MEMBERS
from .systems import SYSTEMS


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="koopfast", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser(
        "generate",
        help="generate a dataset of a built-in system (defaults: its protocol; the pendulum's is the paper's)",
    )
    gen.add_argument("--out", required=True, help="output .npz file")
    gen.add_argument("--system", choices=sorted(SYSTEMS), default="pendulum")
    gen.add_argument(
        "--param", action="append", metavar="NAME=VALUE", help="a system parameter, e.g. --param mu=2 (repeatable)"
    )
    gen.add_argument("--n-trajectories", type=int, default=8000)
    gen.add_argument("--n-steps", type=int, default=None, help="steps per trajectory (default: the system's protocol)")
    gen.add_argument("--dt", type=float, default=None, help="step (default: the system's protocol)")
    gen.add_argument(
        "--x0-low",
        type=float,
        nargs="+",
        default=None,
        help="lower corner of the start box (one number or one per state)",
    )
    gen.add_argument("--x0-high", type=float, nargs="+", default=None, help="upper corner of the start box")
    gen.add_argument(
        "--u-low", type=float, nargs="+", default=None, help="lower input bound (one number or one per input)"
    )
    gen.add_argument("--u-high", type=float, nargs="+", default=None, help="upper input bound")
    gen.add_argument("--input-kind", choices=["uniform", "bang"], default="uniform")
    gen.add_argument("--process-noise-var", type=float, default=1e-3)
    gen.add_argument("--measurement-noise-var", type=float, default=0.0)
    gen.add_argument("--seed", type=int, default=0)
    gen.set_defaults(run=commands.generate)

    tr = sub.add_parser(
        "train",
        help="train the default model (RLDK on a tuned dictionary, kept where it beats DMDc and that "
        "dictionary), a given network, or a least-squares baseline on a dataset file",
        description="Train a model. Flags left out take the model kind's defaults "
        "(koopfast.learn.TrainConfig.for_kind).",
    )
    tr.add_argument("--data", required=True, help="dataset .npz from `koopfast generate`")
    tr.add_argument("--out", required=True, help="output model .npz (a .checkpoint.npz and .history.json go beside it)")
    tr.add_argument(
        "--kind",
        choices=["default", "rldk", "autoencoder", "dmdc", "fourier", "rbf"],
        default="default",
        help="default: the best of DMDc, EDMDc on a tuned Fourier dictionary, RLDK on it and the network "
        "ensemble, by the validation score, among those that pass the control checks "
        "(koopfast.learn.train_default; the network flags put one network of theirs in place of both); rldk, "
        "autoencoder: that network alone; dmdc, fourier, rbf: "
        "least-squares baselines, no training (EDMDc on random Fourier features or Gaussian RBFs, with "
        "--n-features and --length-scale)",
    )
    tr.add_argument("--preset", choices=["paper"], help="'paper': the authors' 2->6x8 SELU network")
    tr.add_argument("--hidden", type=int, nargs="+", help="hidden widths (default: RLDK 64 64, autoencoder 128 128)")
    tr.add_argument("--activation", choices=["tanh", "selu", "relu", "elu", "identity"], help="default tanh")
    tr.add_argument("--n-observables", type=int, help="learned observables (default 16; the default model's RLDK: 4)")
    tr.add_argument("--n-features", type=int, default=100, help="fourier, rbf: dictionary size")
    tr.add_argument(
        "--length-scale", type=_positive_float, default=1.0, help="fourier, rbf: length scale in standardised units"
    )
    # Defaults (None) come from TrainConfig, so they are defined once.
    tr.add_argument("--budget", type=_positive_float, help="training seconds, the final refit included")
    tr.add_argument("--max-epochs", type=int, help="epoch budget")
    tr.add_argument("--horizon", type=int, help="steps of the multi-step loss")
    tr.add_argument("--batch-size", type=int, help="trajectory windows per batch")
    tr.add_argument("--lr", type=_positive_float, help="Adam learning rate")
    tr.add_argument("--keep", choices=["last", "best"], help="final weights, or the best on validation")
    tr.add_argument(
        "--dtype",
        choices=["float64", "float32"],
        help="network precision while training (default float64; the least squares are float64 either way)",
    )
    tr.add_argument(
        "--members",
        type=int,
        help="RLDK networks trained in turn on shares of the budget and merged into "
        f"one (default: {DEFAULT_MEMBERS} for RLDK, 1 for the autoencoder)",
    )
    tr.add_argument(
        "--architectures",
        nargs="+",
        metavar="NAME",
        help="RLDK: train these candidates on shares of the budget and keep the best by the validation "
        "score ('auto': all of ensemble, single, paper, fourier; koopfast.learn.ARCHITECTURES)",
    )
    tr.add_argument("--device", default="cpu", help="cpu or cuda")
    tr.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: re-chosen every epoch from the cores other programs leave free)",
    )
    tr.add_argument("--seed", type=int, default=0)
    tr.set_defaults(run=commands.train)

    ev = sub.add_parser(
        "evaluate", help="prediction accuracy of model files on fresh test starts of the system each was trained on"
    )
    ev.add_argument("models", nargs="+", help="model .npz files")
    ev.add_argument("--n-starts", type=int, default=100)
    ev.add_argument("--seconds", type=_positive_float, default=10.0)
    ev.add_argument("--seed", type=int, default=2024)
    ev.add_argument(
        "--system",
        choices=sorted(SYSTEMS),
        help="the plant, for a file that records none (else it must match the file's)",
    )
    ev.add_argument("--param", action="append", metavar="NAME=VALUE", help="a parameter of --system (repeatable)")
    ev.add_argument("--out", help="write all numbers to this JSON file")
    ev.set_defaults(run=commands.evaluate)

    ct = sub.add_parser(
        "control",
        help="design LQR (or MPC) on a model file and run it on the model and on the true system it was trained on",
    )
    ct.add_argument("model", help="model .npz file")
    ct.add_argument(
        "--controller",
        choices=["lqr", "mpc"],
        default="lqr",
        help="LQR (default), or a constrained MPC (|u| <= --u-max, --horizon steps, --predictor)",
    )
    ct.add_argument("--horizon", type=int, default=20, help="mpc: steps looked ahead")
    ct.add_argument(
        "--predictor",
        choices=["lifted", "linearised", "corrected", "exact", "local"],
        default="lifted",
        help="mpc: the predictor (exact, local: on the plant's own RK4 step, a built-in system)",
    )
    ct.add_argument(
        "--q",
        type=float,
        nargs="+",
        default=None,
        help="weights of the state block of Q, rest 0 (default: pendulum 40 4, else 1 each)",
    )
    ct.add_argument(
        "--u-max", type=_positive_float, default=None, help="input saturation (default: pendulum 5, else none)"
    )
    ct.add_argument(
        "--design-radius", type=_positive_float, default=None, help="cap on |eig K| for the design copy (default: none)"
    )
    ct.add_argument(
        "--method",
        choices=["auto", "continuous", "discrete"],
        default="auto",
        help="LQR design: continuous where dt is small enough for it, else discrete (default auto)",
    )
    ct.add_argument(
        "--design",
        choices=["linearised", "lifted"],
        default=None,
        help="LQR on the learned map linearised at the reference, a state gain (default; for an autoencoder: lifted), "
        "or on the lifted model (the paper)",
    )
    ct.add_argument("--seconds", type=_positive_float, default=20.0)
    ct.add_argument(
        "--start",
        type=float,
        nargs="+",
        action="append",
        help="a start state (repeatable); default: the paper's six for the pendulum, else six in the start box",
    )
    ct.add_argument(
        "--system",
        choices=sorted(SYSTEMS),
        help="the plant, for a file that records none (else it must match the file's)",
    )
    ct.add_argument("--param", action="append", metavar="NAME=VALUE", help="a parameter of --system (repeatable)")
    ct.add_argument("--out", help="write the results to this JSON file")
    ct.add_argument("--save", metavar="FILE", help="write the model with this controller to FILE (for koopfast export)")
    ct.set_defaults(run=commands.control)

    ex = sub.add_parser(
        "export",
        help="write the controller saved in a model file as dependency-free C99 (a header and a source file)",
        description="The controller saved with the model (koopfast control --save, or model.save(path, "
        "controller=...)) as <name>.h and <name>.c: only <math.h>, no allocation, a state struct the caller "
        "owns (docs/export.md).",
    )
    ex.add_argument("model", help="model .npz file holding a controller")
    ex.add_argument("--to", required=True, help="output folder")
    ex.add_argument("--name", default="koopfast_controller", help="the C prefix and file name")
    ex.add_argument("--precision", choices=["float64", "float32"], default="float64", help="the code's arithmetic")
    ex.set_defaults(run=commands.export)

    rp = sub.add_parser("reproduce", help="the paper's study end to end: models, baselines, figures, report")
    rp.add_argument("system", choices=["pendulum"], help="which study (only the pendulum)")
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument(
        "--quick", action="store_true", help="small sizes and budgets: a smoke run of every stage in under 2 minutes"
    )
    rp.add_argument(
        "--budget",
        type=_positive_float,
        default=None,
        help="training seconds per network (default 30, the paper's budget; --quick trains to epoch caps instead)",
    )
    rp.add_argument(
        "--skip",
        nargs="+",
        choices=["control_seeds", "dataset_seeds", "efficiency", "sweep", "upright", "mpc_tracking"],
        help="stages to leave out",
    )
    rp.add_argument(
        "--members",
        type=int,
        default=None,
        help=f"networks merged into the main RLDK (default {DEFAULT_MEMBERS}; "
        "above 1, one network is also trained beside it)",
    )
    rp.add_argument("--threads", type=int, default=None)
    rp.add_argument("--seed", type=int, default=None)
    rp.set_defaults(run=commands.reproduce)

    sw = sub.add_parser(
        "sweep",
        help="a sweep of training runs on Ray Tune, from a TOML or JSON spec (needs the ray extra)",
        description="Run the trials a sweep spec names (docs/sweeps.md): data, training, evaluation and a model "
        "file each; results.csv, best_model.npz and report.md in --out. Without --address (or RAY_ADDRESS) "
        "it starts a local Ray on this machine's cores.",
    )
    sw.add_argument("spec", nargs="?", help="the sweep spec, a .toml or .json file")
    sw.add_argument("--out", help="output folder (Tune's state is kept in OUT/tune)")
    sw.add_argument("--write-example", metavar="PATH", help="write a small example spec to PATH and exit")
    sw.add_argument("--address", default=None, help="an existing Ray cluster (default: RAY_ADDRESS, else local)")
    sw.add_argument("--resume", action="store_true", help="resume the interrupted sweep in --out")
    sw.add_argument(
        "--asha",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="stop bad trials early on the per-epoch validation RMSE (default: the spec's scheduler)",
    )
    sw.set_defaults(run=commands.sweep)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (InvalidInputError, FileNotFoundError, ValueError) as exc:
        print(f"koopfast {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
