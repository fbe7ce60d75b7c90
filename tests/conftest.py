"""Shared test fixtures. Real data is read from ../shared/data beside the repository, never copied in."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

import gapmap  # noqa: F401  (float64 + XLA flags before jax is used anywhere)

# Property tests draw the same examples on every run (the suite is deterministic); settings made in the test
# modules (max_examples, deadline) inherit this profile.
settings.register_profile("gapmap", derandomize=True, database=None)
settings.load_profile("gapmap")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
SPARUS_VIDEO = SHARED_DATA / "sparus" / "sparus_snippet.mp4"
SEABED_PAIR = (SHARED_DATA / "seabed_pair" / "scene1.png", SHARED_DATA / "seabed_pair" / "scene2.png")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def jit_cache_dir(tmp_path_factory):
    """One persistent JAX compilation cache for every `gapmap` subprocess of the session (``run.jit_cache_dir``):
    only the first process compiles, the others load the programs (~1 s instead of ~10 s)."""
    return tmp_path_factory.mktemp("jax_cache")


@pytest.fixture(scope="session")
def tiny_survey(tmp_path_factory):
    """The ``tiny`` preset, seed 1, simulated once per session: 36 frames (512x384), 2 jumps that loops of
    >= 40 % overlap close again, one blurred and one textureless frame. Read-only for the tests."""
    from gapmap.simulate import simulate_survey

    d = tmp_path_factory.mktemp("tiny_survey")
    simulate_survey(d, "tiny", seed=1)
    return d
