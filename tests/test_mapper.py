"""The online mapper's Python API (live use), its checkpoint round trip, the match cache and the renderer."""

from __future__ import annotations

import numpy as np
import pytest

import gapmap
from gapmap import InputError
from gapmap._cache import MatchCache
from gapmap._mapper import OnlineMapper
from gapmap.io import open_frames, read_trajectory, render_mosaic


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    from gapmap.simulate import simulate_survey

    d = tmp_path_factory.mktemp("survey")
    simulate_survey(d, preset="tiny", seed=0, n_frames=14, force=True)
    frames = list(open_frames(d / "images"))
    names, truth, _ = read_trajectory(d / "groundtruth.csv")
    return frames, truth


@pytest.fixture(scope="module")
def mapped(survey, tmp_path_factory):
    frames, _ = survey
    cache = MatchCache(tmp_path_factory.mktemp("cache"))
    m = OnlineMapper(gapmap.load_config(), cache=cache)
    reports = [m.add_frame(f.image, f.name) for f in frames]
    m.finish()
    return m, reports, cache


def test_live_api_answers_at_any_moment(survey, mapped):
    frames, truth = survey
    m, reports, _ = mapped
    n = len(frames)
    assert [r.index for r in reports] == list(range(n)) and reports[0].consecutive == "first"
    assert m.trajectory().shape == (n, 4) and np.allclose(m.trajectory()[0], [1, 0, 0, 0])
    assert m.std().shape == (n, 4) and np.all(m.std()[0] == 0) and np.all(np.isfinite(m.std()))
    P = m.covariance()
    assert P.shape == (4 * n, 4 * n) and np.allclose(P, P.T, atol=1e-6 * max(1.0, np.abs(P).max()))
    assert m.components().shape == (n,)
    rep = m.report()
    assert rep["frames"] == n
    attempts = [p for p in m.pairs if p.kind != "virtual"]
    assert rep["successfully_matched_pairs"] == sum(p.status == "matched" for p in attempts)
    assert rep["unsuccessful_attempts"] == sum(p.status == "failed" for p in attempts)
    assert rep["virtual_links_added"] == sum(p.kind == "virtual" for p in m.pairs)
    # every connected part is internally right: aligned at its first frame, centres match the truth
    from gapmap.geometry.host import to_matrix as _matrix

    comps = m.components()
    He, Ht = _matrix(m.trajectory()), _matrix(truth)
    c = np.array([255.5, 191.5, 1.0])
    checked = 0
    for k in np.unique(comps):
        idx = np.flatnonzero(comps == k)
        if len(idx) < 2:
            continue
        G = Ht[idx[0]] @ np.linalg.inv(He[idx[0]])
        err = np.linalg.norm(((G @ He[idx]) @ c)[:, :2] - (Ht[idx] @ c)[:, :2], axis=1)
        assert err.max() < 15.0, (k, err)
        checked += len(idx)
    assert checked >= n // 2


def test_event_log_is_complete(mapped):
    m, _, _ = mapped
    ev = m.events
    assert ev[0].type == "init"
    assert sum(e.type == "augment" for e in ev) == m.n - 1
    ups = [e for e in ev if e.type == "update"]
    real = sum(len(e.obs) for e in ups if not any(e.virtual))
    assert real == m.report()["successfully_matched_pairs"]
    for e in ups:
        k = len(e.obs)
        assert e.obs.z.shape == (k, 4) and e.obs.R.shape == (k, 4, 4) and len(e.points_i) == k == len(e.kind)
        for pi, pj, v in zip(e.points_i, e.points_j, e.virtual):
            assert pi.shape == pj.shape and (len(pi) == 0) == v
    corr = [e for e in ev if e.type == "correction"]
    assert len(corr) == m.report()["corrections"] and corr[-1].final
    assert 0 in corr[-1].fixed
    assert corr[-1].pair_cov.shape == (len(corr[-1].pairs), 4, 4)


def test_checkpoint_round_trip_continues_identically(survey, mapped):
    frames, _ = survey
    full, _, cache = mapped
    cfg = gapmap.load_config()
    a = OnlineMapper(cfg, cache=cache)
    for f in frames[:8]:
        a.add_frame(f.image, f.name)
    b = OnlineMapper(cfg, cache=cache)
    b.load_state_dict(a.state_dict())
    for f in frames[8:]:
        b.add_frame(f.image, f.name)
    b.finish()
    np.testing.assert_allclose(b.trajectory(), full.trajectory(), rtol=0, atol=1e-9)
    assert b.pairs == full.pairs
    assert cache.hits > 0  # every feature and pair came from the cache on the second pass


def test_unusable_frame_leaves_the_mapper_unchanged(survey):
    frames, _ = survey
    m = OnlineMapper(gapmap.load_config())
    m.add_frame(frames[0].image, frames[0].name)
    before = (m.n, list(m.pairs), len(m.events))
    with pytest.raises(InputError):
        m.add_frame(frames[1].image[:100], "cropped")  # another size
    with pytest.raises(InputError):
        m.add_frame(np.zeros((0, 0), np.uint8), "empty")
    assert (m.n, list(m.pairs), len(m.events)) == before


def test_huge_mosaic_is_downscaled_not_out_of_memory(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (96, 128, 3), np.uint8)
    params = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.3, 5e5, 3e5]])  # a diverged estimate, 1e11 px canvas
    info = render_mosaic(tmp_path / "m.png", params, (128, 96), [(0, img), (1, img)], max_pixels=200_000)
    W, H = info["size"]
    assert W * H <= 200_000 * 1.01 and info["scale"] < 1e-2 and "downscaled" in info["warning"]
    ok = render_mosaic(tmp_path / "n.png", params[:1], (128, 96), [(0, img)], max_pixels=200_000)
    assert ok["warning"] is None and ok["size"] == (128, 96)
    import cv2

    back = cv2.imread(str(tmp_path / "n.png"))
    np.testing.assert_array_equal(back, img)  # identity placement is pixel exact


def test_each_filter_kernel_compiles_once_per_capacity(survey, mapped):
    m, _, cache = mapped
    assert m.estimator.capacity == m.cfg["filter"]["initial_capacity"]  # the 14-frame survey never grows the filter
    counts = m.report()["jit_compilations_by_function"]
    # updates have two static sizes (a lone link: 1 row; with loop matches: K masked rows); the search is one program
    assert counts.get("jit(_update_kernel)", 0) <= 2, counts
    assert counts.get("jit(_search_kernel)", 0) <= 1, counts
    # a filter that grows twice (4 -> 8 -> 16 frames; capacities no other test uses, so these compile here):
    # per capacity, the two update sizes and the search; no augmentation program, no eager op
    frames, _ = survey
    g = OnlineMapper(gapmap.load_config(sets=["filter.initial_capacity=4"]), cache=cache)
    capacities = []
    for f in frames:
        c0 = g._compiles
        g.add_frame(f.image, f.name)
        capacities.append((g.estimator.capacity, g._compiles - c0))
    assert sorted({c for c, _ in capacities}) == [4, 8, 16]
    counts = g.report()["jit_compilations_by_function"]
    assert set(counts) <= {"jit(_update_kernel)", "jit(_search_kernel)", "jit(_linearise)"}, counts
    assert counts["jit(_update_kernel)"] <= 6 and counts.get("jit(_search_kernel)", 0) <= 3, counts
    for cap in (4, 8, 16):  # compilations only on the first frames of a capacity (then only new sizes)
        per = [d for c, d in capacities if c == cap]
        assert sum(d > 0 for d in per) <= 3, capacities
    # the capacity is storage only: the same frames give the same estimate at the default capacity
    d = OnlineMapper(gapmap.load_config(), cache=cache)
    for f in frames:
        d.add_frame(f.image, f.name)
    np.testing.assert_allclose(g.trajectory(), d.trajectory(), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(g.std(), d.std(), rtol=1e-6, atol=1e-9)


def test_every_stacked_update_is_recentred_first(mapped):
    m, _, _ = mapped
    ev = m.events
    real = [k for k, e in enumerate(ev) if e.type == "update" and not any(e.virtual)]
    assert real
    for k in real:
        rec = ev[k - 1]
        assert rec.type == "recentre" and rec.frame == ev[k].frame
        assert (rec.source, rec.frame) in list(zip(ev[k].obs.i, ev[k].obs.j))


def test_held_frame_block_of_the_corrected_factor():
    from gapmap.estimator._dense import held_covariance as _hold_cov, held_sqrt as _hold_sqrt

    rng = np.random.default_rng(0)
    n, held = 5, [3]
    S = rng.normal(size=(4 * n, 4 * n))
    for f in (0, *held):  # fixed frames: zero rows and columns, as correct_trajectory returns them
        S[4 * f : 4 * f + 4] = 0.0
        S[:, 4 * f : 4 * f + 4] = 0.0
    A = rng.normal(size=(n, 4, 4))
    marg = A @ np.swapaxes(A, 1, 2) + np.eye(4)
    Sh = _hold_sqrt(S, held, marg)
    np.testing.assert_allclose(Sh @ Sh.T, _hold_cov(S @ S.T, held, marg), atol=1e-12)
    S[0, 12] = 1.0  # a held frame's column in use: refused (the block would add cross terms)
    assert _hold_sqrt(S, held, marg) is None


def test_forbidden_pairs_fail_without_being_tried(survey, mapped):
    frames, _ = survey
    full, _, cache = mapped
    loop = next((p.i, p.j) for p in full.pairs if p.kind == "loop" and p.status == "matched")
    forbid = {(5, 4), loop[::-1]}  # either order
    m = OnlineMapper(gapmap.load_config(), cache=cache, forbid_pairs=forbid)
    for f in frames:
        m.add_frame(f.image, f.name)
    m.finish()
    rows = {(p.i, p.j, p.kind): p for p in m.pairs}
    assert rows[(4, 5, "consecutive")].status == "failed" and (4, 5, "virtual") in rows
    assert rows[(*loop, "loop")].status == "failed"
    assert all(p.status == "failed" for p in m.pairs if {p.i, p.j} in ({4, 5}, set(loop)))
    assert m.report()["virtual_links_added"] == full.report()["virtual_links_added"] + 1
    assert (4, 5) not in {tuple(sorted(ij)) for ij in m.graph.real_links}


def test_trajectory_scale_is_always_positive(mapped):
    from gapmap.geometry.host import to_matrix as _matrix

    m0, _, _ = mapped
    m = OnlineMapper(gapmap.load_config())
    m.load_state_dict(m0.state_dict())
    mean = m.estimator.means()
    m.estimator.set_mean(2, [-mean[2, 0], mean[2, 1] - np.pi, mean[2, 2], mean[2, 3]])  # the same similarity, s < 0
    t = m.trajectory()
    assert np.all(t[:, 0] > 0) and np.all(np.abs(t[:, 1]) <= np.pi)
    np.testing.assert_allclose(_matrix(t), _matrix(m0.trajectory()), atol=1e-9)
    np.testing.assert_allclose(m.std(), m0.std(), atol=1e-12)


def test_isolated_frames_are_reported_and_keep_their_virtual_links(survey, mapped):
    frames, _ = survey
    full, _, cache = mapped
    base = full.report()["isolated_frames"]  # frames the simulator ruined (blur, no texture)
    k = next(f for f in range(2, len(frames) - 2) if not {f - 1, f, f + 1} & set(base))
    forbid = {(k, j) for j in range(len(frames)) if j != k}  # nothing matches frame k
    m = OnlineMapper(gapmap.load_config(), cache=cache, forbid_pairs=forbid)
    for f in frames:
        m.add_frame(f.image, f.name)
    m.finish()
    rep = m.report()
    isolated = sorted([*base, k])
    assert rep["isolated_frames"] == isolated
    # the virtual links that touch an isolated frame stay (they alone place it); every other one was removed
    open_ = sorted(m.graph.virtual_links)
    assert (k - 1, k) in open_ and (k, k + 1) in open_
    assert all(set(v) & set(isolated) for v in open_)
    assert rep["virtual_links_removed"] == rep["virtual_links_added"] - len(open_)
    comps = m.components()
    assert comps[k] > 0 and np.sum(comps == comps[k]) == 1  # a component of its own


def test_filter_agrees_with_its_links_after_every_frame(survey, mapped):
    """The live estimate places every new frame where its links say, after a virtual link too (a filter that
    drifts from its own observations gates true loop closures away)."""
    from gapmap.geometry.host import to_matrix as _matrix

    frames, _ = survey
    _, _, cache = mapped
    m = OnlineMapper(gapmap.load_config(), cache=cache, forbid_pairs={(5, 6)})
    corners = np.array([[0, 0, 1], [511, 0, 1], [511, 383, 1], [0, 383, 1]], np.float64).T
    checked = 0
    for f in frames:
        m.add_frame(f.image, f.name)
        k = m.n - 1
        H = _matrix(m.estimator.means()[: m.n])
        for a, b, z, _ in m._links:
            if b != k:
                continue
            pred = np.linalg.inv(H[a]) @ H[b] @ corners
            obs = _matrix(z[None])[0] @ corners
            assert np.abs(pred[:2] / pred[2] - obs[:2] / obs[2]).max() < 10.0, (a, b)
            checked += 1
    assert checked >= len(frames) // 2


def test_observation_scale_reaches_the_online_filter(survey, mapped):
    """``tune.observation_scale`` (what `gapmap tune` tunes) scales every real observation's std online:
    R = D C D, recorded in the events, and it moves the estimate."""
    frames, _ = survey
    full, _, cache = mapped
    cfg = gapmap.load_config()
    d = np.array([1.0, 2.0, 3.0, 0.5])
    cfg["tune"]["observation_scale"] = d.tolist()
    m, m0 = OnlineMapper(cfg, cache=cache), OnlineMapper(gapmap.load_config(), cache=cache)
    for f in frames[:6]:
        m.add_frame(f.image, f.name)
        m0.add_frame(f.image, f.name)
    ref = [e for e in m0.events if e.type == "update" and not any(e.virtual)]
    got = [e for e in m.events if e.type == "update" and not any(e.virtual)]
    assert got and len(got[0].obs) == len(ref[0].obs)
    np.testing.assert_allclose(got[0].obs.R, ref[0].obs.R * np.outer(d, d)[None], rtol=1e-12)
    np.testing.assert_array_equal(got[0].obs_scale, d)
    std, std0 = m.std(), m0.std()
    assert std[5, 1] == pytest.approx(2.0 * std0[5, 1], rel=0.2) and std[5, 3] < std0[5, 3]


def test_active_set_backend_maps_the_survey_as_the_dense_ekf(survey, mapped):
    """``filter.backend = "active_set"`` (long surveys): the same decisions on a survey its active set holds,
    and after the paper's final correction the same map; a checkpoint continues it exactly."""
    frames, _ = survey
    full, _, cache = mapped
    cfg = gapmap.load_config(None, ["filter.backend=active_set"])
    m = OnlineMapper(cfg, cache=cache)
    for f in frames[:7]:
        m.add_frame(f.image, f.name)
    b = OnlineMapper(cfg, cache=cache)
    b.load_state_dict(m.state_dict())
    for f in frames[7:]:
        b.add_frame(f.image, f.name)
    b.finish()
    rep = b.report()
    assert rep["backend"] == "active_set" and full.report()["backend"] == "dense_ekf"
    assert list(b.pairs) == list(full.pairs)
    np.testing.assert_array_equal(b.components(), full.components())
    np.testing.assert_allclose(b.trajectory(), full.trajectory(), rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(b.std(), full.std(), rtol=0.5, atol=1e-6)


def test_virtual_links_around_an_isolated_frame_close_without_a_correction(survey, mapped):
    """A frame nothing can match (here: every pair of frame 5 forbidden, as a blurred frame) leaves two virtual
    links open; once frame 6 is linked past it, the paper's trigger corrects, ``correction.skip_isolated``
    closes them without one (they place only frame 5). Same pairs, same final map; Flag 0 either way."""
    frames, _ = survey
    _, _, cache = mapped
    forbid = [(5, j) for j in range(len(frames)) if j != 5]
    runs = {}
    for skip in (False, True):
        cfg = gapmap.load_config(None, [f"correction.skip_isolated={str(skip).lower()}"])
        m = OnlineMapper(cfg, cache=cache, forbid_pairs=forbid)
        reports = [m.add_frame(f.image, f.name) for f in frames]
        m.finish()
        runs[skip] = m, reports
    (paper, rp), (skip, rs) = runs[False], runs[True]
    assert skip.counts["corrections_skipped_isolated"] >= 1 and paper.counts["corrections_skipped_isolated"] == 0
    assert skip.counts["corrections"] == paper.counts["corrections"] - skip.counts["corrections_skipped_isolated"]
    assert [r.flag for r in rs] == [r.flag for r in rp]
    assert list(skip.pairs) == list(paper.pairs)
    linked = np.asarray(skip._degree) > 0
    np.testing.assert_allclose(skip.trajectory()[linked], paper.trajectory()[linked], rtol=1e-6, atol=1e-2)
