"""A run's state on disk as data (`gapmap._datafile`): the checkpoint ``checkpoint/mapper.npz`` with its chunk log
``checkpoint/mapper.chunks``, and the event log ``events.npz``; never a pickle.

``write_checkpoint(path, record, log=None) -> ChunkLog`` / ``read_checkpoint(path) -> record`` (``open_checkpoint``:
``(record, ChunkLog)``): the record `gapmap._run` keeps (``version, settings, consumed, seen, rejected, frames,
complete, mapper, wall_s``, optional ``keyframes`` and ``input_counts``: a live input's frames received and dropped
before, absent in older checkpoints); ``mapper`` is `OnlineMapper.state_dict` output, unchanged: the conversion happens
here, at the file).

Incremental: a checkpoint costs what changed since the last one, not the survey. The lists that only grow
(`APPENDED`: the frames consumed, every mapped frame's features, links, pairs, events, latencies) go to the chunk
log, an append-only file of data blobs (each a `gapmap._datafile` ``.npz`` of the items added since the previous
checkpoint); the head ``mapper.npz`` holds the rest (the estimator, the link graph, counters: the current state)
and, per appended list, its length and the index of the log's chunks (offset, length, CRC-32), written beside
and renamed. A write appends the new chunk (after cutting the log back to the end the head names: a killed write
leaves bytes no head names), fsyncs it, then renames the new head into place: whatever moment a run is killed,
the head on disk names chunks that are whole. ``log``: the `ChunkLog` the previous write (or `open_checkpoint`)
returned; without it the log is written anew (the head, if any, removed first: it would name chunks the new
log no longer holds).

Reading checks the head's format and version, every chunk's place, length, CRC and format, that the chunks add up
to the lengths the head names, then the record's keys and types and the mapper state's shapes (frames, links,
the estimator's arrays against its frame count), so what reaches `OnlineMapper.load_state_dict` has the shape it
expects; any failure is one `InputError` line. Version 1 heads (everything in the one file) still read.

``write_events(path, events)`` / ``read_events(path) -> list[Event]`` (`gapmap._events`).

Folders written before these formats hold ``checkpoint/mapper.pkl`` and ``events.pkl`` (`LEGACY_FILES`): they are
never opened; ``--resume`` refuses such a folder, ``--force`` removes them as gapmap's own files.
"""

from __future__ import annotations

import dataclasses
import os
import time
import zlib
from pathlib import Path

from . import _datafile as df
from ._datafile import DataFileError, check_field
from ._interrupt import pause_point

CHECKPOINT = Path("checkpoint") / "mapper.npz"
CHUNKS = Path("checkpoint") / "mapper.chunks"  # beside the head: ``chunk_log(CHECKPOINT)``
EVENTS = "events.npz"
LEGACY_FILES = ("checkpoint/mapper.pkl", "events.pkl")  # pickles of an older gapmap: never read
_CHECKPOINT_FORMAT, _CHUNK_FORMAT, _EVENTS_FORMAT = "gapmap-checkpoint", "gapmap-checkpoint-chunk", "gapmap-events"
_VERSION, _HEAD_VERSION = 1, 2  # events and chunks; the checkpoint head (2: lists in the chunk log)
# the lists that only grow between checkpoints: (record key, mapper key or None)
APPENDED = (("seen", None), ("rejected", None), ("frames", None), ("mapper", "frames"), ("mapper", "links"),
            ("mapper", "pairs"), ("mapper", "events"), ("mapper", "latencies"), ("mapper", "bridge_waits"))
_NAMES = tuple(k if sub is None else f"{k}.{sub}" for k, sub in APPENDED)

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
_ACTIVE_SQRT = {**{k: v for k, v in _ACTIVE.items() if k not in ("P", "U")}, "S": ("array", _F, (None, None)),
                "colfree": ("array", "b", (None,))}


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
    elif m["backend"] == "active_sqrt":
        _keys(est, _ACTIVE_SQRT, "estimator state")
        c, S4 = est["count"], est["S"].shape[0]
        if S4 % 4 or est["S"].shape[1] != 4 * len(est["colfree"]) or len(est["slot_frame"]) != S4 // 4 - 1 \
                or not (len(est["x"]) == len(est["marg"]) == len(est["slot"]) == c):
            raise DataFileError("estimator state: shapes that do not agree with its frame count")
    else:
        _keys(est, _DENSE, "estimator state")
        c, rows = est["count"], est["mean"].shape[0]
        if rows != max(c, 1) or est["sqrt_cov"].shape != (4 * rows, 4 * rows) or est["capacity"] < rows:
            raise DataFileError("estimator state: shapes that do not agree with its frame count")
    if c != n and not (n == 0 and c <= 1):
        raise DataFileError(f"estimator state: {c} frames for a mapper of {n}")


def chunk_log(path) -> Path:
    """The chunk log beside the checkpoint head ``path`` (``mapper.npz`` -> ``mapper.chunks``)."""
    return Path(path).with_suffix(".chunks")


@dataclasses.dataclass(frozen=True)
class ChunkLog:
    """What the head on disk says of its chunk log: ``counts`` per appended list (`APPENDED`, by ``_NAMES``),
    ``index`` ``[(offset, length, crc32)]`` of its chunks, in order from offset 0; ``last``: the last item written
    of every list (a later write checks by identity that a list only grew); ``bytes``: what the write that made it
    wrote (head and chunk), ``write_s``: how long it took."""

    counts: dict
    index: tuple
    last: dict = dataclasses.field(default_factory=dict, compare=False)
    bytes: int = 0
    write_s: float = 0.0

    @property
    def end(self) -> int:
        return self.index[-1][0] + self.index[-1][1] if self.index else 0


def _lists(record: dict) -> dict:
    return {name: (record[k] if sub is None else record[k][sub]) for name, (k, sub) in zip(_NAMES, APPENDED)}


def _grew(lists: dict, log: ChunkLog | None) -> bool:
    """Whether every list of ``lists`` extends what ``log`` says was written (lengths, and the last item itself)."""
    if log is None or set(log.counts) != set(_NAMES):
        return False
    for name, items in lists.items():
        n = log.counts[name]
        if len(items) < n or (n and not _same(items[n - 1], log.last.get(name))):
            return False
    return True


def _same(a, b) -> bool:
    """The same item: itself, or an equal plain value (a frame's ``(index, time)`` is rebuilt on resume)."""
    return a is b or (type(a) is type(b) and type(a) in (str, int, float, tuple) and a == b)


def _head(record: dict, log_name: str, counts: dict, index) -> dict:
    """``record`` without its appended lists, with the chunk index instead."""
    head = {k: v for k, v in record.items() if k not in {"seen", "rejected", "frames"}}
    head["mapper"] = {k: v for k, v in record["mapper"].items() if k not in {sub for _, sub in APPENDED if sub}}
    head["chunks"] = {"log": log_name, "counts": dict(counts), "index": [list(e) for e in index]}
    return head


def write_checkpoint(path, record: dict, log: ChunkLog | None = None) -> ChunkLog:
    """Write the checkpoint ``record`` at ``path`` (the head) and ``chunk_log(path)``: the items appended since
    ``log`` as one new chunk (module docstring), then the head, atomically. Returns the new `ChunkLog`."""
    t0 = time.perf_counter()
    path = Path(path)
    lists = _lists(record)
    log_path = chunk_log(path)
    if not _grew(lists, log):  # a log written anew: no head may name chunks it no longer holds
        log = ChunkLog({name: 0 for name in _NAMES}, ())
        if log_path.exists():  # (a version 1 head names none: it stays until the new head replaces it)
            path.unlink(missing_ok=True)
            log_path.unlink()
    delta = {name: items[log.counts[name]:] for name, items in lists.items()}
    index = list(log.index)
    written = 0
    if any(delta.values()):
        blob = df.dumps({k: v for k, v in delta.items() if v}, _CHUNK_FORMAT, _VERSION, df.state_types())
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "ab") as f:
            f.truncate(log.end)  # bytes of a killed write past what the head names
            f.seek(log.end)
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        index.append((log.end, len(blob), zlib.crc32(blob)))
        written = len(blob)
        pause_point(f"append:{log_path.name}")  # a test hook: a chunk appended that no head names yet
    counts = {name: len(items) for name, items in lists.items()}
    written += df.write(path, _head(record, log_path.name, counts, index), _CHECKPOINT_FORMAT, _HEAD_VERSION, df.state_types())
    last = {name: items[-1] for name, items in lists.items() if items}
    return ChunkLog(counts, tuple(index), last, written, time.perf_counter() - t0)


def _read_chunks(path: Path, chunks) -> tuple[dict, ChunkLog]:
    """The appended lists named by a head's ``chunks`` entry, from its log beside ``path``."""
    if not isinstance(chunks, dict) or chunks.get("log") != chunk_log(path).name:
        raise DataFileError("a malformed chunk index")
    counts, index = chunks.get("counts"), chunks.get("index")
    if not (isinstance(counts, dict) and set(counts) == set(_NAMES)
            and all(type(v) is int and v >= 0 for v in counts.values())
            and isinstance(index, list) and all(isinstance(e, list) and len(e) == 3
                                               and all(type(v) is int and v >= 0 for v in e) for e in index)):
        raise DataFileError("a malformed chunk index")
    lists: dict = {name: [] for name in _NAMES}
    log_path = chunk_log(path)
    if index:
        try:
            f = open(log_path, "rb")
        except FileNotFoundError:
            raise DataFileError(f"its chunk log {log_path.name} is missing") from None
        with f:
            size, end = os.fstat(f.fileno()).st_size, 0
            for c, (offset, length, crc) in enumerate(index):
                if offset != end or offset + length > size:
                    raise DataFileError(f"chunk {c} of {log_path.name} lies outside the file (a truncated or "
                                        "altered log)")
                f.seek(offset)
                blob = f.read(length)
                end = offset + length
                if zlib.crc32(blob) != crc:
                    raise DataFileError(f"chunk {c} of {log_path.name} does not match its checksum (an altered log)")
                try:
                    part, _ = df.loads(blob, _CHUNK_FORMAT, (_VERSION,), df.state_types())
                except DataFileError as e:
                    raise DataFileError(f"chunk {c} of {log_path.name}: {e}") from None
                if not isinstance(part, dict) or not set(part) <= set(_NAMES) \
                        or not all(isinstance(v, list) for v in part.values()):
                    raise DataFileError(f"chunk {c} of {log_path.name} is not a set of lists")
                for name, items in part.items():
                    lists[name].extend(items)
    for name in _NAMES:
        if len(lists[name]) != counts[name]:
            raise DataFileError(f"{log_path.name} holds {len(lists[name])} items of {name!r} where the head "
                                f"names {counts[name]}")
    last = {name: items[-1] for name, items in lists.items() if items}
    return lists, ChunkLog(dict(counts), tuple(tuple(e) for e in index), last)


def open_checkpoint(path) -> tuple[dict, ChunkLog | None]:
    """``(record, log)``: the checkpoint record at ``path``, checked (module docstring), and the `ChunkLog` a
    next `write_checkpoint` continues (None for a version 1 file: the next write starts a log); `InputError` when
    it is not one."""
    path = Path(path)
    record, version = df.read(path, _CHECKPOINT_FORMAT, (_VERSION, _HEAD_VERSION), df.state_types())
    log = None
    try:
        if not isinstance(record, dict):
            raise DataFileError("not a checkpoint record")
        if version == _HEAD_VERSION:
            if not isinstance(record.get("mapper"), dict):
                raise DataFileError("checkpoint: missing 'mapper'")
            lists, log = _read_chunks(path, record.pop("chunks", None))
            for name, (k, sub) in zip(_NAMES, APPENDED):
                (record if sub is None else record["mapper"])[k if sub is None else sub] = lists[name]
        _keys(record, _RECORD, "checkpoint")
        if record["consumed"] != len(record["seen"]) or not all(isinstance(s, str) for s in record["seen"]) \
                or not all(isinstance(r, tuple) and len(r) == 2 and all(isinstance(v, str) for v in r)
                           for r in record["rejected"]):
            raise DataFileError("checkpoint: malformed frame lists")
        counts = record.get("input_counts", {})  # optional: a checkpoint from before it reads as none dropped
        if not isinstance(counts, dict) or not all(isinstance(k, str) and isinstance(v, int) and v >= 0
                                                   for k, v in counts.items()):
            raise DataFileError("checkpoint: malformed input counts")
        check_mapper_state(record["mapper"])
    except DataFileError as e:
        raise DataFileError(f"cannot read {path}: {e}") from None
    return record, log


def read_checkpoint(path) -> dict:
    """The checkpoint record at ``path``, checked (see the module docstring); `InputError` when it is not one."""
    return open_checkpoint(path)[0]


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


class CheckpointStats:
    """What a run's checkpoints cost (``report.json["checkpoints"]``): ``count``, ``bytes`` written (heads and
    chunks), ``write_s`` total and max (in the writer's thread), ``snapshot_ms_max`` (the loop's own pause: the
    state copied between two frames), ``read_s`` (the checkpoint a resume started from)."""

    def __init__(self) -> None:
        self.count, self.bytes, self.write_s, self.write_s_max, self.snapshot_s_max = 0, 0, 0.0, 0.0, 0.0
        self.read_s: float | None = None

    def add(self, log: ChunkLog, snapshot_s: float = 0.0) -> None:
        self.count += 1
        self.bytes += log.bytes
        self.write_s += log.write_s
        self.write_s_max = max(self.write_s_max, log.write_s)
        self.snapshot_s_max = max(self.snapshot_s_max, snapshot_s)

    def as_dict(self) -> dict:
        return {"count": self.count, "bytes": self.bytes, "write_s": round(self.write_s, 4),
                "write_s_max": round(self.write_s_max, 4), "snapshot_ms_max": round(1e3 * self.snapshot_s_max, 2),
                "read_s": None if self.read_s is None else round(self.read_s, 4)}
