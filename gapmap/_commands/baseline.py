"""`gapmap baseline METHOD INPUT --out OUT_DIR`: a comparison method of the paper (`gapmap.baselines`)."""

from __future__ import annotations

import argparse
import sys

from .run import _position, add_input_arguments, bag_options, summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..baselines import METHODS

    parser.add_argument("method", choices=list(METHODS),
                        help="; ".join(f"{k}: {m.summary}" for k, m in METHODS.items()))
    add_input_arguments(parser)
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="aga/offline: processes matching pairs in parallel (default offline.workers)")


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from ..baselines import run_baseline

    cfg = load_config(args.config, args.set)
    rep = run_baseline(args.method, args.input, args.out, cfg, cache_dir=args.cache_dir, seed=args.seed,
                       force=args.force, quiet=args.quiet, every=args.every, start=_position(args.start),
                       end=_position(args.end), render=not args.no_pictures, workers=args.workers,
                       calibration=args.calibration, **bag_options(args))
    if not args.quiet:
        line = f"{args.method}: " + summary(rep, args.out)
        if "match_s" in rep:
            line += (f"\n  matching {rep['match_s']:.1f} s on {rep['workers']} worker(s), "
                     f"alignment {rep['alignment_s']:.1f} s")
        print(line, file=sys.stderr)
    return 0
