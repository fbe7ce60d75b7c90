"""Pictures of a mapping run: the mosaic and the trajectory (the paper's Fig. 3).

`render_mosaic`: every frame warped into the mosaic frame by its ``H_i`` (INTERFACE.md, ORIGINAL px), in
acquisition order, the last frame on top (the paper's mosaics), or feather-blended (``blend=True``). The canvas
is the bounding box of all frame footprints; when it would exceed ``max_pixels`` it is downscaled to fit (a
warning is returned and the caller prints it): memory stays bounded by ``max_pixels`` whatever the trajectory
(a diverged estimate spanning 1e6 px still gives a small picture, never an out-of-memory). Each frame is warped
only into its own footprint's bounding box.

`render_trajectory`: frame centres (coloured by connected component), consecutive links (grey), non-consecutive
links (dotted blue), failed consecutive pairs / gaps (dashed red), and the 95 % uncertainty ellipse of every
frame centre from its marginal covariance. Image axes: x right, y down.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

_CHI2_95_2DOF = 5.991


def _matrix(p: np.ndarray) -> np.ndarray:
    s, t, tx, ty = p
    return np.array([[s * np.cos(t), -s * np.sin(t), tx], [s * np.sin(t), s * np.cos(t), ty], [0.0, 0.0, 1.0]])


def _footprints(params: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(N, 4, 2)`` mosaic coordinates of every frame's corners."""
    c = np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])
    s, t, tx, ty = (params[:, k][:, None] for k in range(4))
    x = s * (np.cos(t) * c[:, 0] - np.sin(t) * c[:, 1]) + tx
    y = s * (np.sin(t) * c[:, 0] + np.cos(t) * c[:, 1]) + ty
    return np.stack([x, y], -1)


def _to_bgr(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img // 257).astype(np.uint8)
        else:
            f = img.astype(np.float32)
            f = f * 255.0 if f.max(initial=0) <= 1.0 else f
            img = np.clip(f, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return img[:, :, :3]
    if img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    return img


def mosaic_layout(params: np.ndarray, image_size: tuple[int, int], max_pixels: int) -> tuple[float, np.ndarray, tuple[int, int]]:
    """``(scale, origin (2,), (W, H))`` of the canvas: canvas px = ``scale * (mosaic px - origin)``."""
    w, h = image_size
    quads = _footprints(np.asarray(params, np.float64).reshape(-1, 4), w, h).reshape(-1, 2)
    finite = np.all(np.isfinite(quads), axis=1)
    quads = quads[finite] if finite.any() else np.zeros((1, 2))
    lo, hi = np.floor(quads.min(0)), np.ceil(quads.max(0))
    extent = np.maximum(hi - lo + 1.0, 1.0)
    scale = min(1.0, float(np.sqrt(max(int(max_pixels), 1) / (extent[0] * extent[1]))))
    size = (max(int(np.ceil(extent[0] * scale)), 1), max(int(np.ceil(extent[1] * scale)), 1))
    return scale, lo, size


def render_mosaic(path: str | Path, params: np.ndarray, image_size: tuple[int, int],
                  images: Iterable[tuple[int, np.ndarray]], max_pixels: int = 40_000_000,
                  blend: bool = False) -> dict:
    """Write the mosaic to ``path`` (PNG). ``images`` yields ``(frame index, image)`` in drawing order.

    Returns ``{"size": (W, H), "scale": mosaic px -> canvas px, "frames": drawn, "warning": str | None}``.
    """
    params = np.asarray(params, np.float64).reshape(-1, 4)
    w, h = (int(v) for v in image_size)
    scale, origin, (W, H) = mosaic_layout(params, (w, h), max_pixels)
    warning = None
    if scale < 1.0:
        warning = (f"the mosaic would be {int(round(W / scale))}x{int(round(H / scale))} px; "
                   f"downscaled by {scale:.3g} to {W}x{H} (mosaic.max_pixels = {int(max_pixels)})")
    if blend:
        acc = np.zeros((H, W, 3), np.float32)
        wsum = np.zeros((H, W), np.float32)
    else:
        canvas = np.zeros((H, W, 3), np.uint8)
    # Feather weight: distance to the frame border (blending only), computed once per frame size.
    feather = None
    S = np.array([[scale, 0.0, -scale * origin[0]], [0.0, scale, -scale * origin[1]], [0.0, 0.0, 1.0]])
    drawn = 0
    for k, image in images:
        p = params[k]
        if not np.all(np.isfinite(p)):
            continue
        img = _to_bgr(image)
        ih, iw = img.shape[:2]
        pre = 1.0
        if scale < 0.5:  # shrink first: warping a big frame to a few px with bilinear sampling aliases badly
            pre = max(scale * 1.5, 1.0 / max(iw, ih))
            img = cv2.resize(img, (max(int(round(iw * pre)), 1), max(int(round(ih * pre)), 1)),
                             interpolation=cv2.INTER_AREA)
        # pixel-centre convention: x_orig = (x_pre + 0.5) / pre - 0.5
        P = np.array([[1.0 / pre, 0.0, 0.5 / pre - 0.5], [0.0, 1.0 / pre, 0.5 / pre - 0.5], [0.0, 0.0, 1.0]])
        A = S @ _matrix(p) @ P
        quad = _footprints(p[None], w, h)[0]
        cq = (quad - origin) * scale
        x0, y0 = np.maximum(np.floor(cq.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(cq.max(0)).astype(int) + 2, [W, H])
        if x1 <= x0 or y1 <= y0:
            continue
        T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ A
        size = (int(x1 - x0), int(y1 - y0))
        warped = cv2.warpAffine(img, T[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        ones = np.full(img.shape[:2], 255, np.uint8)
        # only pixels whose bilinear footprint lies wholly inside the frame: no dark seams at frame borders
        mask = cv2.warpAffine(ones, T[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) >= 255
        if blend:
            if feather is None or feather.shape != img.shape[:2]:
                border = np.zeros((img.shape[0] + 2, img.shape[1] + 2), np.uint8)
                border[1:-1, 1:-1] = 1
                feather = cv2.distanceTransform(border, cv2.DIST_L2, 3)[1:-1, 1:-1].astype(np.float32)
            wt = cv2.warpAffine(feather, T[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            wt = np.where(mask, wt, 0.0).astype(np.float32)
            acc[y0:y1, x0:x1] += warped.astype(np.float32) * wt[..., None]
            wsum[y0:y1, x0:x1] += wt
        else:
            roi = canvas[y0:y1, x0:x1]
            roi[mask] = warped[mask]  # last on top
        drawn += 1
    if blend:
        canvas = np.where(wsum[..., None] > 0, acc / np.maximum(wsum, 1e-6)[..., None], 0).astype(np.uint8)
        del acc, wsum
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), canvas):
        raise OSError(f"cannot write {path}")
    tmp.replace(path)
    return {"size": (W, H), "scale": scale, "frames": drawn, "warning": warning}


def centre_covariances(params: np.ndarray, marginals: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """``(N, 2, 2)`` covariance of every frame centre's mosaic position, first order from ``marginals (N, 4, 4)``."""
    w, h = image_size
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    s, t = params[:, 0], params[:, 1]
    c, si = np.cos(t), np.sin(t)
    J = np.zeros((len(params), 2, 4))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = c * cx - si * cy, s * (-si * cx - c * cy), 1.0
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 3] = si * cx + c * cy, s * (c * cx - si * cy), 1.0
    return J @ marginals @ np.swapaxes(J, 1, 2)


def render_trajectory(path: str | Path, params: np.ndarray, image_size: tuple[int, int], pairs,
                      marginals: np.ndarray | None = None, components: np.ndarray | None = None,
                      title: str | None = None) -> None:
    """Write the trajectory picture (PNG). ``pairs``: rows with ``i, j, kind, status`` (attributes or keys)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import EllipseCollection, LineCollection
    from matplotlib.patches import Patch

    params = np.asarray(params, np.float64).reshape(-1, 4)
    n = len(params)
    w, h = image_size
    cen = np.stack([params[:, 0] * (np.cos(params[:, 1]) * (w - 1) / 2 - np.sin(params[:, 1]) * (h - 1) / 2)
                    + params[:, 2],
                    params[:, 0] * (np.sin(params[:, 1]) * (w - 1) / 2 + np.cos(params[:, 1]) * (h - 1) / 2)
                    + params[:, 3]], -1)

    def get(r, key):
        return r[key] if isinstance(r, dict) else getattr(r, key)

    groups = {"consecutive": [], "loop": [], "gap": []}
    for r in pairs:
        i, j, kind, status = int(get(r, "i")), int(get(r, "j")), get(r, "kind"), get(r, "status")
        if not (0 <= i < n and 0 <= j < n):
            continue
        if kind == "consecutive" and status == "failed":
            groups["gap"].append((cen[i], cen[j]))
        elif status == "matched":
            groups["consecutive" if kind == "consecutive" else "loop"].append((cen[i], cen[j]))
    span = np.ptp(cen, axis=0) if n else np.ones(2)
    aspect = float(np.clip((span[1] + h) / max(span[0] + w, 1.0), 0.3, 3.0))
    fig, ax = plt.subplots(figsize=(9, max(3.0, 9 * aspect) if aspect < 1.6 else 9 * 1.6))
    style = {"consecutive": dict(colors="0.55", linewidths=0.8, linestyles="solid"),
             "loop": dict(colors="tab:blue", linewidths=0.6, linestyles="dotted"),
             "gap": dict(colors="tab:red", linewidths=1.2, linestyles="dashed")}
    labels = {"consecutive": "consecutive links", "loop": "non-consecutive links", "gap": "gaps (failed consecutive)"}
    for key in ("loop", "consecutive", "gap"):
        if groups[key]:
            ax.add_collection(LineCollection(groups[key], label=f"{labels[key]} ({len(groups[key])})", **style[key]))
    handles = []
    if marginals is not None and n:
        cov = centre_covariances(params, np.asarray(marginals, np.float64).reshape(n, 4, 4), (w, h))
        vals, vecs = np.linalg.eigh(cov)
        vals = np.clip(vals, 0.0, None)
        ok = np.all(np.isfinite(vals), axis=1) & (vals[:, 1] > 0)
        if ok.any():
            # 95 % region: semi-axes sqrt(chi2 * lambda); EllipseCollection wants full widths
            widths = 2 * np.sqrt(_CHI2_95_2DOF * vals[ok, 1])
            heights = 2 * np.sqrt(_CHI2_95_2DOF * vals[ok, 0])
            angles = np.degrees(np.arctan2(vecs[ok, 1, 1], vecs[ok, 0, 1]))
            ax.add_collection(EllipseCollection(widths, heights, angles, units="xy", offsets=cen[ok],
                                                offset_transform=ax.transData, facecolors="none",
                                                edgecolors="tab:green", linewidths=0.5, alpha=0.7))
            handles.append(Patch(facecolor="none", edgecolor="tab:green", label="95 % centre uncertainty"))
    comp = np.zeros(n, int) if components is None else np.asarray(components, int)
    ncomp = int(comp.max()) + 1 if n else 1
    sc = ax.scatter(cen[:, 0], cen[:, 1], c=comp, s=8, cmap="tab10" if ncomp <= 10 else "viridis",
                    vmin=0, vmax=max(ncomp - 1, 1) if ncomp > 1 else 9, zorder=3, label="frame centres")
    if ncomp > 1:
        sc.set_label(f"frame centres ({ncomp} components)")
    if n:
        ax.annotate("0", cen[0], fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.annotate(str(n - 1), cen[-1], fontsize=7, xytext=(3, 3), textcoords="offset points")
        pad = 0.05 * max(span.max(), w)
        ax.set_xlim(cen[:, 0].min() - pad - w / 2, cen[:, 0].max() + pad + w / 2)
        ax.set_ylim(cen[:, 1].max() + pad + h / 2, cen[:, 1].min() - pad - h / 2)  # y down
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (px, mosaic frame)")
    ax.set_ylabel("y (px, mosaic frame)")
    ax.set_title(title or f"trajectory: {n} frames")
    lines, _ = ax.get_legend_handles_labels()
    ax.legend(handles=lines + handles, loc="best", fontsize=7, framealpha=0.8)
    ax.grid(True, alpha=0.2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=130)
    plt.close(fig)
    tmp.replace(path)
