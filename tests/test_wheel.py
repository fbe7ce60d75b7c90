"""A wheel install works outside the checkout (issue 12, defect 1): the wheel carries its defaults
(`gapmap/data/default.toml`, read through importlib.resources), and `gapmap simulate` + `gapmap run` run from it.

The wheel is built offline from a copy of the sources (``pip wheel --no-deps --no-build-isolation``: the build
backend comes from this environment, nothing is downloaded), installed with ``--no-deps --target`` into a
folder that goes first on ``PYTHONPATH`` (the dependencies come from this environment), and its own console
script runs in a folder far from the checkout.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile

import pytest

from conftest import REPO

pytestmark = pytest.mark.slow


def _sh(cmd, **kw):
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=300, **kw)
    assert p.returncode == 0, f"{' '.join(map(str, cmd))} -> {p.returncode}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    return p


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path, jit_cache_dir):
    src = tmp_path / "src"  # a copy: the build writes build/ and *.egg-info beside the sources
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "gapmap", src / "gapmap", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    wheels = tmp_path / "wheels"
    p = _sh([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
             "-w", wheels, src])
    assert "license" not in (p.stderr or "").lower(), p.stderr  # no setuptools licence-table deprecation
    (wheel,) = wheels.glob("gapmap-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "gapmap/data/default.toml" in names and "gapmap/_schema.py" in names
    # the live view's page is served from the package (gapmap run --live works from a wheel, offline)
    assert {"gapmap/live/static/index.html", "gapmap/live/static/app.js", "gapmap/live/static/style.css"} <= set(names)

    target = tmp_path / "site"
    _sh([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target", target, wheel])
    away = tmp_path / "elsewhere"  # no checkout above it, nothing of the repository on the path
    away.mkdir()
    env = dict(os.environ, PYTHONPATH=str(target), PYTHONNOUSERSITE="1")
    env.pop("GAPMAP_SHARED_DATA", None)
    where = _sh([sys.executable, "-c", "import gapmap, gapmap._config as c; print(gapmap.__file__); "
                 "print(c.default_config()['search']['overlap_threshold'])"], cwd=away, env=env).stdout.split()
    assert where[0].startswith(str(target)) and where[1] == "0.9", where
    script = target / "bin" / "gapmap"
    gapmap = [script] if script.is_file() else [sys.executable, "-m", "gapmap"]
    _sh([*gapmap, "simulate", "sv", "--preset", "tiny", "--frames", "8", "--size", "256x192", "--seed", "1"],
        cwd=away, env=env)
    _sh([*gapmap, "run", "sv/images", "--out", "out", "--quiet", "--no-pictures",
         "--set", f"run.jit_cache_dir={jit_cache_dir}"], cwd=away, env=env)
    rep = json.loads((away / "out" / "report.json").read_text())
    assert rep["complete"] is True and rep["frames"] == 8
