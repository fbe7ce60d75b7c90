"""Interrupts at any moment, then ``--resume``, give the outputs of an uninterrupted run (issue 12, defect 2).

The interrupt points are hit deterministically: a wrapper around the stage (extraction, matching, correction,
final writing) sends the signal to this process on its n-th call, or raises `_Crash` (a ``kill -9`` stand-in:
a BaseException nothing in gapmap catches, so the folder holds what the last checkpoint wrote). One real
process gets a real SIGINT from outside, as a user's Ctrl-C. A 10-frame survey of 256x192 frames (no
downscaling) with 2 jumps: 4 virtual links, 3 corrections (frames 3 and 5, and the final one), ~2 s a run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from conftest import REPO

import gapmap.estimator as est
from gapmap import load_config
from gapmap._cache import CachedFrontEnd
from gapmap._cli import main as cli_main
from gapmap._interrupt import Interrupted
from gapmap._run import run_mapping
import gapmap._run as run_module
from gapmap.simulate import simulate_survey

COMPARED = ("trajectory.csv", "pairs.csv", "mosaic.png", "mosaic.pgw")
REPORT_KEYS = ("frames", "successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added",
               "virtual_links_removed", "corrections", "complete", "skipped_frames", "components")


class _Crash(BaseException):
    """The process dies here (what ``kill -9`` does, without killing pytest)."""


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    d = tmp_path_factory.mktemp("int_survey")
    simulate_survey(d, "tiny", seed=1, n_frames=10, image_size=(256, 192))
    return d / "images"


@pytest.fixture(scope="module")
def cfg(jit_cache_dir):
    # the paper's correction trigger: this 10-frame survey then corrects twice mid-run (interrupted below)
    return load_config(sets=["run.checkpoint_every=3", f"run.jit_cache_dir={jit_cache_dir}",
                             "correction.skip_isolated=false"])


@pytest.fixture(scope="module")
def reference(survey, cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("int_ref") / "ref"
    rep = run_mapping(survey, out, cfg)
    assert rep["complete"] and rep["frames"] == 10 and rep["corrections"] == 3
    return out


def _same_outputs(out, ref):
    for name in COMPARED:
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    a, b = (json.loads((d / "report.json").read_text()) for d in (out, ref))
    assert {k: a.get(k) for k in REPORT_KEYS} == {k: b.get(k) for k in REPORT_KEYS}
    assert a["complete"] is True


def _hit(monkeypatch, owner, attr, nth, action, after=False):
    """Wrap ``owner.attr``: on its ``nth`` call (main thread) send ``action`` (a signal number, or "crash")."""
    original = getattr(owner, attr)
    calls = {"n": 0}

    def fire():
        if action == "crash":
            raise _Crash(attr)
        for sig in (action if isinstance(action, tuple) else (action,)):
            os.kill(os.getpid(), sig)

    def wrapper(*a, **kw):
        if threading.current_thread() is threading.main_thread():
            calls["n"] += 1
        hit = calls["n"] == nth and threading.current_thread() is threading.main_thread()
        if hit and not after:
            fire()
        out = original(*a, **kw)
        if hit and after:
            fire()
        return out

    monkeypatch.setattr(owner, attr, wrapper)
    return calls


POINTS = {  # name: (owner, attribute, n-th call, fire after the call)
    "extraction": (CachedFrontEnd, "features", 7, False),
    "matching": (CachedFrontEnd, "match", 10, False),
    "correction": (est.DenseEKF, "correct", 2, False),
    "final_correction": (est.DenseEKF, "correct", 3, False),  # in finish(), after the last frame
    "final_writing": (run_module, "write_outputs", 1, True),  # main thread: only the final tables
}


CASES = [  # every point with a signal or a kill (a kill mid-match: the second-signal test below); SIGTERM takes
    # SIGINT's path (once here, once through the CLI)
    ("extraction", signal.SIGINT), ("matching", signal.SIGINT), ("correction", signal.SIGTERM),
    ("final_writing", signal.SIGINT),
    ("extraction", "crash"), ("final_correction", "crash"), ("final_writing", "crash"),
]


@pytest.mark.parametrize("point, action", CASES, ids=[f"{p}-{getattr(a, 'name', 'kill')}" for p, a in CASES])
def test_interrupt_then_resume_equals_an_uninterrupted_run(point, action, survey, cfg, reference, tmp_path,
                                                           monkeypatch):
    out = tmp_path / "run"
    owner, attr, nth, after = POINTS[point]
    with monkeypatch.context() as m:
        calls = _hit(m, owner, attr, nth, action, after)
        try:
            rep = run_mapping(survey, out, cfg)
            stopped = None
        except Interrupted as e:
            stopped, rep = e, None
        except _Crash:
            stopped, rep = "crash", None
    assert calls["n"] >= nth, f"the run never reached {point} call {nth}"
    if point.startswith("final") and action != "crash":
        # the signal came after the last frame: the run finishes its outputs first
        assert stopped is None and rep["complete"] is True
    else:
        assert stopped is not None
        if isinstance(stopped, Interrupted):
            assert stopped.signum == action and stopped.saved
            partial = json.loads((out / "report.json").read_text())
            assert partial["complete"] is False
            assert len(partial["skipped_frames"]) == 0
        assert not (out / ".gapmap.lock").exists()
        rep = run_mapping(survey, out, cfg, resume=True)
    assert rep["complete"] is True
    _same_outputs(out, reference)


def test_a_second_signal_stops_mid_frame_and_the_last_checkpoint_resumes(survey, cfg, reference, tmp_path,
                                                                        monkeypatch):
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        _hit(m, CachedFrontEnd, "match", 12, (signal.SIGINT, signal.SIGINT))
        with pytest.raises(Interrupted) as e:
            run_mapping(survey, out, cfg)
    assert not e.value.saved  # nothing written from a half-updated mapper
    run_mapping(survey, out, cfg, resume=True)
    _same_outputs(out, reference)


def test_complete_only_when_every_frame_is_mapped_or_skipped(survey, cfg, tmp_path, monkeypatch):
    out = tmp_path / "run"
    rep = run_mapping(survey, out, cfg, stop_after=5)
    assert rep["complete"] is False and rep["frames"] == 5
    assert json.loads((out / "report.json").read_text())["complete"] is False


def test_ctrl_c_from_outside_then_resume(survey, reference, tmp_path, jit_cache_dir, capsys):
    """The issue's reproduction: a real process, a real SIGINT once the first checkpoint is on disk."""
    out = tmp_path / "int"
    cmd = [sys.executable, "-m", "gapmap", "run", str(survey), "--out", str(out), "--quiet",
           "--set", "run.checkpoint_every=3", "--set", f"run.jit_cache_dir={jit_cache_dir}",
           "--set", "correction.skip_isolated=false"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (out / "report.json").is_file() and proc.poll() is None and time.time() - t0 < 240:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=240)[1]
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "progress saved" in err
    assert json.loads((out / "report.json").read_text())["complete"] is False
    capsys.readouterr()
    assert cli_main(["run", str(survey), "--out", str(out), "--quiet", "--resume",
                     "--set", "run.checkpoint_every=3", "--set", f"run.jit_cache_dir={jit_cache_dir}",
           "--set", "correction.skip_isolated=false"]) == 0
    _same_outputs(out, reference)


def test_sigterm_through_the_cli_exits_143_with_progress_saved(survey, cfg, reference, tmp_path, monkeypatch,
                                                               capsys, jit_cache_dir):
    out = tmp_path / "term"
    args = ["run", str(survey), "--out", str(out), "--quiet", "--set", "run.checkpoint_every=3",
            "--set", f"run.jit_cache_dir={jit_cache_dir}", "--set", "correction.skip_isolated=false"]
    capsys.readouterr()
    with monkeypatch.context() as m:
        _hit(m, CachedFrontEnd, "features", 6, signal.SIGTERM)
        assert cli_main(args) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"gapmap: interrupted; progress saved in {out} (continue with --resume)"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers are put back
    assert cli_main([*args, "--resume"]) == 0
    _same_outputs(out, reference)
