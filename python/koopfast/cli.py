"""The `koopfast` command line."""

from __future__ import annotations

import argparse
import sys
import time

from . import InvalidInputError, generate_dataset


def _generate(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    ds = generate_dataset(
        n_trajectories=args.n_trajectories,
        n_steps=args.n_steps,
        dt=args.dt,
        input_kind=args.input_kind,
        process_noise_var=args.process_noise_var,
        measurement_noise_var=args.measurement_noise_var,
        seed=args.seed,
    )
    elapsed = time.perf_counter() - t0
    path = ds.save(args.out)
    split = ds.split(seed=args.seed)
    print(ds.summary())
    print(f"  split train/validation/test: {len(split.train)}/{len(split.validation)}/{len(split.test)} trajectories")
    print(f"generated in {elapsed:.3f} s; wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="koopfast", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="generate the paper's pendulum dataset (defaults: the paper's protocol)")
    gen.add_argument("--out", required=True, help="output .npz file")
    gen.add_argument("--n-trajectories", type=int, default=8000)
    gen.add_argument("--n-steps", type=int, default=200)
    gen.add_argument("--dt", type=float, default=0.01)
    gen.add_argument("--input-kind", choices=["uniform", "bang"], default="uniform")
    gen.add_argument("--process-noise-var", type=float, default=1e-3)
    gen.add_argument("--measurement-noise-var", type=float, default=0.0)
    gen.add_argument("--seed", type=int, default=0)
    gen.set_defaults(run=_generate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (InvalidInputError, FileNotFoundError) as exc:
        print(f"koopfast {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
