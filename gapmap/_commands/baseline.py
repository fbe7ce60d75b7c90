"""`gapmap baseline METHOD INPUT --out OUT_DIR`: a comparison method of the paper (gapmap._baselines)."""

from __future__ import annotations

import argparse
import sys

from .run import _position, add_input_arguments, summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .._baselines import BASELINES

    parser.add_argument("method", choices=list(BASELINES), help="; ".join(
        f"{k}: {(v.__doc__ or '').strip().splitlines()[0]}" for k, v in BASELINES.items()))
    add_input_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from .._run import run_baseline

    cfg = load_config(args.config, args.set)
    rep = run_baseline(args.method, args.input, args.out, cfg, cache_dir=args.cache_dir, seed=args.seed,
                       force=args.force, quiet=args.quiet, every=args.every, start=_position(args.start),
                       end=_position(args.end), render=not args.no_pictures)
    if not args.quiet:
        print(f"{args.method}: " + summary(rep, args.out), file=sys.stderr)
    return 0
