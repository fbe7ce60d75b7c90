"""The event log format (gapmap._events): typed events, and the legacy dict logs read back as the same events."""

import numpy as np

import gapmap  # noqa: F401
from gapmap._events import Augment, Correction, Init, Recentre, Update, as_event, to_dict
from gapmap.estimator import Observations


def _events():
    obs = Observations.of([0, 1], [2, 2], np.tile([1.0, 0.1, 5.0, -3.0], (2, 1)),
                          np.tile(np.diag([1e-4, 1e-4, 4.0, 4.0]), (2, 1, 1)))
    return [Init(0, 8), Augment(2, np.ones(4), np.full(4, 2.0)), Recentre(2, np.arange(4.0), 1),
            Update(2, obs, ["consecutive", "loop"], [np.zeros((3, 2))] * 2, [np.ones((3, 2))] * 2, 0.5,
                   np.array([1.0, 1.0, 2.0, 2.0])),
            Update(3, Observations.of([2], [3], [[1.0, 0, 0, 0]], np.eye(4)[None]), ["virtual"],
                   [np.zeros((0, 2))], [np.zeros((0, 2))]),
            Correction(3, np.array([[0, 1], [1, 2]]), np.ones((2, 4)), np.tile(np.eye(4), (2, 1, 1)), [0], True,
                       [[2, 3]], 1.0, 2.0, 3, True)]


def test_dicts_round_trip_to_the_same_events():
    for ev in _events():
        back = as_event(to_dict(ev))
        assert type(back) is type(ev) and back.frame == ev.frame
        for k in ("mean", "std", "z", "pairs", "pair_cov"):
            if hasattr(ev, k):
                np.testing.assert_array_equal(getattr(back, k), getattr(ev, k))
        if isinstance(ev, Update):
            np.testing.assert_array_equal(back.obs.R, ev.obs.R)
            assert back.kind == ev.kind and back.virtual == ev.virtual and back.pixel_std == ev.pixel_std
        if isinstance(ev, Recentre):
            assert back.source == ev.source


def test_a_legacy_log_reads_with_its_old_keys():
    legacy = {"type": "recentre", "frame": 4, "mean": [1.0, 0, 0, 0], "from": 2}
    assert as_event(legacy).source == 2
    up = {"type": "update", "frame": 4, "i": [3], "j": [4], "z": [[1.0, 0, 0, 0]], "cov": [np.eye(4)],
          "virtual": [True], "points_i": [np.zeros((0, 2))], "points_j": [np.zeros((0, 2))]}
    ev = as_event(up)
    assert ev.kind == ["virtual"] and ev.virtual == [True] and len(ev.obs) == 1
    c = as_event({"type": "correction", "frame": 4, "pairs": [[0, 1]], "z": [[1.0, 0, 0, 0]], "fixed": [0],
                  "final": False})
    assert c.pair_cov.shape == (1, 4, 4) and c.removed_virtual == []
