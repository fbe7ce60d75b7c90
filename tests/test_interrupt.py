"""Interrupts at any moment, then ``--resume``, give the outputs of an uninterrupted run (issue 12, defect 2).

Mid-frame signals (extraction, matching, correction) come from inside this process: a wrapper around the stage
sends the signal to this process on its n-th call. Every stage of a real ``python -m gapmap run`` is reached in a
subprocess through the test hook ``GAPMAP_TEST_PAUSE_AT`` (`gapmap._interrupt.pause_point`: the run prints a line
and waits at the stage), then the test sends a real SIGKILL (no ``finally`` runs: the folder holds what the disk
held), SIGINT or SIGTERM. A 10-frame survey of 256x192 frames (no downscaling) with 2 jumps: 4 virtual links,
3 corrections (frames 3 and 5, and the final one), ~2 s a run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import queue
import threading

import pytest

from conftest import REPO

import gapmap.estimator as est
from gapmap import load_config
from gapmap._cache import CachedFrontEnd
from gapmap._checkpoint import CHECKPOINT, CHUNKS, open_checkpoint
from gapmap._cli import main as cli_main
from gapmap._interrupt import Interrupted
from gapmap._run import run_mapping
import gapmap._run as run_module
from gapmap.simulate import simulate_survey

COMPARED = ("trajectory.csv", "pairs.csv", "mosaic.png", "mosaic.pgw")
# checkpoints at frames 3, 6 and 9 whatever the machine's speed (the default share skips a due one on a fast one:
# "the second checkpoint" was then the final one, after report.json said complete)
SETS = ["run.checkpoint_every=3", "run.checkpoint_share=1", "correction.skip_isolated=false"]
REPORT_KEYS = ("frames", "successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added",
               "virtual_links_removed", "corrections", "complete", "skipped_frames", "components")


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    d = tmp_path_factory.mktemp("int_survey")
    simulate_survey(d, "tiny", seed=1, n_frames=10, image_size=(256, 192))
    return d / "images"


@pytest.fixture(scope="module")
def cfg(jit_cache_dir):
    # the paper's correction trigger: this 10-frame survey then corrects twice mid-run (interrupted below)
    return load_config(sets=[*SETS, f"run.jit_cache_dir={jit_cache_dir}"])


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


def _hit(monkeypatch, owner, attr, nth, action):
    """Wrap ``owner.attr``: on its ``nth`` call (main thread) send ``action`` (a signal number or a tuple) to this
    process, before the call."""
    original = getattr(owner, attr)
    calls = {"n": 0}

    def wrapper(*a, **kw):
        if threading.current_thread() is threading.main_thread():
            calls["n"] += 1
            if calls["n"] == nth:
                for sig in (action if isinstance(action, tuple) else (action,)):
                    os.kill(os.getpid(), sig)
        return original(*a, **kw)

    monkeypatch.setattr(owner, attr, wrapper)
    return calls


POINTS = {  # name: (owner, attribute, n-th call)
    "extraction": (CachedFrontEnd, "features", 7),
    "matching": (CachedFrontEnd, "match", 10),
    "correction": (est.DenseEKF, "correct", 2),
}


@pytest.mark.parametrize("point, sig", [("extraction", signal.SIGINT), ("matching", signal.SIGINT),
                                        ("correction", signal.SIGTERM)])
def test_a_signal_mid_frame_stops_at_the_frame_boundary_then_resume_equals_an_uninterrupted_run(
        point, sig, survey, cfg, reference, tmp_path, monkeypatch):
    out = tmp_path / "run"
    owner, attr, nth = POINTS[point]
    with monkeypatch.context() as m:
        calls = _hit(m, owner, attr, nth, sig)
        with pytest.raises(Interrupted) as e:
            run_mapping(survey, out, cfg)
    assert calls["n"] >= nth, f"the run never reached {point} call {nth}"
    assert e.value.signum == sig and e.value.saved
    partial = json.loads((out / "report.json").read_text())
    assert partial["complete"] is False and len(partial["skipped_frames"]) == 0
    assert not (out / ".gapmap.lock").exists()
    assert run_mapping(survey, out, cfg, resume=True)["complete"] is True
    _same_outputs(out, reference)


def _paused_run(survey, out, stage, jit_cache_dir, timeout=240):
    """A ``python -m gapmap run`` held at ``stage`` (``GAPMAP_TEST_PAUSE_AT``): the process, once it said so."""
    cmd = [sys.executable, "-m", "gapmap", "run", str(survey), "--out", str(out), "--quiet",
           "--set", f"run.jit_cache_dir={jit_cache_dir}", *(a for kv in SETS for a in ("--set", kv))]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "GAPMAP_TEST_PAUSE_AT": stage})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr] + [lines.put(None)], daemon=True).start()
    seen = []
    while True:
        try:
            line = lines.get(timeout=timeout)
        except queue.Empty:
            proc.kill()
            raise AssertionError(f"no pause at {stage} within {timeout} s") from None
        if line is None:
            raise AssertionError(f"the run ended ({proc.wait()}) without pausing at {stage}: {''.join(seen)[-2000:]}")
        seen.append(line)
        if line.startswith("gapmap-test: paused at"):
            assert line.split()[-1] == (stage if "@" in stage else f"{stage}@1")
            return proc, lines, seen


def _rest(lines, seen):
    """The process's stderr after the pause line (the reader thread has ended: the process closed it)."""
    while (line := lines.get(timeout=60)) is not None:
        seen.append(line)
    return "".join(seen[[i for i, x in enumerate(seen) if x.startswith("gapmap-test:")][-1] + 1:])


def _resume(survey, out, jit_cache_dir, capsys):
    capsys.readouterr()
    rc = cli_main(["run", str(survey), "--out", str(out), "--quiet", "--resume",
                   "--set", f"run.jit_cache_dir={jit_cache_dir}", *(a for kv in SETS for a in ("--set", kv))])
    assert rc == 0, capsys.readouterr().err


KILL_STAGES = [  # the stage, and what the folder holds at the kill
    "replace:mapper.npz@2",  # during the frames: the second checkpoint's temporary file written, not yet renamed
                             # (the writer's thread; frames 7-9 are mapped meanwhile, in memory only)
    "append:mapper.chunks@2",  # between incremental chunks: the second checkpoint's chunk appended to the log,
                               # its head not written (the head on disk names the first chunk only)
    "finish",                # every frame mapped, the final correction not run
    "mosaic",                # the final correction done, in memory only
    "write:pairs.csv",       # the final writing half done: trajectory.csv final, pairs.csv and report.json partial
]


@pytest.mark.parametrize("stage", KILL_STAGES)
def test_sigkill_at_each_stage_then_resume_equals_an_uninterrupted_run(stage, survey, reference, tmp_path,
                                                                       jit_cache_dir, capsys):
    out = tmp_path / "run"
    proc, _, _ = _paused_run(survey, out, stage, jit_cache_dir)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL
    assert json.loads((out / "report.json").read_text())["complete"] is False  # never claims what it lacks
    if stage == "write:pairs.csv":
        assert (out / "trajectory.csv").read_bytes() == (reference / "trajectory.csv").read_bytes()
        assert (out / "pairs.csv").read_bytes() != (reference / "pairs.csv").read_bytes()
    if stage.startswith("append:"):  # the log holds a chunk past the end its head names: resume cuts it off
        _, log = open_checkpoint(out / CHECKPOINT)
        assert len(log.index) == 1 and (out / CHUNKS).stat().st_size > log.end
    _resume(survey, out, jit_cache_dir, capsys)
    _same_outputs(out, reference)
    assert not [p.name for p in out.rglob("*.tmp*")]  # nothing the killed writer left half-done stays


SIGNAL_STAGES = [  # (stage, signal, stops): a stop at the next safe point, or the final writing finished (None)
    ("frame@5", signal.SIGINT, "progress saved"),  # a user's Ctrl-C mid-run: the frame boundary
    ("finish", signal.SIGTERM, "progress saved"),  # every frame mapped: all of them saved
    ("mosaic", signal.SIGINT, "the last checkpoint is kept"),  # the final correction done, in memory
    ("write:pairs.csv", signal.SIGTERM, None),  # the final writing half done: finished
]


@pytest.mark.parametrize("stage, sig, stops", SIGNAL_STAGES, ids=[f"{s}-{g.name}" for s, g, _ in SIGNAL_STAGES])
def test_a_signal_from_outside_stops_at_the_next_safe_point_or_the_run_finishes(
        stage, sig, stops, survey, reference, tmp_path, jit_cache_dir, capsys):
    """The contract (README): after Ctrl-C or SIGTERM nothing mapped is lost and ``--resume`` gives the same
    result. Up to the final tables the run stops at the next safe point (exit 128 + signal, the folder
    resumable); once they are being written it finishes them (exit 0, complete)."""
    out = tmp_path / "run"
    proc, lines, seen = _paused_run(survey, out, stage, jit_cache_dir)
    os.kill(proc.pid, sig)
    rc = proc.wait(timeout=120)
    err = _rest(lines, seen)
    assert "Traceback" not in err
    report = json.loads((out / "report.json").read_text())
    if stops is None:
        assert rc == 0 and report["complete"] is True, err
    else:
        assert rc == 128 + sig, err
        assert err.strip().splitlines() == [f"gapmap: interrupted; {stops} in {out} (continue with --resume)"]
        assert report["complete"] is False and not (out / ".gapmap.lock").exists()
        if stops == "progress saved":  # every frame is in the checkpoint: nothing mapped is lost
            assert report["frames"] == (5 if stage == "frame@5" else 10)
        _resume(survey, out, jit_cache_dir, capsys)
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


def _signal_inside_a_gc_callback(signums):
    """Run a collection whose callback receives ``signums`` (and runs Python code, where the handler is called)."""
    import gc
    import time

    def callback(phase, _info):
        if phase == "start":
            for s in signums:
                os.kill(os.getpid(), s)
                sum(range(1000))  # the handler runs here, inside the callback

    gc.callbacks.append(callback)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(callback)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 5.0:  # the signal, sent again, reaches ordinary code
        time.sleep(0.01)


@pytest.mark.parametrize("deferred", [False, True], ids=["immediate", "second-of-deferred"])
def test_a_signal_inside_a_gc_callback_is_not_lost(deferred, monkeypatch):
    """JAX's ``_xla_gc_callback`` runs at every collection: ``KeyboardInterrupt`` raised there was printed as
    "Exception ignored" and dropped, and the run went on to exit 0."""
    from gapmap._interrupt import deferred_signals, immediate_signals

    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append((u.exc_type, u.object)))
    e = None
    try:
        with (deferred_signals() if deferred else immediate_signals()) as state:
            _signal_inside_a_gc_callback([signal.SIGINT, signal.SIGINT] if deferred else [signal.SIGTERM])
    except Interrupted as caught:
        e = caught
    assert e is not None, dropped
    assert e.signum == (signal.SIGINT if deferred else signal.SIGTERM), dropped
    assert state.requested is not None and not dropped


def test_ctrl_c_before_the_run_defers_signals_exits_130_with_one_line(survey, tmp_path, jit_cache_dir):
    out = tmp_path / "run"
    proc, lines, seen = _paused_run(survey, out, "start", jit_cache_dir)
    os.kill(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert _rest(lines, seen).strip().splitlines() == ["gapmap: interrupted"]
    assert not out.exists()


@pytest.mark.parametrize("signals", [(signal.SIGTERM,), (signal.SIGINT, signal.SIGINT)], ids=["SIGTERM", "2xSIGINT"])
def test_a_signal_while_rendering_stops_at_the_next_tile_then_resume_equals_an_uninterrupted_run(
        signals, survey, reference, tmp_path, jit_cache_dir, capsys):
    """The rendering honours signals (a slow mosaic, ``mosaic.tile_px = 16``, ignored SIGTERM for minutes): it
    stops at its next tile, the folder keeps the last checkpoint, ``--resume`` completes it."""
    out = tmp_path / "run"
    proc, lines, seen = _paused_run(survey, out, "tile", jit_cache_dir)
    for s in signals:
        os.kill(proc.pid, s)
    rc = proc.wait(timeout=120)
    err = _rest(lines, seen)
    assert rc == 128 + signals[0], err
    assert err.strip().splitlines() == [f"gapmap: interrupted; the last checkpoint is kept in {out} "
                                        "(continue with --resume)"]
    assert json.loads((out / "report.json").read_text())["complete"] is False
    assert not (out / ".gapmap.lock").exists()
    _resume(survey, out, jit_cache_dir, capsys)
    _same_outputs(out, reference)
