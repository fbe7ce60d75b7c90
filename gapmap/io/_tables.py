"""CSV and JSON tables of INTERFACE.md: trajectories (also ``groundtruth.csv``), pairs, generic tables, JSON.

Writes are atomic (a temporary file beside the target, then ``os.replace``), so a crash never leaves a
half-written table over a good one. Floats are written with 17 significant digits: a table read back
gives exactly the numbers that were written. Malformed files raise `InputError` with one line naming
the file, the line and the column.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .._errors import InputError
from ..geometry import host

TRAJECTORY_COLUMNS = ("frame", "filename", "s", "theta", "tx", "ty")
PAIR_COLUMNS = ("i", "j", "kind", "status", "inliers")
PAIR_KINDS = ("consecutive", "loop", "virtual")
PAIR_STATUSES = ("matched", "failed")


def _fmt(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    return str(v)


def _atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _csv_text(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_fmt(v) for v in row])
    return buf.getvalue()


def _read_csv(path: str | Path, required: Sequence[str]) -> tuple[Path, list[str], list[list[str]]]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"table not found: {path}")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"{path} is not a readable CSV table: {e}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path} is empty (expected a header with {', '.join(required)})")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{path} lacks column(s) {', '.join(missing)} (header: {', '.join(header)})")
    if len(set(header)) != len(header):
        raise InputError(f"{path} has repeated column names in its header")
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise InputError(f"{path} line {n}: {len(r)} values for {len(header)} columns")
    return path, header, [[c.strip() for c in r] for r in rows[1:]]


def _number(path: Path, line: int, column: str, text: str, integer: bool = False):
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{path} line {line}: column {column} is not a number: {text!r}") from None
    if integer:
        if not v.is_integer():
            raise InputError(f"{path} line {line}: column {column} must be a whole number: {text!r}")
        return int(v)
    return v


def _column_array(values: list[str]) -> np.ndarray:
    """Numbers when every value parses (int when all are whole numbers written without a point), else text."""
    try:
        if all(v.lstrip("+-").isdigit() for v in values) and values:
            return np.asarray([int(v) for v in values], np.int64)
        return np.asarray([float(v) for v in values], np.float64)
    except ValueError:
        return np.asarray(values, dtype=str)


def write_table(path: str | Path, columns: Mapping[str, Sequence[Any] | np.ndarray]) -> None:
    """Write a CSV of equal-length ``columns`` (name -> values), in the mapping's order."""
    names = list(columns)
    cols = [list(np.asarray(columns[c]).tolist()) if isinstance(columns[c], np.ndarray) else list(columns[c])
            for c in names]
    if len({len(c) for c in cols}) > 1:
        raise ValueError(f"columns of unequal length: {dict(zip(names, map(len, cols)))}")
    _atomic_write_text(path, _csv_text(names, zip(*cols) if cols else []))


def read_table(path: str | Path, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Read a CSV into name -> array (int64, float64 or str per column); ``required`` columns must exist."""
    _, header, rows = _read_csv(path, required)
    return {h: _column_array([r[k] for r in rows]) for k, h in enumerate(header)}


def canonical_params(params: np.ndarray) -> np.ndarray:
    """``(N, 4)`` with ``s > 0`` (`geometry.host.canonical`): INTERFACE.md files always carry the positive
    scale."""
    return host.canonical(params)


def write_trajectory(path: str | Path, names: Sequence[str], params: np.ndarray,
                     extra: Mapping[str, Sequence[Any] | np.ndarray] | None = None,
                     frames: Sequence[int] | np.ndarray | None = None) -> None:
    """Write ``trajectory.csv`` / ``groundtruth.csv`` (INTERFACE.md): ``frame, filename, s, theta, tx, ty``
    then the ``extra`` columns (name -> ``(N,)`` values: ``time_s``, standard deviations, component ids, ...).

    ``names (N,)`` frame file names; ``params (N, 4)`` ``[s, theta, tx, ty]`` of ``H_i`` (frame i -> mosaic);
    ``frames (N,)`` each row's ``frame``: its index among ALL frames of the input, increasing (default
    ``0..N-1``: every frame mapped).
    """
    params = canonical_params(params)
    names = [str(n) for n in names]
    if len(names) != len(params):
        raise ValueError(f"{len(names)} names for {len(params)} parameter rows")
    frames = np.arange(len(names)) if frames is None else np.asarray(frames, np.int64).reshape(-1)
    if len(frames) != len(names) or np.any(np.diff(frames) <= 0) or (len(frames) and frames[0] < 0):
        raise ValueError(f"frames must be {len(names)} increasing indices >= 0")
    extra = dict(extra or {})
    for k, v in extra.items():
        if k in TRAJECTORY_COLUMNS:
            raise ValueError(f"extra column {k!r} clashes with a standard column")
        if len(v) != len(names):
            raise ValueError(f"extra column {k!r} has {len(v)} values for {len(names)} frames")
    cols = {"frame": frames, "filename": names, "s": params[:, 0], "theta": params[:, 1],
            "tx": params[:, 2], "ty": params[:, 3]}
    cols.update(extra)
    write_table(path, cols)


def read_trajectory(path: str | Path) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """Read ``trajectory.csv`` or ``groundtruth.csv``: ``(names (N,), params (N, 4), extra)``.

    Rows are returned in ``frame`` order; ``frame`` must hold unique whole numbers. ``extra`` maps every
    further column to an ``(N,)`` array and includes ``"frame"`` (int64).
    """
    p, header, rows = _read_csv(path, TRAJECTORY_COLUMNS)
    if not rows:
        raise InputError(f"{p} has a header but no frames")
    col = {h: k for k, h in enumerate(header)}
    frames = [_number(p, n, "frame", r[col["frame"]], integer=True) for n, r in enumerate(rows, start=2)]
    if len(set(frames)) != len(frames):
        raise InputError(f"{p}: column frame has repeated values")
    params = np.array([[_number(p, n, c, r[col[c]]) for c in ("s", "theta", "tx", "ty")]
                       for n, r in enumerate(rows, start=2)], np.float64)
    if np.any(~np.isfinite(params)) or np.any(params[:, 0] <= 0):
        bad = int(np.nonzero(~np.isfinite(params).all(1) | (params[:, 0] <= 0))[0][0])
        raise InputError(f"{p} line {bad + 2}: s must be positive and all parameters finite")
    order = np.argsort(frames, kind="stable")
    names = [rows[k][col["filename"]] for k in order]
    extra = {h: _column_array([rows[k][col[h]] for k in order]) for h in header if h not in TRAJECTORY_COLUMNS}
    extra["frame"] = np.asarray(frames, np.int64)[order]
    return names, params[order], extra


def write_pairs(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> None:
    """Write ``pairs.csv``: one row per matching attempt or link, columns ``i, j, kind, status, inliers``
    then any further keys (union over rows, first-seen order; missing values left empty).

    ``kind`` is ``consecutive`` | ``loop`` | ``virtual``; ``status`` is ``matched`` | ``failed``.
    """
    rows = list(rows)
    extra: list[str] = []
    for n, r in enumerate(rows):
        missing = [c for c in PAIR_COLUMNS if c not in r]
        if missing:
            raise ValueError(f"pair row {n} lacks {', '.join(missing)}")
        if r["kind"] not in PAIR_KINDS or r["status"] not in PAIR_STATUSES:
            raise ValueError(f"pair row {n}: kind {r['kind']!r} / status {r['status']!r} not in "
                             f"{PAIR_KINDS} / {PAIR_STATUSES}")
        extra += [k for k in r if k not in PAIR_COLUMNS and k not in extra]
    header = list(PAIR_COLUMNS) + extra
    _atomic_write_text(path, _csv_text(header, ([r.get(c, "") for c in header] for r in rows)))


def read_pairs(path: str | Path) -> list[dict[str, Any]]:
    """Read ``pairs.csv`` into a list of dicts: ``i, j, inliers`` int, ``kind, status`` str, further
    columns as int / float when they parse, text otherwise (empty -> None)."""
    p, header, rows = _read_csv(path, PAIR_COLUMNS)
    out = []
    for n, r in enumerate(rows, start=2):
        d: dict[str, Any] = dict(zip(header, r))
        for c in ("i", "j", "inliers"):
            d[c] = _number(p, n, c, d[c], integer=True)
        if d["kind"] not in PAIR_KINDS:
            raise InputError(f"{p} line {n}: kind must be one of {', '.join(PAIR_KINDS)}, got {d['kind']!r}")
        if d["status"] not in PAIR_STATUSES:
            raise InputError(f"{p} line {n}: status must be matched or failed, got {d['status']!r}")
        for c in header:
            if c in PAIR_COLUMNS:
                continue
            v = d[c]
            if v == "":
                d[c] = None
                continue
            try:
                d[c] = int(v) if v.lstrip("+-").isdigit() else float(v)
            except ValueError:
                pass
        out.append(d)
    return out


def _jsonable(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON (numpy arrays / scalars and paths converted), atomically."""
    _atomic_write_text(path, json.dumps(obj, indent=2, default=_jsonable, allow_nan=True) + "\n")


def read_json(path: str | Path) -> Any:
    """Read a JSON file; a missing or malformed file is an `InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"JSON file not found: {path}")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path} is not valid JSON: {e}") from None
