"""A run's state on disk as data (`gapmap._datafile`): the checkpoint ``checkpoint/mapper.npz`` and the event log
``events.npz``; never a pickle.

``write_checkpoint(path, record)`` / ``read_checkpoint(path) -> record``: the record `gapmap._run` keeps (``version,
settings, consumed, seen, rejected, complete, mapper, wall_s``; ``mapper`` is `OnlineMapper.state_dict` output,
unchanged: the conversion happens here, at the file). Reading checks the format and version, then the record's
keys and types and the mapper state's shapes (frames, links, the estimator's arrays against its frame count),
so what reaches `OnlineMapper.load_state_dict` has the shape it expects; any failure is one `InputError` line.

``write_events(path, events)`` / ``read_events(path) -> list[Event]`` (`gapmap._events`).

Folders written before these formats hold ``checkpoint/mapper.pkl`` and ``events.pkl`` (`LEGACY_FILES`): they are
never opened; ``--resume`` refuses such a folder, ``--force`` removes them as gapmap's own files.
"""

from __future__ import annotations

from pathlib import Path

from . import _datafile as df
from ._datafile import DataFileError, check_field

CHECKPOINT = Path("checkpoint") / "mapper.npz"
EVENTS = "events.npz"
LEGACY_FILES = ("checkpoint/mapper.pkl", "events.pkl")  # pickles of an older gapmap: never read
_CHECKPOINT_FORMAT, _EVENTS_FORMAT, _VERSION = "gapmap-checkpoint", "gapmap-events", 1

_RECORD = {"version": int, "settings": dict, "consumed": int, "seen": list, "rejected": list, "complete": bool,
           "mapper": dict, "wall_s": (float, int)}
_MAPPER = {"n": int, "backend": str, "estimator": dict, "frames": list, "degree": list,
           "image_size": (tuple, type(None)), "links": list, "pairs": list, "events": list, "flag": int,
           "counts": dict, "timings": dict, "latencies": list, "compiles": int, "bridge_waits": list,
           "compile_counts": dict, "finished": bool, "finish_time": (float, int), "last_correction": int,
           "pending": list, "waiting": dict}
_F = "f"
_DENSE = {"count": int, "capacity": int, "mean": ("array", _F, (None, 4)), "sqrt_cov": ("array", _F, (None, None))}
_ACTIVE = {"count": int, "x": ("array", _F, (None, 4)), "marg": ("array", _F, (None, 4, 4)),
           "slot": ("array", "i", (None,)), "P": ("array", _F, (None, None)), "U": ("array", _F, (None, None)),
           "slot_frame": ("array", "i", (None,)), "stamp": ("array", "i", (None,)), "clock": int, "evictions": int,
           "readmissions": int, "corrections": int}


def _keys(d: dict, spec: dict, where: str) -> None:
    for k, s in spec.items():
        if k not in d:
            raise DataFileError(f"{where}: missing {k!r}")
        check_field(d[k], s, f"{where} {k!r}")


def _items(values: list, cls, where: str) -> None:
    for v in values:
        if not isinstance(v, cls):
            raise DataFileError(f"{where}: an item of type {type(v).__name__}")


def check_mapper_state(m: dict) -> None:
    """Raise `DataFileError` unless ``m`` has the keys, types and shapes of `OnlineMapper.state_dict` output."""
    from ._bridges import PendingBridge, Waiting
    from ._cache import FrameFeatures
    from ._mapper_steps import Link
    from ._records import PairRow
    from .estimator import LinkGraph

    _keys(m, _MAPPER, "mapper state")
    n = m["n"]
    if n < 0 or len(m["frames"]) != n or len(m["degree"]) != n:
        raise DataFileError(f"mapper state: {len(m['frames'])} frames and {len(m['degree'])} link counts for n = {n}")
    _items(m["frames"], FrameFeatures, "mapper state frames")
    _items(m["links"], Link, "mapper state links")
    _items(m["pairs"], PairRow, "mapper state pairs")
    _items(m["pending"], PendingBridge, "mapper state pending")
    if not isinstance(m.get("graph"), LinkGraph):
        raise DataFileError("mapper state: no link graph")
    for k, v in m["waiting"].items():
        if not (isinstance(k, tuple) and len(k) == 2 and isinstance(v, list)):
            raise DataFileError("mapper state waiting: malformed")
        _items(v, Waiting, "mapper state waiting")
    for f in [ln.i for ln in m["links"]] + [ln.j for ln in m["links"]] + [p.i for p in m["pending"]] \
            + [p.k for p in m["pending"]]:
        if not 0 <= int(f) < max(n, 1):
            raise DataFileError(f"mapper state: frame {f} of a link or bridge is not among its {n} frames")
    est = m["estimator"]
    if m["backend"] == "active_set":
        _keys(est, _ACTIVE, "estimator state")
        c, S4 = est["count"], est["P"].shape[0]
        if est["P"].shape != (S4, S4) or S4 % 4 or est["U"].shape[0] != S4 \
                or not (len(est["x"]) == len(est["marg"]) == len(est["slot"]) == c) \
                or len(est["slot_frame"]) != S4 // 4 or len(est["stamp"]) != S4 // 4:
            raise DataFileError("estimator state: shapes that do not agree with its frame count")
    else:
        _keys(est, _DENSE, "estimator state")
        c, rows = est["count"], est["mean"].shape[0]
        if rows != max(c, 1) or est["sqrt_cov"].shape != (4 * rows, 4 * rows) or est["capacity"] < rows:
            raise DataFileError("estimator state: shapes that do not agree with its frame count")
    if c != n and not (n == 0 and c <= 1):
        raise DataFileError(f"estimator state: {c} frames for a mapper of {n}")


def write_checkpoint(path, record: dict) -> int:
    """Write a run's checkpoint ``record`` atomically; returns the file's size in bytes."""
    return df.write(path, record, _CHECKPOINT_FORMAT, _VERSION, df.state_types())


def read_checkpoint(path) -> dict:
    """The checkpoint record at ``path``, checked (see the module docstring); `InputError` when it is not one."""
    record, _ = df.read(path, _CHECKPOINT_FORMAT, (_VERSION,), df.state_types())
    try:
        if not isinstance(record, dict):
            raise DataFileError("not a checkpoint record")
        _keys(record, _RECORD, "checkpoint")
        if record["consumed"] != len(record["seen"]) or not all(isinstance(s, str) for s in record["seen"]) \
                or not all(isinstance(r, tuple) and len(r) == 2 and all(isinstance(v, str) for v in r)
                           for r in record["rejected"]):
            raise DataFileError("checkpoint: malformed frame lists")
        check_mapper_state(record["mapper"])
    except DataFileError as e:
        raise DataFileError(f"cannot read {path}: {e}") from None
    return record


def write_events(path, events: list) -> int:
    """Write the mapper's event log (`gapmap._events`) atomically; returns the file's size in bytes."""
    return df.write(path, list(events), _EVENTS_FORMAT, _VERSION, df.state_types())


def read_events(path) -> list:
    """The event log at ``path`` (typed events); `InputError` when it is not one."""
    from ._events import Augment, Correction, Init, Recentre, Update

    events, _ = df.read(path, _EVENTS_FORMAT, (_VERSION,), df.state_types())
    if not isinstance(events, list) or not all(isinstance(e, (Init, Augment, Recentre, Update, Correction))
                                               for e in events):
        raise DataFileError(f"cannot read {path}: not a list of events")
    return events


def legacy_files(out: Path) -> list[str]:
    """The pickles of an older gapmap in the folder ``out`` (`LEGACY_FILES`), never to be opened."""
    return [name for name in LEGACY_FILES if (Path(out) / name).is_file()]
