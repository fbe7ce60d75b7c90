"""`gapmap tune INPUT --out DIR`: gradient-based tuning of the noise covariances on a recorded run.

Maps INPUT once with the online mapper (``DIR/run``, through the match cache), replays the estimator from the
run's event log as a differentiable JAX function of the noise parameters and optimises their logarithms by
Adam: with ground truth (``--truth``, or a ``groundtruth.csv`` beside the images) the online trajectory error,
without it the innovations' negative log-likelihood (real footage). Writes ``DIR/tuned.toml`` (use it with
``gapmap run --config``), ``DIR/tune.json`` (history, values before/after) and ``DIR/tune_history.png``.
``--validate`` maps INPUT again with the tuned values and reports both runs' errors (with truth).

Known limitation: the trajectory correction minimises the paper's UNWEIGHTED corner transfer error (Eq. 4), so
after a correction the trajectory (and its covariance) does not depend on the noise values: tuning cannot move
the final map. The default target is therefore the ONLINE trajectory (each frame's estimate when the next one
arrived); ``--target final`` is flat in the noise after a final correction.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


EPILOG = ("Known limitation: the trajectory correction minimises the paper's unweighted corner transfer error, so "
          "after a correction the trajectory does not depend on the noise values and tuning cannot move the "
          "final map; the default target is the online trajectory (each frame's estimate when the next arrived).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("input", metavar="INPUT", help="folder of images, glob pattern (quoted) or video file")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--truth", default=None, metavar="CSV",
                        help="ground truth (groundtruth.csv); default: one beside the images, if any")
    parser.add_argument("--objective", default="auto", choices=("auto", "truth", "nll"),
                        help="truth: online trajectory error; nll: innovation likelihood (default: truth if known)")
    parser.add_argument("--params", default=None, metavar="A,B",
                        help="what to tune: pixel_noise, obs_scale, virtual_std, generic_std, generic_mean "
                             "(default tune.params)")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps (default tune.steps)")
    parser.add_argument("--learning-rate", type=float, default=None, help="Adam step, log units (default tune.learning_rate)")
    parser.add_argument("--target", default=None, choices=("online", "final"),
                        help="trajectory error of the online estimates (default tune.target) or of the final state "
                             "(flat in the noise after a correction: see below)")
    parser.add_argument("--validate", action="store_true", help="map again with the tuned values and compare")
    parser.add_argument("--config", default=None, metavar="FILE", help="TOML config file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    parser.add_argument("--cache-dir", default=None, metavar="DIR", help="match cache (default DIR/cache)")
    parser.add_argument("--seed", type=int, default=0, help="MSAC seed")
    parser.add_argument("--every", type=int, default=1, metavar="K", help="use every K-th frame")
    parser.add_argument("--start", default=None, help="first frame (number, or seconds like 12.5s for a video)")
    parser.add_argument("--end", default=None, help="end frame, exclusive")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def _position(text):
    if text is None:
        return None
    t = str(text).strip()
    return int(t) if t.lstrip("+-").isdigit() else t


def _plot(history: list[float], path: Path, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(range(len(history)), history, marker=".")
    ax.set_xlabel("Adam step")
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from .._errors import ConfigError
    from .._outdir import command_folder
    from .._schema import SCHEMA, check_value
    from ..io import open_frames
    from ..tuning import parse_tunable

    cfg = load_config(args.config, args.set)
    parse_tunable(args.params or cfg["tune"]["params"])  # nonsense options fail before any mapping
    if cfg["tune"]["target"] not in ("online", "final") or cfg["tune"]["objective"] not in ("auto", "truth", "nll"):
        raise ConfigError("tune.target must be online or final, tune.objective auto, truth or nll")
    # the flags that stand for [tune] keys get the keys' declared ranges (NaN / negative steps refused)
    for flag, key in (("steps", "tune.steps"), ("learning_rate", "tune.learning_rate")):
        if getattr(args, flag) is not None:
            check_value(f"--{flag.replace('_', '-')} ({key})", getattr(args, flag), SCHEMA[key])
    open_frames(args.input, every=args.every, start=_position(args.start), end=_position(args.end))  # before OUT
    folder = command_folder(args.out, "tune", legacy=("tune.json",))  # locked; re-running reuses its runs
    try:
        return _tune(args, cfg, folder.path)
    finally:
        folder.release()


def _tune(args, cfg, out: Path) -> int:
    """The tuning itself, in the locked folder ``out``."""
    from .._config import merge
    from .._errors import InputError
    from ..io import write_json
    from ..tuning._session import (find_truth, load_truth, overrides_toml, record_run, tune_recorded,
                                   tuned_overrides)

    cache_dir = args.cache_dir if args.cache_dir is not None else out / "cache"
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    say(f"gapmap tune: mapping {args.input} (recording the event log)")
    run = record_run(args.input, out / "run", cfg, cache_dir=cache_dir, seed=args.seed, every=args.every,
                     start=_position(args.start), end=_position(args.end))
    truth_path = Path(args.truth) if args.truth else find_truth(args.input)
    if args.objective == "truth" and truth_path is None:
        raise InputError("--objective truth needs ground truth: give --truth groundtruth.csv")
    truth = load_truth(truth_path, run.names) if truth_path is not None and args.objective != "nll" else None

    def cb(k, v):
        if k % 5 == 0:
            say(f"  step {k:3d}: objective {v:.6g}")

    res, log, objective = tune_recorded(run, truth=truth, objective=args.objective, params=args.params,
                                        steps=args.steps, learning_rate=args.learning_rate, target=args.target,
                                        callback=cb)
    overrides = tuned_overrides(res)
    label = "mean squared corner error (px^2)" if objective == "truth" else "innovation NLL per component"
    (out / "tuned.toml").write_text(overrides_toml(
        overrides, f"gapmap tune: {objective} objective on {args.input}, {res.steps} steps\n"
                   f"objective {res.initial_loss:.6g} -> {res.best_loss:.6g}\n"
                   "use with: gapmap run INPUT --out OUT --config tuned.toml"))
    summary = {"input": str(args.input), "objective": objective, "label": label,
               "truth": None if truth is None else str(truth_path), "tuned": list(res.trainable),
               "initial_loss": res.initial_loss, "best_loss": res.best_loss, "best_step": res.best_step,
               "steps": res.steps, "history": res.history, "grad_norms": res.grad_norms,
               "before": res.initial.values(), "after": res.params.values(), "overrides": overrides,
               "frames": len(run.names), "events": len(run.events)}
    _plot(res.history, out / "tune_history.png", label)
    if args.validate:
        if "obs_scale" in res.trainable:
            say("gapmap: note: the online mapper does not read tune.observation_scale; --validate ignores it")
        summary["validation"] = _validate(args, run, cfg, merge(cfg, overrides, where="tuned"), truth_path, out,
                                          cache_dir)
    write_json(out / "tune.json", summary)
    print(f"{objective} objective: {res.initial_loss:.6g} -> {res.best_loss:.6g} "
          f"(best at step {res.best_step} of {res.steps})")
    for name in res.trainable:
        print(f"  {name}: {res.initial.values()[name]} -> {res.params.values()[name]}")
    if "validation" in summary:
        for which in ("default", "tuned"):
            v = summary["validation"][which]
            print(f"  {which} run: " + ", ".join(f"{k} {v[k]:.4g}" for k in v if isinstance(v[k], float)))
    print(f"tuned values in {out / 'tuned.toml'}")
    return 0


def _validate(args, run, cfg, tuned_cfg, truth_path, out: Path, cache_dir) -> dict:
    """Errors (with truth) and counts of the recorded (default) run and of a run with the tuned config."""
    from ..tuning._session import record_run
    from ..evaluation import evaluate_run

    tuned = record_run(args.input, out / "tuned_run", tuned_cfg, cache_dir=cache_dir, seed=args.seed,
                       every=args.every, start=_position(args.start), end=_position(args.end))
    result = {}
    for which, r in (("default", run), ("tuned", tuned)):
        row = {k: r.report.get(k) for k in ("successfully_matched_pairs", "unsuccessful_attempts", "corrections")}
        if truth_path is not None:
            m = evaluate_run(r.out_dir, truth_path)
            for e in ("centre_error", "mosaic_error", "transfer_error"):
                row[f"{e}_mean"] = float(m[e]["mean"])
        result[which] = row
    return result
