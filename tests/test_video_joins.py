"""Joins in video: a frame's loop candidates reach past its near-duplicate neighbours (`gapmap._reach`).

A slow lawnmower video (96.5 % consecutive overlap) cropped from a real seabed photograph, with 2 gaps that only
the tracks' ~30 % side pairs can bridge: ranked by visual similarity alone, a frame's candidate slots all went to
the frames just before it, and the map stayed in 2 pieces where the truth allows 1."""

import sys

import numpy as np
import pytest

import gapmap
from gapmap.features._index import spread_best
from gapmap.geometry import corners, host
from gapmap.io import open_frames, read_trajectory

from conftest import REPO, SEABED_PAIR, real_data_fixture

sys.path.insert(0, str(REPO / "benchmarks"))
from video_survey import make_video_survey, pieces_allowed  # noqa: E402


@real_data_fixture(SEABED_PAIR[0], scope="module")
def video(tmp_path_factory):
    """140 frames of 480x270 at 3.5 % of the frame height a frame, 2 gaps: ``(dir, frames, truth)``."""
    d = tmp_path_factory.mktemp("slow_video")
    make_video_survey(d, size=(480, 270), frames=140, scene="scene1", seed=0, step=0.035)
    frames = [fr.image for fr in open_frames(d / "video.mp4")]
    return d, frames, read_trajectory(d / "groundtruth.csv")[1]


def _mapped(frames, **search):
    cfg = gapmap.load_config()
    cfg["search"].update(search)
    m = gapmap.OnlineMapper(cfg)
    for k, im in enumerate(frames):
        m.add_frame(im, f"frame_{k:06d}")
    m.finish()
    return m


@pytest.fixture(scope="module")
def mapped(video):
    return _mapped(video[1])


def test_the_slow_video_ends_in_the_pieces_its_truth_allows(video, mapped):
    assert pieces_allowed(video[0], 0.25) == 1
    assert mapped.components().max() == 0  # one piece


@pytest.mark.slow
def test_ranked_by_similarity_alone_the_slow_video_stays_in_two_pieces(video):
    # neighbour_overlap = 0: the previous rule, every candidate slot to the frames just before
    assert _mapped(video[1], neighbour_overlap=0.0).components().max() == 1


def test_no_link_of_the_joined_video_is_false(video, mapped):
    _, frames, truth = video
    h, w = frames[0].shape[:2]
    c = np.asarray(corners(w, h))
    errs = [np.linalg.norm(host.transform_points(host.relative(truth[l.i], truth[l.j]), c)
                           - host.transform_points(l.z, c), axis=1).max() for l in mapped._links]
    # within 3 processing px (256x144) at every corner: 5.6 px at 480x270 (a false link is off by tens)
    assert len(errs) > len(frames) and max(errs) < 5.6


def test_the_neighbour_span_follows_the_consecutive_motion(mapped):
    from gapmap._reach import neighbour_span

    # 3.5 % of the frame height a frame: 0.3 / 0.035 -> 8 frames (the motion varies +-5 % a frame)
    assert 6 <= neighbour_span(mapped) <= 10


def test_spread_best_keeps_the_best_of_each_stretch():
    rng = np.random.default_rng(0)
    votes = rng.integers(0, 50, 300)
    assert np.array_equal(spread_best(votes, 20, 1), np.argsort(-votes, kind="stable")[:20])
    best = spread_best(votes, 20, 7)
    assert best[0] == np.argmax(votes) and len(best) == 20
    assert np.diff(np.sort(best)).min() >= 7
    picked = set(best.tolist())
    for g in np.flatnonzero(votes > votes[best[-1]]):  # a frame left out that beats the last pick ...
        if int(g) not in picked:  # ... is within 6 frames of a pick at least as good
            assert any(abs(int(g) - int(f)) < 7 and votes[f] >= votes[g] for f in best)
