"""Shared test fixtures. Real data is read from ../shared/data beside the repository, never copied in."""

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

import gapmap  # noqa: F401  (float64 + XLA flags before jax is used anywhere)

# The CLI's background numba warm-up (gapmap._warmup) stays off in the suite's subprocesses: every test process
# compiles what it calls, and tests/test_warmup.py tests the warm-up itself.
os.environ.setdefault("GAPMAP_WARMUP", "0")

# Property tests draw the same examples on every run (the suite is deterministic); settings made in the test
# modules (max_examples, deadline) inherit this profile.
settings.register_profile("gapmap", derandomize=True, database=None)
settings.load_profile("gapmap")

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the repository (the project's layout), or wherever GAPMAP_SHARED_DATA points (a clone
# elsewhere). A test that reads it carries ``@pytest.mark.real_data(PATH, ...)`` (no path: the whole folder), or
# uses a fixture made with `real_data_fixture`; without those paths it is skipped, with one reason (below).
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


REAL_DATA_REASON = "real data not found at {} (clone beside ../shared, or set GAPMAP_SHARED_DATA)"


def real_data_fixture(*paths, **fixture_kwargs):
    """``@pytest.fixture(**fixture_kwargs)`` for a fixture that reads ``paths`` of the real data (none: the whole
    folder): every test using it, directly or through other fixtures, gets ``pytest.mark.real_data(*paths)``."""
    def decorate(func):
        func.real_data = paths or (SHARED_DATA,)
        return pytest.fixture(**fixture_kwargs)(func)
    return decorate


def _real_data_paths(item) -> list[Path]:
    """The real-data paths ``item`` needs: its ``real_data`` marks' and those of the fixtures it uses."""
    paths = [p for m in item.iter_markers("real_data") for p in (m.args or (SHARED_DATA,))]
    for name in getattr(item, "fixturenames", ()):
        for fixturedef in item._fixtureinfo.name2fixturedefs.get(name, ()):
            paths += getattr(fixturedef.func, "real_data", ())
    return [Path(p) for p in paths]


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects: ``-m "not real_data"`` leaves the fixtures' users out too
def pytest_collection_modifyitems(config, items):
    for item in items:
        paths = _real_data_paths(item)
        if paths and not any(True for _ in item.iter_markers("real_data")):
            item.add_marker(pytest.mark.real_data(*paths))
        missing = [p for p in paths if not p.exists()]
        if missing:
            item.add_marker(pytest.mark.skip(reason=REAL_DATA_REASON.format(missing[0])))


def gapmap_here(capsys, *args):
    """``gapmap ARGS`` through the CLI entry point in this process: ``(exit status, stdout, stderr)``."""
    from gapmap._cli import main as cli_main

    capsys.readouterr()
    try:
        rc = cli_main([str(a) for a in args])
    except SystemExit as e:  # argparse errors exit from inside parse_args
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err
