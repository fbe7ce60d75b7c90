"""A tuning session: record a run (the online mapper, through the match cache), load its truth, tune, write.

What `gapmap tune` and experiments/tune_noise.py share. Python glue around the pure parts (`_replay`,
`_objectives`, `_optimise`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._config import Config
from .._errors import ConfigError, InputError
from ._objectives import make_objective
from ._optimise import TuneResult, parse_tunable, tune
from ._replay import CONFIG_KEYS, NoiseParams, ReplayLog, build_log


@dataclass
class RecordedRun:
    """A mapped run: its event log, frame names, image size ``(w, h)``, report and output folder."""

    events: list[dict]
    names: list[str]
    image_size: tuple[int, int]
    report: dict
    out_dir: Path
    cfg: Config


def record_run(input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, every: int = 1, start=None,
               end=None, **camera) -> RecordedRun:
    """Map ``input`` with the online mapper into ``out_dir`` (no pictures; the match cache makes a rerun cost
    estimator time only) and read back its event log. ``camera``: `run_mapping`'s ``calibration``, ``topic``,
    ``camera_info``."""
    from .._run import run_mapping
    from ..io import read_trajectory

    report = run_mapping(input, out_dir, cfg, cache_dir=cache_dir, seed=seed, force=True, render=False,
                         every=every, start=start, end=end, **camera)
    from .._checkpoint import EVENTS, read_events

    out = Path(out_dir)
    events = read_events(out / EVENTS)  # data only, never a pickle
    names, _, _ = read_trajectory(out / "trajectory.csv")
    w, h = report["image_size"]
    return RecordedRun(events, list(names), (int(w), int(h)), report, out, cfg)


def find_truth(input) -> Path | None:
    """``groundtruth.csv`` beside a survey's images folder (the simulator's layout), if there is one."""
    p = Path(str(input))
    for cand in (p / "groundtruth.csv", p.parent / "groundtruth.csv"):
        if cand.is_file():
            return cand
    return None


def load_truth(path, names: list[str]) -> np.ndarray:
    """``(F, 4)`` ground truth of the run's frames, by frame name (in the run's order)."""
    from ..io import read_trajectory

    p = Path(path)
    if not p.is_file():
        raise InputError(f"ground truth not found: {p}")
    tnames, truth, _ = read_trajectory(p)
    where = {n: k for k, n in enumerate(tnames)}
    missing = [n for n in names if n not in where]
    if missing:
        raise InputError(f"{len(missing)} frame(s) of the run are not in {p} (first: {missing[0]})")
    return np.asarray(truth, np.float64)[[where[n] for n in names]]


def choose_objective(objective: str, truth) -> str:
    if objective == "auto":
        return "truth" if truth is not None else "nll"
    if objective not in ("truth", "nll"):
        raise InputError(f"objective must be auto, truth or nll, got {objective!r}")
    return objective


def _implicit_bytes(f: int) -> int:
    """The final target's gradient (`FinalCorrection`): the per-pair ``8x8`` exact Hessians of ``M`` pairs (up to
    ``8F`` in a dense dive; a few copies: ``4 M 64 8``) and the sparse LU of the ``4F x 4F`` Hessian, whose fill a
    nested-dissection-like ordering keeps near ``64 log2(4F)`` per row. 5000 dive frames: 2.19 GiB peak RSS with
    the mapping (benchmarks/results/tune-final.md), this estimate ~0.3 GiB of it."""
    n = 4 * f
    return 4 * (8 * f) * 64 * 8 + int(n * 64 * max(1.0, math.log2(max(n, 2))) * 8)


def _replay_bytes(f: int) -> int:
    """The replay's gradient (`gapmap.tuning._replay`, reverse mode through a ``lax.scan`` per segment): the scan
    keeps its carry, the ``4C x 4C`` square-root covariance (``C = F``), for every one of its ~``F`` steps."""
    return f * (4 * f) ** 2 * 8


def check_tune_memory(n_frames: int, implicit: bool, memory: int | None = None) -> None:
    """Refuse, before any mapping, a tuning whose gradient cannot fit in memory: one line with the estimate and the
    longest cut that fits. ``implicit``: the final target through `FinalCorrection`, else the replay."""
    from .._schema import physical_memory

    allow = 0.8 * (physical_memory() if memory is None else memory)
    need = _implicit_bytes if implicit else _replay_bytes
    if need(n_frames) <= allow:
        return
    fit = n_frames
    while fit > 2 and need(fit) > allow:
        fit = int(fit * 0.9)
    gib = 1 << 30
    what = ("--target final (the sparse Hessian of the final correction)" if implicit
            else "the replay of the online filter (reverse mode keeps its covariance at every frame)")
    other = (" or --target online" if implicit and _replay_bytes(n_frames) <= allow else "")
    raise ConfigError(f"tuning on {n_frames} frames needs about {need(n_frames) / gib:.0f} GiB for {what}, this machine "
                      f"allows {allow / gib:.1f} GiB: tune on a cut of at most {fit} frames (--start/--end or "
                      f"--every){other}")


def refuse_flat_final(target: str, cfg) -> None:
    """A `ConfigError` (one line) for the final target under a cost whose optimum no noise value moves."""
    if target == "final" and cfg["correction"]["cost"] != "weighted":
        raise ConfigError(f"--target final: under correction.cost = {cfg['correction']['cost']} the final map does not "
                          "depend on the noise values; add --set correction.cost=weighted (or tune --target online)")


def tune_recorded(run: RecordedRun, *, truth=None, objective: str = "auto", params: str | None = None,
                  steps: int | None = None, learning_rate: float | None = None, target: str | None = None,
                  callback=None) -> tuple[TuneResult, ReplayLog, str]:
    """Tune the noise model of a recorded run; settings default to the run config's ``[tune]`` section."""
    from ..io import read_trajectory
    from ._implicit import FinalMapObjective, final_correction_of

    tc = run.cfg["tune"]
    objective = choose_objective(objective if objective != "auto" else tc["objective"], truth)
    target = target or tc["target"]
    refuse_flat_final(target, run.cfg)
    final = objective == "truth" and target == "final"
    # The final correction matters only to the final-trajectory objective (see `_objectives`).
    log = build_log(run.events, *run.image_size, run.cfg, final_correction=final)
    common = dict(steps=int(tc["steps"] if steps is None else steps),
                  learning_rate=float(tc["learning_rate"] if learning_rate is None else learning_rate),
                  max_log_change=float(tc["max_log_change"]), callback=callback, prior=float(tc.get("prior", 0.0)))
    p0, trainable = NoiseParams.from_config(run.cfg), parse_tunable(params or tc["params"])
    # under the weighted cost the final map goes through FinalCorrection (as `gapmap tune` does), not the replay's LM
    fc = (final_correction_of(run.events, read_trajectory(run.out_dir / "trajectory.csv")[1], *run.image_size, run.cfg)
          if final else None)
    if fc is not None:
        res = tune(None, p0, trainable, value_and_grad=FinalMapObjective(fc, truth).value_and_grad, **common)
    else:
        res = tune(make_objective(log, objective, truth=truth, target=target), p0, trainable, **common)
    return res, log, objective


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(float(v)) if math.isfinite(v) else ("inf" if v > 0 else "-inf") if not math.isnan(v) else "nan"
    if isinstance(v, int):
        return str(v)
    return json.dumps(str(v))


def overrides_toml(overrides: dict[str, dict[str, Any]], header: str = "",
                   notes: dict[str, str] | None = None) -> str:
    """A TOML config file of ``overrides`` (usable as ``gapmap run --config``); ``notes``: a trailing comment per
    ``"section.key"``."""
    notes = notes or {}
    lines = [f"# {line}" if line else "#" for line in header.splitlines()] if header else []
    for section, values in overrides.items():
        lines.append(f"\n[{section}]")
        for k, v in values.items():
            note = notes.get(f"{section}.{k}")
            lines.append(f"{k} = {_toml_value(v)}" + (f"  # {note}" if note else ""))
    return "\n".join(lines).lstrip("\n") + "\n"


def tuned_overrides(res: TuneResult) -> dict[str, dict[str, Any]]:
    """Config overrides of the TUNED fields only (untouched keys keep the user's config)."""
    full = res.params.config_overrides()
    keys = CONFIG_KEYS
    out: dict[str, dict[str, Any]] = {}
    for name in res.trainable:
        sec, key = keys[name]
        out.setdefault(sec, {})[key] = full[sec][key]
    return out


# Every setting a tuning objective reads besides the tuned values (`build_log`, the replay, `final_correction_of`):
# the noise model, the estimator, the correction's cost, robust loss and solver. A run under other values of these
# is not the map that was tuned.
OBJECTIVE_KEYS = ("matching.pixel_noise_std_proc_px", "tune.observation_scale", "filter.backend", "filter.iterations",
                  "filter.generic_mean", "filter.generic_std", "filter.virtual_std", "correction.cost",
                  "correction.robust_loss", "correction.robust_scale", "correction.corner_noise_px",
                  "correction.max_steps", "correction.rtol", "correction.atol")


def explicit_keys(config_path=None, sets: list[str] | None = None) -> list[str]:
    """``"section.key"`` of every setting given by a TOML file at ``config_path`` and by ``--set`` items (the
    keys, whatever their values: a default given explicitly is a choice too)."""
    from .._config import parse_set, read_toml

    given = dict(read_toml(config_path, "config file")) if config_path is not None else {}
    out = [f"{sec}.{k}" for sec, vals in given.items() if isinstance(vals, dict) for k in vals]
    out += [f"{sec}.{k}" for sec, vals in parse_set(list(sets or [])).items() for k in vals]
    return list(dict.fromkeys(out))


def tuned_config(cfg: Config, res: TuneResult, explicit=()) -> dict[str, dict[str, Any]]:
    """What ``tuned.toml`` holds: the tuned values, and the value in ``cfg`` (the config tuned under) of every key
    in `OBJECTIVE_KEYS` and in ``explicit`` (the user's ``--config`` / ``--set`` keys), in the defaults' order.
    ``load_config`` of it equals ``cfg`` with the tuned values: ``gapmap run --config tuned.toml`` maps as tuned."""
    from .._config import default_config

    tuned = tuned_overrides(res)
    wanted = set(OBJECTIVE_KEYS) | set(explicit) | {f"{s}.{k}" for s, vals in tuned.items() for k in vals}
    out: dict[str, dict[str, Any]] = {}
    for sec, vals in default_config().items():
        for k in vals:
            if f"{sec}.{k}" in wanted:
                out.setdefault(sec, {})[k] = tuned.get(sec, {}).get(k, cfg[sec][k])
    return out
