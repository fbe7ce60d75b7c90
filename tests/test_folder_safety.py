"""Nothing outside the output folder is touched and nothing of a previous run or of the user's is lost
(gapmap/_outdir.py): symbolic links in a survey or run folder, ``--force`` that fails after it started, a full
disk, a user's file named like a tile. Runs are in-process (`gapmap._cli.main`) on an 8-frame survey."""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
from pathlib import Path

import pytest

from conftest import gapmap_here
from gapmap._cli import main as cli_main
from gapmap._outdir import ASIDE, MANIFEST
from gapmap.simulate import simulate_survey




def snapshot(root: Path) -> dict:
    """Every file, folder and link under ``root`` with its content hash."""
    return {str(p.relative_to(root)): ("link", str(p.readlink())) if p.is_symlink()
            else hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
            for p in sorted(root.rglob("*"))}


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def world(tmp_path_factory, jit_cache_dir):
    """An 8-frame survey and a complete run of it (with pictures)."""
    root = tmp_path_factory.mktemp("safety")
    simulate_survey(root / "sv", "tiny", seed=1, n_frames=8, image_size=(256, 192))
    images, run = root / "sv" / "images", root / "run"
    rc = cli_main(["run", str(images), "--out", str(run), "--quiet", "--set", f"run.jit_cache_dir={jit_cache_dir}"])
    assert rc == 0
    return root, images, run, jit_cache_dir


def _run_args(world, out, *extra):
    _, images, _, jit = world
    return ("run", images, "--out", out, "--quiet", "--set", f"run.jit_cache_dir={jit}", *extra)


def test_simulate_force_never_deletes_frames_behind_a_linked_images_folder(tmp_path, capsys):
    survey, outside = tmp_path / "S", tmp_path / "my_frames"
    simulate_survey(survey, "tiny", seed=0, n_frames=3, image_size=(64, 48))
    shutil.move(survey / "images", outside)  # the user's frames, elsewhere, and S/images a link to them
    (survey / "images").symlink_to(outside, target_is_directory=True)
    before, survey_before = snapshot(outside), snapshot(survey)
    rc, _, err = gapmap_here(capsys, "simulate", survey, "--force", "--preset", "tiny", "--frames", "3",
                          "--size", "64x48")
    assert rc == 2 and "is a symbolic link" in one_line(err)
    assert snapshot(outside) == before and snapshot(survey) == survey_before


def test_run_force_never_writes_a_checkpoint_through_a_link(world, tmp_path, capsys):
    out, outside = tmp_path / "out", tmp_path / "elsewhere"
    shutil.copytree(world[2], out)
    shutil.move(out / "checkpoint", outside)
    (out / "checkpoint").symlink_to(outside, target_is_directory=True)
    before, out_before = snapshot(outside), snapshot(out)
    rc, _, err = gapmap_here(capsys, *_run_args(world, out, "--force", "--no-pictures"))
    assert rc == 2 and one_line(err) == (f"gapmap: {out / 'checkpoint'} is a symbolic link: gapmap never writes or "
                                         "deletes through one; remove it or choose another output folder "
                                         "(nothing was changed)")
    assert snapshot(outside) == before and snapshot(out) == out_before


def test_force_with_a_bad_cache_dir_keeps_the_complete_run_byte_identical(world, tmp_path, capsys):
    out, afile = tmp_path / "out", tmp_path / "afile"
    shutil.copytree(world[2], out)
    afile.write_text("a file where the cache folder should be")
    before = snapshot(out)
    assert {"trajectory.csv", "pairs.csv", "report.json", "mosaic.png", "checkpoint/mapper.npz"} <= set(before)
    rc, _, err = gapmap_here(capsys, *_run_args(world, out, "--force", "--cache-dir", afile))
    assert rc == 2 and one_line(err).startswith("gapmap: ")
    assert snapshot(out) == before and not (out / ASIDE).exists()


def test_a_full_disk_keeps_the_users_note_and_says_why(world, tmp_path, capsys, monkeypatch):
    import gapmap._run as run_module

    out = tmp_path / "full"

    def full_disk(path, *a, **kw):
        (out / "note.txt").write_text("the user's note, put there during the run")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(run_module, "render_mosaic", full_disk)
    rc, _, err = gapmap_here(capsys, *_run_args(world, out, "--set", "run.checkpoint_every=1000"))
    assert rc == 2 and one_line(err) == f"gapmap: cannot write {out / 'mosaic.png'}: No space left on device"
    assert sorted(p.name for p in out.iterdir()) == ["note.txt"]  # nothing of the run's, the note kept


def test_force_keeps_a_users_file_under_mosaic_files_of_a_run_without_tiles(world, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(world[2], out)
    assert not (out / "mosaic_files").exists()  # this run wrote no tiles...
    assert "mosaic_files" not in json.loads((out / MANIFEST).read_text())["files"]  # ...and says so
    tile = out / "mosaic_files" / "0" / "0_0.png"
    tile.parent.mkdir(parents=True)
    tile.write_bytes(b"the user's picture")
    rc, _, err = gapmap_here(capsys, *_run_args(world, out, "--force", "--no-pictures"))
    assert rc == 0, err
    assert tile.read_bytes() == b"the user's picture"
    assert not (out / ASIDE).exists() and json.loads((out / "report.json").read_text())["complete"] is True
