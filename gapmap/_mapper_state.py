"""The online mapper's checkpoint: `state_dict` (numpy / Python values, picklable) and `load_state_dict`."""

from __future__ import annotations

import copy

import numpy as np

from ._errors import InputError
from ._mapper_steps import Link


def state_dict(m) -> dict:
    """Everything needed to continue exactly where the mapper ``m`` is (`OnlineMapper.state_dict`).

    A snapshot: nothing in it is shared with objects the mapper mutates later, so it may be written to a file
    (`gapmap._checkpoint`) in another thread while mapping goes on (`gapmap._run` writes checkpoints in the
    background).
    """
    return {
        "version": 2, "n": m.n, "backend": m.backend_name, "estimator": m.estimator.state_dict(),
        "frames": list(m.frames), "degree": list(m._degree), "image_size": m.image_size,
        "links": list(m._links), "graph": copy.deepcopy(m.graph), "pairs": list(m.pairs),
        "events": list(m.events), "flag": m.flag, "counts": dict(m.counts),
        "timings": dict(m.timings), "latencies": list(m.latencies), "compiles": m._compiles,
        "bridge_waits": list(m.bridge_waits),
        "compile_counts": dict(m.compile_counts), "finished": m.finished,
        "finish_time": m._finish_time, "last_correction": m._last_correction,
        **m.bridges.state_dict(),
    }


def load_state_dict(m, d: dict) -> None:
    """Restore `state_dict` output into ``m`` (also version 1, written before the estimator back-ends)."""
    if d.get("backend", "dense_ekf") != m.backend_name:
        raise InputError(f"the checkpoint was mapped with filter.backend = {d.get('backend')!r}, this run "
                         f"uses {m.backend_name!r}")
    m._reset()
    m.estimator.load_state_dict(d["estimator"] if "estimator" in d else d)
    for ff in d["frames"]:
        m._append(ff)
    m._degree = list(d["degree"])  # _append's zeros replaced by the saved link counts
    assert len(m.frames) == int(d["n"])
    m.image_size = d["image_size"]
    # version 1 kept (i, j, z) and its events as dicts: links get the noise of their update event
    m._links = [ln if isinstance(ln, Link) else Link(*ln, np.eye(4)) for ln in d["links"]]
    m.graph = d["graph"]
    m.pairs = list(d["pairs"])
    m.events = list(d["events"])
    m.flag = int(d["flag"])
    m._last_correction = int(d.get("last_correction", 0))
    m.counts = {**m.counts, **d["counts"]}  # a checkpoint from before a counter existed: it starts at 0
    m.timings = dict(d["timings"])
    m.latencies = list(d["latencies"])
    m.bridge_waits = list(d.get("bridge_waits", []))
    m._compiles = int(d["compiles"])
    m.compile_counts = dict(d.get("compile_counts", {}))
    m.finished = bool(d["finished"])
    m._finish_time = float(d.get("finish_time", 0.0))
    m.bridges.load_state_dict(d, m.frontend.match_strong, m.frames)
