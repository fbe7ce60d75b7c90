"""`OnlineMapper` from several threads (one lock: frames mapped one at a time, queries between frames) and its
constructor's checks (one `ConfigError` line naming what is wrong)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import gapmap
from gapmap import ConfigError
from gapmap._mapper import OnlineMapper
from gapmap.io import open_frames


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from gapmap.simulate import simulate_survey

    d = tmp_path_factory.mktemp("threads_survey")
    simulate_survey(d, preset="tiny", seed=2, n_frames=10, image_size=(256, 192), force=True)
    return list(open_frames(d / "images"))


def test_frames_added_from_eight_threads_at_once_are_all_mapped(frames):
    """Before the lock: no error, then n = 8, one trajectory row and 0 pairs."""
    m = OnlineMapper(gapmap.load_config())
    start = threading.Barrier(8)
    errors = []

    def add(fr):
        start.wait()
        try:
            m.add_frame(fr.image, fr.name)
        except Exception as e:  # noqa: BLE001  (the test reports any)
            errors.append(e)

    threads = [threading.Thread(target=add, args=(fr,)) for fr in frames[:8]]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert m.n == 8 and sorted(m.names) == sorted(fr.name for fr in frames[:8])
    assert m.trajectory().shape == (8, 4) and len(m.result().names) == 8
    assert sum(1 for p in m.pairs if p.kind in ("consecutive", "virtual")) >= 7  # every frame after the first linked


def test_queries_from_another_thread_see_whole_frames(frames):
    """Before the lock: ``trajectory()`` from a second thread raised IndexError in ~7 % of reads."""
    m = OnlineMapper(gapmap.load_config())
    stop, errors, reads = threading.Event(), [], []

    def read():
        while not stop.is_set():
            try:
                t, r = m.trajectory(), m.result()
                reads.append((len(r.names), r.params.shape[0], r.std.shape[0], r.marginals.shape[0]))
                assert t.shape[1] == 4
                m.state_dict()
            except Exception as e:  # noqa: BLE001
                errors.append(e)
                return

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for fr in frames:
            m.add_frame(fr.image, fr.name)
    finally:
        stop.set()
        reader.join()
    assert not errors and reads
    assert all(a == b == c == d for a, b, c, d in reads)  # every snapshot is of one state
    assert m.trajectory().shape == (len(frames), 4)


@pytest.mark.parametrize("cfg, says", [
    ({}, "the config lacks frontend.backend"),
    (None, "needs a config"),
    ("default.toml", "needs a config"),
    ({"filter": 3}, "the config lacks"),
])
def test_a_wrong_config_is_one_line_naming_it(cfg, says):
    with pytest.raises(ConfigError, match=says) as e:
        OnlineMapper(cfg)
    assert "\n" not in str(e.value)


def test_a_setting_of_the_wrong_type_is_named():
    cfg = gapmap.load_config()
    cfg["filter"]["initial_capacity"] = "x"
    with pytest.raises(ConfigError, match="filter.initial_capacity"):
        OnlineMapper(cfg)


@pytest.mark.parametrize("kw, says", [
    (dict(cache=3), "cache must be"), (dict(seed="a"), "seed must be"), (dict(seed=-1), "seed must be"),
    (dict(forbid_pairs=[(1,)]), "forbid_pairs"), (dict(forbid_pairs=3), "forbid_pairs"),
    (dict(expected_frames=2.5), "expected_frames"),
])
def test_wrong_arguments_are_one_line_naming_them(kw, says):
    with pytest.raises(ConfigError, match=says):
        OnlineMapper(gapmap.load_config(), **kw)
    assert OnlineMapper(gapmap.load_config(), seed=np.int64(3), forbid_pairs={(1, 2)}).n == 0
