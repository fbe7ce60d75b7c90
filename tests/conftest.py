"""Shared test fixtures. Real data is read from ../shared/data beside the repository, never copied in."""

import inspect
import os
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
# ../shared/data beside the repository (the project's layout), or wherever GAPMAP_SHARED_DATA points (a clone
# elsewhere); without it the tests that read real data are skipped, with that reason (pytest_collection_modifyitems)
SHARED_DATA = Path(os.environ.get("GAPMAP_SHARED_DATA", REPO.parent / "shared" / "data"))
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


_DATA_NAMES = ("SHARED_DATA", "SPARUS_VIDEO", "SEABED_PAIR")


def _reads_real_data(item) -> bool:
    """Whether the test function or any fixture it uses (transitively) names the real-data paths."""
    funcs = [getattr(item, "function", None)]
    for name in getattr(item, "fixturenames", ()):
        funcs += [d.func for d in item._fixtureinfo.name2fixturedefs.get(name, ())]
    for f in funcs:
        try:
            src = inspect.getsource(f)
        except (TypeError, OSError):
            continue
        if any(n in src for n in _DATA_NAMES):
            return True
    return False


def pytest_collection_modifyitems(config, items):
    if SHARED_DATA.is_dir():
        return
    skip = pytest.mark.skip(reason=f"real data not found at {SHARED_DATA} (clone beside ../shared, or set "
                                   "GAPMAP_SHARED_DATA)")
    for item in items:
        if _reads_real_data(item):
            item.add_marker(skip)
