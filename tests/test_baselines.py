"""The comparison methods (gapmap.baselines): the registry, AGA, the similarity-matrix method, scoring without
truth."""

import json
import subprocess
import sys

import numpy as np
import pytest

import gapmap
from gapmap import load_config
from gapmap._cache import CachedFrontEnd
from gapmap.baselines import METHODS, PairSet, all_pairs, chain_trajectory, match_pairs, run_method, similarity_matrix
from gapmap.evaluation import (apply_matrices, centre_error, evaluate_against_aga, load_correspondences,
                               mosaic_error_on_correspondences, save_correspondences)
from gapmap.geometry import host
from gapmap.io import open_frames, read_table, read_trajectory
from gapmap.simulate import Preset, simulate_survey

from conftest import REPO, SPARUS_VIDEO

# Two straight tracks and a turn, no jumps, no ruined frames: every pair that overlaps well is matchable.
CONNECTED = Preset(14, 0, 0, 0, 0.3, 0.5, 6, 2, description="test: connected, 2 tracks")


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    out = tmp_path_factory.mktemp("survey")
    meta = simulate_survey(out, CONNECTED, seed=3, image_size=(320, 240))
    assert meta["components"] == 1
    return out


@pytest.fixture(scope="module")
def aga(survey):
    cfg = load_config()
    out = run_method("aga", open_frames(survey / "images"), cfg, workers=1)
    return out.result, out.pairs, out.similarity


def test_aga_finds_every_overlapping_pair_and_the_truth(survey, aga):
    result, ps, _ = aga
    n = len(result.names)
    assert len(ps.pairs) == n * (n - 1) // 2  # every pair tried: no prefilter
    tp = read_table(survey / "true_pairs.csv")
    matchable = {(int(i), int(j)) for i, j, o in zip(tp["i"], tp["j"], tp["overlap"]) if o >= 0.4}
    matched = {tuple(int(v) for v in p) for p in ps.matched}
    assert len(matchable) >= n  # the survey has loops, not only a chain
    assert matchable <= matched, f"missed {sorted(matchable - matched)}"
    truly = {(int(i), int(j)) for i, j in zip(tp["i"], tp["j"])}
    assert matched <= truly  # no false match
    _, truth, _ = read_trajectory(survey / "groundtruth.csv")
    err = centre_error(result.params, truth, 320, 240)
    assert err["max"] < 1.0, err
    assert result.report["connected"] and result.report["correction"]["converged"]
    assert result.report["successfully_matched_pairs"] + result.report["unsuccessful_attempts"] == len(ps.pairs)


def test_offline_agrees_with_aga_with_fewer_attempts(survey, aga):
    cfg = load_config()
    res_aga, ps_aga, _ = aga
    out = run_method("offline", open_frames(survey / "images"), cfg, workers=1)
    res, ps, S = out.result, out.pairs, out.similarity
    assert S.shape == (14, 14) and np.all(S == S.T) and np.all(np.diag(S) == 0)
    assert len(ps.pairs) < len(ps_aga.pairs)
    assert {tuple(p) for p in ps.matched.tolist()} <= {tuple(p) for p in ps_aga.matched.tolist()}
    assert res.report["connected"]
    assert centre_error(res.params, res_aga.params, 320, 240)["max"] < 0.5


def test_one_registry_lists_every_method():
    assert list(METHODS) == ["iti", "aga", "offline"]
    assert all(m.name == k and m.summary and "\n" not in m.summary for k, m in METHODS.items())
    assert "correspondences.npz" in METHODS["aga"].files and "similarity.npy" in METHODS["offline"].files
    with pytest.raises(gapmap.ConfigError, match="unknown baseline 'nope'"):
        run_method("nope", [], load_config())


def test_chain_trajectory_exact_and_components(rng):
    n = 9
    truth = np.column_stack([np.exp(rng.normal(0, 0.1, n)), rng.uniform(-3, 3, n), rng.normal(0, 300, n),
                             rng.normal(0, 300, n)])
    truth[0] = (1, 0, 0, 0)
    H = host.to_matrix(truth)
    # component A: frames 0-5 with a loop; component B: frames 6-8 (never linked to A)
    pairs = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [4, 3], [4, 5], [6, 7], [8, 7]])
    Z = np.linalg.inv(H[pairs[:, 0]]) @ H[pairs[:, 1]]
    z = host.from_matrix(Z)
    init, comp, roots = chain_trajectory(n, pairs, z, weights=np.arange(len(pairs)) + 1.0)
    assert roots == [0, 6] and comp.tolist() == [0] * 6 + [1] * 3
    np.testing.assert_allclose(init[:6], truth[:6], atol=1e-9)
    # the second part is placed on frame 5 (identity link to its time-predecessor) and internally exact
    np.testing.assert_allclose(init[6], init[5], atol=1e-12)
    Hi = host.to_matrix(init)
    np.testing.assert_allclose(np.linalg.inv(Hi[6]) @ Hi[8], np.linalg.inv(H[6]) @ H[8], atol=1e-9)


def test_similarity_matrix_ranks_overlapping_pairs_first(survey, aga):
    result, ps, _ = aga
    cfg = load_config()
    fe = CachedFrontEnd(cfg, None)
    frames = [fe.features(f.name, f.image) for f in open_frames(survey / "images")]
    S = similarity_matrix(frames, float(cfg["matching"]["ratio"]))
    ok = ps.success
    s_match = S[ps.pairs[ok, 0], ps.pairs[ok, 1]]
    s_fail = S[ps.pairs[~ok, 0], ps.pairs[~ok, 1]]
    assert np.median(s_match) > 2 * np.median(s_fail)


def test_correspondences_roundtrip_and_forbidden_pairs(tmp_path, aga):
    result, ps, _ = aga
    save_correspondences(tmp_path / "c.npz", result.names, ps, result.image_size)
    c = load_correspondences(tmp_path / "c.npz")
    assert c["names"] == result.names and c["image_size"] == (320, 240)
    np.testing.assert_array_equal(c["pairs"], ps.matched)
    m = int(np.flatnonzero(ps.success)[3])
    np.testing.assert_array_equal(c["points_i"][3], ps.points_i[m])
    cut = ps.without({(0, 1), (1, 2)})
    assert cut.success.sum() == ps.success.sum() - 2 and not {(0, 1), (1, 2)} & {tuple(p) for p in cut.matched.tolist()}
    assert isinstance(PairSet.empty().extend(np.zeros((0, 2)), []), PairSet)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "gapmap", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, timeout=300)


@pytest.mark.real_data(SPARUS_VIDEO)
def test_real_video_parallel_aga_and_scoring_without_truth(tmp_path, capsys):
    from gapmap._cli import main as cli

    aga_dir, off_dir = tmp_path / "aga", tmp_path / "off"
    # the CLI, with 2 worker processes (chunks of 4 pairs so that the pool really runs)
    r = _cli("baseline", "aga", SPARUS_VIDEO, "--out", aga_dir, "--end", 6, "--workers", 2, "--quiet",
             "--no-pictures", "--set", "offline.chunk_pairs=4")
    assert r.returncode == 0, r.stderr
    rep = json.loads((aga_dir / "report.json").read_text())
    assert rep["frames"] == 6 and rep["workers"] == 2
    assert rep["successfully_matched_pairs"] + rep["unsuccessful_attempts"] == 15
    assert rep["successfully_matched_pairs"] >= 5
    # parallel == serial: the same outcome for every pair as matching in this process
    cfg = load_config()
    fe = CachedFrontEnd(cfg, None)
    frames = [fe.features(f.name, f.image) for f in open_frames(SPARUS_VIDEO, end=6)]
    serial = match_pairs(fe, frames, all_pairs(6), workers=1)
    rows = read_table(aga_dir / "pairs.csv")
    assert [str(s) for s in rows["status"]] == ["matched" if r.success else "failed" for r in serial]
    assert [int(k) for k in rows["inliers"]] == [int(r.inliers) for r in serial]

    assert cli(["eval", str(aga_dir), "--aga", str(aga_dir)]) == 0
    m = json.loads((aga_dir / "metrics.json").read_text())
    assert m["aga_centre_error"]["max"] < 1e-6  # AGA against itself
    assert 0.0 < m["aga_transfer_error"]["mean"] < 3.0
    # a worse trajectory scores worse: the score measures something
    names, params, _ = read_trajectory(aga_dir / "trajectory.csv")
    off_dir.mkdir()
    bad = params.copy()
    bad[3:, 2] += 8.0
    from gapmap.io import write_trajectory

    write_trajectory(off_dir / "trajectory.csv", names, bad)
    worse = evaluate_against_aga(off_dir, aga_dir)
    assert worse["aga_transfer_error"]["mean"] > m["aga_transfer_error"]["mean"] + 2.0
    # bad input: one line, exit 2
    capsys.readouterr()
    assert cli(["eval", str(aga_dir), "--aga", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("gapmap:")


def test_mosaic_error_on_correspondences_is_eq5(rng):
    truth = np.array([[1, 0, 0, 0], [1.05, 0.1, 40, -10], [0.95, -0.2, 80, 30.0]])
    H = host.to_matrix(truth)
    pairs = np.array([[0, 1], [1, 2]])
    pj = [rng.uniform(0, 100, (20, 2)) for _ in pairs]
    pi = [apply_matrices(np.linalg.inv(H[a]) @ H[b], x) for (a, b), x in zip(pairs, pj)]
    assert mosaic_error_on_correspondences(truth, pairs, pi, pj)["max"] < 1e-9
    moved = truth.copy()
    moved[2, 2] += 3.0  # frame 2 shifted 3 px in the mosaic: half the points of the pairs move by 3 px
    e = mosaic_error_on_correspondences(moved, pairs, pi, pj)
    assert abs(e["max"] - 3.0) < 1e-9 and abs(e["mean"] - 1.5) < 1e-9
