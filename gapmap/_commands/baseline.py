"""`gapmap baseline METHOD INPUT --out OUT_DIR`: a comparison method of the paper (gapmap._baselines)."""

from __future__ import annotations

import argparse
import sys

from .run import _position, add_input_arguments, summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .._baselines import BASELINES

    from .._offline import METHODS as BATCH  # aga, offline (issue 6): whole-survey methods, gapmap._offline

    helps = {k: (v.__doc__ or "").strip().splitlines()[0] for k, v in BASELINES.items()}
    helps.update(aga="all-against-all matching + global symmetric-transfer minimisation (the reference)",
                 offline="similarity-matrix topology estimation (paper ref. [7]) + the same minimisation")
    parser.add_argument("method", choices=list(BASELINES) + [m for m in BATCH if m not in BASELINES],
                        help="; ".join(f"{k}: {v}" for k, v in helps.items()))
    add_input_arguments(parser)
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="aga/offline: processes matching pairs in parallel (default offline.workers)")


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from .._run import run_baseline

    cfg = load_config(args.config, args.set)
    from .._offline import METHODS as BATCH, run_batch

    if args.method in BATCH:
        rep = run_batch(args.method, args.input, args.out, cfg, cache_dir=args.cache_dir, seed=args.seed,
                        force=args.force, quiet=args.quiet, every=args.every, start=_position(args.start),
                        end=_position(args.end), render=not args.no_pictures, workers=args.workers)
        if not args.quiet:
            print(f"{args.method}: " + summary(rep, args.out) + f"\n  matching {rep['match_s']:.1f} s on "
                  f"{rep['workers']} worker(s), alignment {rep['alignment_s']:.1f} s", file=sys.stderr)
        return 0
    rep = run_baseline(args.method, args.input, args.out, cfg, cache_dir=args.cache_dir, seed=args.seed,
                       force=args.force, quiet=args.quiet, every=args.every, start=_position(args.start),
                       end=_position(args.end), render=not args.no_pictures)
    if not args.quiet:
        print(f"{args.method}: " + summary(rep, args.out), file=sys.stderr)
    return 0
