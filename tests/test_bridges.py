"""Second chances off the frame's critical path (`gapmap._bridges`, ``loop.defer_frames``): a bridge is asked at
frame k and integrated when frame k + defer_frames arrives, its piece moved rigidly first; the map does not depend
on the worker's speed; a checkpoint with a bridge in flight resumes to the same map; the replay reproduces a
moved piece; the inline path (``defer_frames = 0``) joins the same pieces."""

from __future__ import annotations

import random
import time

import cv2
import numpy as np
import pytest

import gapmap
from gapmap._cache import CachedFrontEnd
from gapmap._errors import ConfigError
from gapmap._mapper import OnlineMapper
from gapmap.io import read_trajectory
from gapmap.simulate import simulate_survey
from gapmap.tuning import NoiseParams, build_log, replay

DEFER = 4


@pytest.fixture(scope="module")
def side(tmp_path_factory):
    """40 frames of the sidelap preset (30 % side overlap, jumps, ruined frames): after a jump only a side pair
    bridges the new segment, through the loop path (measured: two bridges, the pieces 27..30 and 7..39 moved)."""
    d = tmp_path_factory.mktemp("bridges") / "side"
    simulate_survey(d, "sidelap", seed=0, n_frames=40, image_size=(256, 192), side_overlap=0.3)
    names, truth, _ = read_trajectory(d / "groundtruth.csv")
    return names, [cv2.imread(str(d / "images" / n)) for n in names], truth


def _cfg(defer=DEFER):
    return gapmap.load_config(None, [f"loop.defer_frames={defer}", "correction.skip_isolated=false"])


def _map(m, names, images, start=0, stop=None):
    online = []
    for n, im in list(zip(names, images))[start:stop]:
        m.add_frame(im, n)
        online.append(m.trajectory()[-1])
    return online


@pytest.fixture(scope="module")
def deferred(side):
    names, images, _ = side
    m = OnlineMapper(_cfg())
    online = _map(m, names, images)
    before_final = m.trajectory()
    m.finish()
    return m, np.array(online), before_final


def _moves(m):
    return [e for e in m.events if e.type == "recentre" and e.piece is not None]


def test_a_bridge_is_integrated_defer_frames_later_with_its_piece_moved(deferred):
    m, _, _ = deferred
    moves = _moves(m)
    assert moves, "the survey's bridge was not deferred"
    ev = m.events
    for mv in moves:
        at = next(n for n, e in enumerate(ev) if e is mv)
        up = ev[at + 1]
        assert up.type == "update" and len(up.obs.i) == 1
        i, k = int(up.obs.i[0]), int(up.obs.j[0])  # the bridge: frame k asked, i mapped before
        assert {i, k} == {mv.frame, mv.source}  # the piece of either end moves (not frame 0's)
        first, last = mv.piece
        assert first <= mv.frame <= last < k + DEFER
        # integrated when frame k + DEFER arrived (after its features, before its augmentation), or by finish()
        nxt = next((e for e in ev[at + 2:] if e.type == "augment"), None)
        if k + DEFER < m.n:
            assert nxt.frame == k + DEFER == up.frame
        else:
            assert nxt is None and up.frame == m.n
    assert m.report()["second_chance_attempts"] >= len(moves)


def test_the_map_does_not_depend_on_the_workers_speed(side, deferred, monkeypatch):
    names, images, _ = side
    ref, _, _ = deferred
    strong = CachedFrontEnd.match_strong
    rnd = random.Random(0)

    def slow(self, a, b):  # a worker several frames slower than the mapper: the mapper waits at the due frame
        time.sleep(rnd.uniform(0.0, 0.3))
        return strong(self, a, b)

    monkeypatch.setattr(CachedFrontEnd, "match_strong", slow)
    m = OnlineMapper(_cfg())
    _map(m, names, images)
    m.finish()
    np.testing.assert_array_equal(m.trajectory(), ref.trajectory())
    assert m.pairs == ref.pairs and len(m.events) == len(ref.events)


def test_a_checkpoint_with_a_bridge_in_flight_resumes_to_the_same_map(side, deferred):
    names, images, _ = side
    ref, _, _ = deferred
    k = _moves(ref)[0].frame + 1  # the first bridge's frame asked, its bridge is due DEFER - 1 frames later
    a = OnlineMapper(_cfg())
    _map(a, names, images, stop=k)
    state = a.state_dict()
    assert state["pending"], "no bridge in flight at the checkpoint"
    b = OnlineMapper(_cfg())
    from gapmap._datafile import dumps, loads, state_types

    b.load_state_dict(loads(dumps(state, "test", 1, state_types()), "test", (1,), state_types())[0])  # as on disk
    _map(b, names, images, start=k)
    b.finish()
    np.testing.assert_allclose(b.trajectory(), ref.trajectory(), rtol=0, atol=1e-9)
    assert b.pairs == ref.pairs


def test_inline_and_deferred_second_chances_join_the_same_pieces(side, deferred):
    names, images, truth = side
    ref, _, _ = deferred
    inline = OnlineMapper(_cfg(0))
    _map(inline, names, images)
    inline.finish()
    assert not _moves(inline)
    a, b = inline.report(), ref.report()
    assert a["components"] == b["components"]
    assert b["second_chance_matched"] == a["second_chance_matched"] > 0
    from gapmap.evaluation import align_components, centre_error
    errs = [centre_error(align_components(m.trajectory(), truth, m.components()), truth, 256, 192, align=False)
            for m in (inline, ref)]
    assert errs[1]["mean"] <= 1.1 * errs[0]["mean"] + 0.5


def test_the_replay_reproduces_a_run_with_a_moved_piece(deferred):
    """Means after the final correction and the online estimate of every frame, through the bridge's move."""
    m, online, _ = deferred
    log = build_log(m.events, *m.image_size, m.cfg)
    r = replay(NoiseParams.from_config(m.cfg), log)
    scale = np.array([1e-7, 1e-7, 1e-4, 1e-4])  # as tests/test_tune.py: two LM solvers agree to ~rtol * |t|
    assert np.all(np.abs(np.asarray(r.mean)[: m.n] - m.trajectory()) <= scale)
    assert np.all(np.abs(np.asarray(r.online) - online) <= scale)


def test_defer_frames_must_be_a_count():
    with pytest.raises(ConfigError, match="defer_frames"):
        gapmap.load_config(None, ["loop.defer_frames=-1"])


def test_finish_integrates_a_bridge_still_in_flight(side, deferred):
    """A survey that ends while a bridge is in flight: `finish` waits for it and the map holds its link."""
    names, images, _ = side
    ref, _, _ = deferred
    mv = _moves(ref)[0]
    m = OnlineMapper(_cfg())
    _map(m, names, images, stop=mv.frame + 1)  # the last frame asked the bridge
    assert [(p.i, p.k) for p in m.state_dict()["pending"]] == [(mv.source, mv.frame)]
    m.finish()
    assert not m.state_dict()["pending"]
    assert any((i, j) == (mv.source, mv.frame) for i, j, _, _ in m._links)
    assert m.components()[mv.frame] == m.components()[mv.source]
