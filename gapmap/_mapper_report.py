"""What the online mapper reports: its counts, timings and pieces (`OnlineMapper.report`, `OnlineMapper.unattached`)."""

from __future__ import annotations

import numpy as np

from ._records import percentiles_ms


def piece_frames(piece: dict, most: int = 8) -> str:
    """The frames of an `OnlineMapper.unattached` piece in words: ``"29-31"`` for a run of frames, else the
    frames themselves (``"29, 31"``; the first ``most`` then ``", ..."``): ``first-last`` alone would read as a
    run where the piece skips frames (a report of 29 and 31 was read as 29-31 with frame 30 apart)."""
    a, b = piece["frames"]
    members = piece.get("members")
    if members is None or len(members) == b - a + 1:
        return f"{a}-{b}" if a != b else f"{a}"
    return ", ".join(str(k) for k in members[:most]) + (", ..." if len(members) > most else "")


def unattached(comps: np.ndarray, pairs: list, degree: list[int]) -> list[dict]:
    """Every piece of the map but frame 0's (``comps (N,)`` component ids; ``pairs`` the `PairRow` list;
    ``degree`` real links per frame), with why it is apart (`OnlineMapper.unattached`)."""
    if len(comps) == 0 or comps.max() == 0:
        return []
    tried = np.zeros(comps.max() + 1, np.int64)
    for row in pairs:
        if row.kind != "virtual" and comps[row.i] != comps[row.j]:
            tried[comps[row.i]] += 1
            tried[comps[row.j]] += 1
    out = []
    for c in range(1, comps.max() + 1):
        members = np.flatnonzero(comps == c)
        if len(members) == 1 and degree[int(members[0])] == 0:
            why = "isolated frame: nothing matched it"
        elif tried[c] == 0:
            why = "no frame of another piece was a candidate"
        else:
            why = "every attempt to join another piece failed"
        out.append({"frames": [int(members[0]), int(members[-1])], "size": int(len(members)),
                    "members": members.tolist(), "attempts": int(tried[c]), "why": why})
    return out


def report(m) -> dict:
    """The paper's counts of the mapper ``m`` plus timings (s), per-frame latency percentiles (ms) and
    compilations (`OnlineMapper.report`)."""
    comps = m.components()
    sizes = np.bincount(comps).tolist() if len(comps) else []
    fe = m.frontend.cache
    return {
        "frames": m.n,
        "backend": m.backend_name,
        **m.counts,
        "virtual_links_open": m.graph.n_virtual,
        # frames no real link reaches (blurred, textureless): placed by their virtual links alone, they are
        # components of their own; their virtual links stay open (never counted as removed)
        "isolated_frames": m.isolated_frames().tolist(),
        "runtime_s": float(sum(m.latencies) + m._finish_time),
        "stage_timings_s": {s: float(v) for s, v in m.timings.items()},
        "latency_ms": percentiles_ms(m.latencies),
        "update_ms": percentiles_ms(m.update_times),  # the estimator update's own time per frame
        # the waits for the bridge worker at the due frames (loop.defer_frames): all near 0 when it keeps up
        "bridge_wait_ms": percentiles_ms(m.bridge_waits),
        "jit_compilations": int(m._compiles),
        "jit_compilations_by_function": dict(sorted(m.compile_counts.items(), key=lambda kv: -kv[1])),
        "components": len(sizes),
        "component_sizes": sizes,
        "connected": len(sizes) <= 1,
        "unattached": m.unattached(comps),
        "image_size": list(m.image_size) if m.image_size else None,
        "cache": None if fe is None else {"hits": fe.hits, "misses": fe.misses, "dir": str(fe.directory)},
    }
