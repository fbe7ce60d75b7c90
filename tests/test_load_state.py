"""`OnlineMapper.load_state_dict` checks what it is given: anything but `state_dict` output this mapper can continue
from is one `InputError` line and leaves the mapper as it was; through ``gapmap run --resume`` one line, exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

import gapmap
from gapmap import InputError
from gapmap._checkpoint import CHECKPOINT
from gapmap._mapper import OnlineMapper
from gapmap._run import run_mapping
from gapmap.io import open_frames
from gapmap.simulate import simulate_survey


@pytest.fixture(scope="module")
def world(tmp_path_factory, jit_cache_dir):
    d = tmp_path_factory.mktemp("load_state")
    simulate_survey(d, preset="tiny", seed=3, n_frames=5, image_size=(256, 192))
    cfg = gapmap.load_config(sets=[f"run.jit_cache_dir={jit_cache_dir}"])
    m = OnlineMapper(cfg)
    for f in list(open_frames(d / "images"))[:4]:
        m.add_frame(f.image, f.name)
    return dict(dir=d, cfg=cfg, mapper=m, state=m.state_dict(), jit=jit_cache_dir)


def _with(state: dict, **changes) -> dict:
    return {**state, **changes}


def _estimator(state: dict, **changes) -> dict:
    return {**state, "estimator": {**state["estimator"], **changes}}


CASES = {  # name: (the state given, what the message names)
    "none": (lambda s: None, "got NoneType"),
    "a list": (lambda s: [s], "got list"),
    "empty": (lambda s: {}, "version None"),
    "old version": (lambda s: _with(s, version=1), "version 1"),
    "future version": (lambda s: _with(s, version=3), "version 3"),
    "other backend": (lambda s: _with(s, backend="active_set"), "filter.backend = 'active_set'"),
    "missing key": (lambda s: {k: v for k, v in s.items() if k != "pairs"}, "'pairs'"),
    "wrong type": (lambda s: _with(s, n="4"), "'n'"),
    "frames for another n": (lambda s: _with(s, n=3), "n = 3"),
    "wrong frame type": (lambda s: _with(s, frames=[None] * 4), "frames"),
    "wrong shape": (lambda s: _estimator(s, mean=s["estimator"]["mean"][:, :3]), "shape"),
    "wrong dtype": (lambda s: _estimator(s, mean=s["estimator"]["mean"].astype(np.int64)), "dtype"),
    "non-finite mean": (lambda s: _estimator(s, mean=np.where(np.arange(4) == 2, np.nan, s["estimator"]["mean"])),
                        "finite"),
    "negative link count": (lambda s: _with(s, degree=[-1] + s["degree"][1:]), "degree"),
    "link to a frame it lacks": (lambda s: _with(s, links=s["links"] + [s["links"][0]._replace(j=9)]), "frame 9"),
    "bad image size": (lambda s: _with(s, image_size=(0, 192)), "image_size"),
    "negative flag": (lambda s: _with(s, flag=-1), "flag -1"),
    "no graph": (lambda s: _with(s, graph=None), "link graph"),
}


@pytest.mark.parametrize("case", CASES)
def test_a_bad_state_is_one_line_and_leaves_the_mapper_as_it_was(world, case):
    m, state = world["mapper"], world["state"]
    make, says = CASES[case]
    before = (m.n, m.trajectory().copy(), list(m.pairs), len(m.events))
    with pytest.raises(InputError) as e:
        m.load_state_dict(make(state))
    msg = str(e.value)
    assert msg.startswith("load_state_dict: ") and says in msg and "\n" not in msg, msg
    assert m.n == before[0] and np.array_equal(m.trajectory(), before[1])
    assert m.pairs == before[2] and len(m.events) == before[3]


def test_a_good_state_still_loads_and_continues(world):
    m = OnlineMapper(world["cfg"])
    m.load_state_dict(world["state"])
    assert m.n == 4 and np.array_equal(m.trajectory(), world["mapper"].trajectory())
    m.load_state_dict(world["state"])  # the same state twice: nothing of it is shared with the mapper
    frames = list(open_frames(world["dir"] / "images"))
    m.add_frame(frames[4].image, frames[4].name)
    assert m.n == 5 and world["state"]["n"] == 4 and len(world["state"]["frames"]) == 4


def test_resume_from_a_checkpoint_the_mapper_refuses_is_one_line_exit_2(world, tmp_path):
    """A checkpoint that is a well-formed file but not a state this mapper can continue (a negative link count):
    ``gapmap run --resume`` says so in one line, exits 2 and changes nothing."""
    out = tmp_path / "run"
    run_mapping(world["dir"] / "images", out, world["cfg"], stop_after=3, render=False)
    path = out / CHECKPOINT
    with np.load(path, allow_pickle=False) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(members["meta"].tobytes())
    meta["root"]["mapper"]["degree"][1] = -2
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(path, **members)
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = subprocess.run([sys.executable, "-m", "gapmap", "run", str(world["dir"] / "images"), "--out", str(out),
                        "--resume", "--quiet", "--no-pictures", "--set", f"run.jit_cache_dir={world['jit']}"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "does not fit this mapper (load_state_dict: degree" in r.stderr and "--force" in r.stderr
    after = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != ".gapmap.lock"}
    assert after == before
