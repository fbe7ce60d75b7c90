"""The replay of a run mapped by an active-set back-end (`gapmap.tuning._replay_active`): it replays the filter that
ran (the event log's `Init` names it), evictions, re-admissions and bounded corrections included, and reproduces
the online means and covariances to 1e-8 relative. One tiny simulated survey (24 frames) on 6 active frames."""

from __future__ import annotations

import numpy as np
import pytest

import gapmap
from gapmap._cache import MatchCache
from gapmap._mapper import OnlineMapper
from gapmap.io import open_frames
from gapmap.simulate import simulate_survey
from gapmap.tuning import NoiseParams, build_log
from gapmap.tuning._replay import replay


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The run's events, every frame's online estimate, the means and marginals at the end (after the final
    correction). ``skip_isolated = false``: corrections mid-run as well (as tests/test_tune.py)."""
    cfg = gapmap.load_config(overrides={"filter": {"backend": "active_sqrt", "active_frames": 6},
                                        "correction": {"skip_isolated": False}})
    d = tmp_path_factory.mktemp("replay_active") / "survey"
    simulate_survey(d, "tiny", seed=1, n_frames=24, image_size=(320, 240))
    m = OnlineMapper(cfg, cache=MatchCache(d.parent / "cache"))
    online = []
    for fr in open_frames(str(d / "images")):
        m.add_frame(fr.image, fr.name)
        online.append(m.trajectory()[-1])
    m.finish()
    return dict(cfg=cfg, m=m, online=np.array(online), final=m.trajectory(),
                marginals=m.estimator.marginals(np.arange(m.n)))


def test_replay_reproduces_the_active_set_run(run):
    m = run["m"]
    est = m.estimator
    assert m.events[0].backend == "active_sqrt" and m.events[0].active_frames == 6
    assert est.evictions > 0 and est.readmissions > 0 and est.corrections >= 2  # mid-run ones and the final
    log = build_log(m.events, *m.image_size, run["cfg"])
    assert log.active is not None and log.active.active_frames == 6
    r = replay(NoiseParams.from_config(run["cfg"]), log)
    n = m.n
    assert _rel(r.online, run["online"]) < 1e-8
    assert _rel(np.asarray(r.mean)[:n], run["final"]) < 1e-8
    assert _rel(r.state.marginals(np.arange(n)), run["marginals"]) < 1e-8
    assert np.isfinite(float(r.nll)) and int(r.nll_dims) > 0
