"""The mosaic renderer: world file, seams, illumination correction, tiling, the paper's last-on-top."""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from gapmap import load_config
from gapmap.io import render_mosaic
from gapmap.io._mosaic import FrameStore, estimate_illumination

W, H = 128, 96


def _texture(seed: int, w: int = 640, h: int = 480) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = sum(cv2.resize(rng.uniform(0, 1, (h // f + 1, w // f + 1)).astype(np.float32), (w, h),
                          interpolation=cv2.INTER_CUBIC) / f ** 0.5 for f in (2, 8, 32))
    base = (base - base.min()) / np.ptp(base)
    return np.stack([60 + 150 * base, 50 + 140 * base ** 1.2, 40 + 120 * base ** 1.5], -1).astype(np.float32)


def _light(w: int = W, h: int = H) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - 0.55 * w) ** 2 + (yy - 0.45 * h) ** 2) / (0.5 * w) ** 2
    return 1.0 - 0.35 * r2 / 1.6


def _survey(n: int = 60, seed: int = 0, light: bool = True):
    """``(frames [(k, uint8 BGR)], params (n, 4), gains (n,))``: integer translations over a known texture,
    every frame times the light fall-off and a random exposure gain."""
    rng = np.random.default_rng(seed)
    tex = _texture(seed)
    off = np.stack([rng.integers(0, tex.shape[1] - W, n), rng.integers(0, tex.shape[0] - H, n)], 1)
    gains = rng.uniform(0.9, 1.1, n) if light else np.ones(n)
    L = _light() if light else np.ones((H, W), np.float32)
    frames = [(k, np.clip(tex[y:y + H, x:x + W] * L[..., None] * gains[k] + 0.5, 0, 255).astype(np.uint8))
              for k, (x, y) in enumerate(off)]
    params = np.column_stack([np.ones(n), np.zeros(n), off[:, 0], off[:, 1]]).astype(np.float64)
    return frames, params, gains


def test_world_file_maps_pixel_centres_to_the_mosaic_frame_y_up(tmp_path):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 200, (H, W, 3), np.uint8)
    img[40, 70] = 255  # a marker at frame pixel (70, 40)
    params = np.array([[1.0, 0.0, -13.0, 7.0], [1.0, 0.0, 30.0, 25.0]])
    info = render_mosaic(tmp_path / "m.png", params, (W, H), [(0, img), (1, img)], method="last_on_top")
    vals = [float(v) for v in (tmp_path / "m.pgw").read_text().split()]
    assert vals == info["report"]["world_file"] and len(vals) == 6
    A, D, B, E, C, F = vals
    assert (A, D, B, E) == (1.0, 0.0, 0.0, -1.0) and (C, F) == (-13.0, -7.0)
    mosaic = cv2.imread(str(tmp_path / "m.png"))
    rows, cols = np.nonzero(np.all(mosaic == 255, axis=2))
    # the marker of frame 1 (drawn last): mosaic-frame point (70 + 30, 40 + 25); world = (x, -y)
    assert (A * cols[-1] + B * rows[-1] + C, D * cols[-1] + E * rows[-1] + F) == (100.0, -65.0)
    # a downscaled canvas: 1/k px per canvas px, same origin
    small = render_mosaic(tmp_path / "s.png", params, (W, H), [(0, img), (1, img)], max_pixels=4000)
    k = small["scale"]
    assert k < 1 and small["report"]["world_file"] == pytest.approx([1 / k, 0.0, 0.0, -1 / k, -13.0, -7.0])
    assert [float(v) for v in (tmp_path / "s.pgw").read_text().split()] == small["report"]["world_file"]
    # a tile starting at canvas pixel (50, 20): its first pixel is the mosaic's pixel (50, 20)
    from gapmap.io._mosaic import tile_world_file

    t = tile_world_file(vals, 50, 20)
    assert t == [1.0, 0.0, 0.0, -1.0, -13.0 + 50, -7.0 - 20]


def test_seam_map_gives_each_pixel_to_the_nearest_frame_centre(tmp_path):
    img = np.full((H, W, 3), 100, np.uint8)
    params = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 60.0, 0.0]])  # overlap x in [60, 127]
    render_mosaic(tmp_path / "m.png", params, (W, H), [(0, img), (1, img)], method="nearest",
                  seams_path=tmp_path / "seams.png")
    from gapmap.io._mosaic import label_box
    from gapmap.io._mosaic._seams import centre_distance_map

    boxes = np.array([[0, 0, W, H], [60, 0, 60 + W, H]])
    affines = {k: np.array([[1.0, 0, params[k, 2]], [0, 1.0, 0], [0, 0, 1.0]]) for k in (0, 1)}
    lab = label_box([0, 1], affines, boxes, centre_distance_map(W, H), (0, 0, 60 + W, H))
    assert lab.shape == (H, 60 + W) and (lab >= 0).all()
    # frame centres at x = 63.5 and 123.5: the seam is the bisector x = 93.5
    assert (lab[:, :94] == 0).all() and (lab[:, 94:] == 1).all()
    seams = cv2.imread(str(tmp_path / "seams.png"))
    assert seams.shape == (H, 60 + W, 3)
    assert not np.array_equal(seams[H // 2, 20], seams[H // 2, 170])  # one colour per frame


def test_flat_field_and_frame_gains_recovered_from_a_vignetted_survey():
    frames, params, gains = _survey()
    store = FrameStore.from_images(frames, len(params), (W, H), 1.0, np.ones(len(params), bool))
    illum = estimate_illumination(store, params, "multiplicative", gain=True)
    L = _light()
    flat = illum.flat.mean(axis=2)
    truth = L / L.mean()
    assert np.abs(flat / flat.mean() - truth).max() < 0.05  # the fall-off is 35 % at the far corner
    g = illum.gain.mean(axis=1)
    rel = (1 / gains) / np.mean(1 / gains)
    assert np.sqrt(np.mean((g / g.mean() - rel) ** 2)) < 0.01  # gains spread +-10 %
    # the affine model sees the same fall-off
    aff = estimate_illumination(store, params, "affine", gain=False).flat.mean(axis=2)
    assert np.abs(aff / aff.mean() - truth).max() < 0.08
    # from the registered overlaps (the default): no assumption on the scene, ten times closer
    ov = estimate_illumination(store, params, "overlaps", gain=True)
    f = ov.flat.mean(axis=2)
    assert np.abs(f / f.mean() - truth).max() < 0.01
    g = ov.gain.mean(axis=1)
    assert np.sqrt(np.mean((g / g.mean() - rel) ** 2)) < 0.006


def test_overlap_flat_field_needs_no_stationary_scene():
    """A slow pass over one bright rock: per-pixel frame statistics see the rock, the overlaps see the light."""
    rng = np.random.default_rng(5)
    tex = _texture(5, 400, 200)
    yy, xx = np.mgrid[0:200, 0:400]
    tex *= (1.0 + 0.8 * np.exp(-((xx - 200) ** 2 + (yy - 100) ** 2) / (2 * 60.0 ** 2)))[..., None]
    tex = np.clip(tex, 0, 230)
    L = _light()
    n = 20
    off = np.stack([np.linspace(100, 170, n).round().astype(int), rng.integers(45, 60, n)], 1)
    frames = [(k, np.clip(tex[y:y + H, x:x + W] * L[..., None] + 0.5, 0, 255).astype(np.uint8))
              for k, (x, y) in enumerate(off)]
    params = np.column_stack([np.ones(n), np.zeros(n), off[:, 0], off[:, 1]]).astype(np.float64)
    store = FrameStore.from_images(frames, n, (W, H), 1.0, np.ones(n, bool))
    truth = L / L.mean()
    err = {}
    for model in ("multiplicative", "overlaps"):
        f = estimate_illumination(store, params, model, gain=False).flat.mean(axis=2)
        err[model] = np.abs(f / f.mean() - truth).max()
    assert err["overlaps"] < 0.03 and err["multiplicative"] > 5 * err["overlaps"]


def test_illumination_correction_reduces_the_photometric_error(tmp_path):
    frames, params, _ = _survey()
    tex = _texture(0)
    err = {}
    for name, kw in {"raw": dict(method="multiband"),
                     "corrected": dict(method="multiband", illumination="overlaps", frame_gain=True)}.items():
        info = render_mosaic(tmp_path / f"{name}.png", params, (W, H), frames, **kw)
        x0, y0 = (int(v) for v in info["report"]["origin"])
        m = cv2.imread(str(tmp_path / f"{name}.png")).astype(np.float64)
        t = tex[y0:y0 + m.shape[0], x0:x0 + m.shape[1]].astype(np.float64)
        cover = m.max(axis=2) > 0
        a, b = np.polyfit(m[cover].ravel(), t[cover].ravel(), 1)
        err[name] = np.sqrt(np.mean((a * m[cover] + b - t[cover]) ** 2))
    assert err["corrected"] < 0.5 * err["raw"]


def test_tiled_rendering_equals_untiled(tmp_path):
    frames, params, _ = _survey(n=30, seed=2)
    out = {}
    for tile in (64, 100_000):
        render_mosaic(tmp_path / f"t{tile}.png", params, (W, H), frames, method="multiband",
                      illumination="affine", frame_gain=True, tile_px=tile)
        out[tile] = cv2.imread(str(tmp_path / f"t{tile}.png")).astype(int)
    d = np.abs(out[64] - out[100_000])
    assert d.max() <= 2 and d.mean() < 0.05


def test_last_on_top_is_the_paper_rendering_unchanged(tmp_path):
    frames, params, _ = _survey(n=8, seed=3, light=False)
    render_mosaic(tmp_path / "m.png", params, (W, H), frames, method="last_on_top")
    x0, y0 = params[:, 2].min(), params[:, 3].min()
    ref = np.zeros((int(params[:, 3].max() - y0) + H, int(params[:, 2].max() - x0) + W, 3), np.uint8)
    for k, img in frames:  # integer offsets: each frame pasted as it is, the last on top
        x, y = int(params[k, 2] - x0), int(params[k, 3] - y0)
        ref[y:y + H, x:x + W] = img
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "m.png")), ref)
    # the default call (no method) is still last-on-top, and blend=True still the feather average
    render_mosaic(tmp_path / "d.png", params, (W, H), frames)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "d.png")), ref)


def test_config_renders_the_seamless_mosaic_and_its_pictures(tmp_path):
    frames, params, _ = _survey(n=20, seed=4)
    m = load_config()["mosaic"]
    assert m["method"] == "multiband" and m["illumination"] != "none"
    info = render_mosaic(tmp_path / "mosaic.png", params, (W, H), frames, config=m)
    for name in ("mosaic.png", "mosaic.pgw", "seams.png", "flatfield.png"):
        assert (tmp_path / name).is_file()
    rep = info["report"]
    assert rep["method"] == "multiband" and rep["files"]["seams"] == "seams.png"
    assert cv2.imread(str(tmp_path / "seams.png")).shape == cv2.imread(str(tmp_path / "mosaic.png")).shape
    with pytest.raises(Exception, match="mosaic.method"):
        render_mosaic(tmp_path / "x.png", params, (W, H), frames, method="median")


def _seam_steps(mosaic, seams, truth):
    """Mean ``|log(mosaic / truth)|`` change over 2 px (grey) ``(across a seam, within a frame)``: pixel pairs of
    two frames' colours in ``seams`` (seams.png) with the seam between them, and pairs of one frame's colour."""
    key = seams.astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])
    colours, counts = np.unique(key, return_counts=True)
    frame = np.isin(key, colours[counts >= 200])  # a frame's colour: not the seams, uncovered, or the digits
    frame &= (key != 0) & (key != 40 * 0x010101)
    rho = np.log(np.maximum(mosaic.mean(axis=2), 1.0) / truth.mean(axis=2))
    across, within = [], []
    for a, b in (((slice(None), slice(0, -2)), (slice(None), slice(2, None))),
                 ((slice(0, -2), slice(None)), (slice(2, None), slice(None)))):
        both = frame[a] & frame[b]
        step = np.abs(rho[a] - rho[b])
        across.append(step[both & (key[a] != key[b])])
        within.append(step[both & (key[a] == key[b])])
    across, within = np.concatenate(across), np.concatenate(within)
    assert len(across) > 500  # the seams of 20 frames
    return across.mean(), within.mean()


def test_the_blend_leaves_no_step_at_the_seams_where_hard_seams_do(tmp_path):
    """Frames whose exposures differ by up to +-25 %, gains left uncorrected: the default blend (multi-band) crosses
    each seam of seams.png with a step several times smaller than hard seams on the same seams (``nearest``)."""
    rng = np.random.default_rng(12)
    n, tex = 20, _texture(12)
    off = np.stack([rng.integers(0, tex.shape[1] - W, n), rng.integers(0, tex.shape[0] - H, n)], 1)
    gains = rng.uniform(0.75, 1.25, n)
    frames = [(k, np.clip(tex[y:y + H, x:x + W] * gains[k] + 0.5, 0, 255).astype(np.uint8))
              for k, (x, y) in enumerate(off)]
    params = np.column_stack([np.ones(n), np.zeros(n), off[:, 0], off[:, 1]]).astype(np.float64)
    default = load_config()["mosaic"]
    steps, seams = {}, {}
    for name in ("default", "nearest"):
        m = dict(default, illumination="none", frame_gain=False, tiled="off", pictures=True)
        if name == "nearest":
            m["method"] = "nearest"
        info = render_mosaic(tmp_path / name / "mosaic.png", params, (W, H), frames, config=m)
        x0, y0 = (int(v) for v in info["report"]["origin"])
        mosaic = cv2.imread(str(tmp_path / name / "mosaic.png")).astype(np.float64)
        seams[name] = cv2.imread(str(tmp_path / name / "seams.png"))
        truth = tex[y0:y0 + mosaic.shape[0], x0:x0 + mosaic.shape[1]].astype(np.float64)
        steps[name] = _seam_steps(mosaic, seams[name], truth)
    np.testing.assert_array_equal(seams["default"], seams["nearest"])  # the same seams, blended or not
    (hard, hard_within), (blend, _) = steps["nearest"], steps["default"]
    # measured: hard seams 0.144 across against 0.002 within a frame; the blend 0.021 across
    assert hard > 20 * hard_within
    assert blend < 0.3 * hard, steps


def test_a_blurred_frame_gives_its_cell_to_sharper_neighbours():
    from gapmap.io._mosaic import blur_penalty, label_box
    from gapmap.io._mosaic._seams import centre_distance_map

    frames, params, _ = _survey(n=40, seed=6, light=False)
    n, k = len(params), 0
    boxes = np.column_stack([params[:, 2], params[:, 3], params[:, 2] + W, params[:, 3] + H]).astype(int)
    affines = {i: np.array([[1.0, 0, params[i, 2]], [0, 1.0, params[i, 3]], [0, 0, 1.0]]) for i in range(n)}
    box = (0, 0, int(boxes[:, 2].max()), int(boxes[:, 3].max()))
    area = {}
    for name in ("sharp", "blurred"):
        imgs = list(frames)
        if name == "blurred":
            imgs[k] = (k, cv2.blur(imgs[k][1], (25, 1)))  # motion blur
        store = FrameStore.from_images(imgs, n, (W, H), 1.0, np.ones(n, bool))
        pen = blur_penalty(store.sharpness, store.present)
        lab = label_box(list(range(n)), affines, boxes, centre_distance_map(W, H), box, pen)
        area[name] = int((lab == k).sum())
    assert area["sharp"] > 1000 and area["blurred"] < 0.3 * area["sharp"]
    pen = blur_penalty(np.array([1.0, 1.0, 0.25, 1.0]), np.ones(4, bool))
    assert pen[2] == pytest.approx(1.0) and (pen[[0, 1, 3]] == 0).all()


def test_sharpness_of_a_large_frame_at_half_resolution_ranks_blur_as_the_full_measure():
    """1080p frames are measured at half resolution; only ratios between frames of a survey count
    (`blur_penalty`): a motion-blurred frame's ratio to a sharp one within 15 % of the full-resolution ratio."""
    from gapmap.io._mosaic._store import frame_sharpness

    def full(img):
        g = cv2.GaussianBlur(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 2.0)
        return float(np.mean(cv2.Sobel(g, cv2.CV_32F, 1, 0) ** 2 + cv2.Sobel(g, cv2.CV_32F, 0, 1) ** 2))

    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8), (0, 0), 2.5)
    for k in (9, 25, 45):
        blurred = cv2.blur(img, (k, 1))
        half = frame_sharpness(blurred) / frame_sharpness(img)
        assert half < 0.7 and half == pytest.approx(full(blurred) / full(img), rel=0.15)


def test_a_downscaled_seamless_mosaic_matches_the_full_one(tmp_path):
    from gapmap.io._mosaic import canvas_matrix

    frames, params, _ = _survey(n=30, seed=7)
    kw = dict(method="multiband", illumination="overlaps", frame_gain=True)
    full = render_mosaic(tmp_path / "f.png", params, (W, H), frames, **kw)
    small = render_mosaic(tmp_path / "s.png", params, (W, H), frames, **kw,
                          max_pixels=full["size"][0] * full["size"][1] // 9)
    assert small["scale"] < 0.4 and small["warning"]
    a = cv2.imread(str(tmp_path / "f.png")).astype(np.float32)
    b = cv2.imread(str(tmp_path / "s.png")).astype(np.float32)
    # the full mosaic, low-passed and resampled on the small canvas through both world transforms
    M = canvas_matrix(full["scale"], np.array(full["report"]["origin"])) @ np.linalg.inv(
        canvas_matrix(small["scale"], np.array(small["report"]["origin"])))
    a = cv2.warpAffine(cv2.GaussianBlur(a, (0, 0), 1.2), M[:2], (b.shape[1], b.shape[0]),
                       flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    inner = cv2.erode((b.max(axis=2) > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    diff = np.abs(cv2.GaussianBlur(a, (0, 0), 1.0) - cv2.GaussianBlur(b, (0, 0), 1.0))[inner]
    assert inner.mean() > 0.5 and diff.mean() < 1.5  # the same picture, blended over the same mosaic width


def test_run_outputs_carry_the_world_file_in_the_report(tmp_path):
    """`gapmap._run.render_outputs` (what `gapmap run` and the baselines call) with the default config."""
    from types import SimpleNamespace

    from gapmap._records import MapResult
    from gapmap._run import render_outputs

    frames, params, _ = _survey(n=12, seed=8)
    names = [f"f{k}.png" for k in range(len(params))]
    result = MapResult(names=names, params=params, std=None, marginals=None, components=np.zeros(len(names), int),
                       pairs=[], image_size=(W, H), report={})
    source = [SimpleNamespace(name=names[k], image=img) for k, img in frames]
    info = render_outputs(tmp_path, source, result, load_config(), quiet=True)
    rep = info["report"]
    for name in ("mosaic.png", "mosaic.pgw", "seams.png", "flatfield.png", "trajectory.png"):
        assert (tmp_path / name).is_file()
    assert [float(v) for v in (tmp_path / "mosaic.pgw").read_text().split()] == rep["world_file"]
    assert rep["world_file"][4:] == [params[:, 2].min(), -params[:, 3].min()] and rep["method"] == "multiband"
    assert {"size", "scale", "warning"} <= set(rep)  # what report.json's "mosaic" held before
    if importlib.util.find_spec("pyvips") is None:
        return
    # the mosaic of a dive: every file it writes is one the run's manifest names (what --force may remove)
    from gapmap._run import OUTPUT_FILES

    cfg = load_config(sets=["mosaic.tiled=both", "mosaic.pictures=false"])
    rep = render_outputs(tmp_path / "dive", source, result, cfg, quiet=True)["report"]
    assert set(rep["tiled"]["files"].values()) <= set(OUTPUT_FILES)
    assert {p.name for p in (tmp_path / "dive").iterdir()} <= set(OUTPUT_FILES)


def test_overlaps_see_no_veil_where_there_is_none():
    """The veil search (``I = L T g + c``) is conservative: a veil-free survey gets c = 0 in every channel (a wrong
    veil would bend the whole correction; it is weakly observable: ~1 % of the overlap residual)."""
    frames, params, _ = _survey(n=60, seed=9)
    store = FrameStore.from_images(frames, len(params), (W, H), 1.0, np.ones(len(params), bool))
    assert np.all(estimate_illumination(store, params, "overlaps", gain=True).veil == 0)


def test_frames_beyond_the_memory_budget_go_to_a_temporary_file(tmp_path):
    frames, params, _ = _survey(n=20, seed=10)
    kw = dict(method="multiband", illumination="overlaps", frame_gain=True)
    render_mosaic(tmp_path / "ram.png", params, (W, H), frames, **kw)
    render_mosaic(tmp_path / "disk.png", params, (W, H), frames, memory_mb=0, **kw)  # every frame in the file
    assert (tmp_path / "ram.png").read_bytes() == (tmp_path / "disk.png").read_bytes()
    store = FrameStore(3, (W, H), 1.0, budget_bytes=0)
    assert store.on_disk
    img = np.arange(H * W * 3, dtype=np.uint8).reshape(H, W, 3)
    store.put(1, img)
    np.testing.assert_array_equal(store.get(1), img)
    assert not store.get(2).any() and not store.get(0).any()  # never written: black, like an in-memory store
    store.close()


# ------------------------------------------------------------------ the tiled full-resolution mosaic (a whole dive)
def _pages(path):
    """Every level of a pyramidal TIFF as ``(h, w, 3)`` uint8 BGR, full resolution first."""
    pyvips = pytest.importorskip("pyvips")
    n = pyvips.Image.new_from_file(str(path)).get("n-pages")
    return [pyvips.Image.new_from_file(str(path), page=p).numpy()[..., ::-1] for p in range(n)]


def _world(path):
    return [float(v) for v in path.read_text().split()]


def test_tiled_output_is_the_png_at_full_resolution_with_a_consistent_pyramid(tmp_path):
    pytest.importorskip("pyvips")
    frames, params, _ = _survey(n=24, seed=11)
    kw = dict(method="multiband", illumination="affine", frame_gain=True, tile_px=128)
    png = render_mosaic(tmp_path / "png" / "mosaic.png", params, (W, H), frames, **kw)
    info = render_mosaic(tmp_path / "t" / "mosaic.png", params, (W, H), frames, tiled="both",
                         tiled_compression="deflate", **kw)
    t = tmp_path / "t"
    rep = info["report"]["tiled"]
    assert rep["files"] == {"tiff": "mosaic.tif", "tiff_world_file": "mosaic.tfw", "dzi": "mosaic.dzi",
                            "dzi_tiles": "mosaic_files", "viewer": "mosaic.html"}
    ref = cv2.imread(str(tmp_path / "png" / "mosaic.png"))
    levels = _pages(t / "mosaic.tif")
    np.testing.assert_array_equal(levels[0], ref)  # lossless tiles: the one-PNG rendering, pixel for pixel
    # the canvas fits max_pixels: mosaic.png is the full resolution too, and both world files are mosaic.pgw's
    np.testing.assert_array_equal(cv2.imread(str(t / "mosaic.png")), ref)
    assert _world(t / "mosaic.tfw") == _world(t / "mosaic.pgw") == _world(tmp_path / "png" / "mosaic.pgw")
    assert len(levels) == rep["levels"] >= 2 and rep["size"] == png["report"]["size"]
    for a, b in zip(levels, levels[1:]):  # level L+1 = level L, 2x2 means (floor sizes)
        h, w = b.shape[:2]
        assert (h, w) == (a.shape[0] // 2, a.shape[1] // 2)
        mean = a[:2 * h, :2 * w].astype(np.float32).reshape(h, 2, w, 2, 3).mean(axis=(1, 3))
        assert np.abs(mean - b).max() <= 1.0
    # Deep Zoom: the full level is the mosaic again, in 256 px tiles; the viewer page knows its size
    maxlevel = int(np.ceil(np.log2(max(ref.shape[:2]))))
    tile = cv2.imread(str(t / "mosaic_files" / str(maxlevel) / "1_0.png"))
    np.testing.assert_array_equal(tile, ref[:256, 256:512])
    assert f'"width": {ref.shape[1]}, "height": {ref.shape[0]}' in (t / "mosaic.html").read_text()


def test_tiled_overview_is_the_reduced_full_level_and_shares_its_georeferencing(tmp_path):
    pytest.importorskip("pyvips")
    frames, params, _ = _survey(n=24, seed=12)
    kw = dict(method="multiband", illumination="none", tile_px=96)
    full = render_mosaic(tmp_path / "f.png", params, (W, H), frames, **kw)
    Wf, Hf = full["size"]
    info = render_mosaic(tmp_path / "mosaic.png", params, (W, H), frames, tiled="tiff", tiled_compression="deflate",
                         max_pixels=Wf * Hf // 10, seams_path=tmp_path / "seams.png", **kw)
    f = info["report"]["tiled"]["overview_factor"]
    assert f == 4 and info["warning"] is None and info["scale"] == 0.25
    level0 = _pages(tmp_path / "mosaic.tif")[0]
    np.testing.assert_array_equal(level0, cv2.imread(str(tmp_path / "f.png")))
    ov = cv2.imread(str(tmp_path / "mosaic.png"))
    assert ov.shape == (-(-Hf // f), -(-Wf // f), 3) == cv2.imread(str(tmp_path / "seams.png")).shape
    h, w = Hf // f, Wf // f  # whole blocks: the overview is the f x f mean of the full level
    mean = level0[:h * f, :w * f].astype(np.float32).reshape(h, f, w, f, 3).mean(axis=(1, 3))
    assert np.abs(mean - ov[:h, :w]).max() <= 1.0
    # the same world point under both world files: overview pixel (c, r) is the centre of full pixels
    # [c f, (c + 1) f) x [r f, (r + 1) f)
    A, D, B, E, C, F = _world(tmp_path / "mosaic.pgw")
    a, d, b, e, c0, f0 = _world(tmp_path / "mosaic.tfw")
    assert _world(tmp_path / "mosaic.tfw") == full["report"]["world_file"]
    for col, row in ((0, 0), (17, 5), (w - 1, h - 1)):
        fc, fr = (col + 0.5) * f - 0.5, (row + 0.5) * f - 0.5
        assert (A * col + B * row + C, D * col + E * row + F) == pytest.approx((a * fc + b * fr + c0,
                                                                                d * fc + e * fr + f0))
    assert info["report"]["world_file"] == [A, D, B, E, C, F]


def test_auto_writes_the_tiled_output_only_when_the_canvas_exceeds_max_pixels(tmp_path):
    pytest.importorskip("pyvips")
    frames, params, _ = _survey(n=12, seed=13)
    m = load_config()["mosaic"]
    assert m["tiled"] == "auto"
    small = render_mosaic(tmp_path / "a" / "mosaic.png", params, (W, H), frames, config=m)
    assert "tiled" not in small["report"] and not (tmp_path / "a" / "mosaic.tif").exists()
    Wf, Hf = small["size"]
    big = render_mosaic(tmp_path / "b" / "mosaic.png", params, (W, H), frames, config={**m, "max_pixels": Wf * Hf // 2})
    assert big["report"]["tiled"]["format"] == "tiff" and big["report"]["tiled"]["size"] == [Wf, Hf]
    assert big["report"]["files"]["tiff"] == "mosaic.tif" and big["report"]["tiled"]["bytes"] > 0
    assert (tmp_path / "b" / "mosaic.tif").is_file() and big["size"] == (-(-Wf // 2), -(-Hf // 2))
    # a classic method draws one canvas: "auto" keeps the downscaled PNG and says why
    old = render_mosaic(tmp_path / "c" / "mosaic.png", params, (W, H), frames,
                        config={**m, "method": "last_on_top", "max_pixels": Wf * Hf // 2})
    assert "tiled" not in old["report"] and "no tiled" in old["warning"]


def test_tiled_output_errors_are_one_line(tmp_path, monkeypatch):
    from gapmap import ConfigError
    from gapmap._run import OUTPUT_FILES

    frames, params, _ = _survey(n=4, seed=14)
    with pytest.raises(ConfigError, match="mosaic.method"):
        render_mosaic(tmp_path / "m.png", params, (W, H), frames, method="feather", tiled="tiff")
    with pytest.raises(ConfigError, match="mosaic.tiled must be"):
        render_mosaic(tmp_path / "m.png", params, (W, H), frames, method="nearest", tiled="png")
    with pytest.raises(ConfigError, match="mosaic.tiled_compression"):
        render_mosaic(tmp_path / "m.png", params, (W, H), frames, method="nearest", tiled="off",
                      tiled_compression="lzw")
    monkeypatch.setitem(__import__("sys").modules, "pyvips", None)  # as if not installed
    with pytest.raises(ConfigError, match="pip install pyvips pyvips-binary") as e:
        render_mosaic(tmp_path / "m.png", params, (W, H), frames, method="nearest", tiled="dzi")
    assert "\n" not in str(e.value)
    info = render_mosaic(tmp_path / "m.png", params, (W, H), frames, method="nearest", tiled="auto", max_pixels=10_000)
    assert "pip install pyvips" in info["warning"] and "tiled" not in info["report"]  # "auto" falls back
    assert {"mosaic.tif", "mosaic.tfw", "mosaic.dzi", "mosaic.html"} <= set(OUTPUT_FILES)


def test_a_failing_tile_renderer_leaves_no_partial_tiled_file(tmp_path):
    pytest.importorskip("pyvips")
    from gapmap.io._mosaic import write_tiled

    def strips():
        yield np.zeros((64, 300, 3), np.uint8)
        raise KeyboardInterrupt  # e.g. Ctrl-C while a tile renders: re-raised as it is, not as a libvips error

    for fmt in ("tiff", "dzi"):
        with pytest.raises(KeyboardInterrupt):
            write_tiled(tmp_path / "mosaic.png", strips(), (300, 200), fmt, [1.0, 0.0, 0.0, -1.0, 0.0, 0.0])
        assert list(tmp_path.iterdir()) == []


def test_the_seam_picture_in_bands_is_the_picture_in_one_pass():
    from gapmap.io._mosaic._seams import label_colours

    rng = np.random.default_rng(4)
    labels = np.repeat(np.repeat(rng.integers(-1, 5000, (60, 50)), 7, 0), 5, 1)[:413, :247].astype(np.int32)
    whole = label_colours(labels, rows=len(labels))
    assert np.array_equal(label_colours(labels, rows=64), whole) and np.array_equal(label_colours(labels, rows=1), whole)
    assert not whole[labels < 0].any()


@pytest.mark.parametrize("field", [True, False])
def test_illumination_kernels_apply_the_numpy_expression(field):
    """`Illumination.apply`'s one-pass kernels against the numpy expression they replace, on random frames,
    fields, gains and veils, grey levels 0 and 255 included (saturation both ways): within one grey level (the same
    bytes on the CPU the kernel was compiled for; a compiler may round a float32 product differently)."""
    from gapmap.io._mosaic._illumination import Illumination

    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    img[0, :5] = 0
    img[1, :5] = 255
    scale = rng.uniform(0.3, 2.5, img.shape).astype(np.float32) if field else None
    offset = rng.uniform(-60, 60, img.shape).astype(np.float32) if field else None
    gain = rng.uniform(0.7, 1.4, (4, 3)).astype(np.float32)
    for veil in (None, np.array([4.0, -3.0, 0.5], np.float32)):
        il = Illumination("overlaps", scale, offset, gain, None, veil)
        for k in range(4):
            got, want = il.apply(img, k), il._corrected_numpy(img, k, scale, offset)
            assert got.dtype == np.uint8 and got.shape == img.shape
            assert np.abs(got.astype(int) - want).max() <= 1
            assert (got == 0).any() and (got == 255).any()


def test_the_seam_kernel_gives_the_labels_of_the_numpy_expression():
    """`_seams._nearer` (one pass) against the numpy form it replaced, on frames at random poses with blur
    penalties, equal distances (ties: the later frame) and a box larger than some frames."""
    import cv2

    from gapmap.io._mosaic._seams import _OUTSIDE, centre_distance_map, label_box

    def reference(frames, affines, boxes, dmap, box, penalty):
        x0, y0, x1, y1 = box
        labels = np.full((y1 - y0, x1 - x0), -1, np.int32)
        best = np.full((y1 - y0, x1 - x0), np.inf, np.float32)
        for k in frames:
            bx0, by0 = max(int(boxes[k, 0]), x0), max(int(boxes[k, 1]), y0)
            bx1, by1 = min(int(boxes[k, 2]), x1), min(int(boxes[k, 3]), y1)
            if bx1 <= bx0 or by1 <= by0:
                continue
            T = np.array([[1.0, 0.0, -bx0], [0.0, 1.0, -by0], [0.0, 0.0, 1.0]]) @ affines[k]
            wd = cv2.warpAffine(dmap, T[:2], (bx1 - bx0, by1 - by0), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(_OUTSIDE, 0.0, 0.0, 0.0))
            d = np.where(wd[..., 1] >= 0.9999, wd[..., 0] + (0.0 if penalty is None else penalty[k]), np.inf)
            sub = best[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0]
            win = (d <= sub) & np.isfinite(d)
            sub[win] = d[win]
            labels[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0][win] = k
        return labels

    rng = np.random.default_rng(3)
    dmap = centre_distance_map(64, 48)
    affines, boxes = {}, np.zeros((7, 4), int)
    for k in range(7):
        th, s = rng.uniform(-np.pi, np.pi), rng.uniform(0.8, 1.3)
        t = rng.uniform(20, 120, 2) if k != 6 else affines[5][:2, 2]  # frame 6 on frame 5: every distance a tie
        th, s = (th, s) if k != 6 else (np.arctan2(affines[5][1, 0], affines[5][0, 0]), np.hypot(*affines[5][:2, 0]))
        affines[k] = np.array([[s * np.cos(th), -s * np.sin(th), t[0]], [s * np.sin(th), s * np.cos(th), t[1]],
                               [0.0, 0.0, 1.0]])
        c = affines[k][:2, :2] @ np.array([[0, 63, 63, 0], [0, 0, 47, 47]]) + affines[k][:2, 2:]
        boxes[k] = [np.floor(c[0].min()) - 1, np.floor(c[1].min()) - 1, np.ceil(c[0].max()) + 2, np.ceil(c[1].max()) + 2]
    penalty = rng.uniform(0, 0.5, 7).astype(np.float32)
    penalty[6] = penalty[5]
    for pen in (None, penalty):
        for box in ((0, 0, 200, 200), (30, 40, 90, 110)):
            got = label_box(list(range(7)), affines, boxes, dmap, box, pen)
            assert np.array_equal(got, reference(range(7), affines, boxes, dmap, box, pen))
    assert (got == 6).any() and not (got == 5).any()  # the tie went to the later frame


def test_the_blend_rounds_to_pixels_as_numpy_does():
    from gapmap.io._mosaic._tiles import _to_pixels

    rng = np.random.default_rng(5)
    img = rng.uniform(-3.0, 258.0, (40, 50, 3)).astype(np.float32)
    img[0, :6, 0] = [-0.5, -0.4999, 0.4999, 0.5, 254.5, 254.4999]
    out = np.empty((33, 47, 3), np.uint8)
    _to_pixels(img, out)
    assert np.array_equal(out, np.clip(img[:33, :47] + 0.5, 0, 255).astype(np.uint8))


def test_the_pyramid_accumulation_kernel_is_the_numpy_expression():
    from gapmap.io._mosaic._tiles import _accumulate

    rng = np.random.default_rng(7)
    g, up = (rng.uniform(0, 255, (24, 40, 3)).astype(np.float32) for _ in range(2))
    m = (rng.uniform(0, 1, (24, 40)) * (rng.uniform(0, 1, (24, 40)) > 0.3)).astype(np.float32)
    for top in (False, True):
        num, den = rng.uniform(-5, 5, (40, 64, 3)).astype(np.float32), rng.uniform(0, 2, (40, 64)).astype(np.float32)
        ref_num, ref_den = num.copy(), den.copy()
        lap = g.copy() if top else g - up
        ref_num[8:32, 16:56] += np.multiply(lap, m[..., None], out=None if top else lap)
        ref_den[8:32, 16:56] += m
        _accumulate(g, up, np.bool_(top), m, num, den, np.int64(8), np.int64(16))
        assert np.array_equal(num, ref_num) and np.array_equal(den, ref_den)
