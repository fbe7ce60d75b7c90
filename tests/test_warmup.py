"""The numba warm-up (gapmap._warmup): it fills numba's cache with what the pipeline calls, with the same bits.

Each check runs in a subprocess with its own ``NUMBA_CACHE_DIR`` (numba reads it at import), on a few small
kernels so that the compilation stays short; the table's coverage is checked against a mapping run.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gapmap import _warmup

REPO = Path(__file__).resolve().parents[1]
# Small kernels (about a second of compilation each); _refine carries nested kernels (_lstsq, _count, ...).
SMALL = ("_extent", "_overlap_kernel", "_refine")

_PROBE = r"""
import json, sys
import numpy as np
from gapmap import _warmup
rows = [k for k in _warmup.KERNELS if k[1] in sys.argv[2].split(",")]
compiled = _warmup.warm_up(rows) if sys.argv[1] == "eager" else 0
from gapmap.features._msac import _refine
rng = np.random.default_rng(3)
a = rng.normal(size=(40, 2)) * 50
b = a @ np.array([[0.9, -0.3], [0.3, 0.9]]).T + [5.0, -2.0] + rng.normal(size=(40, 2)) * 0.1
out = _refine(a, b, np.array([0.9, 0.3, 5.0, -2.0]), np.ones(40, bool), 4.0, 3)
print(json.dumps({"compiled": compiled, "cold": len(_warmup.cold(rows)),
                  "out": [np.asarray(x).tobytes().hex() for x in (out if isinstance(out, tuple) else (out,))]}))
"""


def _probe(mode: str, cache: Path, names=SMALL) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-c", _PROBE, mode, ",".join(names)], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_table_names_real_kernels():
    disp = _warmup.kernels()
    assert len(disp) == len(_warmup.KERNELS) == len(set((m, n, a) for m, n, a in _warmup.KERNELS))
    for (d, args), (mod, name, _) in zip(disp, _warmup.KERNELS):
        assert d.py_func.__module__ == mod and d.py_func.__name__ == name
        assert d._cache.__class__.__name__ != "NullCache", f"{mod}.{name} is not cache=True"
        assert len(args) == d.py_func.__code__.co_argcount, f"{mod}.{name}: {len(args)} argument types"


def test_warm_up_fills_an_empty_cache_with_the_same_bits(tmp_path):
    eager = _probe("eager", tmp_path / "eager")
    assert eager["compiled"] == len(SMALL) and eager["cold"] == 0
    index = sorted(p.name.split("-")[0] for p in (tmp_path / "eager").rglob("*.nbi"))
    for name in SMALL:
        assert any(i.endswith("." + name) for i in index), (name, index)
    assert any(i.endswith("._lstsq") for i in index)  # nested kernels are cached with their callers
    # A second process finds them cached and compiles nothing; a lazily compiled kernel gives the same bits.
    again = _probe("eager", tmp_path / "eager")
    assert again["compiled"] == 0 and again["out"] == eager["out"]
    lazy = _probe("lazy", tmp_path / "lazy", names=("_refine",))
    assert lazy["out"] == eager["out"]


def test_warm_up_survives_a_cache_folder_it_cannot_write(tmp_path):
    blocked = tmp_path / "a_file"
    blocked.write_text("")  # NUMBA_CACHE_DIR below a file: no one can create it, root neither
    out = _probe("eager", blocked / "cache", names=("_extent",))  # numba falls back to another cache folder
    assert out["cold"] == 0 and out["out"]
    assert blocked.is_file()


_MAP = r"""
import json, sys
from numba.core import event
from gapmap import _warmup, load_config, simulate_survey, run_mapping
_warmup.warm_up()
compiled = []
class Listen(event.Listener):
    def on_start(self, e):
        f = e.data["dispatcher"].py_func
        if f.__module__.startswith("gapmap"):
            compiled.append(f"{f.__module__}.{f.__qualname__}{e.data['args']}")
    def on_end(self, e):
        pass
event.register("numba:compile", Listen())
out = sys.argv[1]
simulate_survey(out + "/s", preset="tiny", seed=1, force=True)
cfg = load_config(None, ["search.index_exhaustive_below=12", "search.index_train_frames=8", "search.index_words=16"])
run_mapping(out + "/s/images", out + "/run", cfg, quiet=True, render=False)
print(json.dumps(compiled))
"""


@pytest.mark.slow
def test_after_warm_up_a_mapping_run_compiles_no_gapmap_kernel(tmp_path):
    """`KERNELS` holds every kernel and type a run calls, the inverted file's too (trained after 8 frames here)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # the suite's own cache (__pycache__): warm after a first run
    r = subprocess.run([sys.executable, "-c", _MAP, str(tmp_path)], env=env, cwd=REPO, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []


def test_background_warm_up_stays_off_when_asked(monkeypatch):
    monkeypatch.setenv("GAPMAP_WARMUP", "0")
    assert _warmup.start_background() == []


_WARM_JIT = r"""
import sys
from gapmap import load_config
from gapmap._warmup import warm_jit
print(warm_jit(load_config(sets=[f"run.jit_cache_dir={sys.argv[1]}"]), doublings=0)["compiled"])
"""


@pytest.mark.slow
def test_warm_jit_fills_jax_cache_so_the_first_run_builds_no_program(tmp_path):
    """`warm_jit` maps the tiny survey into JAX's persistent cache (``run.jit_cache_dir``); the first ``gapmap run``
    of another survey with that cache then loads every XLA program it needs, it compiles none."""
    from gapmap.simulate import simulate_survey

    jit, env = tmp_path / "jit", {**os.environ, "PYTHONPATH": str(REPO), "GAPMAP_WARMUP": "0"}
    r = subprocess.run([sys.executable, "-c", _WARM_JIT, str(jit)], env=env, cwd=REPO, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.split()[-1]) > 0 and any(jit.iterdir())
    simulate_survey(tmp_path / "other", "tiny", seed=2, n_frames=16)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "gapmap", "run", str(tmp_path / "other" / "images"), "--out", str(out),
                        "--quiet", "--no-pictures", "--set", f"run.jit_cache_dir={jit}"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["jit_compilations_process"] > 0
    assert rep["jit_cache_loads_process"] == rep["jit_compilations_process"], rep["jit_compilations_by_function"]
