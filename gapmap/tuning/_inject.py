"""A test hook for tuning experiments: wrong links injected into a recorded event log (not into the mapper).

`inject_wrong_links(events, count, seed, offset)` picks ``count`` real LOOP rows of the log's updates and adds
``offset`` to their observed ``z`` (in the update and in every later correction over that pair), keeping their
recorded noise: a wrong link that claims the precision of a good one, the failure a robust correction must survive.
The decisions stay as recorded (the replay of the modified log is what the mapper would compute from them).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._events import Correction, Update, as_event
from ..estimator import Observations


def inject_wrong_links(events, count: int, seed: int = 0, offset=(0.0, 0.03, 15.0, -12.0)):
    """``(events', pairs)``: a copy of ``events`` (typed) with ``count`` loop links made wrong by ``offset (4,)``
    (``[s, theta rad, tx px, ty px]`` added to ``z``) and the list of those ``(i, j)``."""
    events = [as_event(e) for e in events]
    loops = [(k, r) for k, e in enumerate(events) if isinstance(e, Update) for r in range(len(e.obs))
             if e.kind[r] == "loop"]
    rng = np.random.default_rng(seed)
    pick = [loops[int(t)] for t in rng.choice(len(loops), size=min(int(count), len(loops)), replace=False)]
    offset = np.asarray(offset, np.float64)
    wrong: dict[tuple[int, int], np.ndarray] = {}
    out = list(events)
    for k, r in sorted(pick):
        e = out[k]
        z = np.array(e.obs.z, copy=True)
        z[r] = z[r] + offset
        wrong[(int(e.obs.i[r]), int(e.obs.j[r]))] = z[r]
        out[k] = dataclasses.replace(e, obs=Observations(e.obs.i, e.obs.j, z, e.obs.R, e.obs.mask))
    for k, e in enumerate(out):
        if isinstance(e, Correction):
            z = np.array(e.z, copy=True)
            for m, (a, b) in enumerate(np.asarray(e.pairs)):
                if (int(a), int(b)) in wrong:
                    z[m] = wrong[(int(a), int(b))]
            out[k] = dataclasses.replace(e, z=z)
    return out, sorted(wrong)
