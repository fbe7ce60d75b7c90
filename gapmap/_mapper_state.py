"""The online mapper's checkpoint: `state_dict` (numpy / Python values, data only) and `load_state_dict`.

`load_state_dict` checks what it is given before it changes anything (`check_state`): a dict of `state_dict`'s
version, keys, types and shapes (`gapmap._checkpoint.check_mapper_state`, the checks a checkpoint file gets), then
what only this mapper can tell: its back-end, the estimator's fixed shapes against this mapper's settings, and the
ranges (frame indices, counters, finite means). Anything else is one `InputError` line (``load_state_dict: ...``)
and the mapper is left as it was.
"""

from __future__ import annotations

import numpy as np

from ._datafile import DataFileError
from ._errors import InputError

STATE_VERSION = 2


def state_dict(m) -> dict:
    """Everything needed to continue exactly where the mapper ``m`` is (`OnlineMapper.state_dict`).

    A snapshot: nothing in it is shared with objects the mapper mutates later, so it may be written to a file
    (`gapmap._checkpoint`) in another thread while mapping goes on (`gapmap._run` writes checkpoints in the
    background). The lists it holds only grow from one snapshot to the next (a checkpoint appends what is new).
    """
    return {
        "version": STATE_VERSION, "n": m.n, "backend": m.backend_name, "estimator": m.estimator.state_dict(),
        "frames": list(m.frames), "degree": list(m._degree), "image_size": m.image_size,
        "links": list(m._links), "graph": m.graph.copy(), "pairs": list(m.pairs),
        "events": list(m.events), "flag": m.flag, "counts": dict(m.counts),
        "timings": dict(m.timings), "latencies": list(m.latencies), "compiles": m._compiles,
        "bridge_waits": list(m.bridge_waits),
        "compile_counts": dict(m.compile_counts), "finished": m.finished,
        "finish_time": m._finish_time, "last_correction": m._last_correction,
        **m.bridges.state_dict(),
    }


def _fail(msg: str):
    raise InputError(f"load_state_dict: {msg}")


def check_state(m, d) -> None:
    """Raise `InputError` (one line) unless ``d`` is `state_dict` output this mapper ``m`` can continue from."""
    from ._checkpoint import check_mapper_state

    if not isinstance(d, dict):
        _fail(f"expected the dict that state_dict() returns, got {type(d).__name__}")
    if d.get("version") != STATE_VERSION:
        _fail(f"a state of version {d.get('version')!r}; this gapmap loads version {STATE_VERSION}")
    if d.get("backend") != m.backend_name:
        _fail(f"the state was mapped with filter.backend = {d.get('backend')!r}, this mapper uses "
              f"{m.backend_name!r}")
    try:
        check_mapper_state(d)
    except DataFileError as e:
        _fail(str(e))
    n = d["n"]
    size = d["image_size"]
    if n > 0 and not (isinstance(size, tuple) and len(size) == 2
                      and all(isinstance(v, (int, np.integer)) and v > 0 for v in size)):
        _fail(f"image_size {size!r} is not (width, height) in pixels")
    if not all(isinstance(v, (int, np.integer)) and v >= 0 for v in d["degree"]):
        _fail("degree: link counts must be non-negative integers")
    if not all(isinstance(v, (int, np.integer)) and v >= 0 for v in d["counts"].values()) or d["compiles"] < 0:
        _fail("counts must be non-negative integers")
    if not 0 <= d["last_correction"] <= max(n, 1) or d["flag"] < 0:
        _fail(f"flag {d['flag']} or last_correction {d['last_correction']} out of range for {n} frames")
    if len(d["graph"]._parent) > max(n, 1):
        _fail(f"the link graph holds {len(d['graph']._parent)} frames, the state {n}")
    for (a, b), v in d["waiting"].items():
        if not (0 <= int(a) < max(n, 1) and 0 <= int(b) < max(n, 1)) \
                or any(not 0 <= int(w.frame) < max(n, 1) for w in v):
            _fail(f"a waiting frame of the bridge ({a}, {b}) is not among its {n} frames")
    est = d["estimator"]
    means = est["x"] if m.backend_name in ("active_set", "active_sqrt") else est["mean"]
    if not np.all(np.isfinite(means)):
        _fail("the estimator's means are not all finite")
    if m.backend_name == "active_set":
        limit = 4 * m.estimator.active_frames
        if est["P"].shape[0] > limit or est["U"].shape[1] > m.estimator.pending_rank:
            _fail(f"an active set of {est['P'].shape[0] // 4} frames (rank {est['U'].shape[1]}); this mapper holds "
                  f"at most {limit // 4} (filter.active_frames, rank {m.estimator.pending_rank})")
        if np.any(est["slot"] >= est["P"].shape[0] // 4) or np.any(est["slot_frame"] >= max(n, 1)):
            _fail("active-set slots out of range")


def load_state_dict(m, d: dict) -> None:
    """Restore `state_dict` output into ``m`` after `check_state` (nothing changes when it fails)."""
    check_state(m, d)
    m._reset()
    m.estimator.load_state_dict(d["estimator"])
    for ff in d["frames"]:
        m._append(ff)
    m._degree = list(d["degree"])  # _append's zeros replaced by the saved link counts
    m.image_size = d["image_size"]
    m._links = list(d["links"])
    m.graph = d["graph"].copy()
    m.pairs = list(d["pairs"])
    m.events = list(d["events"])
    m.flag = int(d["flag"])
    m._last_correction = int(d["last_correction"])
    m.counts = {**m.counts, **d["counts"]}  # a state from before a counter existed: it starts at 0
    m.timings = dict(d["timings"])
    m.latencies = list(d["latencies"])
    m.bridge_waits = list(d["bridge_waits"])
    m._compiles = int(d["compiles"])
    m.compile_counts = dict(d["compile_counts"])
    m.finished = bool(d["finished"])
    m._finish_time = float(d["finish_time"])
    m.bridges.load_state_dict(d, m.frontend.match_strong, m.frames)
