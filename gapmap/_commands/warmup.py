"""`gapmap warmup [--jobs N]`: compile the numba kernels into numba's cache on this machine (gapmap._warmup).

Run once after installing (``make install`` does): the first ``gapmap run`` then loads the kernels instead of
compiling them. The cache is numba's (``__pycache__`` beside gapmap's modules, or ``NUMBA_CACHE_DIR``), keyed by
the CPU, so it is made where gapmap runs.
"""

from __future__ import annotations

import argparse
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--jobs", type=int, default=min(os.cpu_count() or 1, 4), metavar="N",
                        help="processes compiling in parallel (default: the cores, at most 4)")
    parser.add_argument("--quiet", action="store_true", help="only the final line")


def main(args: argparse.Namespace) -> int:
    from .._errors import ConfigError
    from .._warmup import main as warm

    if args.jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {args.jobs}")
    return warm(["--jobs", str(args.jobs)] + (["--quiet"] if args.quiet else []))
