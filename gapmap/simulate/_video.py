"""The ``video`` preset: a lawnmower dive filmed at 30 fps through a wide-angle lens, written as one MP4.

The path is a `generate_poses` lawnmower (tracks at ``side_overlap``, altitude levels per track, heading and
lateral noise, jumps cut as the other presets cut them) drawn at ``COARSE_STEP`` of the frame height per pose and
interpolated ``SUBSTEPS`` times between poses (log scale, angle and position linear), so consecutive video frames
overlap ~98.5 % as 30 fps footage does; a jump is never interpolated (consecutive frames far apart).

The lens: OpenCV's ``plumb_bob`` model with barrel coefficients ``k1 = -strength, k2 = 0.15 strength`` and
``fx = fy = 0.73 w`` (a ~70-degree action camera), written to ``calibration.yaml`` in the format `gapmap run
--calibration` reads. Distorted pixel ``d`` shows the seabed point of undistorted pixel ``u = undistort(d)``
(`cv2.undistortPoints` with ``P = K``), so undistorting a frame into ``K`` (INTERFACE.md, Geometry) gives the
frame a pinhole camera would have taken; the truth ``H_i = inv(G_0) G_i`` is in those undistorted pixels.

Rendering streams: each frame is one `cv2.remap` from a window of the texture through the precomputed
``undistort`` map composed with the frame's similarity ``G_i`` (`cv2.transform`), written at once to the
`cv2.VideoWriter` (``mp4v``, in a thread); no frame is kept. Texture windows are cut a frame's size beyond the
footprint and reused while the footprint stays inside (consecutive frames move ~1.5 %), so a tiled texture is read
rarely; they are kept as BGRA, since OpenCV's 4-channel `remap` is ~2.5x faster than its 3-channel one (the alpha
is dropped after). The look (`_Look`) is two passes over the frame (a gain to float32, then offset plus a cut of a
precomputed noise field, rounded and saturated to uint8 by `cv2.add`), so a 1080p frame renders in ~20 ms of one
core and the mp4v encoder (~17 ms a frame) sets the pace.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from .._errors import ConfigError, InputError
from ..geometry import host
from ..io._png import write_png
from ._overlap import components, footprints, overlapping_pairs
from ._texture import TiledSeabed
from ._trajectory import Preset, generate_poses, pose_matrices

FPS = 30.0
SUBSTEPS = 20             # video frames per pose of the coarse lawnmower
COARSE_STEP = 0.3         # coarse along-track step / frame height: 0.3 / 20 = 1.5 % per video frame
DEFAULT_SIZE = (1920, 1080)
DEFAULT_DURATION_S = 60.0
DEFAULT_STRENGTH = 0.12   # barrel k1 = -0.12: corners move ~3.5 % of the half diagonal
FOCAL_PER_WIDTH = 0.73
SECONDS_PER_JUMP = 60.0   # one gap a minute (the dive preset's rate), the first from 20 s of video on
BLUR_BURSTS_PER_S = 0.1   # camera shakes: a few consecutive frames smeared along the travel
COMPONENT_MIN_OVERLAP = 0.25
TRUTH_PAIRS_EVERY = 10    # true_pairs.csv / components: every 10th frame (and both frames of each jump)
MP4V_BYTES_PER_PX = 0.06  # disk estimate per frame pixel (mp4v wrote 0.027 at 1080p, 0.036 at 960x540)
RENDER_BYTES_PER_PX = 120  # maps, noise field, light field, texture window, frame buffers
VIDEO_FILES = ("video.mp4", "calibration.yaml")
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)


def video_lens(width: int, height: int, strength: float = DEFAULT_STRENGTH):
    """The `Calibration` the video is filmed through: ``plumb_bob``, ``k1 = -strength``, ``k2 = 0.15 strength``,
    ``fx = fy = 0.73 width``, principal point at the frame centre (pixel-centre convention)."""
    from ..io._calibration import Calibration

    f = FOCAL_PER_WIDTH * width
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Calibration(K, [-strength, 0.15 * strength, 0.0, 0.0, 0.0], "plumb_bob", (int(width), int(height)))


def undistort_map(cal, width: int, height: int) -> np.ndarray:
    """``(height, width, 2)`` float32: for every distorted pixel ``d`` the undistorted pixel ``u`` it shows
    (`cv2.undistortPoints` into ``K``); the plain pixel grid when the lens has no distortion."""
    grid = np.dstack(np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)))
    if cal.is_identity:
        return grid.astype(np.float32)
    K = cal.camera_matrix
    u = cv2.undistortPoints(grid.reshape(-1, 1, 2), K, cal.distortion, None, None, K, _CRITERIA)
    return u.reshape(height, width, 2).astype(np.float32)


def _lens_invertible(cal, width: int, height: int) -> bool:
    """The frame's border pixels, undistorted and imaged through the lens again, land back where they were (far
    from the centre, as in the corners of a tall frame, `undistortPoints`' iteration can fail to converge)."""
    xs, ys = np.linspace(0, width - 1, 64), np.linspace(0, height - 1, 64)
    border = np.concatenate([np.column_stack([xs, np.zeros(64)]), np.column_stack([xs, np.full(64, height - 1.0)]),
                             np.column_stack([np.zeros(64), ys]), np.column_stack([np.full(64, width - 1.0), ys])])
    K = cal.camera_matrix
    u = cv2.undistortPoints(border.reshape(-1, 1, 2), K, cal.distortion, None, None, None, _CRITERIA).reshape(-1, 2)
    back, _ = cv2.projectPoints(np.column_stack([u, np.ones(len(u))]), np.zeros(3), np.zeros(3), K, cal.distortion)
    return bool(np.all(np.isfinite(back)) and np.abs(back.reshape(-1, 2) - border).max() < 0.05)


def check_video(n: int, width: int, height: int, strength: float, out: Path) -> None:
    """Refuse, in one line, a lens strength outside 0-0.5 or a video this machine cannot write (disk) or render
    (memory), before anything is written."""
    from .._schema import physical_memory

    if not (np.isfinite(strength) and 0.0 <= strength <= 0.3):
        raise ConfigError(f"distortion strength must be between 0 (none) and 0.3, got {strength!r}")
    if strength > 0 and not _lens_invertible(video_lens(width, height, strength), width, height):
        raise ConfigError(f"a barrel strength of {strength:g} cannot be inverted at the corners of {width}x{height} "
                          "frames (OpenCV's undistortPoints does not converge there): choose a smaller --distortion")

    px = width * height
    need_disk = n * px * MP4V_BYTES_PER_PX
    probe = out if out.exists() else next((p for p in out.absolute().parents if p.exists()), Path("/"))
    free = shutil.disk_usage(probe).free
    gib = 2.0 ** 30
    if need_disk > 0.9 * free:
        raise ConfigError(f"{n} frames of {width}x{height} need about {need_disk / gib:.1f} GiB of disk, "
                          f"{free / gib:.1f} GiB free at {probe}: choose a shorter --duration or a smaller --size")
    need_mem = px * RENDER_BYTES_PER_PX + 1.5 * gib  # + the texture tiles kept
    memory = physical_memory()
    if need_mem > 0.8 * memory:
        raise ConfigError(f"rendering {width}x{height} frames needs about {need_mem / gib:.1f} GiB of memory, "
                          f"more than this machine's {memory / gib:.1f} GiB allows: choose a smaller --size")


def video_frame_count(frames: int | None, duration_s: float | None, fps: float) -> int:
    """Frames of the video from ``frames`` or ``duration_s`` (not both; neither: `DEFAULT_DURATION_S`)."""
    if not (np.isfinite(fps) and 1.0 <= fps <= 240.0):
        raise ConfigError(f"fps must be between 1 and 240, got {fps!r}")
    if frames is not None and duration_s is not None:
        raise ConfigError("give --frames or --duration, not both")
    if frames is None:
        d = DEFAULT_DURATION_S if duration_s is None else float(duration_s)
        if not np.isfinite(d) or d <= 0:
            raise ConfigError(f"duration must be a positive number of seconds, got {duration_s!r}")
        frames = int(round(d * fps))
    if frames < 2:
        raise ConfigError(f"a video needs at least 2 frames, got {frames}")
    return int(frames)


def _interpolate(coarse: np.ndarray, jumps: list[int], n: int) -> tuple[np.ndarray, list[int]]:
    """``(n, 4)`` video poses between the coarse poses (`SUBSTEPS` a coarse step, none across a jump) and the
    video indices ``k`` of the jumps (pair ``(k-1, k)``)."""
    jump_set, poses, video_jumps = set(jumps), [coarse[0]], []
    t = np.arange(1, SUBSTEPS + 1)[:, None] / SUBSTEPS
    for k in range(1, len(coarse)):
        if len(poses) >= n:
            break
        a, b = coarse[k - 1], coarse[k]
        if k in jump_set:
            video_jumps.append(len(poses))
            poses.append(b)
            continue
        dth = (b[1] - a[1] + np.pi) % (2 * np.pi) - np.pi
        seg = np.column_stack([np.exp(np.log(a[0]) * (1 - t[:, 0]) + np.log(b[0]) * t[:, 0]), a[1] + dth * t[:, 0],
                               a[2] + (b[2] - a[2]) * t[:, 0], a[3] + (b[3] - a[3]) * t[:, 0]])
        poses.extend(seg)
    poses = np.asarray(poses[:n])
    return poses, [k for k in video_jumps if k < n]


def video_layout(rng: np.random.Generator, n: int, width: int, height: int, side_overlap: float,
                 cfg: dict, fps: float = FPS) -> tuple[np.ndarray, list[int], int, int, float]:
    """``G (n, 3, 3)`` video frame (undistorted) px -> texture px, jump indices, texture ``(w, h)`` and the texture
    scale. The texture holds the detail of a 960-px-wide frame (finer would only cost time: the front-end works
    at a few hundred px), so 1080p frames magnify it twice. The footprints are widened by a quarter frame each side
    before the texture is sized, so any lens strength renders the same survey on the same texture."""
    n_jumps = max(1, int(round(n / fps / SECONDS_PER_JUMP))) if n >= 20 * fps else 0
    p = Preset(frames=n, jumps=n_jumps, blurred=0, low_texture=0, step=COARSE_STEP, spacing=1.0 - side_overlap,
               track_frames=20, turn_frames=4, heading_noise_deg=2.0, altitude_std=0.1,
               min_loop_overlap=min(0.2, 0.6 * side_overlap))
    n_coarse = int(np.ceil((n - 1 + (SUBSTEPS - 1) * n_jumps) / SUBSTEPS)) + 2
    coarse, jumps = generate_poses(rng, p, n_coarse, width, height, float(cfg["jump_diagonals"]))
    poses, video_jumps = _interpolate(coarse, jumps, n)
    # A gentle altitude wobble inside tracks (a ~9 s period), on top of the levels between tracks.
    poses[:, 0] *= np.exp(0.03 * np.sin(2 * np.pi * np.arange(n) / (9.0 * fps) + rng.uniform(0, 2 * np.pi)))
    scale = float(cfg["texture_scale"]) * min(1.0, 960.0 / width)
    poses = poses * np.array([scale, 1.0, scale, scale])
    G = pose_matrices(poses, width, height)
    wide = footprints(host.from_matrix(G @ _widen(width, height)), width, height)
    margin = int(cfg["margin_px"])
    lo, hi = wide.reshape(-1, 2).min(0), wide.reshape(-1, 2).max(0)
    tex_w, tex_h = (int(np.ceil(v)) + 2 * margin + 1 for v in (hi - lo))
    G[:, 0, 2] += margin - lo[0]
    G[:, 1, 2] += margin - lo[1]
    return G, video_jumps, tex_w, tex_h, scale


def _widen(width: int, height: int) -> np.ndarray:
    """A frame-pixel map that widens the frame by a quarter each side about its centre (texture sizing)."""
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    W = np.eye(3)
    W[:2, :2] *= 1.5
    W[:2, 2] = c - 1.5 * c
    return W


def blur_bursts(rng: np.random.Generator, n: int, jumps: list[int], fps: float) -> np.ndarray:
    """``(n,)`` motion-blur length factor (0: sharp): bursts of 3-9 frames, rising and falling (a camera shake),
    about `BLUR_BURSTS_PER_S` a second, none touching a jump."""
    factor = np.zeros(n)
    count = int(round(n / fps * BLUR_BURSTS_PER_S))
    near = np.zeros(n, bool)
    for k in jumps:
        near[max(0, k - 12):k + 12] = True
    for _ in range(count):
        length = int(rng.integers(3, 10))
        start = int(rng.integers(1, max(2, n - length)))
        if near[start:start + length].any() or factor[max(0, start - 3):start + length + 3].any():
            continue
        factor[start:start + length] = np.sin(np.pi * (np.arange(length) + 1) / (length + 1))
    return factor


class _TextureWindow:
    """Cuts of the texture around the current footprint, reused while frames stay inside (module docstring)."""

    def __init__(self, texture, reach: np.ndarray):
        self.texture, self.reach = texture, reach  # reach (4, 3): the corners of the undistorted map's extent
        self.x0 = self.y0 = 0
        self.x1 = self.y1 = -1
        self.image = None
        self.scale = 1.0

    def _bounds(self, G: np.ndarray) -> tuple[int, int, int, int]:
        q = (G @ self.reach.T)[:2]
        return (int(np.floor(q[0].min())) - 2, int(np.floor(q[1].min())) - 2,
                int(np.ceil(q[0].max())) + 3, int(np.ceil(q[1].max())) + 3)

    def get(self, G: np.ndarray) -> tuple[np.ndarray, int, int]:
        """The window ``(h, w, 4)`` uint8 BGRA (anti-aliased for the frame's scale) covering frame ``G``, its
        origin."""
        x0, y0, x1, y1 = self._bounds(G)
        s = float(np.hypot(G[0, 0], G[1, 0]))
        inside = x0 >= self.x0 and y0 >= self.y0 and x1 <= self.x1 and y1 <= self.y1
        if not inside or abs(s / self.scale - 1.0) > 0.05:
            pad = max(x1 - x0, y1 - y0) // 2
            H, W = self.texture.shape[:2]
            self.x0, self.y0 = max(x0 - pad, 0), max(y0 - pad, 0)
            self.x1, self.y1 = min(x1 + pad, W), min(y1 + pad, H)
            if isinstance(self.texture, TiledSeabed):
                img = self.texture.region(self.x0, self.y0, self.x1, self.y1)
            else:
                img = self.texture[self.y0:self.y1, self.x0:self.x1]
            if s > 1.05:  # sampling a finer texture: low-pass first (anti-aliasing)
                img = cv2.GaussianBlur(img, (0, 0), 0.5 * np.sqrt(s * s - 1.0))
            self.image, self.scale = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA), s
        return self.image, self.x0, self.y0


class _Look:
    """The underwater look of `_survey._degrade` at video rates: light field, colour gain and haze as one gain map
    and offset, per-frame flicker, mild blur, and sensor noise cut from one larger noise field at a random offset
    (drawing 6 million normals a frame would cost more than rendering it); the offset is folded into that field."""

    def __init__(self, width: int, height: int, cfg: dict, rng: np.random.Generator, light: np.ndarray):
        gain = np.asarray(cfg["colour_gain_bgr"], np.float32)
        h = float(cfg["haze"])
        self.gain = (light[..., None] * gain * (1.0 - h)).astype(np.float32)
        offset = (np.asarray(cfg["haze_bgr"], np.float32) * 255.0 * h).astype(np.float32)
        self.blur = float(cfg["blur_sigma_px"])
        std = float(cfg["noise_std"])
        self.noisy = std > 0
        self.pad = 64 if self.noisy else 0
        shape = (height + self.pad, width + self.pad, 3)
        # offset + noise, one float32 field added in the same pass that rounds and saturates to uint8
        self.bias = rng.normal(0.0, std, shape).astype(np.float32) if self.noisy else np.zeros(shape, np.float32)
        self.bias += offset
        self.width, self.height = width, height

    def __call__(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur)
        f = cv2.multiply(img, self.gain, dtype=cv2.CV_32F, scale=float(rng.uniform(0.92, 1.05)))
        dx, dy = (int(v) for v in rng.integers(0, self.pad, 2)) if self.noisy else (0, 0)
        return cv2.add(f, self.bias[dy:dy + self.height, dx:dx + self.width], dtype=cv2.CV_8U)


class _Writer:
    """`cv2.VideoWriter` (``mp4v``) fed from a thread: encoding a 1080p frame costs about as much as rendering it,
    and OpenCV releases the GIL in both, so on two cores they overlap. At most ``depth`` frames wait."""

    def __init__(self, path: Path, fps: float, width: int, height: int, depth: int = 4):
        import queue
        import threading

        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not self.writer.isOpened():
            raise InputError(f"OpenCV cannot write an mp4v video at {path}")
        self.queue: queue.Queue = queue.Queue(depth)
        self.thread = threading.Thread(target=self._drain, name="gapmap-video-writer", daemon=True)
        self.thread.start()

    def _drain(self) -> None:
        while (frame := self.queue.get()) is not None:
            self.writer.write(frame)

    def write(self, frame: np.ndarray) -> None:
        self.queue.put(frame)

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join()
        self.writer.release()


def _truth_tables(out: Path, G: np.ndarray, jumps: list[int], blur: np.ndarray, fps: float, width: int,
                  height: int) -> dict:
    """``groundtruth.csv`` (every frame: INTERFACE.md columns, ``time_s``, ``blurred``), ``true_pairs.csv`` and
    the components on every `TRUTH_PAIRS_EVERY`-th frame plus both frames of each jump (all pairs of 36,000
    near-duplicate frames would be millions); returns the meta counts."""
    from ..io._tables import write_trajectory
    from ._survey import write_true_pairs

    n = len(G)
    truth = host.from_matrix(np.linalg.inv(G[0]) @ G)
    truth[0] = (1.0, 0.0, 0.0, 0.0)
    names = [f"frame_{k:06d}" for k in range(n)]
    write_trajectory(out / "groundtruth.csv", names, truth,
                     {"time_s": np.round(np.arange(n) / fps, 6), "blurred": (blur > 0.3).astype(int)})
    sample = sorted(set(range(0, n, TRUTH_PAIRS_EVERY)) | {n - 1} | {k for j in jumps for k in (j - 1, j)})
    sample = np.asarray(sample)
    quads = footprints(truth[sample], width, height)
    pairs, areas = overlapping_pairs(quads)
    frame_area = truth[sample, 0] ** 2 * (width - 1) * (height - 1)
    write_true_pairs(out / "true_pairs.csv", pairs, areas, frame_area, sample)
    strong = pairs[areas >= COMPONENT_MIN_OVERLAP * frame_area[pairs[:, 1]]] if len(pairs) else pairs
    comp = components(len(sample), strong)
    return {"overlapping_pairs_sampled": int(len(pairs)), "components": int(comp.max() + 1)}


def simulate_video(out: Path, seed: int, n: int, width: int, height: int, fps: float, strength: float,
                   side_overlap: float, degrade: bool, overview: bool, cfg: dict, texture_fn, overview_fn) -> dict:
    """Write the video survey (module docstring) to ``out`` (checked and emptied by the caller); the meta.

    ``texture_fn(tex_w, tex_h, tex_seed, G)``: the texture (`_survey._make_texture`); ``overview_fn``: the overview
    drawing (`_survey._overview`). Files: ``video.mp4``, ``calibration.yaml``, ``groundtruth.csv``,
    ``true_pairs.csv``, ``meta.json`` (by the caller) and, with ``overview``, ``overview.png``.
    """
    from ..io._calibration import save_calibration
    from ._survey import _light_field, _motion_blur

    seq = np.random.SeedSequence([int(seed), 0x71DE0])
    traj_seed, blur_seed, light_seed, noise_seed, frame_seed, tex_seed = seq.spawn(6)
    G, jumps, tex_w, tex_h, tex_scale = video_layout(np.random.default_rng(traj_seed), n, width, height,
                                                     side_overlap, cfg, fps)
    texture, _ = texture_fn(tex_w, tex_h, tex_seed, G)
    blur = blur_bursts(np.random.default_rng(blur_seed), n, jumps, fps)
    lens = video_lens(width, height, strength)
    umap = undistort_map(lens, width, height)
    lo, hi = umap.reshape(-1, 2).min(0), umap.reshape(-1, 2).max(0)
    reach = np.array([[lo[0], lo[1], 1], [hi[0], lo[1], 1], [hi[0], hi[1], 1], [lo[0], hi[1], 1]], np.float64)
    window = _TextureWindow(texture, reach)
    look = _Look(width, height, cfg, np.random.default_rng(noise_seed),
                 _light_field(width, height, float(cfg["vignetting"]), np.random.default_rng(light_seed)))
    frame_rng = np.random.default_rng(frame_seed)
    blur_px = max(3, int(round(float(cfg["motion_blur_px"]) * width / 512.0)))

    out.mkdir(parents=True, exist_ok=True)
    partial = out / ".video.partial.mp4"  # renamed when complete: an interrupted run leaves no video.mp4
    writer = _Writer(partial, fps, width, height)
    try:
        for k in range(n):
            img, x0, y0 = window.get(G[k])
            A = G[k][:2].astype(np.float32)
            A[:, 2] -= (x0, y0)
            frame = cv2.remap(img, cv2.transform(umap, A), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
            frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
            if blur[k] > 0.3:  # along the travel: the frame's vertical
                frame = _motion_blur(frame, max(3, int(blur_px * blur[k])), np.pi / 2 + frame_rng.uniform(-0.3, 0.3))
            if degrade:
                frame = look(frame, frame_rng)
            writer.write(frame)
    except BaseException:
        writer.close()
        partial.unlink(missing_ok=True)
        raise
    writer.close()
    os.replace(partial, out / "video.mp4")
    save_calibration(lens, out / "calibration.yaml", extra={"simulated_barrel_strength": float(strength)})
    counts = _truth_tables(out, G, jumps, blur, fps, width, height)
    corner = np.array([[0.0, 0.0]])
    shift = float(np.linalg.norm(umap[0, 0] - corner)) if strength > 0 else 0.0
    meta = {
        "preset": "video", "description": PRESET_DESCRIPTION, "seed": int(seed), "degrade": bool(degrade),
        "image_size": [width, height], "fps": fps, "duration_s": round(n / fps, 6), "frames": n,
        "side_overlap": side_overlap, "texture_size": [int(tex_w), int(tex_h)], "texture_scale": tex_scale,
        "lens": {"model": lens.model, "strength": float(strength), "distortion_coefficients": lens.distortion.tolist(),
                 "corner_shift_px": round(shift, 3)},
        "jump_diagonals": float(cfg["jump_diagonals"]), "jumps": len(jumps),
        "jump_pairs": [[k - 1, k] for k in jumps],
        "blurred": int((blur > 0.3).sum()), "blurred_frames": [int(k) for k in np.nonzero(blur > 0.3)[0]],
        **counts, "component_min_overlap": COMPONENT_MIN_OVERLAP, "truth_pairs_every": TRUTH_PAIRS_EVERY,
        "files": {"video": "video.mp4", "calibration": "calibration.yaml", "groundtruth": "groundtruth.csv",
                  "true_pairs": "true_pairs.csv"},
    }
    if isinstance(texture, TiledSeabed):
        meta["texture_tiles"] = texture.tile
    if overview:
        sample = np.arange(0, n, SUBSTEPS)
        jump_set = set(jumps)
        bad = [i for i, k in enumerate(sample[:-1]) if any(sample[i] < j <= sample[i + 1] for j in jump_set)]
        ov = overview_fn(texture, G[sample], width, height, bad, {i for i, k in enumerate(sample) if blur[k] > 0.3},
                         set(), int(cfg["overview_max_px"]))
        write_png(out / "overview.png", ov)
        meta["files"]["overview"] = "overview.png"
    return meta


PRESET_DESCRIPTION = ("a lawnmower dive as an MP4 (default 1920x1080, 30 fps, 60 s) through a barrel lens with its "
                      "calibration.yaml, altitude changes, a gap a minute, blur bursts, ~30 % side overlap")
