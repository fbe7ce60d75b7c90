"""Shared test fixtures. Real data is read from ../shared/data beside the repository, never copied in."""

from pathlib import Path

import numpy as np
import pytest

import gapmap  # noqa: F401  (float64 + XLA flags before jax is used anywhere)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
SPARUS_VIDEO = SHARED_DATA / "sparus" / "sparus_snippet.mp4"
SEABED_PAIR = (SHARED_DATA / "seabed_pair" / "scene1.png", SHARED_DATA / "seabed_pair" / "scene2.png")


@pytest.fixture
def rng():
    return np.random.default_rng(0)
