"""End to end, as a user runs it: `gapmap run / baseline iti / eval` in real subprocesses (one of each, plus
the run that is killed mid-way), the other scenarios through the same CLI entry point in-process
(`gapmap._cli.main`: the same code without paying a Python + JAX start-up per case). `gapmap simulate` runs as
a process in test_simulate.py; here the surveys come from the API.

Small simulated surveys with gaps (512x384 frames, processed at 256x192); the subprocesses share the session's
JAX compilation cache (``--set run.jit_cache_dir``) so only the first pays the compile time.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, SPARUS_VIDEO

from gapmap._cli import main as cli_main
from gapmap.io import read_pairs, read_trajectory
from gapmap.simulate import simulate_survey


def _with_jit(args, jit_dir):
    args = [str(a) for a in args]
    if jit_dir is not None and args and args[0] in ("run", "baseline"):
        args += ["--set", f"run.jit_cache_dir={jit_dir}"]
    return args


def gapmap(*args, check=True, timeout=300, jit_dir=None):
    """`python -m gapmap ARGS` in a subprocess, as a user runs it."""
    cmd = [sys.executable, "-m", "gapmap", *_with_jit(args, jit_dir)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {p.returncode}\n{p.stderr[-3000:]}")
    return p


def gapmap_here(capsys, *args, check=True, jit_dir=None):
    """The same command through the CLI entry point in this process: ``(exit status, stdout, stderr)``."""
    argv = _with_jit(args, jit_dir)
    capsys.readouterr()
    try:
        rc = cli_main(argv)
    except SystemExit as e:  # argparse errors exit from inside parse_args
        rc = e.code
    out, err = capsys.readouterr()
    if check and rc != 0:
        raise AssertionError(f"gapmap {' '.join(argv)} -> {rc}\n{err[-3000:]}")
    return rc, out, err


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


N_FRAMES = 36


@pytest.fixture(scope="module")
def tiny(tiny_survey):
    """The tiny preset (conftest): 2 jumps (non-overlapping consecutive pairs) that loops of >= 40 % overlap
    close at once, a blurred and a textureless frame."""
    return tiny_survey


@pytest.fixture(scope="module")
def tiny_run(work, tiny, jit_cache_dir):
    out = work / "tiny_run"
    gapmap("run", tiny / "images", "--out", out, "--quiet", jit_dir=jit_cache_dir)
    return out


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def test_proposed_recovers_where_iti_drifts(work, tiny, tiny_run, jit_cache_dir, capsys):
    out = tiny_run
    for name in ("trajectory.csv", "pairs.csv", "report.json", "mosaic.png", "trajectory.png"):
        assert (out / name).is_file(), name
    rep = _report(out)
    assert rep["frames"] == N_FRAMES and rep["complete"] is True
    for key in ("successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added",
                "virtual_links_removed", "corrections", "runtime_s", "stage_timings_s", "latency_ms",
                "jit_compilations", "skipped_frames", "components"):
        assert key in rep, key
    # the gaps were bridged by virtual links, the graph connected again and they were removed
    assert rep["virtual_links_added"] >= 2
    assert rep["virtual_links_removed"] >= 1 and rep["corrections"] >= 2
    pairs = read_pairs(out / "pairs.csv")
    kinds = {(p["kind"], p["status"]) for p in pairs}
    assert {("consecutive", "matched"), ("loop", "matched"), ("virtual", "failed")} <= kinds
    names, params, extra = read_trajectory(out / "trajectory.csv")
    assert {"std_s", "std_theta", "std_tx", "std_ty", "component"} <= set(extra)
    assert np.allclose(params[0], [1, 0, 0, 0]) and len(names) == N_FRAMES

    iti = work / "tiny_iti"
    gapmap("baseline", "iti", tiny / "images", "--out", iti, "--quiet", "--cache-dir", out / "cache",
           jit_dir=jit_cache_dir)
    assert (iti / "mosaic.png").is_file() and _report(iti)["method"] == "iti"
    printed = gapmap("eval", out, "--truth", tiny / "groundtruth.csv").stdout
    assert "symmetric transfer" in printed
    _, printed_iti, _ = gapmap_here(capsys, "eval", iti, "--truth", tiny / "groundtruth.csv")
    assert "symmetric transfer" in printed_iti
    m_prop = json.loads((out / "metrics.json").read_text())
    m_iti = json.loads((iti / "metrics.json").read_text())
    assert m_prop["centre_error"]["mean"] < 10.0
    assert m_iti["centre_error"]["mean"] > 10 * m_prop["centre_error"]["mean"]
    assert m_prop["transfer_error"]["mean"] < 3.0 and m_prop["mosaic_error"]["mean"] < 5.0


def test_resume_after_kill_reproduces_the_result(work, tiny, tiny_run, jit_cache_dir, capsys):
    out = work / "tiny_killed"
    cmd = [sys.executable, "-m", "gapmap", "run", str(tiny / "images"), "--out", str(out), "--quiet",
           "--set", "run.checkpoint_every=4", "--set", f"run.jit_cache_dir={jit_cache_dir}"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    partial_tables = out / "report.json"  # written right after each checkpoint
    t0 = time.time()
    while not partial_tables.is_file() and proc.poll() is None and time.time() - t0 < 240:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    partial = _report(out)
    assert partial["complete"] is False and 0 < partial["frames"] < N_FRAMES
    # a killed run's folder is never silently reused
    rc, _, err = gapmap_here(capsys, "run", tiny / "images", "--out", out, "--quiet", check=False)
    assert rc == 2 and "--resume" in err
    gapmap_here(capsys, "run", tiny / "images", "--out", out, "--quiet", "--resume", "--set",
                "run.checkpoint_every=4", jit_dir=jit_cache_dir)
    assert _report(out)["complete"] is True
    a = read_trajectory(out / "trajectory.csv")
    b = read_trajectory(tiny_run / "trajectory.csv")
    assert a[0] == b[0]
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-9)
    assert read_pairs(out / "pairs.csv") == read_pairs(tiny_run / "pairs.csv")


def test_two_transects_come_out_as_two_components(work, jit_cache_dir, capsys):
    meta = simulate_survey(work / "tr", "transects", seed=0, n_frames=30)
    out = work / "tr_run"
    gapmap_here(capsys, "run", work / "tr" / "images", "--out", out, "--quiet", jit_dir=jit_cache_dir)
    names, _, extra = read_trajectory(out / "trajectory.csv")
    assert json.loads((work / "tr" / "meta.json").read_text()) == meta
    assert meta["components"] == 2
    comp = extra["component"].astype(int)
    sizes = np.bincount(comp)
    big = np.flatnonzero(sizes >= 5)
    assert len(big) == 2, f"component sizes {sizes}"
    rep = _report(out)
    assert rep["components"] >= 2 and rep["connected"] is False
    gapmap_here(capsys, "eval", out, "--truth", work / "tr" / "groundtruth.csv")
    m = json.loads((out / "metrics.json").read_text())
    assert m["components_aligned"] >= 2 and m["centre_error"]["mean"] < 10.0


def test_shuffled_order_and_a_corrupt_frame(work, jit_cache_dir, capsys):
    # 30 frames in random order; by the truth 24 of them form one matchable group
    simulate_survey(work / "sh", "demo", seed=0, n_frames=30, shuffle=True)
    images = work / "sh_images"
    shutil.copytree(work / "sh" / "images", images)
    victim = sorted(images.iterdir())[9]
    victim.write_bytes(victim.read_bytes()[:300])  # truncated PNG mid-survey
    out = work / "sh_run"
    gapmap_here(capsys, "run", images, "--out", out, "--quiet", jit_dir=jit_cache_dir)
    rep = _report(out)
    assert [s["name"] for s in rep["skipped_frames"]] == [victim.name]
    assert rep["frames"] == 29
    gapmap_here(capsys, "eval", out, "--truth", work / "sh" / "groundtruth.csv")
    m = json.loads((out / "metrics.json").read_text())
    names, _, extra = read_trajectory(out / "trajectory.csv")
    largest = np.bincount(extra["component"].astype(int)).max()
    assert largest >= 18, f"only {largest} of 29 shuffled frames in the largest component"
    assert m["centre_error"]["mean"] < 10.0


def test_bad_input_gets_one_clear_line(work, tiny, tiny_run, capsys):
    empty = work / "empty"
    empty.mkdir()
    notimg = work / "notes.txt"
    notimg.write_text("not an image")
    # A real process: exactly one line on stderr (no warning or traceback from the start-up either).
    in_subprocess = [("run", work / "missing", "--out", work / "o1")]
    in_process = [  # the same entry point, without paying a Python + JAX start-up per case
        ("run", tiny / "images", "--out", tiny_run),                       # non-empty output folder
        ("run", tiny / "images", "--out", tiny_run, "--resume", "--set", "search.subset_size=2"),
        ("eval", tiny_run, "--truth", work / "missing.csv"),
        ("run", empty, "--out", work / "o2"),
        ("run", notimg, "--out", work / "o3"),
        ("run", tiny / "images", "--out", work / "o4", "--set", "search.nope=1"),
        ("run", tiny / "images", "--out", work / "o5", "--set", "search.subset_size=abc"),
        ("run", tiny / "images", "--out", work / "o5", "--resume", "--force"),
        ("eval", work / "o1", "--truth", tiny / "groundtruth.csv"),
        ("baseline", "nope", tiny / "images", "--out", work / "o6"),
    ]
    for args in in_subprocess + in_process:
        if args in in_subprocess:
            p = gapmap(*args, check=False, timeout=120)
            rc, err = p.returncode, p.stderr
        else:
            rc, _, err = gapmap_here(capsys, *args, check=False)
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        assert rc == 2, (args, rc, err)
        assert len(lines) == 1 and lines[0].startswith("gapmap: "), (args, err)
        assert "Traceback" not in err
    assert not (work / "o1").exists() and not (work / "o3").exists()  # nothing created for bad input
    assert _report(tiny_run)["complete"] is True  # the refused runs left the finished one alone


@pytest.mark.real_data(SPARUS_VIDEO)
def test_real_auv_video_maps_every_frame(work, jit_cache_dir, capsys):
    out = work / "sparus"
    gapmap_here(capsys, "run", SPARUS_VIDEO, "--out", out, "--quiet", "--set", "keyframes.mode=off",
                jit_dir=jit_cache_dir)
    rep = _report(out)
    names, params, extra = read_trajectory(out / "trajectory.csv")
    assert rep["frames"] == len(names) == 22 and rep["skipped_frames"] == []
    assert names[0] == "frame_000000" and np.all(np.isfinite(params))
    assert rep["successfully_matched_pairs"] >= 15
    assert (out / "mosaic.png").stat().st_size > 10_000
