"""Ahead-of-time compilation of the numba kernels into numba's on-disk cache, so a run loads them (~0.1 s)
instead of compiling them (~25 s of CPU on the first run after an install).

`KERNELS` lists every kernel with the argument types the pipeline calls it with, in the order a run first needs
them (detector, descriptor, matching, MSAC, overlap, covariance, similarity, guided matching, prior, inverted
file). Compiling a kernel for these types is what its first call does (`numba.core.dispatcher.Dispatcher.compile`:
the cache is read first, and written after), so the machine code, and every result, are the same bits as a lazy
compile's; nested kernels come with their callers. The cache is keyed by the CPU, so it is filled on the machine
that runs gapmap: by ``gapmap warmup`` (``make install`` runs it after pip), or, when a command that maps finds it
cold, by `start_background`: warm-up processes that compile the kernels LAST-needed first while the run compiles
what it needs first on its own, each loading what the other has written; on 2 cores they meet about halfway.

`warm_jit` does the same for JAX's persistent compilation cache (``run.jit_cache_dir``, `gapmap._run.enable_jit_cache`):
it maps a small simulated survey (the ``tiny`` preset: consecutive and loop matches, virtual links, corrections)
with the run's settings at each filter capacity a survey of up to 4 x ``filter.initial_capacity`` frames meets,
so the first ``gapmap run`` loads the online loop's XLA programs instead of compiling them.

A cache folder numba cannot write (read-only install, read-only ``NUMBA_CACHE_DIR``) is numba's own fallback
(``__pycache__`` beside the module, then the user-wide cache); a kernel that fails to compile here is skipped
(its first call reports the error as it would have). ``GAPMAP_WARMUP=0`` turns the background warm-up off.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import subprocess
import sys
import tempfile
import time

from numba.core import types as nt

_f4, _f8, _i4, _i8, _u8, _b1 = nt.float32, nt.float64, nt.int32, nt.int64, nt.uint64, nt.boolean


def _a(dtype, ndim: int, layout: str = "C", readonly: bool = False) -> nt.Array:
    return nt.Array(dtype, ndim, layout, readonly=readonly)


def _r(dtype, ndim: int) -> nt.Array:  # a read-only array: a kernel's global constant passed on to a callee
    return _a(dtype, ndim, readonly=True)


_F1, _F2, _I1, _I2 = _a(_f8, 1), _a(_f8, 2), _a(_i8, 1), _a(_i8, 2)
_W2, _W3, _J1, _J2 = _a(_u8, 2), _a(_u8, 3), _a(_i4, 1), _a(_i4, 2)
_S1, _S2, _S3, _B1 = _a(_f4, 1), _a(_f4, 2), _a(_f4, 3), _a(_b1, 1)
_P3 = _a(nt.uint8, 3)  # pixels

_FEAT = "gapmap.features."
# (module, kernel, argument types) of the kernels called from Python, in the order a run first calls them; the
# kernels they call (``_msac._lstsq`` from ``_refine``, ``geometry._kernels.compose_into`` ...) are compiled and cached with them.
_FIRST: tuple[tuple[str, str, tuple], ...] = (
    (_FEAT + "_box_responses", "_det_trace_kernel", (_S2, _i8, _i8, _i8, _b1, _S2, _S2)),
    (_FEAT + "_fast_hessian", "_maxima_kernel", (_S3, _i8, _i8, _i8, _i8, _f4)),
    (_FEAT + "_orientation", "_orientation_kernel", (_F2, _F2, _F1, _F2, _F1, _i8, _i8, _f8)),
    (_FEAT + "_ldb", "_sample_maps", (_S1, _S1, _S1, _S1, _i8)),
    (_FEAT + "_ldb", "_describe_kernel", (_S3, _I1, _I1, _I1, _I2, _F1, _I1, _I1, _I1)),
    (_FEAT + "_hamming", "hamming_top2", (_W2, _W2)),
    (_FEAT + "_msac", "_best_hypothesis", (_F2, _F2, _I1, _I1, _f8)),
    (_FEAT + "_msac", "_refine", (_F2, _F2, _F1, _B1, _f8, _i8)),
    (_FEAT + "_msac", "_lstsq", (_F1, _F1, _F1, _F1)),
    (_FEAT + "_pair", "_extent", (_F2, _f8, _f8)),
    ("gapmap.geometry.host", "_overlap_kernel", (_F2, _f8, _f8, _i8)),
    ("gapmap.geometry._kernels", "pair_rows", (_i8, _F2, _F2)),
    ("gapmap.geometry._kernels", "jacobian_rows", (_i8, _F2, _F2)),
    (_FEAT + "_covariance", "_similarity_covariance", (_F2, _f8, _f8, _f8)),
    (_FEAT + "_covariance", "_corner_variance", (_f8, _f8, _F2, _F2)),
    (_FEAT + "_hamming", "_hamming_ratio_counts", (_W2, _W3, _I1, _i8, _f8)),
    (_FEAT + "_guided", "_gate_pairs", (_F2, _F2, _I1, _F1, _f8)),
    (_FEAT + "_guided", "_select", (_I1, _I1, _F1, _f8, _f8)),
    (_FEAT + "_prior", "_predict", (_F1, _r(_f8, 1), _F2, _F2, _r(_f8, 2), _F1, _F2)),
    (_FEAT + "_hamming", "hamming_rows", (_W2, _W2)),
    (_FEAT + "_ivf", "_nearest_parallel", (_W2, _W2, _i8)),
    (_FEAT + "_ivf", "_majority", (_W2, _J1, _i8, _i8)),
    (_FEAT + "_ivf", "nearest_centres", (_W2, _W2, _i8)),
    (_FEAT + "_ivf", "append_to_lists", (_W2, _i8, _J1, _W3, _J2, _i8, _J2, _I1)),
)
# the mosaic's illumination correction and seams (after the mapping)
_MOSAIC: tuple[tuple[str, str, tuple], ...] = (
    ("gapmap.io._mosaic._illumination", "_correct_field", (_P3, _S3, _S3, _S1, _S1, _P3)),
    ("gapmap.io._mosaic._illumination", "_correct_gain", (_P3, _S1, _S1, _P3)),
    ("gapmap.io._mosaic._seams", "_nearer", (_S3, _f4, _S2, _J2, _i8, _i8, _i8)),
    ("gapmap.io._mosaic._tiles", "_accumulate", (_S3, _S3, _b1, _S2, _S3, _S2, _i8, _i8)),
    ("gapmap.io._mosaic._tiles", "_to_pixels", (_S3, _P3)),
)
# past ``search.index_exhaustive_below`` frames (a long dive): the inverted file's votes and the shortlist's counts
_LATER: tuple[tuple[str, str, tuple], ...] = (
    (_FEAT + "_ivf", "_vote_rows", (_W2, _i8, _i8, _J2, _W3, _J2, _J2, _I1, _i8, _I1)),
    (_FEAT + "_ivf", "vote", (_W2, _J2, _W3, _J2, _J2, _I1, _i8, _i8)),
    (_FEAT + "_ivf", "vote_parallel", (_W2, _J2, _W3, _J2, _J2, _I1, _i8, _i8, _i8)),
    (_FEAT + "_hamming", "_hamming_ratio_counts_of", (_W2, _W3, _I1, _I1, _f8)),
)
KERNELS = _FIRST + _MOSAIC + _LATER
# The background's order: what a run needs first comes last (the run compiles it itself before a warm-up could),
# what only a long dive needs after everything else.
_BACKGROUND = _FIRST[::-1] + _MOSAIC + _LATER


def kernels(entries=KERNELS) -> list[tuple[object, tuple]]:
    """``[(dispatcher, argument types), ...]`` of ``entries`` (`KERNELS` rows), their modules imported."""
    return [(getattr(importlib.import_module(mod), name), args) for mod, name, args in entries]


def _cached(dispatcher, args: tuple) -> bool:
    """Whether numba's on-disk cache holds ``dispatcher`` for ``args`` on this CPU (its index, not the code)."""
    cache = dispatcher._cache
    try:
        key = cache._index_key(args, dispatcher.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # an unreadable index, or a numba whose cache internals differ: a compile will tell
        return False


def cold(entries=KERNELS) -> list[tuple[object, tuple]]:
    """The `kernels` of ``entries`` that numba's on-disk cache does not hold yet (on this CPU, this source)."""
    return [(d, args) for d, args in kernels(entries) if args not in d.overloads and not _cached(d, args)]


def warm_up(entries=KERNELS, say=None) -> int:
    """Compile ``entries`` (`KERNELS` rows, in that order) into numba's cache; returns how many it compiled
    (those neither loaded nor cached already). ``say(line)`` hears one line per compiled kernel."""
    done = 0
    for d, args in cold(entries):
        t = time.perf_counter()
        try:
            d.compile(args)
        except Exception as e:  # noqa: BLE001 - the run's own first call raises the same, where it can be read
            if say:
                say(f"{d.py_func.__module__}.{d.py_func.__name__}{args}: not compiled ({type(e).__name__})")
            continue
        done += 1
        if say:
            say(f"{time.perf_counter() - t:6.2f} s  {d.py_func.__module__}.{d.py_func.__name__}")
    return done


def warm_jit(cfg, doublings: int = 2, say=None) -> dict:
    """Fill JAX's persistent cache (``cfg["run"]["jit_cache_dir"]``) with the online loop's programs: the ``tiny``
    survey mapped once per filter capacity ``filter.initial_capacity * 2**k``, ``k = 0..doublings`` (the capacity
    doubles as a survey grows: `gapmap.estimator.DenseEKF`). Returns ``{"dir", "compiled", "seconds"}``; ``dir``
    None when ``run.jit_cache`` is off or the folder cannot be made (nothing compiled)."""
    from ._compile_log import compilations
    from ._config import merge
    from ._run import enable_jit_cache, run_mapping
    from .simulate import simulate_survey

    where = enable_jit_cache(cfg)
    if where is None:
        return {"dir": None, "compiled": 0, "seconds": 0.0}
    t0, c0 = time.perf_counter(), compilations()
    with tempfile.TemporaryDirectory(prefix="gapmap-warmup-") as tmp:
        simulate_survey(os.path.join(tmp, "survey"), "tiny", seed=1)
        for k in range(doublings + 1):
            capacity = int(cfg["filter"]["initial_capacity"]) * 2 ** k
            t, c = time.perf_counter(), compilations()
            run_cfg = merge(cfg, {"filter": {"initial_capacity": capacity}, "run": {"cache": False}})
            run_mapping(os.path.join(tmp, "survey", "images"), os.path.join(tmp, f"run{k}"), run_cfg, render=False)
            if say:
                say(f"{time.perf_counter() - t:6.2f} s  JAX programs at filter capacity {capacity} "
                    f"({compilations() - c} built)")
    return {"dir": str(where), "compiled": compilations() - c0, "seconds": time.perf_counter() - t0}


def _lock_path() -> str:
    """One lock per gapmap source tree and user: concurrent runs start one warm-up, not one each."""
    tag = hashlib.blake2b(os.path.dirname(os.path.abspath(__file__)).encode(), digest_size=8).hexdigest()
    return os.path.join(tempfile.gettempdir(), f"gapmap-warmup-{os.getuid() if hasattr(os, 'getuid') else 0}-{tag}.lock")


def start_background(jobs: int | None = None) -> list[subprocess.Popen]:
    """When any kernel is cold, start ``jobs`` warm-up processes (default: the cores beyond the run's own, 1 to
    4) that compile `KERNELS` last-needed first (a long dive's last of all), in parallel with the run; returns them (none when warm, when
    ``GAPMAP_WARMUP=0`` or when another run's warm-up holds the lock). They never write to the terminal."""
    if os.environ.get("GAPMAP_WARMUP", "1") == "0" or not cold():
        return []
    if jobs is None:
        jobs = min(max((os.cpu_count() or 2) - 1, 1), 4)
    procs = []
    for i in range(jobs):
        cmd = [sys.executable, "-m", "gapmap._warmup", "--background", "--part", f"{i}/{jobs}"]
        try:
            procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, env={**os.environ, "GAPMAP_WARMUP": "0"}))
        except OSError:  # no process to spare: the run compiles what it needs itself
            break
    return procs


def _hold_lock(name: str):
    """An exclusive lock on ``name`` held until the process exits, or None when another process holds it."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no guard against a second warm-up (it only duplicates work)
        return True
    try:
        f = open(name, "a")
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return None
    return f


def main(argv: list[str] | None = None) -> int:
    """``python -m gapmap._warmup [--jobs N] [--quiet]``: fill numba's cache for `KERNELS` (``gapmap warmup``)."""
    p = argparse.ArgumentParser(prog="python -m gapmap._warmup", description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=1, help="processes compiling in parallel (default 1)")
    p.add_argument("--quiet", action="store_true", help="no line per kernel")
    p.add_argument("--no-jit", action="store_true", help="numba's kernels only, not JAX's persistent cache")
    p.add_argument("--config", default=None, help="TOML config file (its run.jit_cache_dir, filter capacity)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--background", action="store_true", help=argparse.SUPPRESS)  # last-needed first, one lock
    p.add_argument("--part", default="0/1", help=argparse.SUPPRESS)  # I/N: every N-th kernel from the I-th
    args = p.parse_args(argv)
    i, n = (int(v) for v in args.part.split("/"))
    entries = _BACKGROUND if args.background else KERNELS
    entries = entries[i::n]
    if args.background and _hold_lock(f"{_lock_path()}.{i}of{n}") is None:
        return 0
    say = None if (args.quiet or args.background) else (lambda line: print(line, file=sys.stderr))
    t0 = time.perf_counter()
    if args.jobs > 1 and n == 1:  # parallel parts, each in its own process (numba compiles one kernel at a time)
        before = len(cold(entries))
        procs = [subprocess.Popen([sys.executable, "-m", "gapmap._warmup", "--quiet", "--part", f"{k}/{args.jobs}"])
                 for k in range(args.jobs)]
        rc = max(pr.wait() for pr in procs)
        done = before - len(cold(entries))
    else:
        rc, done = 0, warm_up(entries, say)
    if not args.background:
        left = len(cold(entries))
        print(f"gapmap warmup: {done} kernel(s) compiled in {time.perf_counter() - t0:.1f} s"
              + (f", {left} not cached (see above)" if left else ", numba's cache is warm"), file=sys.stderr)
        if not args.no_jit and n == 1:
            from ._config import load_config

            jit = warm_jit(load_config(args.config, args.set), say=say)
            print(f"gapmap warmup: JAX's cache in {jit['dir']}: {jit['compiled']} program(s) built or loaded in "
                  f"{jit['seconds']:.1f} s" if jit["dir"] else "gapmap warmup: JAX's cache is off (run.jit_cache) "
                  "or its folder cannot be made", file=sys.stderr)
        return 1 if (rc or left) else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
