"""Batch parameter sweeps: a grid over config keys x surveys x seeds, run on a Dask cluster, one tidy table.

A sweep is a list of `SweepTask`s (one full config, one survey, one seed). Each task is keyed by a hash of
its config, its survey's identity and its seed; its result row is written to ``OUT/results/<key>.json`` (its
run folder is ``OUT/runs/<key>``) as soon as it finishes, so a resumed sweep never recomputes a finished
configuration. The rows are gathered into ``OUT/results.csv`` (and ``results.parquet`` when pyarrow is
installed): one row per task with every swept parameter (as its dotted key) and every metric.

Execution: ``workers == 1`` runs in this process (serial); otherwise on a ``dask.distributed`` cluster:
the one at ``scheduler`` (an address) or a `LocalCluster` of worker processes on loopback. All tasks of
one survey share the mapper's match cache (``OUT/cache``), so a sweep costs estimator time, not feature
time: the first task of each survey x seed x front-end group runs first and fills the cache, the rest
reuse it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from ._config import Config, ConfigError, frontend_key, merge, read_toml
from ._errors import GapmapError, InputError
from ._input_digest import files_digest

SIM_PREFIX = "sim:"

# Metric columns of the tidy table, in order (absent ones are left empty).
ERROR_NAMES = ("centre_error", "transfer_error", "mosaic_error")
COUNT_NAMES = ("frames", "successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added",
               "virtual_links_removed", "corrections", "runtime_s")
METRIC_COLUMNS = tuple(f"{e}_{s}" for e in ERROR_NAMES for s in ("mean", "std", "max")) + COUNT_NAMES + ("wall_s",)


# ----------------------------------------------------------------------------------------------- grids
def parse_value(text: str) -> Any:
    """A grid value from the command line: JSON if it parses (numbers, true/false, lists), else text."""
    text = text.strip()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _split_values(text: str) -> list[str]:
    # Commas split values, except inside brackets (so list-valued keys like filter.virtual_std work).
    out, depth, cur = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [v for v in (s.strip() for s in out) if v]


def parse_grid_items(items: Iterable[str]) -> dict[str, list[Any]]:
    """``["search.overlap_threshold=0.7,0.8", ...]`` -> ``{"search.overlap_threshold": [0.7, 0.8], ...}``."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or "." not in key or not values.strip():
            raise ConfigError(f"--grid expects section.key=v1,v2,..., got {item!r}")
        grid[key] = [parse_value(v) for v in _split_values(values)]
    return grid


def expand_grid(grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """Cartesian product of a grid, keys in the given order (the first key varies slowest).

    ``{"a.x": [1, 2], "b.y": [3]}`` -> ``[{"a.x": 1, "b.y": 3}, {"a.x": 2, "b.y": 3}]``; ``{}`` -> ``[{}]``.
    """
    keys = list(grid)
    for k in keys:
        if not isinstance(grid[k], (list, tuple)) or len(grid[k]) == 0:
            raise ConfigError(f"sweep values for {k} must be a non-empty list")
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def nested(point: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"search.subset_size": 3}`` -> ``{"search": {"subset_size": 3}}``."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in point.items():
        section, _, name = key.partition(".")
        if not name:
            raise ConfigError(f"sweep keys are section.key, got {key!r}")
        out.setdefault(section, {})[name] = value
    return out


def point_config(base: Config, point: dict[str, Any]) -> Config:
    """``base`` with one grid point applied (unknown keys / wrong types are a `ConfigError`)."""
    return merge(base, nested(point), where="sweep")


@dataclass
class SweepSpec:
    """What a sweep covers: grid points (dotted key -> value), surveys, seeds."""

    points: list[dict[str, Any]] = field(default_factory=lambda: [{}])
    surveys: list[str] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [0])


def load_sweep_file(path: str | Path) -> SweepSpec:
    """Read a TOML sweep file.

    ``[sweep]`` may give ``surveys = [...]`` and ``seeds = [...]``; ``[grid]`` maps quoted dotted keys to
    value lists (a cartesian grid); ``[[points]]`` tables list explicit points instead (or as well: the
    grid's points come first).
    """
    p = Path(path)
    data = read_toml(p, "sweep file")
    unknown = set(data) - {"sweep", "grid", "points"}
    if unknown:
        raise ConfigError(f"unknown table(s) {', '.join(sorted(unknown))} in sweep file {p}")
    meta = data.get("sweep", {})
    shape = {"sweep": dict, "grid": dict, "points": list}
    for table, kind in shape.items():
        if table in data and not isinstance(data[table], kind):
            form = f"a [{table}] table" if kind is dict else f"[[{table}]] tables"
            raise ConfigError(f"{table} in sweep file {p} must be {form}, got {type(data[table]).__name__}")
    if not all(isinstance(pt, dict) for pt in data.get("points", [])):
        raise ConfigError(f"points in sweep file {p} must be [[points]] tables of keys")
    seeds, surveys = meta.get("seeds", [0]), meta.get("surveys", [])
    if not (isinstance(seeds, list) and seeds and all(isinstance(v, int) and not isinstance(v, bool)
                                                    and 0 <= v < 2 ** 32 for v in seeds)):
        raise ConfigError(f"sweep.seeds in sweep file {p} must be a list of whole numbers in [0, 2^32), "
                          f"got {seeds!r}"[:300])
    if not (isinstance(surveys, list) and all(isinstance(v, str) for v in surveys)):
        raise ConfigError(f"sweep.surveys in sweep file {p} must be a list of paths or sim:PRESET texts")
    points: list[dict[str, Any]] = []
    if "grid" in data:
        points += expand_grid({k: list(v) if isinstance(v, list) else [v] for k, v in data["grid"].items()})
    for pt in data.get("points", []):
        points.append({k: v for k, v in pt.items()})
    return SweepSpec(points=points or [{}], surveys=list(surveys), seeds=list(seeds))


# ----------------------------------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class SweepTask:
    """One run of a sweep. ``params``: the grid point (dotted keys); ``config``: the full merged config."""

    params: dict[str, Any]
    survey: str
    seed: int
    config: Config
    key: str


def survey_identity(survey: str) -> str:
    """A stable identity of a survey for the task key: the preset name, or the path with its files' digest.

    Simulated surveys (``sim:PRESET``) are a pure function of preset and seed. For folders and files the
    identity includes the name and contents of every file (`gapmap._input_digest.files_digest`), so a changed
    input (another survey with the same names and sizes too) is a new task.
    """
    if survey.startswith(SIM_PREFIX):
        parse_sim(survey)  # a malformed spec fails before any work
        return survey
    p = Path(survey).expanduser().resolve()
    if p.is_dir():
        root, files = p, sorted(q for q in p.rglob("*") if q.is_file())
    elif p.is_file():
        root, files = p.parent, [p]
    else:
        raise InputError(f"survey not found: {survey}")
    return f"{p}#{files_digest(root, files)[:16]}"


def task_key(config: Config, survey_id: str, seed: int) -> str:
    """Hash of (full config, survey identity, seed): the resume key of a task."""
    blob = json.dumps({"config": config, "survey": survey_id, "seed": int(seed)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def make_tasks(base: Config, spec: SweepSpec) -> list[SweepTask]:
    """Every (point, survey, seed) combination as a task; surveys outermost, then seeds, then points."""
    if not spec.surveys:
        raise InputError("a sweep needs at least one survey (a folder, a video, or sim:PRESET)")
    configs = [point_config(base, pt) for pt in spec.points]  # validates every point before any work
    tasks = []
    for survey in spec.surveys:
        ident = survey_identity(survey)
        for seed in spec.seeds:
            for pt, cfg in zip(spec.points, configs):
                tasks.append(SweepTask(dict(pt), survey, int(seed), cfg, task_key(cfg, ident, seed)))
    return tasks


# ------------------------------------------------------------------------------------------- evaluation
Evaluate = Callable[[SweepTask, Path], dict[str, Any]]


def parse_sim(survey: str) -> tuple[str, dict[str, Any]]:
    """``"sim:PRESET[:FRAMES[:WxH]]"`` -> ``(preset, simulate_survey keyword arguments)``."""
    parts = survey[len(SIM_PREFIX):].split(":")
    kwargs: dict[str, Any] = {}
    try:
        if len(parts) > 1 and parts[1]:
            kwargs["n_frames"] = int(parts[1])
        if len(parts) > 2:
            w, h = parts[2].lower().split("x")
            kwargs["image_size"] = (int(w), int(h))
    except ValueError:
        raise InputError(f"simulated survey must be sim:PRESET[:FRAMES[:WxH]], got {survey!r}") from None
    if len(parts) > 3 or not parts[0]:
        raise InputError(f"simulated survey must be sim:PRESET[:FRAMES[:WxH]], got {survey!r}")
    from .simulate import PRESETS

    if parts[0] not in PRESETS:  # before any work: a bad name is not a failed run in results.csv
        raise InputError(f"unknown simulated survey preset {parts[0]!r} in {survey!r} (choose from "
                         f"{', '.join(PRESETS)})")
    if kwargs.get("n_frames", 2) < 2 or any(v < 16 for v in kwargs.get("image_size", (16, 16))):
        raise InputError(f"simulated survey {survey!r}: at least 2 frames of at least 16x16 px")
    return parts[0], kwargs


def _simulated_survey_dir(out_dir: Path, preset: str, seed: int) -> Path:
    return out_dir / "surveys" / f"{preset}_seed{seed}"


def prepare_survey(task: SweepTask, out_dir: Path) -> tuple[Path, Path | None]:
    """The input path and ground-truth path (or None) of a task's survey; simulates ``sim:`` ones once."""
    if task.survey.startswith(SIM_PREFIX):
        from .simulate import simulate_survey

        preset, kwargs = parse_sim(task.survey)
        d = _simulated_survey_dir(out_dir, task.survey[len(SIM_PREFIX):].replace(":", "_"), task.seed)
        done = d / "meta.json"
        if not done.is_file():
            d.parent.mkdir(parents=True, exist_ok=True)
            tmp = d.with_name(d.name + f".tmp{os.getpid()}")
            simulate_survey(tmp, preset=preset, seed=task.seed, **kwargs)
            try:
                os.replace(tmp, d)  # atomic: concurrent workers never see half a survey
            except OSError:
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)  # another worker won the race
        return d / "images", d / "groundtruth.csv"
    p = Path(task.survey).expanduser()
    truth = None
    for cand in ((p if p.is_dir() else p.parent) / "groundtruth.csv",
                 (p.parent if p.is_dir() else p.parent.parent) / "groundtruth.csv"):
        if cand.is_file():
            truth = cand
            break
    return p, truth


def evaluate_mapper(task: SweepTask, out_dir: Path) -> dict[str, Any]:
    """Default evaluation: the online mapper on the task's survey (shared match cache), then its metrics.

    Returns the report counts (``frames``, matched pairs, unsuccessful attempts, virtual links, corrections,
    ``runtime_s``) and, with ground truth, the three paper errors flattened as ``<error>_<mean|std|max>``.
    """
    from ._run import run_mapping  # the driver (gapmap/_run.py)

    images, truth = prepare_survey(task, out_dir)
    run_dir = out_dir / "runs" / task.key
    # No mosaic pictures: a sweep wants numbers; force: a half-written folder of a killed task is redone.
    report = run_mapping(images, run_dir, task.config, cache_dir=out_dir / "cache", seed=task.seed, force=True,
                         render=False)
    row: dict[str, Any] = {k: report.get(k) for k in COUNT_NAMES if k in report}
    if truth is not None:
        from .evaluation import evaluate_run

        metrics = evaluate_run(run_dir, truth)
        for name in ERROR_NAMES:
            for stat in ("mean", "std", "max"):
                v = metrics.get(name, {}).get(stat)
                if v is not None:
                    row[f"{name}_{stat}"] = float(v)
    return row


def _run_task(task: SweepTask, out_dir: str, evaluate: Evaluate | None) -> dict[str, Any]:
    """Run one task (in a worker or in-process): its result row, never an exception."""
    out = Path(out_dir)
    row: dict[str, Any] = {"key": task.key, "survey": task.survey, "seed": task.seed, **task.params}
    t0 = time.perf_counter()
    try:
        metrics = (evaluate or evaluate_mapper)(task, out)
        row.update(metrics)
        row["status"] = "ok"
        row["error"] = ""
    except GapmapError as e:
        row["status"], row["error"] = "failed", str(e)
    except Exception as e:  # a worker must report, not die: the sweep goes on and the row says why
        row["status"] = "failed"
        row["error"] = f"{type(e).__name__}: {e} | " + traceback.format_exc(limit=3).replace("\n", " ")[-400:]
    row["wall_s"] = time.perf_counter() - t0
    return row


# ------------------------------------------------------------------------------------------ bookkeeping
def result_path(out_dir: Path, key: str) -> Path:
    return Path(out_dir) / "results" / f"{key}.json"


def load_done(out_dir: Path, tasks: list[SweepTask]) -> dict[str, dict[str, Any]]:
    """Finished rows (status ok) of these tasks already on disk."""
    done = {}
    for t in tasks:
        p = result_path(out_dir, t.key)
        if p.is_file():
            try:
                row = json.loads(p.read_text())
            except (json.JSONDecodeError, OSError):
                continue  # a torn write: recompute
            if row.get("status") == "ok":
                done[t.key] = row
    return done


def _save_row(out_dir: Path, row: dict[str, Any]) -> None:
    p = result_path(out_dir, row["key"])
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(row, indent=1, default=float))
    os.replace(tmp, p)


def _warmup_split(tasks: list[SweepTask]) -> tuple[list[SweepTask], list[SweepTask]]:
    # The first task of each survey x seed x front-end group fills the feature/match cache for the others.
    seen, first, rest = set(), [], []
    for t in tasks:
        g = (t.survey, t.seed, frontend_key(t.config))
        (rest if g in seen else first).append(t)
        seen.add(g)
    return first, rest


def _worker_env() -> dict[str, str]:
    # One thread per worker process: the workers are the parallelism (no oversubscription of the cores).
    flags = os.environ.get("XLA_FLAGS", "")
    extra = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    return {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
            "XLA_FLAGS": f"{flags} {extra}".strip()}


@dataclass
class SweepOutcome:
    """What `run_sweep` did: the table, how many tasks ran / were reused / failed, the wall time."""

    table: Any  # pandas.DataFrame
    computed: int
    reused: int
    failed: int
    wall_s: float
    workers: int
    paths: dict[str, str]


def run_sweep(tasks: list[SweepTask], out_dir: str | Path, *, workers: int | None = None,
              scheduler: str | None = None, evaluate: Evaluate | None = None,
              progress: Callable[[dict[str, Any]], None] | None = None, plots: bool = True) -> SweepOutcome:
    """Run every task not finished before, write the tidy table (and plots), return a `SweepOutcome`.

    ``workers``: ``None`` or ``0`` = one worker process per core; ``1`` = serial, in this process (no
    cluster). ``scheduler``: address of a running ``dask.distributed`` scheduler (then ``workers`` is
    ignored). ``evaluate(task, out_dir) -> metrics dict``: defaults to `evaluate_mapper`; it must be
    importable by the workers (a module-level function).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    done = load_done(out, tasks)
    todo = [t for t in tasks if t.key not in done]
    # Duplicate points (same key) run once.
    uniq: dict[str, SweepTask] = {}
    for t in todo:
        uniq.setdefault(t.key, t)
    todo = list(uniq.values())
    rows = dict(done)
    failed = 0

    def record(row):
        nonlocal failed
        _save_row(out, row)
        rows[row["key"]] = row
        failed += row["status"] != "ok"
        if progress is not None:
            progress(row)

    n_workers = (os.cpu_count() or 1) if not workers else int(workers)
    if todo and scheduler is None and n_workers <= 1:
        n_workers = 1
        for t in todo:
            record(_run_task(t, str(out), evaluate))
    elif todo:
        from dask.distributed import Client, LocalCluster, as_completed

        cluster = None
        if scheduler is None:
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, env=_worker_env())
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError, ValueError) as e:
                raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from None
            n_workers = len(client.scheduler_info().get("workers", {}))
        try:
            for phase in _warmup_split(todo):
                futures = [client.submit(_run_task, t, str(out.resolve()), evaluate, key=f"sweep-{t.key}",
                                         pure=False) for t in phase]
                for fut in as_completed(futures):
                    record(fut.result())
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    wall = time.perf_counter() - t0
    ordered = [rows[t.key] for t in tasks if t.key in rows]
    table = write_table(ordered, out, list(dict.fromkeys(k for t in tasks for k in t.params)))
    paths = {"csv": str(out / "results.csv")}
    if (out / "results.parquet").is_file():
        paths["parquet"] = str(out / "results.parquet")
    if plots and len(table):
        paths["plots"] = str(out / "plots")
        plot_sweep(table, list(dict.fromkeys(k for t in tasks for k in t.params)), out / "plots")
    return SweepOutcome(table, len(todo), len(done), failed, wall, n_workers, paths)


# ------------------------------------------------------------------------------------------ table, plots
def write_table(rows: list[dict[str, Any]], out_dir: Path, param_keys: list[str]):
    """The tidy table (one row per task): key, survey, seed, parameters, status, metrics. CSV (+ Parquet)."""
    import pandas as pd

    base = ["key", "survey", "seed", *param_keys, "status"]
    df = pd.DataFrame(rows)
    for c in (*base, *METRIC_COLUMNS, "error"):
        if c not in df.columns:
            df[c] = None
    extra = [c for c in df.columns if c not in (*base, *METRIC_COLUMNS, "error")]
    df = df[[*base, *METRIC_COLUMNS, *extra, "error"]]
    for c in param_keys:  # list-valued keys as text, so the table stays flat
        df[c] = df[c].map(lambda v: json.dumps(v) if isinstance(v, (list, tuple)) else v)
    tmp = Path(out_dir) / f"results.csv.tmp{os.getpid()}"
    df.to_csv(tmp, index=False)
    os.replace(tmp, Path(out_dir) / "results.csv")
    try:
        import pyarrow  # noqa: F401

        df.to_parquet(Path(out_dir) / "results.parquet", index=False)
    except ImportError:
        pass
    return df


PLOT_METRICS = ("centre_error_mean", "mosaic_error_mean", "transfer_error_mean", "successfully_matched_pairs",
                "unsuccessful_attempts", "corrections", "runtime_s")


def plot_sweep(table, param_keys: list[str], plot_dir: Path, metrics: Iterable[str] = PLOT_METRICS) -> list[Path]:
    """Plots of each metric against each swept parameter: one panel per survey, one line per value of the
    other parameters, mean over seeds with a +-1 std band. Returns the written PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    plot_dir = Path(plot_dir)
    plot_dir.mkdir(parents=True, exist_ok=True)
    ok = table[table["status"] == "ok"]
    written = []
    for metric in metrics:
        if metric not in ok or ok[metric].isna().all():
            continue
        vals = pd.to_numeric(ok[metric], errors="coerce")
        for x in param_keys:
            others = [k for k in param_keys if k != x]
            surveys = list(dict.fromkeys(ok["survey"]))
            fig, axes = plt.subplots(1, len(surveys), figsize=(4.2 * len(surveys), 3.4), squeeze=False)
            for ax, survey in zip(axes[0], surveys):
                sub = ok[ok["survey"] == survey].assign(_y=vals)
                groups = sub.groupby(others, dropna=False) if others else [((), sub)]
                for gkey, g in groups:
                    stats = g.groupby(x)["_y"].agg(["mean", "std"]).sort_index()
                    gk = gkey if isinstance(gkey, tuple) else (gkey,)
                    label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(others, gk)) or metric
                    ax.plot(stats.index, stats["mean"], marker="o", label=label)
                    if stats["std"].notna().any():
                        ax.fill_between(stats.index, stats["mean"] - stats["std"].fillna(0),
                                        stats["mean"] + stats["std"].fillna(0), alpha=0.15)
                ax.set_title(survey, fontsize=9)
                ax.set_xlabel(x)
                ax.set_ylabel(metric)
                ax.grid(alpha=0.3)
                if others:
                    ax.legend(fontsize=7)
            fig.tight_layout()
            path = plot_dir / f"{metric}_vs_{x.replace('.', '_')}.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            written.append(path)
    return written
