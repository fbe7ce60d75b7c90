"""Survey simulator: texture, exact footprint overlaps, trajectories with gaps, ground truth, CLI."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gapmap
from gapmap import geometry
from gapmap.geometry import host
from gapmap.io import read_table, read_trajectory
from gapmap.simulate import (
    PRESETS,
    clip_convex,
    components,
    footprints,
    intersection_area,
    overlapping_pairs,
    polygon_area,
    procedural_seabed,
    simulate_survey,
)
from gapmap.simulate._trajectory import generate_poses, pose_matrices

from conftest import REPO, SEABED_PAIR

W, H = 512, 384


@pytest.fixture(scope="module")
def tiny_clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_clean")
    meta = simulate_survey(out, "tiny", seed=3, degrade=False, overview=True, force=True)
    return out, meta


# -- texture -------------------------------------------------------------------------------------------------

def test_procedural_seabed_is_seeded_and_feature_rich():
    a = procedural_seabed(700, 500, seed=1)
    assert a.shape == (500, 700, 3) and a.dtype == np.uint8
    assert np.array_equal(a, procedural_seabed(700, 500, seed=1))
    assert not np.array_equal(a, procedural_seabed(700, 500, seed=2))
    grey = cv2.cvtColor(cv2.resize(a[:384, :512], (256, 192), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    assert len(cv2.ORB_create(250).detect(grey)) >= 100
    assert len(cv2.SIFT_create().detect(grey)) >= 30
    # Not white noise: neighbouring pixels are strongly correlated (real seabed is smooth at 1 px).
    g = grey.astype(float)
    corr = np.corrcoef(g[:, :-1].ravel(), g[:, 1:].ravel())[0, 1]
    assert corr > 0.6


def test_procedural_seabed_rejects_tiny_size():
    with pytest.raises(ValueError):
        procedural_seabed(4, 4, 0)


# -- polygon clipping ----------------------------------------------------------------------------------------

def _raster_area(a, b, scale=4.0):
    """Independent check: intersecting pixels of the two quads filled on a fine raster."""
    lo = np.minimum(a.min(0), b.min(0)) - 2
    size = (np.ceil((np.maximum(a.max(0), b.max(0)) - lo) * scale) + 4).astype(int)
    ma, mb = (np.zeros((size[1], size[0]), np.uint8) for _ in range(2))
    cv2.fillConvexPoly(ma, np.round((a - lo) * scale * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    cv2.fillConvexPoly(mb, np.round((b - lo) * scale * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return float((ma & mb).sum()) / scale**2


def test_clip_known_cases():
    sq = np.array([[0, 0], [10, 0], [10, 10], [0, 10.0]])
    assert polygon_area(sq) == 100.0
    assert intersection_area(sq, sq + [5, 0]) == pytest.approx(50.0)
    assert intersection_area(sq, sq + [5, 5]) == pytest.approx(25.0)
    assert intersection_area(sq, sq + [20, 0]) == 0.0
    assert intersection_area(sq, sq[::-1] + [5, 0]) == pytest.approx(50.0)  # either vertex order
    assert len(clip_convex(sq, sq + [30, 30])) == 0
    diamond = np.array([[5, -2], [12, 5], [5, 12], [-2, 5.0]])
    assert intersection_area(sq, diamond) == pytest.approx(intersection_area(diamond, sq))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.floats(0.6, 1.6), st.floats(-3.1, 3.1), st.floats(-500, 500), st.floats(-400, 400))
def test_clip_matches_raster_and_is_symmetric(s, theta, tx, ty):
    a, b = footprints(np.array([[1.0, 0.0, 0.0, 0.0], [s, theta, tx / 8, ty / 8]]), 64, 48)
    area = intersection_area(a, b)
    assert area == pytest.approx(intersection_area(b, a), abs=1e-6)
    assert 0.0 <= area <= min(polygon_area(a), polygon_area(b)) + 1e-6
    perimeter = sum(np.linalg.norm(q - np.roll(q, 1, 0), axis=1).sum() for q in (a, b))
    assert abs(area - _raster_area(a, b)) <= 0.25 * perimeter + 1.0


def test_footprints_follow_interface_convention():
    p = np.array([[2.0, np.pi / 2, 10.0, 20.0]])
    q = footprints(p, 5, 3)[0]
    H = host.to_matrix(p[0])
    assert np.allclose(q[2], (H @ [4.0, 2.0, 1.0])[:2])
    assert np.allclose(host.from_matrix(H), p[0])


def test_components_labels():
    lab = components(5, np.array([[0, 1], [3, 4]]))
    assert lab.tolist() == [0, 0, 1, 2, 2]


# -- trajectories --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tiny", "demo", "dense"])
def test_presets_have_their_jumps_and_stay_connected(name):
    p = PRESETS[name]
    poses, jumps = generate_poses(np.random.default_rng(0), p, p.frames, W, H)
    assert len(poses) == p.frames and len(jumps) == p.jumps
    quads = footprints(host.from_matrix(pose_matrices(poses, W, H)), W, H)
    diag = np.hypot(W, H)
    centres = quads.mean(1)
    for k in jumps:
        assert np.linalg.norm(centres[k] - centres[k - 1]) >= 1.5 * diag * poses[k - 1:k + 1, 0].max() - 1e-6
        assert intersection_area(quads[k - 1], quads[k]) == 0.0
    assert components(len(poses), overlapping_pairs(quads)[0]).max() == 0  # the gaps can be closed
    # Lawnmower: 180-degree turns and altitude changes are there.
    assert np.ptp(np.unwrap(poses[:, 1])) > 0.9 * np.pi
    assert poses[:, 0].max() / poses[:, 0].min() > 1.05


def test_every_tiny_gap_closes_by_a_large_loop_overlap(tmp_path):
    """For every seed the tiny survey's segments between jumps are joined by loops overlapping >= 40 %
    (what the online method can close), and meta.json says one component; small frames: same geometry."""
    for seed in range(6):
        meta = simulate_survey(tmp_path / str(seed), "tiny", seed=seed, image_size=(128, 96), degrade=False)
        assert meta["jumps"] == 2 and meta["components"] == 1, (seed, meta["jumps"], meta["components"])
        t = read_table(tmp_path / str(seed) / "true_pairs.csv", ["i", "j", "kind", "overlap"])
        strong = t["overlap"] >= 0.4
        assert components(meta["frames"], np.stack([t["i"][strong], t["j"][strong]], 1)).max() == 0, seed
        # Each jump is closable soon: a frame of the segment after it overlaps a frame before it by >= 40 %.
        starts = [b for _, b in meta["jump_pairs"]] + [meta["frames"]]
        for (a, b), end in zip(meta["jump_pairs"], starts[1:]):
            back = strong & (t["j"] >= b) & (t["j"] < end) & (t["i"] <= a)
            assert back.any(), (seed, a, b)
        # Without the threshold a sliver would do: the 40 % links are not all the overlapping pairs.
        assert strong.sum() < len(t["i"])


def test_transects_never_overlap_each_other():
    p = PRESETS["transects"]
    poses, jumps = generate_poses(np.random.default_rng(0), p, p.frames, W, H)
    quads = footprints(host.from_matrix(pose_matrices(poses, W, H)), W, H)
    pairs, _ = overlapping_pairs(quads)
    lab = components(len(poses), pairs)
    assert lab.max() == 1 and jumps == [p.frames // 2]
    assert np.all(lab[: p.frames // 2] == 0) and np.all(lab[p.frames // 2:] == 1)


# -- written survey ------------------------------------------------------------------------------------------

def test_survey_files_and_counts(tiny_clean):
    out, meta = tiny_clean
    names, params, extra = read_trajectory(out / "groundtruth.csv")
    n = meta["frames"]
    assert len(names) == n == len(list((out / "images").glob("frame_*.png"))) == PRESETS["tiny"].frames
    assert names[0] == "frame_00000.png" and np.allclose(params[0], [1, 0, 0, 0], atol=0)
    assert meta["jumps"] == 2 and meta["blurred"] == 1 and meta["low_texture"] == 1
    assert meta["components"] == 1 and (out / "overview.png").is_file()
    assert extra["blurred"].sum() == 1 and extra["low_texture"].sum() == 1
    assert json.loads((out / "meta.json").read_text()) == meta
    # Independent check of the non-overlapping consecutive pairs: rasterised footprints.
    quads = footprints(params, W, H)
    raster = np.array([_raster_area(quads[k], quads[k + 1], scale=1.0) for k in range(n - 1)])
    assert sorted(np.nonzero(raster == 0)[0].tolist()) == [k for k, _ in meta["non_overlapping_pairs"]]
    assert meta["non_overlapping_consecutive_pairs"] == int((raster == 0).sum()) >= meta["jumps"]
    assert all(list(p) in meta["non_overlapping_pairs"] for p in meta["jump_pairs"])
    # true_pairs.csv lists exactly the overlapping pairs, with exact overlap fractions.
    t = read_table(out / "true_pairs.csv", ["i", "j", "kind", "overlap"])
    assert len(t["i"]) == meta["overlapping_pairs"]
    assert np.all(t["i"] < t["j"]) and np.all((t["overlap"] > 0) & (t["overlap"] <= 1 + 1e-9))
    k = int(np.argmax(t["overlap"]))
    frac = geometry.overlap_fraction(
        geometry.relative(params[t["i"][k]], params[t["j"][k]]), W, H, 60)
    assert abs(float(frac) - t["overlap"][k]) < 0.05
    assert set(t["kind"].tolist()) <= {"consecutive", "loop"}
    # meta's component count links only pairs that overlap enough to be matched, not slivers.
    assert 0.2 <= meta["component_min_overlap"] <= 0.5
    strong = t["overlap"] >= meta["component_min_overlap"]
    links = np.stack([t["i"][strong], t["j"][strong]], 1).astype(int)
    assert components(n, links).max() + 1 == meta["components"]


def _warp_into(img_j, p_i, p_j):
    """Frame j resampled in frame i's pixels with iHj = inv(H_i) H_j, and the valid mask."""
    iHj = np.linalg.inv(host.to_matrix(p_i)) @ host.to_matrix(p_j)
    jHi = np.linalg.inv(iHj)
    warped = cv2.warpAffine(img_j, jHi[:2], (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    mask = cv2.warpAffine(np.ones((H, W), np.uint8), jHi[:2], (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    return warped, cv2.erode(mask, np.ones((7, 7), np.uint8)) > 0


def test_ground_truth_reprojects_frames(tiny_clean):
    out, meta = tiny_clean
    names, params, extra = read_trajectory(out / "groundtruth.csv")
    t = read_table(out / "true_pairs.csv")
    bad = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    sel = [k for k in range(len(t["i"])) if t["overlap"][k] > 0.3 and t["i"][k] not in bad and t["j"][k] not in bad]
    assert len(sel) >= 20
    loops = [k for k in sel if t["kind"][k] == "loop" and t["j"][k] - t["i"][k] > 5]
    assert loops  # across a turn or a jump: ground truth must agree far apart too
    rng = np.random.default_rng(0)
    for k in list(rng.choice(sel, 6, replace=False)) + loops[:3]:
        i, j = int(t["i"][k]), int(t["j"][k])
        gi = cv2.imread(str(out / "images" / names[i]), cv2.IMREAD_GRAYSCALE).astype(float)
        gj = cv2.imread(str(out / "images" / names[j]), cv2.IMREAD_GRAYSCALE)
        warped, mask = _warp_into(gj, params[i], params[j])
        err = np.median(np.abs(warped.astype(float) - gi)[mask])
        assert err < 2.0, (i, j, err)
        # The test can fail: 3 px off in translation is clearly worse.
        wrong = params[j] + [0, 0, 3.0, 0]
        warped, mask = _warp_into(gj, params[i], wrong)
        assert np.median(np.abs(warped.astype(float) - gi)[mask]) > 2 * err + 1.0


def test_seed_reproduces_bytes_and_shuffle_keeps_geometry(tmp_path):
    a = simulate_survey(tmp_path / "a", "tiny", seed=5, n_frames=6)
    b = simulate_survey(tmp_path / "b", "tiny", seed=5, n_frames=6)
    simulate_survey(tmp_path / "c", "tiny", seed=6, n_frames=6)
    assert a == b
    for f in ["groundtruth.csv", "true_pairs.csv"] + [f"images/frame_{k:05d}.png" for k in range(6)]:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    assert (tmp_path / "a/images/frame_00003.png").read_bytes() != (tmp_path / "c/images/frame_00003.png").read_bytes()
    s = simulate_survey(tmp_path / "s", "tiny", seed=5, n_frames=6, shuffle=True, degrade=False)
    _, p0, _ = read_trajectory(tmp_path / "a/groundtruth.csv")
    _, ps, ex = read_trajectory(tmp_path / "s/groundtruth.csv")
    order = ex["survey_index"]
    assert sorted(order.tolist()) == list(range(6)) and order.tolist() != list(range(6))
    assert np.allclose(ps[0], [1, 0, 0, 0])
    # Same relative motion between the same two survey frames, whatever the written order.
    for i, j in [(0, 1), (2, 5), (4, 3)]:
        rel_s = np.linalg.inv(host.to_matrix(ps[i])) @ host.to_matrix(ps[j])
        rel_0 = np.linalg.inv(host.to_matrix(p0[order[i]])) @ host.to_matrix(p0[order[j]])
        assert np.allclose(rel_s, rel_0, atol=1e-9)
    assert s["non_overlapping_consecutive_pairs"] >= 0


@pytest.mark.real_data(SEABED_PAIR[0])
def test_source_texture(tmp_path):
    meta = simulate_survey(tmp_path / "src", "tiny", seed=0, n_frames=5, source=SEABED_PAIR[0])
    assert meta["source"] == str(SEABED_PAIR[0]) and meta["source_resize"] > 0
    img = cv2.imread(str(tmp_path / "src/images/frame_00004.png"))
    assert img.shape == (H, W, 3) and img.std() > 5


def test_api_errors(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(gapmap.InputError, match="not empty"):
        simulate_survey(tmp_path / "full", "tiny", n_frames=3)
    simulate_survey(tmp_path / "full", "tiny", n_frames=3, force=True)
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"  # --force removes only its own files
    with pytest.raises(gapmap.ConfigError, match="unknown preset"):
        simulate_survey(tmp_path / "x", "nope")
    with pytest.raises(gapmap.ConfigError, match="at least 2"):
        simulate_survey(tmp_path / "x", "tiny", n_frames=1)
    with pytest.raises(gapmap.InputError, match="not found"):
        simulate_survey(tmp_path / "x", "tiny", source=tmp_path / "missing.png")
    assert not (tmp_path / "x").exists()  # nothing written on a bad source


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "gapmap", "simulate", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_cli(tmp_path, capsys):
    # One real process, as a user runs it; the error cases in-process through the same CLI front (a subprocess
    # each would only re-import jax; test_cli_run.py checks a real process's stderr on bad input).
    r = _cli(tmp_path / "o", "--preset", "tiny", "--frames", "4", "--seed", "2")
    assert r.returncode == 0, r.stderr
    assert "wrote 4 frames" in r.stdout and (tmp_path / "o/groundtruth.csv").is_file()
    (tmp_path / "notimg.png").write_text("not an image")
    from gapmap._cli import main
    for args, msg in [((tmp_path / "o", "--preset", "tiny", "--frames", "4"), "not empty"),
                      ((tmp_path / "q", "--source", tmp_path / "notimg.png"), "not a readable image"),
                      ((tmp_path / "p", "--source", tmp_path / "nope.png"), "not found"),
                      ((tmp_path / "p", "--size", "big"), "512x384"),
                      ((tmp_path / "p", "--frames", "1"), "at least 2"),
                      ((tmp_path / "p", "--preset", "nope"), "invalid choice"),
                      ((tmp_path / "p", "--set", "simulate.noise_std=loud"), "must be a number")]:
        try:
            rc = main(["simulate", *map(str, args)])
        except SystemExit as e:  # argparse errors exit through the parser
            rc = e.code
        captured = capsys.readouterr()
        err = captured.err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("gapmap: ") and msg in err[0], (args, err)
        assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "p").exists() and not (tmp_path / "q").exists()
    assert len(list((tmp_path / "o/images").iterdir())) == 4  # the refused run left the survey alone


def _orb(path):
    g = cv2.resize(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), (256, 192), interpolation=cv2.INTER_AREA)
    return cv2.ORB_create(250, fastThreshold=5).detectAndCompute(cv2.createCLAHE(2.0, (4, 4)).apply(g), None)


def _inliers(a, b):
    (ka, da), (kb, db) = a, b
    if da is None or db is None:
        return 0
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    ms = [t[0] for t in knn if len(t) == 2 and t[0].distance < 0.8 * t[1].distance]
    if len(ms) < 3:
        return 0
    pa = np.float32([ka[m.queryIdx].pt for m in ms])
    pb = np.float32([kb[m.trainIdx].pt for m in ms])
    _, mask = cv2.estimateAffinePartial2D(pb, pa, method=cv2.RANSAC, ransacReprojThreshold=2.0)
    return 0 if mask is None else int(mask.sum())


def test_gaps_defeat_matching_and_the_rest_matches(tiny_clean):
    """Behaves like seafloor for a feature matcher: ordinary consecutive pairs match with many inliers,
    jumps, motion-blurred and low-texture frames do not."""
    out, meta = tiny_clean
    cv2.setRNGSeed(0)
    feats = [_orb(out / "images" / f"frame_{k:05d}.png") for k in range(meta["frames"])]
    bad = {i for i, _ in meta["jump_pairs"]}
    for k in meta["blurred_frames"] + meta["low_texture_frames"]:
        bad |= {k - 1, k}
    for k in sorted(bad):
        assert _inliers(feats[k], feats[k + 1]) < 10, k
    normal = [_inliers(feats[k], feats[k + 1]) for k in range(meta["frames"] - 1) if k not in bad]
    assert np.median(normal) >= 25


# -- presets given directly, the dive preset, the tiled texture -----------------------------------------------

def test_preset_object_or_dict_gives_the_named_presets_bytes(tmp_path):
    from gapmap.simulate import Preset  # noqa: F401 (the public type of a preset)

    named = simulate_survey(tmp_path / "n", "tiny", seed=2, n_frames=5, image_size=(128, 96))
    obj = simulate_survey(tmp_path / "o", PRESETS["tiny"], seed=2, n_frames=5, image_size=(128, 96))
    fields = {f: getattr(PRESETS["tiny"], f) for f in PRESETS["tiny"].__dataclass_fields__}
    dct = simulate_survey(tmp_path / "d", fields, seed=2, n_frames=5, image_size=(128, 96))
    assert obj["preset"] == dct["preset"] == "custom" and named["preset"] == "tiny"
    for f in ["groundtruth.csv", "true_pairs.csv", "images/frame_00004.png"]:
        assert (tmp_path / "n" / f).read_bytes() == (tmp_path / "o" / f).read_bytes() == (tmp_path / "d" / f).read_bytes()
    with pytest.raises(gapmap.ConfigError, match="bad preset fields"):
        simulate_survey(tmp_path / "x", {"frames": 5, "loud": True})


def test_dive_preset_small_override(tmp_path):
    """`--preset dive` is issue 14's 10,000-frame survey at 256x192; a few frames here (never 10,000 in a test)."""
    p = PRESETS["dive"]
    assert p.frames == 10_000 and p.image_size == (256, 192) and abs(p.spacing - 0.7) < 1e-9
    assert p.jumps > 0 and p.blurred > 0 and p.low_texture > 0
    meta = simulate_survey(tmp_path / "dive", "dive", seed=0, n_frames=12, degrade=False)
    assert meta["image_size"] == [256, 192] and meta["frames"] == 12 and meta["preset"] == "dive"
    assert cv2.imread(str(tmp_path / "dive/images/frame_00011.png")).shape == (192, 256, 3)


def test_tiled_texture_is_one_seeded_function_of_position():
    from gapmap.simulate._texture import TiledSeabed

    t = TiledSeabed(700, 500, seed=4, tile=256, overlap=32)
    whole = t.region(0, 0, 700, 500)
    assert whole.shape == (500, 700, 3) and whole.dtype == np.uint8 and whole.std() > 5
    fresh = TiledSeabed(700, 500, seed=4, tile=256, overlap=32, cache=1)  # other cache, other order
    assert np.array_equal(fresh.region(240, 250, 530, 420), whole[250:420, 240:530])
    assert np.array_equal(t.region(-5, -5, 10, 10), whole[:10, :10])  # clipped like a slice
    assert not np.array_equal(TiledSeabed(700, 500, seed=5, tile=256, overlap=32).region(0, 0, 50, 50), whole[:50, :50])
    # The cross-fade leaves no seam: across a tile border the texture is as smooth as inside a tile.
    g = whole.astype(float).mean(2)
    step = np.abs(np.diff(g, axis=1)).mean(0)
    assert step[250:262].max() < 3 * np.median(step)


def test_large_texture_is_tiled_and_frames_stay_consistent(tmp_path):
    """Above ``simulate.tile_texture_above_mpx`` the texture is made in tiles; the ground truth still reprojects."""
    cfg = gapmap.load_config(sets=["simulate.tile_texture_above_mpx=0.01", "simulate.texture_tile_px=256"])
    out = tmp_path / "tiled"
    meta = simulate_survey(out, "tiny", seed=1, n_frames=8, image_size=(256, 192), degrade=False, config=cfg,
                           overview=True)
    assert meta["texture_tiles"] == 256 and (out / "overview.png").is_file()
    names, params, _ = read_trajectory(out / "groundtruth.csv")
    gi = cv2.imread(str(out / "images" / names[0]), cv2.IMREAD_GRAYSCALE).astype(float)
    gj = cv2.imread(str(out / "images" / names[1]), cv2.IMREAD_GRAYSCALE)
    iHj = np.linalg.inv(host.to_matrix(params[0])) @ host.to_matrix(params[1])
    warped = cv2.warpAffine(gj, np.linalg.inv(iHj)[:2], (256, 192), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    mask = cv2.warpAffine(np.ones((192, 256), np.uint8), np.linalg.inv(iHj)[:2], (256, 192),
                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    mask = cv2.erode(mask, np.ones((7, 7), np.uint8)) > 0
    assert mask.sum() > 5000 and np.median(np.abs(warped - gi)[mask]) < 2.0
