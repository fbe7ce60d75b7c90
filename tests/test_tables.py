"""CSV / JSON tables of INTERFACE.md: exact round trips and clear errors for malformed files."""

import numpy as np
import pytest

import gapmap
from gapmap.io import (
    read_json,
    read_pairs,
    read_table,
    read_trajectory,
    write_json,
    write_pairs,
    write_table,
    write_trajectory,
)


def test_trajectory_round_trip_is_exact(tmp_path, rng):
    params = np.column_stack([rng.uniform(0.5, 2, 7), rng.uniform(-np.pi, np.pi, 7), rng.normal(0, 1e3, (7, 2))])
    names = [f"img_{k}.jpg" for k in range(7)]
    extra = {"std_tx": rng.uniform(0, 5, 7), "component": np.arange(7) % 2, "note": ["a", "b,c"] + ["x"] * 5}
    write_trajectory(tmp_path / "t.csv", names, params, extra)
    header = (tmp_path / "t.csv").read_text().splitlines()[0]
    assert header == "frame,filename,s,theta,tx,ty,std_tx,component,note"
    n2, p2, e2 = read_trajectory(tmp_path / "t.csv")
    assert n2 == names and np.array_equal(p2, params)  # bit-exact floats
    assert np.array_equal(e2["std_tx"], extra["std_tx"]) and e2["component"].dtype == np.int64
    assert e2["note"].tolist() == extra["note"] and e2["frame"].tolist() == list(range(7))
    assert list(tmp_path.iterdir()) == [tmp_path / "t.csv"]  # atomic write leaves no temporary file


def test_trajectory_rows_sorted_by_frame(tmp_path):
    (tmp_path / "g.csv").write_text("frame,filename,s,theta,tx,ty\n1,b.png,1,0,5,6\n0,a.png,1,0,0,0\n")
    names, params, extra = read_trajectory(tmp_path / "g.csv")
    assert names == ["a.png", "b.png"] and params[1].tolist() == [1, 0, 5, 6]


@pytest.mark.parametrize("text, match", [
    ("", "is empty"),
    ("frame,filename,s,theta,tx\n0,a,1,0,0\n", "lacks column"),
    ("frame,filename,s,theta,tx,ty\n", "no frames"),
    ("frame,filename,s,theta,tx,ty\n0,a,1,0,zero,0\n", "line 2: column tx is not a number"),
    ("frame,filename,s,theta,tx,ty\n0,a,1,0,0\n", "line 2: 5 values for 6 columns"),
    ("frame,filename,s,theta,tx,ty\n0,a,1,0,0,0\n0,b,1,0,0,0\n", "repeated"),
    ("frame,filename,s,theta,tx,ty\n0.5,a,1,0,0,0\n", "whole number"),
    ("frame,filename,s,theta,tx,ty\n0,a,-1,0,0,0\n", "s must be positive"),
    ("frame,filename,s,theta,tx,ty\n0,a,nan,0,0,0\n", "finite"),
])
def test_malformed_trajectory(tmp_path, text, match):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(gapmap.InputError, match=match) as e:
        read_trajectory(tmp_path / "bad.csv")
    assert "\n" not in str(e.value)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(gapmap.InputError, match="not found"):
        read_trajectory(tmp_path / "none.csv")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(gapmap.InputError):
        read_trajectory(tmp_path / "bin.csv")


def test_write_trajectory_checks_shapes(tmp_path):
    with pytest.raises(ValueError):
        write_trajectory(tmp_path / "t.csv", ["a"], np.ones((2, 4)))
    with pytest.raises(ValueError):
        write_trajectory(tmp_path / "t.csv", ["a"], np.ones((1, 4)), {"s": [1]})


def test_pairs_round_trip(tmp_path):
    rows = [{"i": 0, "j": 1, "kind": "consecutive", "status": "matched", "inliers": 57, "rmse": 0.25},
            {"i": 0, "j": 5, "kind": "loop", "status": "failed", "inliers": 0, "reason": "few inliers"},
            {"i": 5, "j": 6, "kind": "virtual", "status": "matched", "inliers": 0}]
    write_pairs(tmp_path / "pairs.csv", rows)
    assert (tmp_path / "pairs.csv").read_text().splitlines()[0] == "i,j,kind,status,inliers,rmse,reason"
    back = read_pairs(tmp_path / "pairs.csv")
    assert back[0] == {**rows[0], "reason": None}
    assert back[1]["reason"] == "few inliers" and back[1]["rmse"] is None and back[2]["kind"] == "virtual"
    with pytest.raises(ValueError):
        write_pairs(tmp_path / "p2.csv", [{"i": 0, "j": 1, "kind": "other", "status": "matched", "inliers": 1}])


@pytest.mark.parametrize("text, match", [
    ("i,j,kind,status\n0,1,loop,matched\n", "lacks column"),
    ("i,j,kind,status,inliers\n0,1,loopy,matched,3\n", "kind must be"),
    ("i,j,kind,status,inliers\n0,1,loop,ok,3\n", "status must be"),
    ("i,j,kind,status,inliers\n0,x,loop,failed,3\n", "column j is not a number"),
])
def test_malformed_pairs(tmp_path, text, match):
    (tmp_path / "p.csv").write_text(text)
    with pytest.raises(gapmap.InputError, match=match):
        read_pairs(tmp_path / "p.csv")


def test_generic_table_and_json(tmp_path):
    write_table(tmp_path / "t.csv", {"i": np.array([0, 1]), "overlap": [0.5, 1 / 3], "kind": ["loop", "loop"]})
    t = read_table(tmp_path / "t.csv", ["i", "overlap"])
    assert t["i"].dtype == np.int64 and t["overlap"][1] == 1 / 3 and t["kind"].tolist() == ["loop", "loop"]
    with pytest.raises(gapmap.InputError, match="lacks column"):
        read_table(tmp_path / "t.csv", ["j"])
    obj = {"frames": np.int64(3), "errors": np.array([1.5, 2.0]), "path": tmp_path, "ok": True}
    write_json(tmp_path / "r.json", obj)
    assert read_json(tmp_path / "r.json") == {"frames": 3, "errors": [1.5, 2.0], "path": str(tmp_path), "ok": True}
    (tmp_path / "bad.json").write_text("{frames: 3")
    with pytest.raises(gapmap.InputError, match="not valid JSON"):
        read_json(tmp_path / "bad.json")
    with pytest.raises(gapmap.InputError, match="not found"):
        read_json(tmp_path / "none.json")


def test_negative_scale_is_written_as_the_same_matrix_with_positive_scale(tmp_path):
    from gapmap.geometry import to_matrix
    from gapmap.io import read_trajectory, write_trajectory

    params = np.array([[1.0, 0.0, 0.0, 0.0], [-0.9, 0.3, 12.0, -4.0], [-1.1, -3.0, 1.0, 2.0]])
    write_trajectory(tmp_path / "t.csv", ["a", "b", "c"], params)
    _, back, _ = read_trajectory(tmp_path / "t.csv")
    assert np.all(back[:, 0] > 0) and np.all(np.abs(back[:, 1]) <= np.pi)
    np.testing.assert_allclose(np.asarray(to_matrix(back)), np.asarray(to_matrix(params)), atol=1e-12)
