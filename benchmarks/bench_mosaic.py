"""Mosaic rendering: photometric error against the true texture, sharpness, time and peak memory.

    .venv/bin/python benchmarks/bench_mosaic.py [--quick] [--pictures experiments/results/mosaic]
    .venv/bin/python benchmarks/bench_mosaic.py --dive 2000,10000   # the mosaic of a whole dive only

Simulated surveys (256x192 frames, the simulator's degradations on: light fall-off, colour cast, backscatter,
exposure flicker, noise) rendered with the GROUND-TRUTH trajectory, so only the photometry differs between
methods. The true texture is the one the simulator sampled (captured by wrapping its frame renderer), warped to
the mosaic canvas through frame 0's texture pose: canvas px -> mosaic px -> texture px.

- photometric error: RMSE (grey levels) over the covered canvas (eroded 3 px) after ONE global gain and offset
  per colour channel fitted by least squares (the colour cast of the water is global, not an artefact);
- sharpness: median over the covered area of the local Laplacian energy (9x9 mean of the squared grey
  Laplacian), divided by the same median over all input frames (1 = the frames' detail kept; the feather blend
  of misregistered frames loses it; steps at seams add some);
- on the real sparus ROV video: sharpness only (trajectory from `gapmap run`);
- render time and peak resident memory growth during the rendering (a fresh process per run) for 250 and 1000
  frames (dense / large presets), frames read from PNG files as `gapmap run` does. The machine is shared: times
  vary with its load; compare rows of one run.
- ``--dive N,...``: the mosaic of a whole dive (issue 14): a `large`-preset lawnmower of N frames (30 % side
  overlap), ground-truth poses, the default mosaic settings, rendered (fresh process each) as today's one
  downscaled PNG (``tiled = "off"``) and as the tiled full-resolution outputs (``"tiff"``, ``"dzi"``): wall time,
  peak RSS (total and anonymous: the frame store beyond ``memory_mb`` is a memory-mapped file whose pages count
  as resident until evicted), full canvas, tiles written, bytes on disk.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SIZE = (256, 192)
METHODS = {  # name -> render_mosaic keyword arguments
    "last_on_top (paper)": dict(method="last_on_top"),
    "feather (old blend)": dict(method="feather"),
    "last_on_top + illum": dict(method="last_on_top", illumination="overlaps", frame_gain=True),
    "feather + illum": dict(method="feather", illumination="overlaps", frame_gain=True),
    "nearest seams + illum": dict(method="nearest", illumination="overlaps", frame_gain=True),
    "multiband, no illum": dict(method="multiband"),
    "multiband + flat(mult)": dict(method="multiband", illumination="multiplicative", frame_gain=True),
    "multiband + affine stats": dict(method="multiband", illumination="affine", frame_gain=True),
    "multiband + illum (default)": dict(method="multiband", illumination="overlaps", frame_gain=True),
}


def simulate_with_texture(out: Path, preset: str, source: str | None, seed: int = 0, n_frames=None):
    """Simulate, returning ``(meta, texture (Ht, Wt, 3) float32, G0 (3, 3))`` (frame 0 px -> texture px)."""
    from gapmap.simulate import _survey

    captured = {}
    real = _survey._render

    def spy(texture, G, width, height):
        captured.setdefault("texture", texture)
        captured.setdefault("G0", np.array(G, np.float64))
        return real(texture, G, width, height)

    _survey._render = spy
    try:
        meta = _survey.simulate_survey(out, preset=preset, seed=seed, source=source, image_size=SIZE, force=True,
                                       n_frames=n_frames)
    finally:
        _survey._render = real
    _TEXTURES[Path(out)] = (captured["texture"].astype(np.float32), captured["G0"])
    return meta, *_TEXTURES[Path(out)]


_TEXTURES: dict[Path, tuple[np.ndarray, np.ndarray]] = {}


def frames_of(folder: Path):
    from gapmap.io import open_frames

    for k, fr in enumerate(open_frames(folder)):
        yield k, fr.image


def laplacian_energy(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) if img.ndim == 3 else img.astype(np.float32)
    lap = cv2.Laplacian(g, cv2.CV_32F, ksize=3)
    return cv2.blur(lap * lap, (9, 9))


def frames_sharpness(images) -> float:
    vals = [laplacian_energy(np.asarray(im))[8:-8, 8:-8].ravel() for _, im in images]
    return float(np.median(np.concatenate(vals)))


def fit_rmse(render: np.ndarray, truth: np.ndarray, mask: np.ndarray, sigma: float = 0.0) -> float:
    """RMSE after one least-squares gain and offset per channel; ``sigma > 0``: both low-passed first (the
    illumination bands and seam steps, without the pixel noise that any single-frame rendering keeps)."""
    if sigma > 0:
        render = cv2.GaussianBlur(render.astype(np.float32), (0, 0), sigma)
        truth = cv2.GaussianBlur(truth.astype(np.float32), (0, 0), sigma)
    err = []
    for c in range(3):
        x, y = render[..., c][mask].astype(np.float64), truth[..., c][mask].astype(np.float64)
        A = np.stack([x, np.ones_like(x)], 1)
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        err.append(y - A @ coef)
    return float(np.sqrt(np.mean(np.concatenate(err) ** 2)))


def render_all(folder: Path, params, out: Path, methods=METHODS) -> dict:
    from gapmap.io import render_mosaic

    res = {}
    for name, kw in methods.items():
        tag = f"{name.split()[0]}_{kw.get('illumination', 'none')}"
        t = time.perf_counter()
        info = render_mosaic(out / f"{tag}.png", params, SIZE,
                             frames_of(folder), **kw)
        res[name] = dict(info=info, path=out / f"{tag}.png", seconds=time.perf_counter() - t)
    return res


def bench_simulated(preset: str, source: str | None, work: Path, pictures: Path | None, label: str,
                    mapped: bool = False) -> dict:
    """``mapped``: render with the trajectory `gapmap run` estimates (real misregistration) instead of the truth."""
    from gapmap.io._mosaic import canvas_matrix

    survey = work / f"survey_{preset}_{source is None}"
    if not (survey / "meta.json").is_file():
        simulate_with_texture(survey, preset, source)
    meta, texture, G0 = json.loads((survey / "meta.json").read_text()), *_TEXTURES[survey]
    params = _truth(survey)
    if mapped:
        from gapmap import load_config
        from gapmap._run import run_mapping
        from gapmap.io import read_trajectory

        run_mapping(survey / "images", work / f"run_{label}", load_config(), force=True, quiet=True, render=False)
        params = np.asarray(read_trajectory(work / f"run_{label}" / "trajectory.csv")[1], np.float64)
    out = work / f"render_{label}"
    out.mkdir(parents=True, exist_ok=True)
    res = render_all(survey / "images", params, out)
    first = next(iter(res.values()))["info"]["report"]
    W, H = first["size"]
    S = canvas_matrix(first["scale"], np.array(first["origin"]))
    M = G0 @ _drift(params, _truth(survey)) @ np.linalg.inv(S)  # canvas px -> (estimated) mosaic -> texture px
    truth = cv2.warpAffine(texture, M[:2], (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    imgs = {name: cv2.imread(str(r["path"])) for name, r in res.items()}
    cover = np.ones((H, W), bool)
    for im in imgs.values():
        cover &= im.max(axis=2) > 0
    cover = cv2.erode(cover.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    ref = frames_sharpness(frames_of(survey / "images"))
    rows = {}
    for name, im in imgs.items():
        rows[name] = dict(rmse=fit_rmse(im, truth, cover), rmse_lowpass=fit_rmse(im, truth, cover, 2.0),
                          sharpness=float(np.median(laplacian_energy(im)[cover])) / ref,
                          seconds=res[name]["seconds"])
    rows["_truth_texture"] = dict(rmse=0.0, rmse_lowpass=0.0, sharpness=float(np.median(laplacian_energy(
        np.clip(truth, 0, 255).astype(np.uint8))[cover])) / ref, seconds=0.0)
    if pictures is not None and mapped:  # what `gapmap demo` shows: the default mosaic, its seams, its flat field
        from gapmap import load_config
        from gapmap.io import render_mosaic

        render_mosaic(out / "mosaic.png", params, SIZE, frames_of(survey / "images"), config=load_config()["mosaic"])
        pictures.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(pictures / f"{label}_mosaic.jpg"), cv2.imread(str(out / "mosaic.png")),
                    [cv2.IMWRITE_JPEG_QUALITY, 85])
        for name in ("seams", "flatfield"):
            (pictures / f"{label}_{name}.png").write_bytes((out / f"{name}.png").read_bytes())
    if pictures is not None:
        _side_by_side(pictures / f"{label}_old_vs_new.jpg",
                      [imgs["last_on_top (paper)"], imgs["feather (old blend)"], imgs["multiband + illum (default)"]],
                      ["last-on-top (paper)", "feather (old)", "multiband + illumination (new default)"])
    return dict(preset=preset, source=source, frames=meta["frames"], canvas=[W, H], rows=rows)


def _drift(params: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(3, 3)`` similarity, estimated mosaic frame -> true mosaic frame, least squares over all frame corners:
    an estimated trajectory's global drift is removed, its local misregistration stays (identity for the truth)."""
    from gapmap.io._mosaic import footprints

    a = footprints(params, *SIZE).reshape(-1, 2)
    b = footprints(truth, *SIZE).reshape(-1, 2)
    ok = np.all(np.isfinite(a), axis=1)
    za, zb = a[ok] @ [1.0, 1j], b[ok] @ [1.0, 1j]  # b = z a + t in complex numbers (closed form)
    ca, cb = za - za.mean(), zb - zb.mean()
    z = np.vdot(ca, cb) / np.vdot(ca, ca).real
    t = zb.mean() - z * za.mean()
    return np.array([[z.real, -z.imag, t.real], [z.imag, z.real, t.imag], [0.0, 0.0, 1.0]])


def _truth(survey: Path) -> np.ndarray:
    from gapmap.io import read_trajectory

    t = read_trajectory(survey / "groundtruth.csv")
    return np.asarray(t[1], np.float64)


def _side_by_side(path: Path, images, titles, width: int = 1500) -> None:
    """Old vs new next to each other, downscaled so the JPEG stays small."""
    h = max(im.shape[0] for im in images)
    tiles = []
    for im, title in zip(images, titles):
        pad = np.zeros((h + 28, im.shape[1], 3), np.uint8)
        pad[28:28 + im.shape[0]] = im
        cv2.putText(pad, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(pad)
        tiles.append(np.zeros((h + 28, 6, 3), np.uint8))
    pic = np.concatenate(tiles[:-1], axis=1)
    f = min(1.0, width / pic.shape[1])
    pic = cv2.resize(pic, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) if f < 1 else pic
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), pic, [cv2.IMWRITE_JPEG_QUALITY, 80])


def bench_sparus(work: Path, pictures: Path | None) -> dict | None:
    video = SHARED / "sparus" / "sparus_snippet.mp4"
    if not video.is_file():
        return None
    from gapmap import load_config
    from gapmap._run import run_mapping
    from gapmap.io import open_frames, read_trajectory, render_mosaic

    out = work / "sparus_run"
    run_mapping(video, out, load_config(sets=["mosaic.method=last_on_top"]), force=True, quiet=True, render=False)
    t = read_trajectory(out / "trajectory.csv")
    params = np.asarray(t[1], np.float64)
    src = open_frames(video)
    size = src.image_size

    def frames():
        for k, fr in enumerate(open_frames(video)):
            yield k, fr.image

    ref = frames_sharpness(frames())
    rows, imgs = {}, {}
    for name, kw in METHODS.items():
        p = work / f"sparus_{len(rows)}.png"  # the same trajectory for every method
        tt = time.perf_counter()
        render_mosaic(p, params, size, frames(), **kw)
        im = cv2.imread(str(p))
        cover = cv2.erode((im.max(axis=2) > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        rows[name] = dict(sharpness=float(np.median(laplacian_energy(im)[cover])) / ref,
                          seconds=time.perf_counter() - tt)
        imgs[name] = im
    if pictures is not None:
        _side_by_side(pictures / "sparus_old_vs_new.jpg",
                      [imgs["last_on_top (paper)"], imgs["feather (old blend)"], imgs["multiband + illum (default)"]],
                      ["last-on-top (paper)", "feather (old)", "multiband + illumination (new)"], width=1500)
        render_mosaic(work / "sparus_mosaic.png", params, size, frames(), method="multiband",
                      illumination="overlaps", frame_gain=True, seams_path=pictures / "sparus_seams.png",
                      flat_path=pictures / "sparus_flatfield.png")
        cv2.imwrite(str(pictures / "sparus_mosaic.jpg"), cv2.imread(str(work / "sparus_mosaic.png")),
                    [cv2.IMWRITE_JPEG_QUALITY, 85])
    return dict(frames=len(params), size=list(size), rows=rows)


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _render_child(folder: str, method: str) -> None:
    """One rendering in this (fresh) process; prints seconds, peak RSS and its growth during the rendering
    (MiB, RSS sampled every 5 ms: ru_maxrss is dominated by the imports) as JSON."""
    import threading

    import gapmap  # noqa: F401  (the package import, as a run has it)
    from gapmap.io import render_mosaic

    params = _truth(Path(folder).parent)
    rss0 = _rss_mib()
    peak = [rss0]
    done = threading.Event()

    def sample():
        while not done.wait(0.005):
            peak[0] = max(peak[0], _rss_mib())

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t = time.perf_counter()
    kw = dict(METHODS[method])
    info = render_mosaic(Path(tempfile.mkdtemp()) / "m.png", params, SIZE, frames_of(Path(folder)), **kw)
    dt = time.perf_counter() - t
    done.set()
    th.join()
    print(json.dumps(dict(seconds=dt, peak_rss_mib=peak[0], rss_growth_mib=peak[0] - rss0, canvas=info["size"])))


def _rss_status() -> tuple[float, float]:
    """``(VmRSS, RssAnon)`` MiB of this process."""
    vals = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "RssAnon:")):
                vals[line.split(":")[0]] = int(line.split()[1]) / 1024
    return vals.get("VmRSS", 0.0), vals.get("RssAnon", 0.0)


def _dive_child(folder: str, tiled: str) -> None:
    """One rendering of a dive with the default [mosaic] settings and ``tiled``; prints its figures as JSON."""
    import threading

    from gapmap import load_config
    from gapmap.io import render_mosaic

    params = _truth(Path(folder).parent)
    peak = [*_rss_status()]
    done = threading.Event()

    def sample():
        while not done.wait(0.01):
            r = _rss_status()
            peak[0], peak[1] = max(peak[0], r[0]), max(peak[1], r[1])

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out = Path(tempfile.mkdtemp(prefix="bench-dive-"))
    cfg = load_config(sets=[f"mosaic.tiled={tiled}"])["mosaic"]
    t = time.perf_counter()
    info = render_mosaic(out / "mosaic.png", params, SIZE, frames_of(Path(folder)), config=cfg)
    dt = time.perf_counter() - t
    done.set()
    th.join()
    rep = info["report"]
    tiled_rep = rep.get("tiled")
    row = dict(seconds=dt, peak_rss_mib=peak[0], peak_anon_mib=peak[1], png=rep["size"],
               png_bytes=(out / "mosaic.png").stat().st_size, frames=info["frames"])
    if tiled_rep is None:
        row.update(canvas=rep["size"], tiles=0, tiled_bytes=0)
    else:
        tiles = 0
        if "dzi_tiles" in tiled_rep["files"]:
            tiles = sum(1 for q in (out / tiled_rep["files"]["dzi_tiles"]).rglob("*.*") if q.suffix != ".xml")
        else:  # TIFF tiles over all levels (halved, floor sizes)
            w, h = tiled_rep["size"]
            for _ in range(tiled_rep["levels"]):
                tiles += -(-w // tiled_rep["tile"]) * -(-h // tiled_rep["tile"])
                w, h = max(w // 2, 1), max(h // 2, 1)
        row.update(canvas=tiled_rep["size"], tiles=tiles, tiled_bytes=tiled_rep["bytes"], levels=tiled_rep["levels"])
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    print(json.dumps(row))


def bench_dive(work: Path, sizes=(2000,), modes=("off", "tiff", "dzi")) -> dict:
    """The mosaic of a whole dive at each size in ``sizes`` (frames), each of ``modes`` (``mosaic.tiled``)."""
    from gapmap.simulate import simulate_survey

    out = {}
    for n in sizes:
        survey = work / f"dive_{n}"
        if not (survey / "meta.json").is_file():
            t = time.perf_counter()
            simulate_survey(survey, preset="large", seed=0, image_size=SIZE, force=True, n_frames=n,
                            side_overlap=0.3)
            print(f"  (simulated {n} frames in {time.perf_counter() - t:.0f} s)", flush=True)
        for mode in modes:
            r = subprocess.run([sys.executable, __file__, "--_dive", str(survey / "images"), mode],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"dive {n} {mode}: {r.stderr.strip().splitlines()[-1:]}")
            row = json.loads(r.stdout.strip().splitlines()[-1])
            out[f"{n} frames, tiled={mode}"] = row
            _print_dive(f"{n} frames, tiled={mode}", row)
    return out


def _print_dive(name: str, row: dict) -> None:
    W, H = row["canvas"]
    tiled = (f"{row['tiles']:6d} tiles {row['tiled_bytes'] / 2**20:7.1f} MiB" if row["tiles"]
             else f"{'-':>6s} tiles {'-':>7s}    ")
    print(f"  {name:28s} {row['seconds']:7.1f} s  peak RSS {row['peak_rss_mib']:6.0f} MiB (anon "
          f"{row['peak_anon_mib']:5.0f})  full canvas {W}x{H} ({W * H / 1e6:.0f} MP)  {tiled}  "
          f"mosaic.png {row['png'][0]}x{row['png'][1]} {row['png_bytes'] / 2**20:.1f} MiB", flush=True)


def bench_scaling(work: Path, sizes=(("dense", 250), ("large", 1000))) -> dict:
    out = {}
    for preset, n in sizes:
        survey = work / f"scale_{n}"
        from gapmap.simulate import simulate_survey

        simulate_survey(survey, preset=preset, seed=0, image_size=SIZE, force=True, n_frames=n)
        for method in ("last_on_top (paper)", "feather (old blend)", "multiband, no illum",
                       "multiband + illum (default)"):
            r = subprocess.run([sys.executable, __file__, "--_render", str(survey / "images"), method],
                               capture_output=True, text=True, check=True)
            out[f"{n} frames, {method}"] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="built-in texture only, no scaling run")
    ap.add_argument("--pictures", default=None, help="folder for the side-by-side pictures")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    ap.add_argument("--dive", default=None, help="frames of whole-dive surveys, comma-separated (only these run)")
    ap.add_argument("--dive-modes", default="off,tiff,dzi", help="mosaic.tiled values of --dive")
    ap.add_argument("--work", default=None, help="keep the simulated surveys here (default: a temporary folder)")
    ap.add_argument("--_render", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--_dive", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._render:
        _render_child(*a._render)
        return
    if a._dive:
        _dive_child(*a._dive)
        return
    if a.dive:
        print("the mosaic of a whole dive (fresh process each, 256x192 frames read from PNG, default [mosaic]):")
        with tempfile.TemporaryDirectory(prefix="bench-dive-") as tmp:
            work = Path(a.work) if a.work else Path(tmp)
            res = bench_dive(work, tuple(int(v) for v in a.dive.split(",")), tuple(a.dive_modes.split(",")))
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1))
        return
    pictures = Path(a.pictures) if a.pictures else None
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench-mosaic-") as tmp:
        work = Path(tmp)
        surveys = [("demo", None, "demo_builtin", False)]
        scene = SHARED / "seabed_pair" / "scene1.png"
        if not a.quick:
            surveys.append(("demo", None, "demo_builtin_mapped", True))
            if scene.is_file():
                surveys.append(("sidelap_scene", str(scene), "sidelap_scene1", False))
        for preset, source, label, mapped in surveys:
            r = bench_simulated(preset, source, work, pictures, label, mapped)
            results[label] = r
            poses = "trajectory estimated by gapmap run" if mapped else "ground-truth poses"
            print(f"\n{label}: {r['frames']} frames, canvas {r['canvas'][0]}x{r['canvas'][1]} ({poses})")
            print(f"  {'method':30s} {'RMSE (grey)':>11s} {'low-pass':>9s} {'sharpness':>10s} {'render s':>9s}")
            for name, row in r["rows"].items():
                print(f"  {name:30s} {row['rmse']:11.2f} {row['rmse_lowpass']:9.2f} {row['sharpness']:10.2f} "
                      f"{row['seconds']:9.2f}")
        if not a.quick:
            s = bench_sparus(work, pictures)
            if s is not None:
                results["sparus"] = s
                print(f"\nsparus ROV video: {s['frames']} frames {s['size'][0]}x{s['size'][1]} "
                      "(trajectory: gapmap run)")
                for name, row in s["rows"].items():
                    print(f"  {name:30s} sharpness {row['sharpness']:5.2f}  render {row['seconds']:.2f} s")
            sc = bench_scaling(work)
            results["scaling"] = sc
            print("\nrender time / peak memory (fresh process, 256x192 frames read from PNG):")
            for name, row in sc.items():
                print(f"  {name:45s} {row['seconds']:6.2f} s  peak RSS {row['peak_rss_mib']:6.0f} MiB "
                      f"(+{row['rss_growth_mib']:.0f} MiB)  canvas {row['canvas'][0]}x{row['canvas'][1]}")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main()
