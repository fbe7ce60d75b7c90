"""Sweeps: grid expansion, task keys, resume without recomputation, a Dask LocalCluster run, the CLI."""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
import pytest

import gapmap
from gapmap._sweep import (SweepSpec, expand_grid, load_sweep_file, make_tasks, parse_grid_items, run_sweep,
                           task_key)



def counting_evaluate(task, out_dir):
    """A cheap, deterministic stand-in for the mapper: records each call in a file, returns metrics."""
    log = Path(out_dir) / "calls.txt"
    with open(log, "a") as f:
        f.write(task.key + "\n")
    thr = task.config["search"]["overlap_threshold"]
    n = task.config["search"]["subset_size"]
    return {"centre_error_mean": float(thr * 10 + n + task.seed), "successfully_matched_pairs": int(10 * n),
            "unsuccessful_attempts": int(n), "corrections": 1, "runtime_s": 0.01}


def failing_evaluate(task, out_dir):
    if task.config["search"]["subset_size"] == 3:
        raise ValueError("boom")
    return counting_evaluate(task, out_dir)


def _calls(out):
    p = Path(out) / "calls.txt"
    return p.read_text().split() if p.is_file() else []


def test_grid_items_and_expansion():
    grid = parse_grid_items(["search.overlap_threshold=0.7,0.8,0.9", "search.subset_size=1,3",
                             "filter.virtual_std=[0.3,0.5,300,300],[0.1,0.1,100,100]"])
    assert grid["search.overlap_threshold"] == [0.7, 0.8, 0.9]
    assert grid["filter.virtual_std"] == [[0.3, 0.5, 300, 300], [0.1, 0.1, 100, 100]]
    pts = expand_grid(grid)
    assert len(pts) == 3 * 2 * 2
    assert pts[0] == {"search.overlap_threshold": 0.7, "search.subset_size": 1,
                      "filter.virtual_std": [0.3, 0.5, 300, 300]}
    assert expand_grid({}) == [{}]
    with pytest.raises(gapmap.ConfigError):
        parse_grid_items(["overlap=0.7"])
    with pytest.raises(gapmap.ConfigError):  # unknown key: caught before any work
        make_tasks(gapmap.default_config(), SweepSpec(points=[{"search.nope": 1}], surveys=["sim:tiny"]))
    with pytest.raises(gapmap.ConfigError):  # wrong type
        make_tasks(gapmap.default_config(), SweepSpec(points=[{"search.subset_size": 1.5}], surveys=["sim:tiny"]))


def test_task_keys_depend_on_config_survey_seed():
    cfg = gapmap.default_config()
    spec = SweepSpec(points=expand_grid({"search.subset_size": [1, 3]}), surveys=["sim:tiny", "sim:dense"],
                     seeds=[0, 1])
    tasks = make_tasks(cfg, spec)
    assert len(tasks) == 8 and len({t.key for t in tasks}) == 8
    again = make_tasks(gapmap.default_config(), spec)
    assert [t.key for t in tasks] == [t.key for t in again]  # stable across processes/calls
    assert task_key(cfg, "sim:tiny", 0) != task_key(cfg, "sim:tiny", 1)
    assert tasks[0].config["search"]["subset_size"] == 1 and tasks[1].config["search"]["subset_size"] == 3


def test_a_replaced_survey_with_the_same_names_and_sizes_is_a_new_task(tmp_path):
    from gapmap._sweep import survey_identity

    folder = tmp_path / "survey"
    (folder / "images").mkdir(parents=True)
    for k in range(3):
        (folder / "images" / f"f{k}.png").write_bytes(bytes([k]) * 100)
    video = tmp_path / "dive.mp4"
    video.write_bytes(b"a" * 1000)
    ids = survey_identity(str(folder)), survey_identity(str(video))
    assert ids == (survey_identity(str(folder)), survey_identity(str(video)))  # stable
    (folder / "images" / "f1.png").write_bytes(bytes([9]) * 100)  # same name, same size, other pixels
    video.write_bytes(b"b" * 1000)
    assert survey_identity(str(folder)) != ids[0] and survey_identity(str(video)) != ids[1]
    (folder / "images" / "f1.png").rename(folder / "images" / "f7.png")  # a renamed frame is another survey too
    assert survey_identity(str(folder)) not in ids


def test_sweep_file(tmp_path):
    f = tmp_path / "sweep.toml"
    f.write_text('[sweep]\nsurveys = ["sim:tiny"]\nseeds = [0, 2]\n[grid]\n"search.overlap_threshold" = [0.8, 0.9]\n'
                 '"search.subset_size" = [1, 5]\n[[points]]\n"search.subset_size" = 2\n')
    spec = load_sweep_file(f)
    assert spec.surveys == ["sim:tiny"] and spec.seeds == [0, 2]
    assert len(spec.points) == 5 and spec.points[-1] == {"search.subset_size": 2}
    (tmp_path / "bad.toml").write_text("[sweep\n")
    with pytest.raises(gapmap.ConfigError):
        load_sweep_file(tmp_path / "bad.toml")


def test_serial_sweep_resume_never_recomputes(tmp_path):
    cfg = gapmap.default_config()
    spec = SweepSpec(points=expand_grid({"search.overlap_threshold": [0.8, 0.9], "search.subset_size": [1, 3]}),
                     surveys=["sim:tiny"], seeds=[0, 1])
    tasks = make_tasks(cfg, spec)
    first = run_sweep(tasks[:5], tmp_path, workers=1, evaluate=counting_evaluate, plots=False)
    assert first.computed == 5 and first.reused == 0 and len(_calls(tmp_path)) == 5
    second = run_sweep(tasks, tmp_path, workers=1, evaluate=counting_evaluate)
    assert second.computed == 3 and second.reused == 5
    assert sorted(_calls(tmp_path)) == sorted(t.key for t in tasks)  # each task evaluated exactly once
    third = run_sweep(tasks, tmp_path, workers=1, evaluate=counting_evaluate)
    assert third.computed == 0 and len(_calls(tmp_path)) == 8
    df = pd.read_csv(tmp_path / "results.csv")
    assert len(df) == 8 and set(df["status"]) == {"ok"}
    for col in ("search.overlap_threshold", "search.subset_size", "seed", "survey", "centre_error_mean",
                "transfer_error_mean", "mosaic_error_max", "successfully_matched_pairs", "unsuccessful_attempts",
                "corrections", "runtime_s", "wall_s"):
        assert col in df.columns
    row = df[(df["search.subset_size"] == 3) & (df["search.overlap_threshold"] == 0.8) & (df["seed"] == 1)]
    assert row["centre_error_mean"].item() == pytest.approx(0.8 * 10 + 3 + 1)
    assert any(p.name.startswith("centre_error_mean_vs_search_subset_size") for p in (tmp_path / "plots").iterdir())


def test_failures_are_rows_and_are_retried(tmp_path):
    tasks = make_tasks(gapmap.default_config(),
                       SweepSpec(points=expand_grid({"search.subset_size": [1, 3]}), surveys=["sim:tiny"]))
    res = run_sweep(tasks, tmp_path, workers=1, evaluate=failing_evaluate, plots=False)
    assert res.failed == 1
    df = pd.read_csv(tmp_path / "results.csv")
    assert "boom" in df.loc[df["search.subset_size"] == 3, "error"].item()
    res = run_sweep(tasks, tmp_path, workers=1, evaluate=counting_evaluate, plots=False)
    assert res.computed == 1 and res.reused == 1 and res.failed == 0


def test_dask_local_cluster_matches_serial(tmp_path):
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import the test module
    tasks = make_tasks(gapmap.default_config(),
                       SweepSpec(points=expand_grid({"search.overlap_threshold": [0.7, 0.9],
                                                     "search.subset_size": [1, 5]}), surveys=["sim:tiny"]))
    par = run_sweep(tasks, tmp_path / "par", workers=2, evaluate=counting_evaluate, plots=False)
    ser = run_sweep(tasks, tmp_path / "ser", workers=1, evaluate=counting_evaluate, plots=False)
    assert par.computed == 4 and par.workers == 2 and par.failed == 0
    assert ser.computed == 4 and ser.failed == 0
    a = pd.read_csv(tmp_path / "par" / "results.csv").drop(columns=["wall_s"])
    b = pd.read_csv(tmp_path / "ser" / "results.csv").drop(columns=["wall_s"])
    pd.testing.assert_frame_equal(a, b)
    # Resumed on the cluster path: nothing is submitted again.
    again = run_sweep(tasks, tmp_path / "par", workers=2, evaluate=counting_evaluate, plots=False)
    assert again.computed == 0 and len(_calls(tmp_path / "par")) == 4


def test_sweep_cli_errors_are_one_line(tmp_path, capsys):
    from gapmap._cli import main as cli

    for argv in (["sweep", "sim:tiny", "--out", str(tmp_path), "--grid", "search.nope=1,2"],
                 ["sweep", str(tmp_path / "missing"), "--out", str(tmp_path), "--grid", "search.subset_size=1"],
                 ["sweep", "sim:tiny:x", "--out", str(tmp_path)],
                 ["sweep", "--out", str(tmp_path)]):
        capsys.readouterr()
        assert cli(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gapmap:"), (argv, err)
