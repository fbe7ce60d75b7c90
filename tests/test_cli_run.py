"""End to end, as a user runs it: `gapmap simulate / run / baseline iti / eval` in subprocesses.

Small simulated surveys with gaps (512x384 frames, processed at 256x192); every run shares one JAX compilation
cache (``--set run.jit_cache_dir``) so only the first subprocess pays the compile time.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, SPARUS_VIDEO

from gapmap.io import read_pairs, read_trajectory


def gapmap(*args, check=True, timeout=300, jit_dir=None):
    cmd = [sys.executable, "-m", "gapmap", *map(str, args)]
    if jit_dir is not None and args and args[0] in ("run", "baseline"):
        cmd += ["--set", f"run.jit_cache_dir={jit_dir}"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {p.returncode}\n{p.stderr[-3000:]}")
    return p


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def jit_dir(work):
    return work / "jax"


N_FRAMES = 48


@pytest.fixture(scope="module")
def tiny(work):
    """48 frames of the demo preset: 3 jumps (non-overlapping consecutive pairs), blurred and textureless
    frames; for this seed every jump can be closed again by matching (checked from true_pairs.csv)."""
    gapmap("simulate", work / "tiny", "--preset", "demo", "--frames", N_FRAMES, "--seed", "1")
    return work / "tiny"


@pytest.fixture(scope="module")
def tiny_run(work, tiny, jit_dir):
    out = work / "tiny_run"
    gapmap("run", tiny / "images", "--out", out, "--quiet", jit_dir=jit_dir)
    return out


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def test_proposed_recovers_where_iti_drifts(work, tiny, tiny_run, jit_dir):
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
           jit_dir=jit_dir)
    assert (iti / "mosaic.png").is_file() and _report(iti)["method"] == "iti"
    printed = gapmap("eval", out, "--truth", tiny / "groundtruth.csv").stdout
    assert "symmetric transfer" in printed
    gapmap("eval", iti, "--truth", tiny / "groundtruth.csv")
    m_prop = json.loads((out / "metrics.json").read_text())
    m_iti = json.loads((iti / "metrics.json").read_text())
    assert m_prop["centre_error"]["mean"] < 10.0
    assert m_iti["centre_error"]["mean"] > 10 * m_prop["centre_error"]["mean"]
    assert m_prop["transfer_error"]["mean"] < 3.0 and m_prop["mosaic_error"]["mean"] < 5.0


def test_resume_after_kill_reproduces_the_result(work, tiny, tiny_run, jit_dir):
    out = work / "tiny_killed"
    cmd = [sys.executable, "-m", "gapmap", "run", str(tiny / "images"), "--out", str(out), "--quiet",
           "--set", "run.checkpoint_every=4", "--set", f"run.jit_cache_dir={jit_dir}"]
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
    again = gapmap("run", tiny / "images", "--out", out, "--quiet", check=False)
    assert again.returncode == 2 and "--resume" in again.stderr
    gapmap("run", tiny / "images", "--out", out, "--quiet", "--resume", "--set", "run.checkpoint_every=4",
           jit_dir=jit_dir)
    assert _report(out)["complete"] is True
    a = read_trajectory(out / "trajectory.csv")
    b = read_trajectory(tiny_run / "trajectory.csv")
    assert a[0] == b[0]
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-9)
    assert read_pairs(out / "pairs.csv") == read_pairs(tiny_run / "pairs.csv")


def test_two_transects_come_out_as_two_components(work, jit_dir):
    gapmap("simulate", work / "tr", "--preset", "transects", "--frames", "30", "--seed", "0")
    out = work / "tr_run"
    gapmap("run", work / "tr" / "images", "--out", out, "--quiet", jit_dir=jit_dir)
    names, _, extra = read_trajectory(out / "trajectory.csv")
    truth_names, _, truth_extra = read_trajectory(work / "tr" / "groundtruth.csv")
    meta = json.loads((work / "tr" / "meta.json").read_text())
    assert meta["components"] == 2
    comp = extra["component"].astype(int)
    sizes = np.bincount(comp)
    big = np.flatnonzero(sizes >= 5)
    assert len(big) == 2, f"component sizes {sizes}"
    rep = _report(out)
    assert rep["components"] >= 2 and rep["connected"] is False
    gapmap("eval", out, "--truth", work / "tr" / "groundtruth.csv")
    m = json.loads((out / "metrics.json").read_text())
    assert m["components_aligned"] >= 2 and m["centre_error"]["mean"] < 10.0


def test_shuffled_order_and_a_corrupt_frame(work, jit_dir):
    # 30 frames in random order; by the truth 24 of them form one matchable group
    gapmap("simulate", work / "sh", "--preset", "demo", "--frames", "30", "--shuffle", "--seed", "0")
    images = work / "sh_images"
    shutil.copytree(work / "sh" / "images", images)
    victim = sorted(images.iterdir())[9]
    victim.write_bytes(victim.read_bytes()[:300])  # truncated PNG mid-survey
    out = work / "sh_run"
    gapmap("run", images, "--out", out, "--quiet", jit_dir=jit_dir)
    rep = _report(out)
    assert [s["name"] for s in rep["skipped_frames"]] == [victim.name]
    assert rep["frames"] == 29
    gapmap("eval", out, "--truth", work / "sh" / "groundtruth.csv")
    m = json.loads((out / "metrics.json").read_text())
    names, _, extra = read_trajectory(out / "trajectory.csv")
    largest = np.bincount(extra["component"].astype(int)).max()
    assert largest >= 18, f"only {largest} of 29 shuffled frames in the largest component"
    assert m["centre_error"]["mean"] < 10.0


def test_bad_input_gets_one_clear_line(work, tiny, tiny_run, capsys):
    from gapmap._cli import main

    empty = work / "empty"
    empty.mkdir()
    notimg = work / "notes.txt"
    notimg.write_text("not an image")
    in_subprocess = [
        ("run", work / "missing", "--out", work / "o1"),
        ("run", tiny / "images", "--out", tiny_run),                       # non-empty output folder
        ("run", tiny / "images", "--out", tiny_run, "--resume", "--set", "search.subset_size=2"),
        ("eval", tiny_run, "--truth", work / "missing.csv"),
    ]
    in_process = [  # the same entry point, without paying a Python + JAX start-up per case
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
            try:
                rc = main([str(a) for a in args])
            except SystemExit as e:  # argparse errors exit from inside parse_args
                rc = e.code
            err = capsys.readouterr().err
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        assert rc == 2, (args, rc, err)
        assert len(lines) == 1 and lines[0].startswith("gapmap: "), (args, err)
        assert "Traceback" not in err
    assert not (work / "o1").exists() and not (work / "o3").exists()  # nothing created for bad input
    assert _report(tiny_run)["complete"] is True  # the refused runs left the finished one alone


@pytest.mark.skipif(not SPARUS_VIDEO.is_file(), reason="shared AUV video not present")
def test_real_auv_video_maps_every_frame(work, jit_dir):
    out = work / "sparus"
    gapmap("run", SPARUS_VIDEO, "--out", out, "--quiet", jit_dir=jit_dir)
    rep = _report(out)
    names, params, extra = read_trajectory(out / "trajectory.csv")
    assert rep["frames"] == len(names) == 22 and rep["skipped_frames"] == []
    assert names[0] == "frame_000000" and np.all(np.isfinite(params))
    assert rep["successfully_matched_pairs"] >= 15
    assert (out / "mosaic.png").stat().st_size > 10_000
