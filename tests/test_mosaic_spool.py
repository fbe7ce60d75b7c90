"""A video's mapped frames kept for the mosaic while mapping (`gapmap.io._mosaic._spool`): the mosaic drawn from them
is the mosaic drawn by reading the video again, in one session or across a ``--resume``."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from conftest import REPO, SEABED_PAIR, real_data_fixture

from gapmap.io._mosaic import FrameStore
from gapmap.io._mosaic._spool import FrameSpool

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_keyframes import crop_video  # noqa: E402


def _frames(n, size=(64, 48), seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8) for _ in range(n)]


@pytest.mark.parametrize("budget", [1 << 30, 1])  # in memory: copied; on disk: the spool's file adopted
def test_a_store_from_a_spool_holds_what_a_store_from_the_images_holds(budget):
    frames, size = _frames(6), (64, 48)
    valid = np.array([True, True, False, True, True, True])
    spool = FrameSpool(size)
    for k in (2, 3, 5):  # frames 0, 1, 4 come from the images (mapped before a resume, say)
        spool.add(k, f"f{k}", frames[k])
    spool.add(9, "f9", frames[0])  # not a state of this map
    assert spool.select([f"f{k}" for k in range(6)]) == {"f2", "f3", "f5"}
    whole = FrameStore.from_images(enumerate(frames), 6, size, 1.0, valid, budget_bytes=budget)
    mixed = FrameStore.from_images(((k, frames[k]) for k in (0, 1, 4)), 6, size, 1.0, valid, budget_bytes=budget,
                                   kept=spool)
    assert mixed.on_disk == whole.on_disk == (budget == 1)
    assert np.array_equal(mixed.present, whole.present) and not mixed.present[2]
    assert np.array_equal(mixed.thumbs, whole.thumbs) and np.array_equal(mixed.sharpness, whole.sharpness)
    for k in np.nonzero(whole.present)[0]:
        assert np.array_equal(mixed.get(k), whole.get(k))
    for s in (whole, mixed):
        s.close()
    spool.close()


def test_a_frame_of_another_size_is_not_kept():
    spool = FrameSpool((64, 48))
    spool.add(0, "a", _frames(1, (32, 24))[0])
    spool.add(1, "b", _frames(1)[0])
    assert spool.select(["a", "b"]) == {"b"}
    spool.close()


@real_data_fixture(SEABED_PAIR[0], scope="module")
def video(tmp_path_factory):
    return crop_video(tmp_path_factory.mktemp("spool_video"), 60, (480, 270), blurred=(20, 21), fps=30.0)


def test_the_mosaic_of_kept_frames_is_the_mosaic_of_the_video_read_again(video, tmp_path):
    from gapmap._config import load_config, merge
    from gapmap._run import run_mapping

    cfg = lambda **m: merge(load_config(), {"mosaic": m})  # noqa: E731
    again = run_mapping(video, tmp_path / "again", cfg(keep_frames=False, memory_mb=1))
    kept = run_mapping(video, tmp_path / "kept", cfg(memory_mb=1))  # the store adopts the spool's file
    # resumed: the frames mapped before the checkpoint are read again, those after it kept
    part = run_mapping(video, tmp_path / "resumed", cfg(memory_mb=1), stop_after=4, render=False)
    assert part["complete"] is False
    resumed = run_mapping(video, tmp_path / "resumed", cfg(memory_mb=1), resume=True)
    for rep in (again, kept, resumed):
        assert rep["complete"] is True and "missing_frames" not in rep["mosaic"]
    for name in ("trajectory.csv", "mosaic.png", "seams.png", "flatfield.png", "coverage.png"):
        ref = (tmp_path / "again" / name).read_bytes()
        assert (tmp_path / "kept" / name).read_bytes() == ref, name
        assert (tmp_path / "resumed" / name).read_bytes() == ref, name


def test_the_classic_rendering_draws_kept_frames_in_state_order(video, tmp_path):
    """Last on top without a store (no illumination correction): the kept frames are drawn among the others in
    state order, as the re-read draws them."""
    from gapmap._config import load_config, merge
    from gapmap._run import run_mapping

    plain = dict(method="last_on_top", illumination="none", frame_gain=False)
    cfg = lambda **m: merge(load_config(), {"mosaic": plain | m})  # noqa: E731
    part = run_mapping(video, tmp_path / "resumed", cfg(), stop_after=4, render=False)
    assert part["complete"] is False
    run_mapping(video, tmp_path / "resumed", cfg(), resume=True)
    run_mapping(video, tmp_path / "again", cfg(keep_frames=False))
    for name in ("mosaic.png", "seams.png"):
        assert (tmp_path / "resumed" / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name


def test_frames_are_kept_only_for_a_keyframe_run_with_pictures(video, tmp_path, monkeypatch):
    """Keyframes off, every frame is mapped and the mosaic's re-read decodes only them: nothing is kept (a
    temporary file of every full-size frame would be the price); likewise without pictures."""
    from gapmap._config import load_config, merge
    from gapmap._run import run_mapping
    from gapmap.io._sources import FrameReader

    asked = []
    real = FrameReader.keep_for_mosaic
    monkeypatch.setattr(FrameReader, "keep_for_mosaic", lambda self: asked.append(1) or real(self))
    for mode, render, want in (("off", True, 0), ("on", False, 0), ("on", True, 1)):
        asked.clear()
        cfg = merge(load_config(), {"keyframes": {"mode": mode}})
        rep = run_mapping(video, tmp_path / f"{mode}-{render}", cfg, end=12, render=render)
        assert rep["complete"] is True and len(asked) == want, (mode, render)
