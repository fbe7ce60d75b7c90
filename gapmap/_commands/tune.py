"""`gapmap tune INPUT [INPUT ...] --out DIR`: gradient-based tuning of the noise model on recorded runs.

Maps every INPUT once with the online mapper (``DIR/run``, ``DIR/run_1``, ...; through the match cache),
replays the estimator from each run's event log as a differentiable JAX function of the noise parameters and
optimises their logarithms by Adam on the mean of the runs' objectives: with ground truth (``--truth`` for a single
INPUT, or a ``groundtruth.csv`` beside each survey's images) the trajectory error of the online estimates
(``--target online``) or of the final map (``--target final``), without it the innovations' negative
log-likelihood (real footage). ``--validate C D`` (or ``--holdout K``: the last K inputs) maps further surveys
that are NOT tuned on and reports their objective before and after: whether the tuning generalises.
``--remap`` maps the validation inputs (else the training ones) again with the tuned values and reports the
paper's errors of both maps (with truth) or, with ``--aga AGA_DIR ...`` (one `gapmap baseline aga` folder per
remapped input), the symmetric transfer error on all-pairs correspondences (footage without truth).

Writes ``DIR/tuned.toml``, ``DIR/tune.json`` (histories, training and validation losses before/after, the values
before/after and at every step, the ``gapmap run`` command) and ``DIR/tune_history.png``. Every tuned value is one
the mapper reads: ``matching.pixel_noise_std_proc_px``, ``tune.observation_scale``, ``filter.virtual_std``,
``filter.generic_std`` / ``generic_mean`` and ``correction.robust_scale``. ``tuned.toml`` holds the tuned values
AND the settings they were tuned under (`gapmap.tuning._session.tuned_config`: every key the objective reads, the
cost, robust loss and estimator among them, and every key given by ``--config`` / ``--set``), so the printed
``gapmap run INPUT --out OUT_DIR --config DIR/tuned.toml`` (with the tuning's frame selection and seed) maps as
tuned; ``--remap`` maps with that file.

The final map and the noise model: with ``correction.cost = "weighted"`` the correction whitens each link by the
covariance its correspondences give and applies the robust loss, so the final map depends on the pixel noise,
the observation scale and the robust scale, and ``--target final`` has a real gradient: the recorded final
correction re-solved on the host under each noise model (held frames where the run left them), differentiated by
the implicit function theorem at its optimum (`gapmap.tuning.FinalCorrection`; no solver is differentiated). With
the paper's unweighted cost (``"paper"``) the corrected trajectory does not depend on the noise values:
``--target final`` is refused there (`refuse_flat_final`) before any mapping; tune the online target then.

Which values are kept: with validation inputs (``--select auto`` or ``validation``) the step whose parameters
give the lowest VALIDATION objective, the start (step 0) included, so the tuned values are never worse than the
start on the validation surveys; without, the lowest training objective. ``--prior W`` adds a Gaussian prior
on the tuned log-parameters around the start (``W |objective(start)| |d - d0|^2``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .run import _position, add_camera_arguments, bag_options, camera_options


EPILOG = ("The final map depends on the noise model only with correction.cost = weighted (each link whitened by its "
          "own covariance, under the robust loss): then --target final has a real gradient. With the paper's "
          "unweighted cost the corrected trajectory does not depend on the noise values: --target final is refused; "
          "tune the online target (each frame's estimate when the next arrived) instead. tuned.toml holds the tuned "
          "values and the settings they were tuned under; map with the gapmap run command printed at the end.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("inputs", metavar="INPUT", nargs="+",
                        help="folder of images, glob pattern (quoted) or video file; several: tuned on together")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--validate", nargs="+", default=[], metavar="INPUT",
                        help="surveys to validate on (mapped, not tuned on): objective before and after")
    parser.add_argument("--holdout", type=int, default=0, metavar="K",
                        help="validate on the last K of the INPUTs instead of tuning on them")
    parser.add_argument("--truth", default=None, metavar="CSV",
                        help="ground truth of a single INPUT (groundtruth.csv); default: one beside each survey's images")
    parser.add_argument("--objective", default="auto", choices=("auto", "truth", "nll"),
                        help="truth: trajectory error; nll: innovation likelihood (default: truth if every input has it)")
    parser.add_argument("--params", default=None, metavar="A,B",
                        help="what to tune: pixel_noise, obs_scale, virtual_std, generic_std, generic_mean, "
                             "robust_scale (default tune.params)")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps (default tune.steps)")
    parser.add_argument("--learning-rate", type=float, default=None, help="Adam step, log units (default tune.learning_rate)")
    parser.add_argument("--select", default=None, choices=("auto", "training", "validation"),
                        help="keep the step of the lowest validation objective (the start included) or training "
                             "objective (default tune.select; auto: validation when there are validation inputs)")
    parser.add_argument("--prior", type=float, default=None, metavar="W",
                        help="weight of a prior on the tuned log-parameters around the start, relative to the "
                             "start's objective (default tune.prior; 0: none)")
    parser.add_argument("--target", default=None, choices=("online", "final"),
                        help="trajectory error of the online estimates or of the final map (default tune.target; "
                             "final needs correction.cost = weighted: the paper cost's final map does not move with the noise)")
    parser.add_argument("--remap", action="store_true",
                        help="map the validation inputs (else the training ones) again with the tuned values and compare")
    parser.add_argument("--aga", nargs="+", default=[], metavar="AGA_DIR",
                        help="with --remap: score each remapped input on these AGA correspondences (in order)")
    parser.add_argument("--config", default=None, metavar="FILE", help="TOML config file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    parser.add_argument("--cache-dir", default=None, metavar="DIR", help="match cache (default DIR/cache)")
    parser.add_argument("--seed", type=int, default=0, help="MSAC seed")
    parser.add_argument("--every", type=int, default=1, metavar="K", help="use every K-th frame")
    parser.add_argument("--start", default=None,
                        help="first frame: a frame number, or for a video a time (12.5s, MM:SS or HH:MM:SS.fff)")
    parser.add_argument("--end", default=None, help="end frame, exclusive")
    add_camera_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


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
    from .._errors import InputError
    from .._outdir import command_folder
    from .._schema import check
    from ..io import open_frames
    from ..tuning import parse_tunable
    from ..tuning._session import check_tune_memory, find_truth, refuse_flat_final

    cfg = load_config(args.config, args.set)
    refuse_flat_final(args.target or cfg["tune"]["target"], cfg)
    parse_tunable(args.params or cfg["tune"]["params"])  # nonsense options fail before any mapping
    # the flags that stand for [tune] keys get the keys' declared ranges (NaN / negative steps refused)
    for flag, key in (("steps", "tune.steps"), ("learning_rate", "tune.learning_rate"), ("prior", "tune.prior")):
        if getattr(args, flag) is not None:
            check(key, getattr(args, flag), f"--{flag.replace('_', '-')} ({key})")
    args.select = select = args.select or cfg["tune"]["select"]
    if select == "validation" and not (args.holdout or args.validate):
        raise InputError("--select validation needs validation inputs (--validate INPUT ... or --holdout K)")
    if args.holdout < 0 or args.holdout >= len(args.inputs):
        raise InputError(f"--holdout must leave at least one INPUT to tune on (0 <= K < {len(args.inputs)})")
    if args.truth is not None and len(args.inputs) + len(args.validate) > 1:
        raise InputError("--truth names the truth of a single INPUT; with several, put groundtruth.csv beside each")
    if args.aga and not args.remap:
        raise InputError("--aga scores the maps of --remap: give --remap too")
    target = args.target or cfg["tune"]["target"]
    wanted = args.objective if args.objective != "auto" else cfg["tune"]["objective"]
    for inp in list(args.inputs) + list(args.validate):  # before OUT
        source = open_frames(inp, every=args.every, start=_position(args.start), end=_position(args.end),
                             **bag_options(args))
        try:
            n = len(source)
        except TypeError:  # a stream that does not say how long it is
            continue
        truth = args.truth or find_truth(inp)
        check_tune_memory(n, implicit=target == "final" and wanted != "nll" and truth is not None)
    folder = command_folder(args.out, "tune", legacy=("tune.json",))  # locked; re-running reuses its runs
    try:
        return _tune(args, cfg, folder.path)
    finally:
        folder.release()


def _tune(args, cfg, out: Path) -> int:
    """The tuning itself, in the locked folder ``out``."""
    import jax

    from .._config import load_config, merge
    from .._errors import InputError
    from ..io import write_json
    from ..io import read_trajectory
    from ..tuning import (FinalMapObjective, NoiseParams, build_log, final_correction_of, make_objective,
                          mean_value_and_grad, parse_tunable, sum_objectives, tune)
    from ..tuning._replay import CONFIG_KEYS
    from ..tuning._session import (choose_objective, explicit_keys, find_truth, load_truth, overrides_toml,
                                   record_run, tuned_config, tuned_overrides)

    cache_dir = args.cache_dir if args.cache_dir is not None else out / "cache"
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    k = len(args.inputs) - args.holdout
    train_in, valid_in = list(args.inputs[:k]), list(args.inputs[k:]) + list(args.validate)
    span = dict(seed=args.seed, every=args.every, start=_position(args.start), end=_position(args.end),
                **camera_options(args))

    def recorded(inp, folder):
        say(f"gapmap tune: mapping {inp} (recording the event log)")
        run = record_run(inp, out / folder, cfg, cache_dir=cache_dir, **span)
        tp = Path(args.truth) if args.truth else find_truth(inp)
        return run, tp

    train = [recorded(inp, "run" if n == 0 else f"run_{n}") for n, inp in enumerate(train_in)]
    valid = [recorded(inp, f"validate_{n}") for n, inp in enumerate(valid_in)]
    wanted = args.objective if args.objective != "auto" else cfg["tune"]["objective"]
    have_truth = all(tp is not None for _, tp in train + valid)
    if wanted == "truth" and not have_truth:
        raise InputError("--objective truth needs ground truth for every input: give --truth groundtruth.csv "
                         "(single input) or put groundtruth.csv beside each survey's images")
    objective = choose_objective(wanted, True if have_truth else None)
    target = args.target or cfg["tune"]["target"]
    final = objective == "truth" and target == "final"
    # The final map under the weighted cost: the recorded final correction re-solved on the host and differentiated
    # by the implicit function theorem (FinalCorrection), instead of reverse mode through optimistix's LM inside
    # the replay (minutes to compile per survey shape). Every run needs its final correction for that.
    implicit = None
    if final:  # the weighted cost (refuse_flat_final)
        implicit = [final_correction_of(r.events, read_trajectory(r.out_dir / "trajectory.csv")[1], *r.image_size,
                                        cfg) for r, _ in train + valid]
        if any(fc is None for fc in implicit):
            say("gapmap tune: a run has no final correction (no real link): the final target goes through the replay")
            implicit = None

    def objective_of(n, run, tp):
        """``(value(p) -> float, value_and_grad(p) or None)`` of one run."""
        truth = load_truth(tp, run.names) if objective == "truth" else None
        if implicit is not None:
            o = FinalMapObjective(implicit[n], truth)
            return o, o
        log = build_log(run.events, *run.image_size, cfg, final_correction=final)
        f = make_objective(log, objective, truth=truth, target=target)
        jf = jax.jit(f)  # one compilation for every value of this run
        return f, (lambda p: float(jf(p)))

    scored = [objective_of(n, r, tp) for n, (r, tp) in enumerate(train + valid)]
    f_train, f_valid = scored[: len(train)], scored[len(train):]

    def cb(step, v):
        if step % 5 == 0:
            say(f"  step {step:3d}: objective {v:.6g}")

    tc = cfg["tune"]
    p0 = NoiseParams.from_config(cfg)
    select = args.select if args.select != "auto" else ("validation" if f_valid else "training")
    validate = (lambda p: sum(v(p) for _, v in f_valid) / len(f_valid)) if select == "validation" else None
    trainable = parse_tunable(args.params or tc["params"])
    common = dict(steps=int(tc["steps"] if args.steps is None else args.steps),
                  learning_rate=float(tc["learning_rate"] if args.learning_rate is None else args.learning_rate),
                  max_log_change=float(tc["max_log_change"]), callback=cb, validate=validate,
                  prior=float(tc["prior"] if args.prior is None else args.prior))
    if implicit is not None:
        res = tune(None, p0, trainable, value_and_grad=mean_value_and_grad([o for o, _ in f_train]), **common)
    else:
        res = tune(sum_objectives([f for f, _ in f_train]), p0, trainable, **common)

    def per_input(fs, ins):
        return [{"input": str(i), "before": float(v(p0)), "after": float(v(res.params))} for (_, v), i in zip(fs, ins)]

    training = per_input(f_train, train_in)
    validation = per_input(f_valid, valid_in)
    overrides = tuned_overrides(res)
    label = "mean squared corner error (px^2)" if objective == "truth" else "innovation NLL per component"
    advice = run_command(out / "tuned.toml", args)
    written = tuned_config(cfg, res, explicit_keys(args.config, args.set))
    backends = sorted({str(r.report.get("backend")) for r, _ in train + valid})
    short = lambda v: f"{v:.6g}" if isinstance(v, float) else "[" + ", ".join(f"{x:.6g}" for x in v) + "]"  # noqa: E731
    notes = {".".join(CONFIG_KEYS[n]): f"tuned; start {short(res.initial.values()[n])}" for n in res.trainable}
    notes["filter.backend"] = f"the tuning runs: {', '.join(backends)}"
    (out / "tuned.toml").write_text(overrides_toml(written, (
        f"gapmap tune: {objective} objective ({target if objective == 'truth' else 'likelihood'}) on "
        f"{', '.join(map(str, train_in))}, {res.steps} steps; objective {res.initial_loss:.6g} -> {res.best_loss:.6g}\n"
        "The tuned values (marked) and the settings they were tuned under: every setting the objective reads and\n"
        "every one given by --config / --set. Under other values of these the tuned values do not give this map.\n"
        f"Map with: {advice}"), notes))
    tuned_cfg = load_config(out / "tuned.toml")  # what the advice maps with
    if tuned_cfg != merge(cfg, overrides, where="tuned"):
        raise AssertionError("tuned.toml does not reproduce the tuned config")
    mean = lambda rows, key: float(sum(r[key] for r in rows) / len(rows)) if rows else None  # noqa: E731
    summary = {"inputs": [str(i) for i in train_in], "validate": [str(i) for i in valid_in], "objective": objective,
               "target": target if objective == "truth" else None, "label": label,
               "truth": [None if tp is None else str(tp) for _, tp in train], "tuned": list(res.trainable),
               "gradient": ("implicit: the final correction re-solved on the host, held frames as recorded"
                            if implicit is not None else "replay (reverse mode)"),
               "differentiated": _differentiated(implicit is not None, backends, cfg),
               "initial_loss": res.initial_loss, "best_loss": res.best_loss, "best_step": res.best_step,
               "selected_by": res.selected_by, "validation_history": res.validation_history,
               "prior": common["prior"], "prior_history": res.prior_history,
               "steps": res.steps, "stopped": res.stopped, "history": res.history, "grad_norms": res.grad_norms,
               "step_seconds": res.step_seconds,
               "before": res.initial.values(), "after": res.params.values(), "overrides": overrides,
               "path": [q.values() for q in res.path], "run_command": advice,
               "correction_cost": cfg["correction"].get("cost", "paper"),
               "training": {"per_input": training, "before": mean(training, "before"), "after": mean(training, "after")},
               "validation": {"per_input": validation, "before": mean(validation, "before"),
                              "after": mean(validation, "after")},
               "frames": [len(r.names) for r, _ in train], "events": [len(r.events) for r, _ in train]}
    _plot(res.history, out / "tune_history.png", label)
    if args.remap:
        summary["remap"] = _remap(args, valid or train, valid_in if valid else train_in,
                                  tuned_cfg, out, cache_dir, span)
    write_json(out / "tune.json", summary)
    picked = (f"validation {res.validation_history[0]:.6g} -> {res.best_validation:.6g}"
              if res.selected_by == "validation" else "lowest training objective")
    print(f"{objective} objective: {res.initial_loss:.6g} -> {res.best_loss:.6g} "
          f"(kept step {res.best_step} of {res.steps}, by {picked}; stopped: {res.stopped})")
    for name in res.trainable:
        print(f"  {name}: {res.initial.values()[name]} -> {res.params.values()[name]}")
    for which, rows in (("training", training), ("validation", validation)):
        for r in rows:
            print(f"  {which} {r['input']}: {r['before']:.6g} -> {r['after']:.6g}")
    for r in summary.get("remap", []):
        print(f"  remapped {r['input']}: " + ", ".join(f"{k} {r['default'][k]:.4g} -> {r['tuned'][k]:.4g}"
                                                   for k in r["default"] if isinstance(r["default"][k], float)))
    print(f"tuned values and the settings they were tuned under in {out / 'tuned.toml'}; map with them:")
    print(f"  {advice}")
    return 0


def _differentiated(implicit: bool, backends: list[str], cfg: dict) -> dict:
    """What the gradient went through: the filter and correction solver of the tuning runs (``mapped_with``)
    and those the gradient differentiated, so a user sees where the two differ."""
    if implicit:
        return {"mapped_with": backends, "filter": None,
                "correction": f"host {cfg['correction'].get('solver', 'sparse')} LM optimum (the runs' own), "
                              "exact block-sparse Hessian, SuperLU (implicit function theorem)"}
    return {"mapped_with": backends, "filter": f"{', '.join(backends)} (the replay of the filter that ran, "
                                              "square-root form)",
            "correction": "optimistix LM (reverse mode inside the replay)"}


def run_command(toml: Path, args) -> str:
    """The ``gapmap run`` command that maps with ``toml`` as the tuning mapped (its frame selection and seed);
    ``INPUT`` and ``OUT_DIR`` stand for the user's survey and output folder."""
    import shlex

    words = ["gapmap", "run", "INPUT", "--out", "OUT_DIR", "--config", str(toml)]
    for flag, value, default in (("--every", args.every, 1), ("--start", args.start, None), ("--end", args.end, None),
                                 ("--seed", args.seed, 0), ("--calibration", getattr(args, "calibration", None), None),
                                 ("--topic", getattr(args, "topic", None), None),
                                 ("--camera-info", getattr(args, "camera_info", None), None)):
        if value != default:
            words += [flag, str(value)]
    return shlex.join(words)


def _remap(args, runs, inputs, tuned_cfg, out: Path, cache_dir, span) -> list[dict]:
    """Errors of each recorded (default) run and of a run with the tuned config: the paper's errors with truth,
    the STE on AGA correspondences with ``--aga`` (one folder per run, in order)."""
    from ..evaluation import evaluate_against_aga, evaluate_run
    from ..tuning._session import record_run

    rows = []
    for n, (run, tp) in enumerate(runs):
        inp = inputs[n]
        tuned = record_run(inp, out / f"tuned_{n}", tuned_cfg, cache_dir=cache_dir, **span)
        row = {"input": str(inp), "default": {}, "tuned": {}}
        for which, r in (("default", run), ("tuned", tuned)):
            for key in ("successfully_matched_pairs", "unsuccessful_attempts", "corrections"):
                row[which][key] = r.report.get(key)
            if tp is not None:
                m = evaluate_run(r.out_dir, tp)
                for e in ("centre_error", "mosaic_error", "transfer_error"):
                    row[which][f"{e}_mean"] = float(m[e]["mean"])
            if n < len(args.aga):
                row[which]["aga_transfer_error_mean"] = float(
                    evaluate_against_aga(r.out_dir, args.aga[n])["aga_transfer_error"]["mean"])
        rows.append(row)
    return rows
