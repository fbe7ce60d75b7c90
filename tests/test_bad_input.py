"""Hostile but realistic input, table-driven (issue 12): every case exits 2 with one `gapmap:` line on stderr,
no traceback, and leaves every file the user had exactly as it was (no output folder appears either).

Then the output-folder rules one by one: ``--resume`` / ``--force`` never touch a folder gapmap did not write,
one run per folder (a live lock refuses, a dead one is taken over with a note), write errors are one line and
keep the checkpoint, warnings reach stderr under ``--quiet``. Through the CLI entry point in-process (the same
code as the ``gapmap`` command without a Python + JAX start-up per case).
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from conftest import gapmap_here
from gapmap import load_config
from gapmap._errors import InputError
from gapmap._outdir import LOCK, MANIFEST
from gapmap._run import run_mapping
from gapmap.simulate import simulate_survey




def snapshot(root: Path) -> dict:
    """Every file and folder under ``root`` with its content hash (folders: None)."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def _png(path: Path, w: int, h: int, seed: int = 0) -> None:
    img = np.random.default_rng(seed).integers(0, 255, (h, w), dtype=np.uint8)
    cv2.imwrite(str(path), img)


@pytest.fixture(scope="module")
def live_pid():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    yield proc.pid
    proc.kill()
    proc.wait()


@pytest.fixture(scope="module")
def dead_pid():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.fixture(scope="module")
def world(tmp_path_factory, jit_cache_dir, live_pid):
    """A user's disk: a survey, odd inputs, the user's own folders, a gapmap run stopped after 3 frames."""
    root = tmp_path_factory.mktemp("user")
    w = SimpleNamespace(root=root, jit=jit_cache_dir)
    simulate_survey(root / "sv", "tiny", seed=1, n_frames=8, image_size=(256, 192))
    w.images = root / "sv" / "images"
    w.truth = root / "sv" / "groundtruth.csv"
    (root / "empty").mkdir()
    (root / "notes.txt").write_text("not an image")
    (root / "docs").mkdir()
    (root / "docs" / "a.txt").write_text("a")
    (root / "docs" / "b.csv").write_text("1,2")
    (root / "corrupt").mkdir()
    for k, src in enumerate(sorted(w.images.iterdir())[:3]):
        (root / "corrupt" / src.name).write_bytes(src.read_bytes()[:200])
    (root / "zero").mkdir()
    (root / "zero" / "frame_0.png").write_bytes(b"")
    (root / "one_px").mkdir()
    for k in range(3):
        _png(root / "one_px" / f"f{k}.png", 1, 1, k)
    (root / "eight_px").mkdir()
    for k in range(3):
        _png(root / "eight_px" / f"f{k}.png", 8, 8, k)
    (root / "fake.mp4").write_text("this is not a video")
    (root / "afile").write_text("a file where a folder should be")
    mine = root / "mine"  # the defect 3: the user's own results, no gapmap run
    mine.mkdir()
    (mine / "trajectory.csv").write_text("frame,filename,s,theta,tx,ty\n0,a.png,1,0,0,0\n")
    (mine / "report.json").write_text('{"frames": 1, "note": "my own"}')
    (mine / "metrics.json").write_text('{"rmse": 1.5}')  # the user's own evaluation
    cfgs = root / "cfg"
    cfgs.mkdir()
    (cfgs / "bad.toml").write_text("[search\nsubset_size = 2\n")
    (cfgs / "nan.toml").write_text("[search]\noverlap_threshold = nan\n")
    (cfgs / "inf.toml").write_text("[matching]\nratio = inf\n")
    (cfgs / "section.toml").write_text("[nosuch]\nx = 1\n")
    (cfgs / "type.toml").write_text("[search]\nsubset_size = \"five\"\n")
    (cfgs / "binary.toml").write_bytes(b"\xff\xfe\x00\x01garbage")
    (cfgs / "array_of_tables.toml").write_text("[[search]]\nsubset_size = 2\n")
    (cfgs / "top_level.toml").write_text("subset_size = 2\n")
    (cfgs / "date.toml").write_text("[search]\nsubset_size = 1979-05-27\n")
    (cfgs / "mixed_list.toml").write_text('[search]\nomi_R_std = [1, "a", 2, 3]\n')
    (cfgs / "deep.toml").write_text("a = " + "[" * 2000 + "]" * 2000 + "\n")  # past Python's recursion limit
    (cfgs / "deep_tables.toml").write_text("[search]\nx = " + "{a = " * 2000 + "1" + "}" * 2000 + "\n")
    (cfgs / "seeds_text.toml").write_text('[sweep]\nseeds = ["a"]\n')
    (cfgs / "grid_number.toml").write_text("grid = 3\n")
    (cfgs / "points_number.toml").write_text("points = 3\n")
    (cfgs / "surveys_number.toml").write_text("[sweep]\nsurveys = [1]\n")
    w.video = root / "clip.avi"  # 12 frames of the survey, MJPG (every OpenCV build writes it)
    writer = cv2.VideoWriter(str(w.video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (256, 192))
    for src in sorted(w.images.iterdir())[:6] * 2:
        writer.write(cv2.imread(str(src)))
    writer.release()
    (root / "bad_cache").mkdir()
    (root / "bad_cache" / "matches.sqlite").write_bytes(b"SQLite format 3\x00" + bytes(200))  # a truncated db
    # a gapmap run of the default settings, stopped after 3 frames (what --resume continues)
    w.run = root / "gm"
    run_mapping(w.images, w.run, load_config(), stop_after=3)
    w.locked = root / "gm_locked"
    shutil.copytree(w.run, w.locked)
    (w.locked / LOCK).write_text(json.dumps({"pid": live_pid, "host": __import__("socket").gethostname(),
                                             "token": "x"}))
    w.other_input = root / "sv_copy"
    shutil.copytree(w.images, w.other_input)
    w.huge_pid = root / "gm_huge_pid"  # a lock holding a pid no process can have
    shutil.copytree(w.run, w.huge_pid)
    (w.huge_pid / LOCK).write_text(json.dumps({"pid": 10 ** 20, "host": __import__("socket").gethostname(),
                                               "token": "x"}))
    for k, report in enumerate(("[1, 2]", '{"image_size": "ab"}', '{"image_size": [1e400, 3]}',
                                '{"image_size": [true, 5]}')):  # report.json tampered with
        d = root / f"tampered{k}"
        shutil.copytree(w.run, d)
        (d / "report.json").write_text(report)
    return w


def _run(w, *extra):
    return ["run", w.images, "--out", w.root / "out", *extra]


def _set(item):
    return lambda w: _run(w, "--set", item)


def _sweep_file(name):
    return lambda w: ["sweep", "sim:tiny", "--out", w.root / "out", "--quiet", "--sweep-file", w.root / "cfg" / name]


CASES = {
    # ---- input
    "missing input": lambda w: ["run", w.root / "nowhere", "--out", w.root / "out"],
    "empty folder": lambda w: ["run", w.root / "empty", "--out", w.root / "out"],
    "text file": lambda w: ["run", w.root / "notes.txt", "--out", w.root / "out"],
    "folder of non-images": lambda w: ["run", w.root / "docs", "--out", w.root / "out"],
    "every frame corrupt": lambda w: ["run", w.root / "corrupt", "--out", w.root / "out"],
    "zero-byte frame": lambda w: ["run", w.root / "zero", "--out", w.root / "out"],
    "glob matching nothing": lambda w: ["run", str(w.root / "sv" / "*.jpg"), "--out", w.root / "out"],
    "1x1 frames": lambda w: ["run", w.root / "one_px", "--out", w.root / "out"],
    "8x8 frames": lambda w: ["run", w.root / "eight_px", "--out", w.root / "out"],
    "text file named .mp4": lambda w: ["run", w.root / "fake.mp4", "--out", w.root / "out"],
    "--every 0": lambda w: _run(w, "--every", "0"),
    "--every -2": lambda w: _run(w, "--every", "-2"),
    "--every abc": lambda w: _run(w, "--every", "abc"),
    "end before start": lambda w: _run(w, "--start", "5", "--end", "2"),
    "start beyond the end": lambda w: _run(w, "--start", "99"),
    "seconds on images": lambda w: _run(w, "--start", "2.5s"),
    "start not a number": lambda w: _run(w, "--start", "abc"),
    "negative start": lambda w: _run(w, "--start", "-3"),
    "start infs": lambda w: _run(w, "--start", "infs"),
    "end 1e400s": lambda w: _run(w, "--end", "1e400s"),
    "negative start time": lambda w: _run(w, "--start", "-2s"),
    "start 00:75": lambda w: _run(w, "--start", "00:75"),
    "fractional frame number": lambda w: _run(w, "--start", "2.5"),
    "clock time on images": lambda w: _run(w, "--start", "00:00:01"),
    "video --start infs": lambda w: ["run", w.video, "--out", w.root / "out", "--start", "infs"],
    "video --end 1e400s": lambda w: ["run", w.video, "--out", w.root / "out", "--end", "1e400s"],
    "video --start 1e300s": lambda w: ["run", w.video, "--out", w.root / "out", "--start", "1e300s"],
    "--seed abc": lambda w: _run(w, "--seed", "abc"),
    # ---- output folder
    "out is a file": lambda w: ["run", w.images, "--out", w.root / "afile"],
    "out under a file": lambda w: ["run", w.images, "--out", w.root / "afile" / "sub"],
    "out holds the user's files": lambda w: ["run", w.images, "--out", w.root / "mine"],
    "--resume into the user's folder": lambda w: ["run", w.images, "--out", w.root / "mine", "--resume"],
    "--force over the user's folder": lambda w: ["run", w.images, "--out", w.root / "mine", "--force"],
    "--resume into a folder of non-images": lambda w: ["run", w.images, "--out", w.root / "docs", "--resume"],
    "--resume and --force": lambda w: _run(w, "--resume", "--force"),
    "cache dir is a file": lambda w: _run(w, "--cache-dir", w.root / "afile"),  # fails after OUT is made: restored
    "out is the input folder": lambda w: ["run", w.images, "--out", w.images, "--force"],
    "--resume with other settings": lambda w: ["run", w.images, "--out", w.run, "--resume",
                                               "--set", "search.subset_size=2"],
    "--resume with another input": lambda w: ["run", w.other_input, "--out", w.run, "--resume"],
    "--resume with another seed": lambda w: ["run", w.images, "--out", w.run, "--resume", "--seed", "3"],
    "--resume with another frame range": lambda w: ["run", w.images, "--out", w.run, "--resume", "--every", "2"],
    "run into a stopped run": lambda w: ["run", w.images, "--out", w.run],
    "folder locked by a live run": lambda w: ["run", w.images, "--out", w.locked, "--resume"],
    "lock holding pid 10^20": lambda w: ["run", w.images, "--out", w.huge_pid, "--resume"],
    "truncated match cache": lambda w: _run(w, "--cache-dir", w.root / "bad_cache"),
    "--force on a locked folder": lambda w: ["run", w.images, "--out", w.locked, "--force"],
    "baseline --force over the user's folder": lambda w: ["baseline", "iti", w.images, "--out", w.root / "mine",
                                                          "--force"],
    "baseline into a stopped run": lambda w: ["baseline", "iti", w.images, "--out", w.run],
    # ---- settings
    "overlap_threshold nan": _set("search.overlap_threshold=nan"),
    "ratio inf": _set("matching.ratio=inf"),
    "ratio -inf": _set("matching.ratio=-inf"),
    "overflow to inf": _set("search.overlap_threshold=1e400"),
    "subset_size 1e9": _set("search.subset_size=1e9"),
    "capacity beyond memory": _set("filter.initial_capacity=60000"),
    "mosaic beyond memory": _set("mosaic.max_pixels=2000000000"),
    "negative ratio": _set("matching.ratio=-0.5"),
    "threshold above 1": _set("search.overlap_threshold=1.5"),
    "zero width": _set("frontend.process_width=0"),
    "negative features": _set("frontend.max_features=-5"),
    "unknown backend": _set("frontend.backend=nope"),
    "unknown solver": _set("correction.solver=newton"),
    "short std vector": _set("filter.virtual_std=[1, 2, 3]"),
    "negative std": _set("filter.virtual_std=[1, 2, 3, -4]"),
    "nan in a vector": _set("filter.generic_std=[nan, 1, 1, 1]"),
    "not a list": _set("filter.virtual_std=big"),
    "unknown key": _set("search.nope=1"),
    "unknown section": _set("nosuch.key=1"),
    "no section": _set("subset_size=3"),
    "no value": _set("search.subset_size"),
    "text for a number": _set("search.subset_size=abc"),
    "fraction for a count": _set("search.subset_size=2.5"),
    "maybe for a bool": _set("mosaic.blend=maybe"),
    "checkpoint every 0": _set("run.checkpoint_every=0"),
    "zero learning rate": _set("tune.learning_rate=0"),
    "config missing": lambda w: _run(w, "--config", w.root / "cfg" / "missing.toml"),
    "config invalid TOML": lambda w: _run(w, "--config", w.root / "cfg" / "bad.toml"),
    "config with nan": lambda w: _run(w, "--config", w.root / "cfg" / "nan.toml"),
    "config with inf": lambda w: _run(w, "--config", w.root / "cfg" / "inf.toml"),
    "config unknown section": lambda w: _run(w, "--config", w.root / "cfg" / "section.toml"),
    "config wrong type": lambda w: _run(w, "--config", w.root / "cfg" / "type.toml"),
    "config binary": lambda w: _run(w, "--config", w.root / "cfg" / "binary.toml"),
    "config is a folder": lambda w: _run(w, "--config", w.root / "cfg"),
    "config array of tables": lambda w: _run(w, "--config", w.root / "cfg" / "array_of_tables.toml"),
    "config key outside a section": lambda w: _run(w, "--config", w.root / "cfg" / "top_level.toml"),
    "config date for a count": lambda w: _run(w, "--config", w.root / "cfg" / "date.toml"),
    "config text in a vector": lambda w: _run(w, "--config", w.root / "cfg" / "mixed_list.toml"),
    "config nested 2000 deep": lambda w: _run(w, "--config", w.root / "cfg" / "deep.toml"),
    "config tables nested 2000 deep": lambda w: _run(w, "--config", w.root / "cfg" / "deep_tables.toml"),
    # ---- other commands
    "sweep unknown preset": lambda w: ["sweep", "sim:nosuch", "--out", w.root / "out", "--quiet"],
    "sweep one-frame survey": lambda w: ["sweep", "sim:tiny:1", "--out", w.root / "out", "--quiet"],
    "sweep into the user's folder": lambda w: ["sweep", "sim:tiny", "--out", w.root / "mine", "--quiet"],
    "sweep into a run folder": lambda w: ["sweep", "sim:tiny", "--out", w.run, "--quiet"],
    "tune into the user's folder": lambda w: ["tune", w.images, "--out", w.root / "mine"],
    "sweep bad grid": lambda w: ["sweep", "sim:tiny", "--out", w.root / "out", "--grid",
                                 "search.overlap_threshold=nan"],
    "sweep seeds as text": _sweep_file("seeds_text.toml"),
    "sweep grid = 3": _sweep_file("grid_number.toml"),
    "sweep points = 3": _sweep_file("points_number.toml"),
    "sweep surveys = [1]": _sweep_file("surveys_number.toml"),
    "sweep file nested 2000 deep": _sweep_file("deep.toml"),
    "baseline unknown method": lambda w: ["baseline", "nope", w.images, "--out", w.root / "out"],
    "eval without a run": lambda w: ["eval", w.root / "empty", "--truth", w.truth],
    "eval missing truth": lambda w: ["eval", w.run, "--truth", w.root / "missing.csv"],
    "eval over the user's metrics.json": lambda w: ["eval", w.root / "mine", "--truth", w.truth],
    "eval --aga over the user's metrics.json": lambda w: ["eval", w.root / "mine", "--aga", w.run],
    "eval of a report.json that is a list": lambda w: ["eval", w.root / "tampered0", "--truth", w.truth],
    "eval of image_size as text": lambda w: ["eval", w.root / "tampered1", "--truth", w.truth],
    "eval of an infinite image_size": lambda w: ["eval", w.root / "tampered2", "--truth", w.truth],
    "eval of image_size true": lambda w: ["eval", w.root / "tampered3", "--truth", w.truth],
    "simulate unknown preset": lambda w: ["simulate", w.root / "out", "--preset", "nosuch"],
    "simulate nan setting": lambda w: ["simulate", w.root / "out", "--set", "simulate.haze=nan"],
    "tune nan learning rate": lambda w: ["tune", w.images, "--out", w.root / "out", "--learning-rate", "nan"],
    "tune negative steps": lambda w: ["tune", w.images, "--out", w.root / "out", "--steps", "-3"],
    "tune missing input": lambda w: ["tune", w.root / "nowhere", "--out", w.root / "out"],
    "tune into a file": lambda w: ["tune", w.images, "--out", w.root / "afile"],
    "demo --force over the user's folder": lambda w: ["demo", "--out", w.root / "mine", "--force"],
    "unknown command": lambda w: ["mosaic", w.images],
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_exit_2_and_changes_nothing(case, world, capsys):
    before = snapshot(world.root)
    rc, _, err = gapmap_here(capsys, *CASES[case](world))
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2, (case, rc, err)
    assert len(lines) == 1 and lines[0].startswith("gapmap: "), (case, err)
    assert "Traceback" not in err
    assert snapshot(world.root) == before, f"{case}: the user's files changed"


def test_there_are_at_least_forty_cases():
    assert len(CASES) >= 40


def test_resume_in_the_users_folder_is_refused_with_the_reason(world, capsys):
    """Issue 12, defect 3: ``--resume`` passed the overwrite guard and replaced the user's two files."""
    _, _, err = gapmap_here(capsys, "run", world.images, "--out", world.root / "mine", "--resume")
    assert "holds no gapmap run" in err and "nothing in it was changed" in err
    _, _, err = gapmap_here(capsys, "run", world.images, "--out", world.root / "mine", "--force")
    assert "did not write" in err
    assert json.loads((world.root / "mine" / "report.json").read_text())["note"] == "my own"


def test_a_live_lock_names_its_process(world, live_pid, capsys):
    _, _, err = gapmap_here(capsys, "run", world.images, "--out", world.locked, "--resume")
    assert f"pid {live_pid}" in err and "in use" in err


def test_a_stale_lock_is_taken_over_with_a_note(world, dead_pid, tmp_path, capsys):
    out = tmp_path / "stale"
    shutil.copytree(world.run, out)
    (out / LOCK).write_text(json.dumps({"pid": dead_pid, "host": __import__("socket").gethostname(),
                                        "token": "t"}))
    rc, _, err = gapmap_here(capsys, "run", world.images, "--out", out, "--resume", "--quiet", "--no-pictures",
                             "--set", f"run.jit_cache_dir={world.jit}")
    assert rc == 0, err
    assert f"took over the stale lock of gapmap pid {dead_pid}" in err
    assert json.loads((out / "report.json").read_text())["complete"] is True
    assert not (out / LOCK).exists()  # released at the end


def test_force_removes_only_what_gapmap_wrote(world, tmp_path, capsys):
    out = tmp_path / "forced"
    shutil.copytree(world.run, out)
    (out / "my_notes.txt").write_text("keep me")
    rc, _, err = gapmap_here(capsys, "run", world.images, "--out", out, "--force", "--quiet", "--no-pictures",
                             "--set", f"run.jit_cache_dir={world.jit}")
    assert rc == 0, err
    assert (out / "my_notes.txt").read_text() == "keep me"
    assert json.loads((out / MANIFEST).read_text())["kind"] == "run"


def test_a_settings_error_leaves_no_folder_behind(world, capsys):
    """Issue 12, defect 5: a refused run left cache/matches.sqlite, so the corrected command was refused."""
    out = world.root / "fresh"
    rc, _, _ = gapmap_here(capsys, "run", world.images, "--out", out, "--set", "search.subset_size=1e9")
    assert rc == 2 and not out.exists()


def test_a_disk_full_write_is_one_line_and_keeps_the_checkpoint(world, tmp_path, capsys, monkeypatch):
    import gapmap._run as run_module

    out = tmp_path / "full"

    def full_disk(path, *a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    args = ("run", world.images, "--out", out, "--quiet", "--set", "run.checkpoint_every=2",
            "--set", f"run.jit_cache_dir={world.jit}")
    with monkeypatch.context() as m:
        m.setattr(run_module, "render_mosaic", full_disk)
        rc, _, err = gapmap_here(capsys, *args)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err
    assert lines[0] == f"gapmap: cannot write {out / 'mosaic.png'}: No space left on device"
    assert (out / "checkpoint" / "mapper.npz").is_file()  # what was mapped is kept
    rc, _, err = gapmap_here(capsys, *args, "--resume")
    assert rc == 0, err
    assert json.loads((out / "report.json").read_text())["complete"] is True and (out / "mosaic.png").is_file()


def test_warnings_reach_stderr_with_quiet(world, tmp_path, capsys):
    """Issue 12, defect 6: frames skipped for their size were only in the summary, not at all with --quiet."""
    images = tmp_path / "mixed"
    shutil.copytree(world.images, images)
    odd = sorted(images.iterdir())[3]
    cv2.imwrite(str(odd), cv2.resize(cv2.imread(str(odd)), (200, 150)))
    broken = sorted(images.iterdir())[5]
    broken.write_bytes(broken.read_bytes()[:100])
    rc, _, err = gapmap_here(capsys, "run", images, "--out", tmp_path / "o", "--quiet", "--no-pictures",
                             "--set", f"run.jit_cache_dir={world.jit}")
    assert rc == 0, err
    assert f"gapmap: warning: skipped frame {odd.name}: size 200x150 differs" in err
    assert f"gapmap: warning: skipped frame {broken.name}" in err
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["complete"] is True and rep["frames"] == 6 and len(rep["skipped_frames"]) == 2


def test_small_frames_get_a_warning(tmp_path, capsys):
    from gapmap._run import check_frame_size

    check_frame_size(SimpleNamespace(image_size=(48, 40)))
    assert "48x40 px are very small" in capsys.readouterr().err


def test_resume_refuses_an_input_whose_files_changed(world, tmp_path, capsys):
    """Same folder, same names, one frame rewritten: the checkpoint's frames are not this input's."""
    images = tmp_path / "imgs"
    shutil.copytree(world.images, images)
    out = tmp_path / "r"
    run_mapping(images, out, load_config(sets=[f"run.jit_cache_dir={world.jit}"]), stop_after=2)
    frame = sorted(images.iterdir())[1]
    cv2.imwrite(str(frame), cv2.imread(str(frame)), [cv2.IMWRITE_PNG_COMPRESSION, 0])  # same pixels, new file
    before = snapshot(out)
    rc, _, err = gapmap_here(capsys, "run", images, "--out", out, "--resume", "--quiet")
    assert rc == 2 and "another input or other settings" in err
    assert snapshot(out) == before


def test_resume_of_a_run_from_before_manifests_is_refused_without_opening_its_checkpoint(world, tmp_path, capsys):
    out = tmp_path / "legacy"
    shutil.copytree(world.run, out)
    (out / MANIFEST).unlink()  # as a gapmap from before manifests left it: a pickled checkpoint
    (out / "checkpoint" / "mapper.npz").unlink()
    (out / "checkpoint" / "mapper.pkl").write_bytes(b"\x80\x05not opened")
    before = snapshot(out)
    rc, _, err = gapmap_here(capsys, "run", world.images, "--out", out, "--resume")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "older gapmap" in err and "--force" in err
    assert snapshot(out) == before


def test_a_survey_too_long_for_memory_is_refused_before_mapping(world, tmp_path, capsys, monkeypatch):
    """2049 frames need a 4096-frame filter: 2 x 16384^2 x 8 B = 4 GiB, refused on a (pretended) 4 GiB machine."""
    import os

    import gapmap._survey_checks as survey_checks
    from gapmap._run import check_survey_memory

    frame = sorted(world.images.iterdir())[0]
    images = tmp_path / "long"
    images.mkdir()
    for k in range(2049):
        os.link(frame, images / f"f{k:05d}.png")
    monkeypatch.setattr(survey_checks, "physical_memory", lambda: 4 << 30)
    rc, _, err = gapmap_here(capsys, "run", images, "--out", tmp_path / "o", "--set", "filter.backend=dense_ekf")
    assert rc == 2 and err.startswith("gapmap: 2049 frames need about 4.4 GiB (4.0 GiB for the filter)")
    assert not (tmp_path / "o").exists()
    dense = load_config(sets=["filter.backend=dense_ekf"])
    check_survey_memory(2048, dense, memory=4 << 30)  # 2048 fit: 1 GiB + 0.35 GiB


def test_a_dive_is_sized_for_the_back_end_that_maps_it():
    """``filter.backend = "auto"`` maps a 10,000-frame dive with the active-set EKF (bounded covariance): it fits a
    24 GiB machine (the dense factor alone would need 64 GiB); an hour of 30 fps video, every frame a state, not."""
    from gapmap._run import check_survey_memory

    cfg = load_config()
    check_survey_memory(10_000, cfg, memory=24 << 30)
    with pytest.raises(InputError, match="^108000 frames need about 18.6 GiB"):
        check_survey_memory(108_000, cfg, memory=16 << 30)
    with pytest.raises(InputError, match="^10000 frames need about 65.7 GiB .64.0 GiB for the filter"):
        check_survey_memory(10_000, load_config(sets=["filter.backend=dense_ekf"]), memory=24 << 30)


def test_two_runs_into_one_folder_at_once_one_is_refused(world, tmp_path, capsys):
    """Issue 12, defect 5: two ``--force`` runs into the same ``--out`` both exited 0 (last writer won). Another
    process opens the folder as ``gapmap run`` does (`OutputFolder`) and holds it; this run is refused."""
    from conftest import REPO

    out = tmp_path / "shared"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from gapmap._outdir import OutputFolder; "
         f"f = OutputFolder({str(out)!r}, 'run', {{}}, []); print('held', flush=True); sys.stdin.read(); f.release()"],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        rc, _, err = gapmap_here(capsys, "run", world.images, "--out", out, "--quiet", "--force")
        assert rc == 2 and f"in use by gapmap run pid {holder.pid}" in err
    finally:
        holder.communicate(input="", timeout=60)
    assert holder.returncode == 0 and not (out / LOCK).exists()
    rc, _, err = gapmap_here(capsys, "run", world.images, "--out", out, "--quiet", "--force", "--no-pictures",
                             "--set", f"run.jit_cache_dir={world.jit}")
    assert rc == 0, err  # released: the folder is free again


def test_a_permission_error_in_a_background_checkpoint_is_one_line_and_keeps_the_last_one(world, tmp_path, capsys,
                                                                                        monkeypatch):
    import gapmap._run_progress as run_module  # where the background checkpoint is written

    out = tmp_path / "perm"
    original = run_module.write_checkpoint
    calls = {"n": 0}

    def second_fails(path, obj, *log):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint, written by the background thread
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return original(path, obj, *log)

    args = ("run", world.images, "--out", out, "--quiet", "--no-pictures", "--set", "run.checkpoint_every=2",
            "--set", "run.checkpoint_share=1", "--set", f"run.jit_cache_dir={world.jit}")
    with monkeypatch.context() as m:
        m.setattr(run_module, "write_checkpoint", second_fails)
        rc, _, err = gapmap_here(capsys, *args)
    assert rc == 2 and err.strip().splitlines() == [
        f"gapmap: cannot write {out / 'checkpoint' / 'mapper.npz'}: Permission denied"]
    assert (out / "checkpoint" / "mapper.npz").is_file()  # the first checkpoint is kept
    rc, _, err = gapmap_here(capsys, *args, "--resume")
    assert rc == 0, err
    assert json.loads((out / "report.json").read_text())["frames"] == 8
