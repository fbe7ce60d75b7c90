"""`gapmap warmup [--jobs N]`: compile the numba kernels into numba's cache on this machine, then the online loop's
XLA programs into JAX's persistent cache (``run.jit_cache_dir``) (gapmap._warmup).

Run once after installing (``make install`` does): the first ``gapmap run`` then loads the kernels and programs
instead of compiling them. numba's cache is ``__pycache__`` beside gapmap's modules (or ``NUMBA_CACHE_DIR``), keyed
by the CPU, so it is made where gapmap runs; JAX's is ``run.jit_cache_dir`` (``--config`` / ``--set`` as for ``run``).
"""

from __future__ import annotations

import argparse
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--jobs", type=int, default=min(os.cpu_count() or 1, 4), metavar="N",
                        help="processes compiling in parallel (default: the cores, at most 4)")
    parser.add_argument("--quiet", action="store_true", help="only the final lines")
    parser.add_argument("--no-jit", action="store_true", help="numba's kernels only, not JAX's persistent cache")
    parser.add_argument("--config", default=None, metavar="FILE", help="TOML config file (its run.jit_cache_dir)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")


def main(args: argparse.Namespace) -> int:
    from .._errors import ConfigError
    from .._warmup import main as warm

    if args.jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {args.jobs}")
    return warm(["--jobs", str(args.jobs)] + (["--quiet"] if args.quiet else []) + (["--no-jit"] if args.no_jit else [])
                + (["--config", args.config] if args.config else []) + [a for kv in args.set for a in ("--set", kv)])
