"""Output-folder rules (gapmap/_outdir.py) on their own, without a mapping run: refusals change nothing, one
run per folder, stale locks, ``--force`` limited to what the manifest names, legacy folders, restore."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from gapmap import InputError
from gapmap._outdir import ASIDE, LOCK, MANIFEST, OutputFolder

FILES = ["trajectory.csv", "report.json", "checkpoint/mapper.pkl"]


def _open(path, files=FILES, **kw):
    return OutputFolder(path, "run", {"input": "x"}, files, **kw)


def test_a_second_run_into_a_held_folder_is_refused(tmp_path):
    first = _open(tmp_path / "o")
    with pytest.raises(InputError, match=f"in use by gapmap run pid {os.getpid()}"):
        _open(tmp_path / "o", force=True)
    first.release()
    assert not (tmp_path / "o" / LOCK).exists()
    _open(tmp_path / "o", resume=True).release()  # released: the folder can be continued


def test_a_lock_left_by_this_process_but_not_held_is_stale(tmp_path, capsys):
    out = tmp_path / "o"
    _open(out).release()
    (out / LOCK).write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "token": "gone"}))
    _open(out, resume=True).release()
    assert "took over the stale lock" in capsys.readouterr().err


def test_a_lock_from_another_host_is_not_guessed_at(tmp_path):
    out = tmp_path / "o"
    _open(out).release()
    (out / LOCK).write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "token": "t"}))
    with pytest.raises(InputError, match="locked by gapmap pid 1 on elsewhere.example"):
        _open(out, resume=True)
    assert (out / LOCK).exists()


def test_force_removes_only_the_manifests_files(tmp_path):
    out = tmp_path / "o"
    _open(out).release()
    (out / "checkpoint").mkdir()
    for name in (*FILES, "mine.txt"):
        (out / name).write_text("x")
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["files"] = [*FILES, "../outside.txt"]  # a doctored manifest is not followed out of the folder
    (out / MANIFEST).write_text(json.dumps(manifest))
    (tmp_path / "outside.txt").write_text("keep")
    _open(out, force=True).release()
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint", "gapmap-run.json", "mine.txt"]
    assert (tmp_path / "outside.txt").read_text() == "keep"


def test_a_folder_from_before_manifests_is_still_gapmaps(tmp_path):
    out = tmp_path / "old"
    (out / "checkpoint").mkdir(parents=True)
    (out / "checkpoint" / "mapper.pkl").write_bytes(b"x")
    _open(out, force=True).release()  # a gapmap checkpoint: gapmap wrote this folder
    old_baseline = tmp_path / "old_iti"
    old_baseline.mkdir()
    (old_baseline / "report.json").write_text(json.dumps({"method": "iti", "skipped_frames": [],
                                                          "successfully_matched_pairs": 3}))
    with pytest.raises(InputError, match="holds no checkpoint"):  # a legacy baseline has nothing to continue
        OutputFolder(old_baseline, "run", {}, FILES, resume=True)
    OutputFolder(old_baseline, "baseline:iti", {}, FILES, force=True).release()


def test_resume_into_another_kind_of_run_is_refused(tmp_path):
    OutputFolder(tmp_path / "b", "baseline:iti", {}, FILES).release()
    before = sorted(os.listdir(tmp_path / "b"))
    with pytest.raises(InputError, match="holds a baseline iti run, not an online-mapping run"):
        _open(tmp_path / "b", resume=True)
    assert sorted(os.listdir(tmp_path / "b")) == before


def test_restore_puts_a_fresh_folder_back(tmp_path):
    f = _open(tmp_path / "new", keep=("cache",))
    (tmp_path / "new" / "cache").mkdir()
    (tmp_path / "new" / "checkpoint").mkdir()
    (tmp_path / "new" / "checkpoint" / ".mapper.pkl.tmp123").write_text("x")  # a write cut short
    f.restore()
    assert not (tmp_path / "new").exists()
    (tmp_path / "empty").mkdir()
    f = _open(tmp_path / "empty")
    (tmp_path / "empty" / "trajectory.csv").write_text("x")
    f.restore()
    assert (tmp_path / "empty").is_dir() and not any((tmp_path / "empty").iterdir())


def test_restore_removes_only_what_the_run_wrote(tmp_path):
    """A note the user put in the folder while the run went on stays (and so does the folder)."""
    out = tmp_path / "new"
    f = _open(out)
    (out / "report.json").write_text("x")
    (out / "note.txt").write_text("mine")
    f.restore()
    assert sorted(os.listdir(out)) == ["note.txt"]


def test_a_refused_lock_never_removes_the_folder_of_the_run_that_holds_it(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "o"
        _open(out).release()
        (out / "data.csv").write_text("theirs")
        (out / LOCK).write_text(json.dumps({"pid": proc.pid, "host": socket.gethostname(), "token": "t"}))
        with pytest.raises(InputError, match="in use"):
            _open(out, force=True)
        assert (out / "data.csv").read_text() == "theirs" and (out / LOCK).exists()
    finally:
        proc.kill()
        proc.wait()


def test_a_lock_being_written_means_in_use_an_old_empty_one_is_stale(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / LOCK).write_text("")  # another run between creating its lock and writing it
    with pytest.raises(InputError, match="in use by another gapmap run"):
        _open(out)
    old = 1_000_000_000
    os.utime(out / LOCK, (old, old))  # ...or a run killed right there, long ago
    _open(out).release()
    assert "took over the stale lock" in capsys.readouterr().err


def test_a_folder_holding_only_a_stale_lock_is_empty(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / LOCK).write_text(json.dumps({"pid": 0, "host": socket.gethostname(), "token": "t"}))
    f = _open(out)  # not "not empty": a run killed as it started left only its lock
    assert f.fresh
    f.release()


def test_a_live_lock_is_named_before_anything_else(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "o"
        out.mkdir()  # a run that has just taken its lock: no manifest yet
        (out / LOCK).write_text(json.dumps({"pid": proc.pid, "host": socket.gethostname(), "token": "t"}))
        for kw in ({}, {"force": True}, {"resume": True}):
            with pytest.raises(InputError, match=f"in use by gapmap run pid {proc.pid}"):
                _open(out, **kw)
    finally:
        proc.kill()
        proc.wait()


def test_command_folders_take_only_their_own_kind(tmp_path):
    from gapmap._outdir import command_folder

    command_folder(tmp_path / "sw", "sweep").release()  # absent: made, with a manifest
    command_folder(tmp_path / "sw", "sweep").release()  # re-running the same command: its own folder
    with pytest.raises(InputError, match="holds no gapmap tune"):
        command_folder(tmp_path / "sw", "tune")
    old = tmp_path / "old_sweep"
    (old / "runs").mkdir(parents=True)
    (old / "results.csv").write_text("status\n")
    command_folder(old, "sweep", legacy=("results.csv", "runs")).release()  # from before manifests
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "results.csv").write_text("my table")
    with pytest.raises(InputError, match="holds no gapmap sweep"):
        command_folder(mine, "sweep", legacy=("results.csv", "runs"))
    assert sorted(os.listdir(mine)) == ["results.csv"]


def test_write_errors_are_one_line_naming_the_file(tmp_path):
    import errno

    from gapmap import GapmapError
    from gapmap._outdir import writing

    with pytest.raises(GapmapError, match=r"^cannot write .*/o/mosaic\.png: No space left on device$"):
        with writing(str(tmp_path / "o")):
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "o" / "mosaic.png"))
    with pytest.raises(GapmapError, match=r"^cannot read or write /media/x\.mp4: Input/output error$"):
        with writing(str(tmp_path / "o")):
            raise OSError(errno.EIO, "Input/output error", "/media/x.mp4")


def test_force_removes_a_tile_pyramid_it_wrote_but_not_a_folder_with_a_users_file(tmp_path):
    """``mosaic_files/`` (Deep Zoom tiles) is a folder: --force removes it (a re-run without tiles left stale
    ones behind), unless something other than tiles is in it."""
    for extra, kept in ((None, False), ("notes.txt", True)):
        out = tmp_path / f"o{kept}"
        _open(out, files=[*FILES, "mosaic_files"]).release()
        for level in ("0", "1"):
            (out / "mosaic_files" / level).mkdir(parents=True)
            (out / "mosaic_files" / level / "0_0.jpg").write_bytes(b"x")
        if extra:
            (out / "mosaic_files" / "1" / extra).write_text("mine")
        _open(out, force=True, files=[*FILES, "mosaic_files"]).release()
        assert (out / "mosaic_files").exists() is kept


def test_force_moves_the_previous_run_aside_and_restore_puts_it_back(tmp_path):
    out = tmp_path / "o"
    _open(out).release()
    (out / "checkpoint").mkdir()
    for name in FILES:
        (out / name).write_text(f"old {name}")
    manifest = (out / MANIFEST).read_bytes()
    f = _open(out, force=True, claims=True)
    assert not (out / "report.json").exists()  # aside, not deleted
    f.claim("report.json")
    (out / "report.json").write_text("new, half written")
    f.restore()  # the new run failed before its first checkpoint
    assert all((out / name).read_text() == f"old {name}" for name in FILES)
    assert (out / MANIFEST).read_bytes() == manifest and not (out / ASIDE).exists()


def test_a_force_run_killed_before_its_checkpoint_gets_the_previous_run_back(tmp_path, capsys):
    from gapmap._outdir import _HELD

    out = tmp_path / "o"
    _open(out).release()
    (out / "report.json").write_text("old")
    f = _open(out, force=True, claims=True)
    _HELD.discard(f._token)  # the process is gone: its lock is stale, its ASIDE still there
    _open(out, resume=True).release()
    assert (out / "report.json").read_text() == "old" and not (out / ASIDE).exists()
    assert "put back" in capsys.readouterr().err


def test_a_manifest_lists_only_what_the_run_claimed_and_wrote(tmp_path):
    out = tmp_path / "o"
    f = _open(out, files=[*FILES, "mosaic_files"], claims=True)
    f.claim("report.json", "mosaic_files")
    (out / "report.json").write_text("x")
    f.settle()  # no tiles were written after all
    f.release()
    assert json.loads((out / MANIFEST).read_text())["files"] == ["report.json"]


def test_a_symlink_on_a_gapmap_path_is_refused_and_nothing_changes(tmp_path):
    out, elsewhere = tmp_path / "o", tmp_path / "elsewhere"
    _open(out).release()
    elsewhere.mkdir()
    (elsewhere / "mapper.pkl").write_text("theirs")
    (out / "checkpoint").symlink_to(elsewhere, target_is_directory=True)
    before = sorted(os.listdir(out))
    for kw in ({"force": True}, {"resume": True}):
        with pytest.raises(InputError, match=r"checkpoint is a symbolic link: gapmap never writes or deletes"):
            _open(out, **kw)
    assert sorted(os.listdir(out)) == before and (elsewhere / "mapper.pkl").read_text() == "theirs"


def test_a_write_error_without_errno_says_why(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from gapmap import GapmapError
    from gapmap._outdir import writing

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(100, 100, 0))
    (tmp_path / "o").mkdir()
    with pytest.raises(GapmapError, match=r"^cannot write .*/o/mosaic\.png: No space left on device$"):
        with writing(str(tmp_path / "o")):
            raise OSError(f"cannot write {tmp_path / 'o' / 'mosaic.png'}")  # cv2.imwrite gives no reason
