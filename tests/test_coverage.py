"""coverage.png: a survey with a known hole (a ring of frames around an uncovered middle) gives the hole outlined, the
counts of every pixel equal the number of frame footprints that contain its centre, and the picture shares the
mosaic's canvas (world file)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gapmap.io import render_mosaic
from gapmap.io._mosaic import canvas_matrix, coverage_counts, coverage_holes
from gapmap.io._mosaic._coverage import HOLE_BGRA

W, H = 100, 80


def _ring(rotate_last: bool = False) -> np.ndarray:
    """A 3 x 3 grid of frames 80 x 64 px apart (20 % overlap) without its middle: an uncovered 60 x 48 px hole
    at x in (99.5, 159.5), y in (79.5, 127.5)."""
    params = [[1.0, 0.0, 80.0 * c, 64.0 * r] for r in range(3) for c in range(3) if (r, c) != (1, 1)]
    if rotate_last:  # one frame rotated and scaled about its centre, away from the hole
        s, t = 1.1, 0.3
        cx, cy = (W - 1) / 2, (H - 1) / 2
        x, y = params[-1][2:]
        params[-1] = [s, t, x + cx - s * (np.cos(t) * cx - np.sin(t) * cy),
                      y + cy - s * (np.sin(t) * cx + np.cos(t) * cy)]
    return np.asarray(params)


def _inside(params: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``(N, P)`` whether each mosaic point lies in each frame's pixel area (inverse similarity, independently of
    the rasteriser)."""
    out = []
    for s, t, tx, ty in params:
        d = pts - [tx, ty]
        c, si = np.cos(t), np.sin(t)
        u = (c * d[:, 0] + si * d[:, 1]) / s
        v = (-si * d[:, 0] + c * d[:, 1]) / s
        out.append((u >= -0.5) & (u <= W - 0.5) & (v >= -0.5) & (v <= H - 0.5))
    return np.asarray(out)


@pytest.mark.parametrize("rotate_last", [False, True])
def test_counts_match_the_footprints(rotate_last):
    params = _ring(rotate_last)
    origin = np.array([-10.0, -10.0])
    size = (300, 240)
    counts = coverage_counts(params, (W, H), canvas_matrix(1.0, origin), size)
    ys, xs = np.mgrid[0:size[1], 0:size[0]]
    pts = np.stack([xs.ravel(), ys.ravel()], -1) + origin
    inside = _inside(params, pts)
    # pixels whose centre lies ON a footprint edge may go either way: compare away from the edges
    margin = _inside(params, pts + [0.01, 0.01]) == _inside(params, pts - [0.01, 0.01])
    clear = margin.all(0)
    assert clear.mean() > 0.9
    assert np.array_equal(counts.ravel()[clear], inside.sum(0)[clear])
    holes, outlines = coverage_holes(counts)
    assert len(outlines) == 1
    ys, xs = np.nonzero(holes)
    assert abs(xs.mean() + origin[0] - 129.5) < 1 and abs(ys.mean() + origin[1] - 103.5) < 1
    assert abs(holes.sum() - 60 * 48) <= 60 + 48


def test_coverage_png_beside_the_mosaic(tmp_path, rng):
    params = _ring()
    images = [(k, rng.integers(0, 255, (H, W, 3), np.uint8)) for k in range(len(params))]
    info = render_mosaic(tmp_path / "mosaic.png", params, (W, H), iter(images),
                         config={"method": "last_on_top", "coverage": True})
    cov = info["report"]["coverage"]
    assert cov["holes"] == 1 and abs(cov["hole_area_px"] - 60 * 48) <= 60 + 48
    assert cov["max_count"] == 3  # where three frames of the ring meet (the fourth would be the missing middle)
    assert cov["files"] == ["coverage.png", "coverage.pgw"]
    # the same canvas as the mosaic: size and world file
    pic = cv2.imread(str(tmp_path / "coverage.png"), cv2.IMREAD_UNCHANGED)
    mosaic = cv2.imread(str(tmp_path / "mosaic.png"))
    assert pic.shape[:2] == mosaic.shape[:2] and pic.shape[2] == 4
    assert (tmp_path / "coverage.pgw").read_text() == (tmp_path / "mosaic.pgw").read_text()
    # the hole is outlined in red and shaded; outside the survey is transparent
    ox, oy = info["report"]["origin"]
    cx, cy = int(round(129.5 - ox)), int(round(103.5 - oy))
    assert pic[cy, cx, 3] == 90 and pic[cy, cx, 2] > 200
    ring = pic[cy - 30:cy + 31, cx - 38:cx + 39].reshape(-1, 4)
    assert (ring == HOLE_BGRA).all(1).sum() > 150, "an outline around the 60 x 48 hole"
    assert pic[cy, cx + 60, 3] == 255  # a covered pixel
    json.dumps(cov)  # report.json takes it as it is


def test_no_coverage_unless_asked(tmp_path, rng):
    params = _ring()
    images = [(k, rng.integers(0, 255, (H, W, 3), np.uint8)) for k in range(len(params))]
    info = render_mosaic(tmp_path / "mosaic.png", params, (W, H), iter(images), config={"method": "last_on_top"})
    assert "coverage" not in info["report"] and not (tmp_path / "coverage.png").exists()
