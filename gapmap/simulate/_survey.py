"""Render a synthetic survey with exact ground truth, and write it to a folder.

Frame i is rendered by warping the texture with ``G_i`` (frame pixels -> texture pixels,
``cv2.warpAffine(..., WARP_INVERSE_MAP)`` samples texture at ``G_i x`` for every frame pixel ``x``, pixel
centres at integers as in INTERFACE.md). The ground truth is ``H_i = inv(G_0) G_i`` (frame i -> frame 0
pixels), with frame 0 the first frame of the WRITTEN order (after ``shuffle``).
"""

from __future__ import annotations

import dataclasses
import json

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .._config import load_config
from .._errors import ConfigError, InputError
from .._outdir import refuse_symlinks
from ..io._png import write_png
from ..geometry import host
from ._overlap import components, consecutive_overlaps, footprints, overlapping_pairs
from ._texture import TiledSeabed, procedural_seabed
from ._trajectory import PRESETS, Preset, generate_poses, pick_frames, pose_matrices

DEFAULT_IMAGE_SIZE = (512, 384)  # (w, h) original px of a preset without its own image_size
OUTPUT_FILES = ("groundtruth.csv", "true_pairs.csv", "meta.json", "overview.png")
# meta.json's ``components``: frames linked by pairs overlapping at least this fraction of frame j's area. A
# sliver of overlap does not join a survey: a feature matcher needs a real shared area (at 30 % the
# 256x192-processed frames still give dozens of MSAC inliers; below ~20 % registration is unreliable).
COMPONENT_MIN_OVERLAP = 0.3


def _is_simulated_survey(out: Path) -> bool:
    try:
        meta = json.loads((out / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and "preset" in meta and "files" in meta


# What one simulated frame costs at most: its PNG (noisy texture barely compresses: 3.3 KB a 32x32 frame measured)
# plus its rows of the tables on disk; its pose, random generator and pair records in memory (317 MB peak at 2000
# frames of 32x32, the interpreter included).
_FRAME_DISK_EXTRA = 1 << 10
_FRAME_MEMORY = 16 << 10


def _check_resources(out: Path, n: int, width: int, height: int) -> None:
    """Refuse, before any work, a survey whose frames cannot fit on the disk under ``out`` or in memory (one line
    with the estimate and the frame count that would fit): ``--frames 1000000000`` grew 75 MB/s with no output."""
    import shutil

    from .._schema import physical_memory

    per_disk = 3 * width * height + _FRAME_DISK_EXTRA
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    try:
        free = shutil.disk_usage(base).free
    except OSError:
        free = None
    memory = 0.8 * physical_memory()
    gib = 1 << 30
    fit = int(min(memory / _FRAME_MEMORY, free / per_disk if free is not None else float("inf")))
    if n * per_disk > (free if free is not None else float("inf")):
        raise ConfigError(f"{n} frames of {width}x{height} px need about {n * per_disk / gib:.1f} GiB of disk, "
                          f"{free / gib:.1f} GiB are free under {base}: at most {fit} frames fit")
    if n * _FRAME_MEMORY > memory:
        raise ConfigError(f"{n} frames need about {n * _FRAME_MEMORY / gib:.1f} GiB of memory to simulate, this "
                          f"machine allows {memory / gib:.1f} GiB: at most {fit} frames fit")


def _check_out_dir(out: Path, force: bool, files: tuple[str, ...] = OUTPUT_FILES) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"output path exists and is not a folder: {out}")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise InputError(f"output folder {out} is not empty (use --force to overwrite)")
        refuse_symlinks(out, [*files, "images"])  # never a user's frames behind a link out of the folder
        # Only what a survey writes is removed, and only from a folder that holds a survey: other files of the
        # user stay, and a user's own groundtruth.csv in a folder gapmap did not write is never touched.
        ours = any((out / name).exists() for name in files) or (out / "images").is_dir()
        if ours and not _is_simulated_survey(out):
            raise InputError(f"{out} holds files named like a survey's but no survey written by gapmap simulate "
                             "(no meta.json of one): refusing to overwrite them, --force or not")
        for name in files:
            (out / name).unlink(missing_ok=True)
        images = out / "images"
        if images.is_dir():
            for f in images.glob("frame_*.png"):
                f.unlink()


def _load_source(source: str | Path) -> np.ndarray:
    from ..io._loaders import read_image  # the loaders own image decoding (16-bit, grey, alpha)

    img = read_image(Path(source))
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return img


def _render(texture: np.ndarray, G: np.ndarray, width: int, height: int) -> np.ndarray:
    """Warp the texture into one ``height x width`` frame (float32 BGR, 0..255)."""
    s = float(np.hypot(G[0, 0], G[1, 0]))
    tiled = isinstance(texture, TiledSeabed)
    if s > 1.05 or tiled:
        # Sampling a finer texture: low-pass a crop first (anti-aliasing), then warp from the crop. A tiled
        # texture is only ever read through a crop.
        quad = (G @ np.array([[0, 0, 1], [width - 1, 0, 1], [width - 1, height - 1, 1], [0, height - 1, 1.0]]).T)
        pad = 8
        x0, y0 = np.floor(quad[:2].min(1)).astype(int) - pad
        x1, y1 = np.ceil(quad[:2].max(1)).astype(int) + pad
        x0, y0 = max(x0, 0), max(y0, 0)
        crop = texture.region(x0, y0, x1 + 1, y1 + 1) if tiled else texture[y0:y1 + 1, x0:x1 + 1]
        if s > 1.05:
            crop = cv2.GaussianBlur(crop, (0, 0), 0.5 * np.sqrt(s * s - 1.0))
        G = G.copy()
        G[0, 2] -= x0
        G[1, 2] -= y0
        src = crop
    else:
        src = texture
    out = cv2.warpAffine(src, G[:2], (width, height), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT101)
    return out.astype(np.float32)


def _motion_blur(img: np.ndarray, length: int, angle: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    d = np.array([np.cos(angle), np.sin(angle)]) * c
    cv2.line(k, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))),
             1.0, 1, cv2.LINE_AA)
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT101)


def _low_texture(img: np.ndarray, sigma: float, contrast: float) -> np.ndarray:
    smooth = cv2.GaussianBlur(img, (0, 0), sigma)
    return smooth + contrast * (img - smooth)


def _degrade(img: np.ndarray, rng: np.random.Generator, cfg: dict[str, Any], light: np.ndarray) -> np.ndarray:
    """Underwater look: non-uniform light, attenuation + blue-green backscatter, mild blur, sensor noise."""
    gain = np.asarray(cfg["colour_gain_bgr"], np.float32)
    haze = np.asarray(cfg["haze_bgr"], np.float32) * 255.0
    h = float(cfg["haze"])
    flicker = float(rng.uniform(0.92, 1.05))  # strobe / sun flicker from frame to frame
    img = img * (light[..., None] * flicker) * gain * (1.0 - h) + h * haze
    if cfg["blur_sigma_px"] > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(cfg["blur_sigma_px"]))
    if cfg["noise_std"] > 0:
        img = img + rng.normal(0.0, float(cfg["noise_std"]), img.shape).astype(np.float32)
    return img


def _light_field(width: int, height: int, strength: float, rng: np.random.Generator) -> np.ndarray:
    """``(H, W)`` vehicle light: radial fall-off about an off-centre spot plus a gentle gradient."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    cx, cy = (width - 1) * rng.uniform(0.4, 0.6), (height - 1) * rng.uniform(0.35, 0.55)
    r2 = ((xx - cx) / (0.5 * width)) ** 2 + ((yy - cy) / (0.5 * width)) ** 2
    grad = 1.0 + 0.1 * ((xx / width - 0.5) * rng.uniform(-1, 1) + (yy / height - 0.5) * rng.uniform(-1, 1))
    return (np.clip(1.0 - strength * r2 / 1.6, 0.25, 1.0) * grad * 1.08).astype(np.float32)


def _dashed_line(img, p, q, colour, thickness, dash=12):
    p, q = np.asarray(p, float), np.asarray(q, float)
    n = max(1, int(np.linalg.norm(q - p) / dash))
    for k in range(0, n, 2):
        a, b = p + (q - p) * k / n, p + (q - p) * min(k + 1, n) / n
        cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), colour, thickness, cv2.LINE_AA)


def _tiled_thumbnail(texture: TiledSeabed, f: float) -> np.ndarray:
    """The whole tiled texture at scale ``f``, one tile-sized block at a time (never the full texture)."""
    H, W = texture.shape[:2]
    out = np.zeros((max(1, int(round(H * f))), max(1, int(round(W * f))), 3), np.uint8)
    t = texture.tile
    for y in range(0, H, t):
        for x in range(0, W, t):
            oy0, ox0 = int(round(y * f)), int(round(x * f))
            oy1, ox1 = min(int(round(min(y + t, H) * f)), out.shape[0]), min(int(round(min(x + t, W) * f)), out.shape[1])
            if oy1 > oy0 and ox1 > ox0:
                out[oy0:oy1, ox0:ox1] = cv2.resize(texture.region(x, y, x + t, y + t), (ox1 - ox0, oy1 - oy0),
                                                   interpolation=cv2.INTER_AREA)
    return out


def _overview(texture, G, width, height, jumps_nonoverlap, blurred, low, max_px) -> np.ndarray:
    """Footprints and centres over the texture (the paper's Fig. 2): non-overlapping consecutive pairs
    dashed red, blurred frames magenta, low-texture frames cyan, the first frame green."""
    f = min(1.0, max_px / max(texture.shape[:2]))
    if isinstance(texture, TiledSeabed):
        img = _tiled_thumbnail(texture, f)
    else:
        img = cv2.resize(texture, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1 else texture.copy()
    quads = footprints(host.from_matrix(G), width, height) * f
    centres = (G[:, :2, :2] @ np.array([(width - 1) / 2.0, (height - 1) / 2.0]) + G[:, :2, 2]) * f
    layer = img.copy()
    for q in quads:
        cv2.polylines(layer, [np.round(q).astype(np.int32)], True, (255, 255, 255), 1, cv2.LINE_AA)
    img = cv2.addWeighted(layer, 0.35, img, 0.65, 0)
    t = max(1, int(round(max(img.shape[:2]) / 800)))
    bad = set(int(k) for k in jumps_nonoverlap)
    for k in range(len(centres) - 1):
        if k in bad:
            _dashed_line(img, centres[k], centres[k + 1], (0, 0, 255), 2 * t)
        else:
            cv2.line(img, tuple(int(v) for v in centres[k]), tuple(int(v) for v in centres[k + 1]),
                     (0, 220, 255), t, cv2.LINE_AA)
    for k, c in enumerate(centres):
        colour = (255, 0, 255) if k in blurred else (255, 255, 0) if k in low else (0, 140, 255)
        cv2.circle(img, tuple(int(v) for v in c), 2 * t, colour, -1, cv2.LINE_AA)
    cv2.polylines(img, [np.round(quads[0]).astype(np.int32)], True, (0, 255, 0), 2 * t, cv2.LINE_AA)
    return img


def _resolve_preset(preset: str | Preset | dict, side_overlap: float | None) -> tuple[str, Preset]:
    """``(name, Preset)`` from a preset name, a `Preset` or a dict of `Preset` fields (name ``"custom"``);
    ``side_overlap`` replaces the track spacing."""
    if isinstance(preset, Preset):
        name, p = "custom", preset
    elif isinstance(preset, dict):
        try:
            name, p = "custom", Preset(**preset)
        except TypeError as e:
            raise ConfigError(f"bad preset fields: {e}") from None
    elif isinstance(preset, str) and preset in PRESETS:
        name, p = preset, PRESETS[preset]
    else:
        raise ConfigError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if side_overlap is not None:
        so = float(side_overlap)
        if not 0.05 <= so <= 0.95:  # also refuses NaN
            raise ConfigError(f"side overlap must be between 0.05 and 0.95 of the frame width, got {side_overlap!r}")
        p = dataclasses.replace(p, spacing=1.0 - so, min_loop_overlap=min(p.min_loop_overlap, 0.6 * so))
    return name, p


def _check_sizes(p: Preset, n_frames: int | None, image_size, seed: int) -> tuple[int, int, int]:
    """``(n, width, height)``, refusing what cannot be simulated (`ConfigError`)."""
    n = p.frames if n_frames is None else int(n_frames)
    if n < 2:
        raise ConfigError(f"a survey needs at least 2 frames, got {n}")
    if image_size is None:
        image_size = p.image_size or DEFAULT_IMAGE_SIZE
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise ConfigError(f"image size must be two whole numbers (width, height), got {image_size!r}") from None
    if width < 32 or height < 32 or width > 8192 or height > 8192:
        raise ConfigError(f"image size must be between 32 and 8192 pixels a side, got {width}x{height}")
    if seed < 0:
        raise ConfigError(f"seed must be non-negative, got {seed}")
    return n, width, height


def _layout(rng: np.random.Generator, p: Preset, n: int, width: int, height: int,
            cfg: dict) -> tuple[np.ndarray, list[int], int, int]:
    """Poses -> ``G (n, 3, 3)`` frame -> texture pixels (texture origin at the footprints' bounding box minus
    the margin), the jump indices and the texture size ``(tex_w, tex_h)``."""
    poses, jumps = generate_poses(rng, p, n, width, height, float(cfg["jump_diagonals"]))
    scale = float(cfg["texture_scale"])
    poses = poses * np.array([scale, 1.0, scale, scale])
    G = pose_matrices(poses, width, height)
    quads = footprints(host.from_matrix(G), width, height)
    margin = int(cfg["margin_px"])
    lo, hi = quads.reshape(-1, 2).min(0), quads.reshape(-1, 2).max(0)
    tex_w, tex_h = (int(np.ceil(v)) + 2 * margin + 1 for v in (hi - lo))
    G[:, 0, 2] += margin - lo[0]
    G[:, 1, 2] += margin - lo[1]
    return G, jumps, tex_w, tex_h


def _make_texture(src_img: np.ndarray | None, tex_w: int, tex_h: int, tex_seed, G: np.ndarray,
                  cfg: dict) -> tuple[np.ndarray | TiledSeabed, float | None]:
    """The texture (an array, or a `TiledSeabed` above ``simulate.tile_texture_above_mpx``) and the resize of
    the user's ``source`` (None for the procedural seabed). Shifts ``G`` in place to a centred source."""
    if src_img is None:
        seed = int(np.random.default_rng(tex_seed).integers(2**31))
        if tex_w * tex_h > float(cfg["tile_texture_above_mpx"]) * 1e6:
            return TiledSeabed(tex_w, tex_h, seed, tile=int(cfg["texture_tile_px"])), None
        return procedural_seabed(tex_w, tex_h, seed), None
    # Fit the survey inside the user's image: resize the image, the poses stay (ground truth is
    # relative to frame 0, so the texture's own scale never shows in it).
    sh, sw = src_img.shape[:2]
    source_resize = max(tex_w / sw, tex_h / sh)
    interp = cv2.INTER_AREA if source_resize < 1 else cv2.INTER_CUBIC
    texture = cv2.resize(src_img, (max(tex_w, int(np.ceil(sw * source_resize))),
                                   max(tex_h, int(np.ceil(sh * source_resize)))), interpolation=interp)
    G[:, 0, 2] += (texture.shape[1] - tex_w) / 2.0
    G[:, 1, 2] += (texture.shape[0] - tex_h) / 2.0
    return texture, source_resize


def _ruined_frames(prng: np.random.Generator, p: Preset, n: int, jumps: list[int]):
    """Survey indices of the motion-blurred and low-texture frames (never beside a jump or each other) and
    the ``(n,)`` blur direction of every frame."""
    jump_set = set(jumps) | {k - 1 for k in jumps}
    blurred = pick_frames(prng, n, p.blurred, jump_set)
    low = pick_frames(prng, n, p.low_texture, jump_set | set(blurred) | {k + 1 for k in blurred}
                      | {k - 1 for k in blurred})
    blur_angle = prng.uniform(-0.3, 0.3, n) + np.pi / 2  # along the travel direction (frame's vertical)
    return blurred, low, blur_angle


def _render_frames(images: Path, texture, Gw, order, is_blur, is_low, blur_angle, light, frame_rngs,
                   width: int, height: int, degrade: bool, cfg: dict) -> list[str]:
    """Render and write ``images/frame_%05d.png`` in written order; returns the file names."""
    images.mkdir(parents=True, exist_ok=True)
    names = [f"frame_{k:05d}.png" for k in range(len(order))]
    png = [cv2.IMWRITE_PNG_COMPRESSION, int(cfg["png_compression"])]
    for k in range(len(order)):
        idx = int(order[k])
        img = _render(texture, Gw[k], width, height)
        if is_blur[k]:
            img = _motion_blur(img, int(cfg["motion_blur_px"]), float(blur_angle[idx]))
        if is_low[k]:
            img = _low_texture(img, float(cfg["low_texture_sigma_px"]), float(cfg["low_texture_contrast"]))
        if degrade:
            img = _degrade(img, frame_rngs[idx], cfg, light)
        try:
            write_png(images / names[k], np.clip(img + 0.5, 0, 255).astype(np.uint8), tuple(png), atomic=False)
        except OSError as e:
            raise InputError(f"could not write {images / names[k]}: {e.strerror or e}") from None
    return names


def write_true_pairs(path: Path, pairs: np.ndarray, areas: np.ndarray, frame_area: np.ndarray,
                     frames: np.ndarray | None = None) -> None:
    """``true_pairs.csv``: ``i, j, kind, overlap, intersection_px`` of ``pairs (M, 2)`` (rows of ``frame_area``,
    the frames' areas; ``frames``: the frame index of each row, default the row itself)."""
    from ..io._tables import write_table

    ij = pairs if frames is None or not len(pairs) else np.asarray(frames)[pairs]
    write_table(path, {
        "i": ij[:, 0], "j": ij[:, 1],
        "kind": np.where(ij[:, 1] == ij[:, 0] + 1, "consecutive", "loop"),
        "overlap": areas / frame_area[pairs[:, 1]] if len(pairs) else np.zeros(0),
        "intersection_px": areas,
    })


def _write_truth(out: Path, names: list[str], truth: np.ndarray, order, is_blur, is_low,
                 width: int, height: int) -> tuple[list[int], np.ndarray, np.ndarray]:
    """``groundtruth.csv`` and ``true_pairs.csv``; returns the non-overlapping consecutive pairs ``k`` (pair
    ``(k, k+1)``), the overlapping pairs and the component labels of the strong ones."""
    from ..io._tables import write_trajectory

    n = len(names)
    write_trajectory(out / "groundtruth.csv", names, truth,
                     {"survey_index": order, "blurred": is_blur.astype(int), "low_texture": is_low.astype(int)})
    tq = footprints(truth, width, height)
    cons_area = consecutive_overlaps(tq)
    non_overlap = [int(k) for k in np.nonzero(cons_area <= 0.0)[0]]  # pair (k, k+1)
    pairs, areas = overlapping_pairs(tq)
    frame_area = truth[:, 0] ** 2 * (width - 1) * (height - 1)
    write_true_pairs(out / "true_pairs.csv", pairs, areas, frame_area)
    comp = components(n, pairs[areas >= COMPONENT_MIN_OVERLAP * frame_area[pairs[:, 1]]] if len(pairs) else pairs)
    return non_overlap, pairs, comp


def simulate_survey(out_dir: str | Path, preset: str | Preset | dict = "dense", seed: int = 0,
                    n_frames: int | None = None, source: str | Path | None = None, shuffle: bool = False,
                    overview: bool = False, image_size: tuple[int, int] | None = None, force: bool = False,
                    degrade: bool = True, config: dict | None = None, side_overlap: float | None = None,
                    duration_s: float | None = None, fps: float | None = None,
                    distortion: float | None = None) -> dict:
    """Write a synthetic survey with ground truth to ``out_dir``; returns the meta (also ``meta.json``).

    ``preset``: a name in `PRESETS`, a `Preset`, or a dict of `Preset` fields (meta ``preset`` is then
    ``"custom"``). ``out_dir/images/frame_00000.png ...`` (``image_size = (w, h)`` original px; None: the
    preset's, else 512x384), ``groundtruth.csv``
    (INTERFACE.md columns, then ``survey_index``, ``blurred``, ``low_texture``), ``true_pairs.csv``
    (every pair ``i < j`` whose footprints intersect: ``i, j, kind, overlap, intersection_px`` with
    ``overlap`` the fraction of frame j's area inside frame i, by polygon clipping), ``meta.json`` and,
    with ``overview``, ``overview.png``. ``degrade=False`` renders clean frames (no light fall-off,
    colour cast, noise or blur; motion-blurred / low-texture frames stay). Deterministic for a seed.
    ``side_overlap`` (0.05-0.95): the nominal overlap of neighbouring lawnmower tracks, as a fraction of the
    frame width (track spacing ``1 - side_overlap``), instead of the preset's.

    Meta counts: ``frames``, ``jumps`` (cuts made >= ``jump_diagonals`` apart; for ``transects`` the
    cut between transects), ``blurred``, ``low_texture``, ``non_overlapping_consecutive_pairs`` (exact, by
    polygon clipping, in the written order: after ``shuffle`` nearly every pair), ``overlapping_pairs``,
    ``components`` (of the true overlap graph, pairs overlapping >= ``component_min_overlap`` = 0.3 of frame j's
    area: what a matcher can link, not slivers); lists ``jump_pairs``, ``blurred_frames``,
    ``low_texture_frames``, ``non_overlapping_pairs`` use written frame indices.
    Errors: unknown preset / bad size / fewer than 2 frames -> `ConfigError`; a non-empty ``out_dir``
    without ``force`` or an unreadable ``source`` -> `InputError` (nothing is written).

    ``preset="video"`` (`gapmap.simulate._video`) writes ``video.mp4`` (``image_size`` default 1920x1080, ``fps``
    default 30, ``n_frames`` or ``duration_s`` long, default 60 s) filmed through a barrel lens of ``distortion``
    strength (default 0.12, 0: none) and its ``calibration.yaml`` instead of ``images/``; the truth is per video
    frame (``frame_000123``, with ``time_s``) in undistorted pixels.
    """
    cfg = (config or load_config())["simulate"]
    if preset == "video":
        return _simulate_video(out_dir, seed, n_frames, source, shuffle, overview, image_size, force, degrade, cfg,
                               side_overlap, duration_s, fps, distortion)
    if duration_s is not None or fps is not None or distortion is not None:
        raise ConfigError("duration, fps and distortion are options of the video preset (--preset video)")
    name, p = _resolve_preset(preset, side_overlap)
    n, width, height = _check_sizes(p, n_frames, image_size, seed)
    out = Path(out_dir)
    src_img = _load_source(source) if source is not None else None  # bad source fails before any writing
    _check_out_dir(out, force)
    _check_resources(out, n, width, height)

    seq = np.random.SeedSequence([int(seed), 3])
    traj_seed, pick_seed, shuffle_seed, light_seed, frame_seed, tex_seed = seq.spawn(6)
    G, jumps, tex_w, tex_h = _layout(np.random.default_rng(traj_seed), p, n, width, height, cfg)
    texture, source_resize = _make_texture(src_img, tex_w, tex_h, tex_seed, G, cfg)
    blurred, low, blur_angle = _ruined_frames(np.random.default_rng(pick_seed), p, n, jumps)

    order = np.arange(n)
    if shuffle:
        order = np.random.default_rng(shuffle_seed).permutation(n)
    Gw = G[order]
    truth = host.from_matrix(np.linalg.inv(Gw[0]) @ Gw)
    truth[0] = (1.0, 0.0, 0.0, 0.0)  # exact identity, not 1e-17 noise
    is_blur = np.isin(order, blurred)
    is_low = np.isin(order, low)

    light = _light_field(width, height, float(cfg["vignetting"]), np.random.default_rng(light_seed))
    frame_rngs = [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), 4]).spawn(n)]
    names = _render_frames(out / "images", texture, Gw, order, is_blur, is_low, blur_angle, light, frame_rngs,
                           width, height, degrade, cfg)
    non_overlap, pairs, comp = _write_truth(out, names, truth, order, is_blur, is_low, width, height)

    from ..io._tables import write_json

    inv = np.argsort(order)  # survey index -> written index
    meta = {
        "preset": name, "description": p.description, "side_overlap": round(1.0 - p.spacing, 6), "seed": int(seed),
        "shuffle": bool(shuffle), "degrade": bool(degrade), "source": None if source is None else str(source),
        "source_resize": source_resize, "image_size": [width, height],
        "texture_size": [int(texture.shape[1]), int(texture.shape[0])],
        "jump_diagonals": float(cfg["jump_diagonals"]),
        "frames": n,
        "jumps": len(jumps),
        "blurred": len(blurred),
        "low_texture": len(low),
        "non_overlapping_consecutive_pairs": len(non_overlap),
        "overlapping_pairs": int(len(pairs)),
        "components": int(comp.max() + 1),
        "component_min_overlap": COMPONENT_MIN_OVERLAP,
        "jump_pairs": [[int(inv[k - 1]), int(inv[k])] for k in jumps],
        "blurred_frames": sorted(int(inv[k]) for k in blurred),
        "low_texture_frames": sorted(int(inv[k]) for k in low),
        "non_overlapping_pairs": [[k, k + 1] for k in non_overlap],
        "files": {"images": "images", "groundtruth": "groundtruth.csv", "true_pairs": "true_pairs.csv"},
    }
    if isinstance(texture, TiledSeabed):
        meta["texture_tiles"] = texture.tile
    if overview:
        ov = _overview(texture, Gw, width, height, non_overlap, set(np.nonzero(is_blur)[0].tolist()),
                       set(np.nonzero(is_low)[0].tolist()), int(cfg["overview_max_px"]))
        write_png(out / "overview.png", ov)
        meta["files"]["overview"] = "overview.png"
    write_json(out / "meta.json", meta)
    return meta


def _simulate_video(out_dir, seed, n_frames, source, shuffle, overview, image_size, force, degrade, cfg,
                    side_overlap, duration_s, fps, distortion) -> dict:
    """`simulate_survey` for ``preset="video"``: checks as the other presets, then `_video.simulate_video`."""
    from ..io._tables import write_json
    from . import _video

    if shuffle:
        raise ConfigError("a video cannot be shuffled (--shuffle is for the image presets)")
    fps = _video.FPS if fps is None else float(fps)
    n = _video.video_frame_count(n_frames, duration_s, fps)
    so = 0.3 if side_overlap is None else float(side_overlap)
    if not 0.05 <= so <= 0.95:
        raise ConfigError(f"side overlap must be between 0.05 and 0.95 of the frame width, got {side_overlap!r}")
    p = Preset(n, 0, 0, 0, 0.3, 1.0 - so, 20, image_size=_video.DEFAULT_SIZE)
    n, width, height = _check_sizes(p, n, image_size, seed)
    strength = _video.DEFAULT_STRENGTH if distortion is None else float(distortion)
    out = Path(out_dir)
    _video.check_video(n, width, height, strength, out)
    src_img = _load_source(source) if source is not None else None
    _check_out_dir(out, force, (*OUTPUT_FILES, *_video.VIDEO_FILES))

    def texture(tex_w, tex_h, tex_seed, G):
        return _make_texture(src_img, tex_w, tex_h, tex_seed, G, cfg)

    meta = _video.simulate_video(out, seed, n, width, height, fps, strength, so, degrade, overview, cfg, texture,
                                 _overview)
    meta["source"] = None if source is None else str(source)
    write_json(out / "meta.json", meta)
    return meta
