"""Front-end benchmark at 256x192: per backend, extraction / pair matching / similarity-search speed and
match success on the real data (Sparus AUV video, seabed pair) plus accuracy on synthetic known motions.

    .venv/bin/python benchmarks/bench_frontend.py [--repeats 5] [--backends orb,akaze,sift,surf_ldb,kornia_sift]

Prints medians (ms); the machine is shared, so expect +-20-50 %. Paper: 30 ms per frame, 0.5 ms per pair.
kornia_sift (torch; meant for a GPU) runs on CUDA when torch sees one, else on one CPU thread (~100 ms/frame).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import cv2
import numpy as np

import gapmap
from gapmap.features import DescriptorBank, make_extractor, match_descriptors, match_pair
from gapmap.geometry import host

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _median_ms(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def _sparus():
    cap = cv2.VideoCapture(str(DATA / "sparus" / "sparus_snippet.mp4"))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            return out
        out.append(f)


def _corners(p, w, h):
    s, t, tx, ty = p
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    return c @ (s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])).T + [tx, ty]


def _synthetic_pairs(n, seed=0):
    """(image_i, image_j, true iHj) views of the real seabed texture with random similarity motions."""
    tex = cv2.resize(cv2.imread(str(DATA / "seabed_pair" / "scene1.png"), cv2.IMREAD_GRAYSCALE), (960, 540),
                     interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        m = (rng.uniform(0.9, 1.1), rng.uniform(-0.6, 0.6), *rng.uniform(-40, 40, 2))
        Gj = host.to_matrix([1, 0, rng.uniform(250, 450), rng.uniform(150, 200)])
        Gi = Gj @ np.linalg.inv(host.to_matrix(m))
        view = lambda G: cv2.warpAffine(tex, G[:2], (256, 192), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        out.append((view(Gi), view(Gj), np.array(m)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backends", default="surf_ldb,akaze,orb,sift,kornia_sift")
    args = ap.parse_args()
    backends = [b for b in args.backends.split(",")
                if b != "surf_ldb" or importlib.util.find_spec("gapmap.features._surf_ldb") is not None]
    frames = _sparus()
    small = [cv2.resize(f, (256, 192), interpolation=cv2.INTER_AREA) for f in frames]
    seabed = [cv2.imread(str(DATA / "seabed_pair" / f"scene{k}.png")) for k in (1, 2)]
    synth = _synthetic_pairs(10)
    rows, motions = {}, {}
    for b in backends:
        cfg = gapmap.load_config()
        cfg["frontend"]["backend"] = b
        ex = make_extractor(cfg)
        ex.extract(small[0])
        t_extract = float(np.median([_median_ms(lambda f=f: ex.extract(f), args.repeats) for f in small[:8]]))
        F = [ex.extract(f) for f in frames]
        ratio = cfg["matching"]["ratio"]
        t_knn = float(np.median([_median_ms(lambda k=k: match_descriptors(F[k], F[k + 1], ratio), args.repeats)
                                 for k in range(0, 20, 3)]))
        t_pair = float(np.median([_median_ms(lambda k=k: match_pair(F[k], F[k + 1], cfg), args.repeats)
                                  for k in range(0, 20, 3)]))
        consecutive = [match_pair(F[k], F[k + 1], cfg) for k in range(len(F) - 1)]
        skip4 = [match_pair(F[k], F[k + 4], cfg) for k in range(len(F) - 4)]
        skip10 = [match_pair(F[k], F[k + 10], cfg) for k in range(len(F) - 10)]
        sb = match_pair(ex.extract(seabed[0]), ex.extract(seabed[1]), cfg)
        errs = []
        for im_i, im_j, m in synth:
            r = match_pair(ex.extract(im_i), ex.extract(im_j), cfg)
            errs.append(np.linalg.norm(_corners(r.params, 256, 192) - _corners(m, 256, 192), axis=1).mean()
                        if r.success else np.inf)
        # similarity search against 250 / 1000 previous frames (real descriptors, cycled)
        bank = DescriptorBank()
        search = {}
        for n in (250, 1000):
            while len(bank) < n:
                bank.add(F[len(bank) % len(F)])
            bank.similarity(F[0], ratio)  # compile / warm
            search[n] = _median_ms(lambda: bank.similarity(F[0], ratio), args.repeats)
        rows[b] = dict(extract=t_extract, knn=t_knn, pair=t_pair, s250=search[250], s1000=search[1000],
                       ok=sum(r.success for r in consecutive), n=len(consecutive),
                       inl=np.median([r.inliers for r in consecutive]), ok4=sum(r.success for r in skip4),
                       n4=len(skip4), ok10=sum(r.success for r in skip10), n10=len(skip10), sb_ok=sb.success, sb_inl=sb.inliers,
                       synth_ok=int(np.isfinite(errs).sum()), synth_err=float(np.median(errs)))
        motions[b] = ([r.params for r in consecutive], sb.params)
        print(f"  ... {b} done", flush=True)

    # cross-backend agreement: corner deviation from the median over backends (processing px)
    for b in backends:
        devs = []
        for k in range(len(frames) - 1):
            c = np.stack([_corners(motions[o][0][k], 384, 288) for o in backends])
            devs.append(np.linalg.norm(_corners(motions[b][0][k], 384, 288) - np.median(c, 0), axis=1).max() * 256 / 384)
        rows[b]["agree"] = float(np.max(devs))

    # the descriptor-bank options for binary descriptors, 250 per frame
    cfg = gapmap.load_config()
    cfg["frontend"]["backend"] = "orb"
    ex = make_extractor(cfg)
    F = [ex.extract(f) for f in frames]
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    bank_frames = [F[k % len(F)] for k in range(250)]
    t_bf = _median_ms(lambda: [bf.knnMatch(F[0].descriptors, f.descriptors, k=2) for f in bank_frames], 3)

    print("\nFront-end at 256x192 (medians, ms; shared 2-core machine: +-20-50 %)")
    print(f"{'backend':9} {'extract/frame':>13} {'knn+ratio/pair':>14} {'match_pair':>10} {'search@250':>10} "
          f"{'search@1000':>11} {'sparus ok':>9} {'inliers':>7} {'skip-4 ok':>9} {'skip-10 ok':>10} {'seabed':>10} "
          f"{'synth ok':>8} {'synth err px':>12} {'agree px':>8}")
    for b, r in rows.items():
        print(f"{b:9} {r['extract']:13.2f} {r['knn']:14.3f} {r['pair']:10.3f} {r['s250']:10.2f} {r['s1000']:11.2f} "
              f"{r['ok']:>4}/{r['n']:<4} {r['inl']:7.0f} {r['ok4']:>4}/{r['n4']:<4} {r['ok10']:>5}/{r['n10']:<4} "
              f"{('ok ' if r['sb_ok'] else 'FAIL ') + str(r['sb_inl']):>10} {r['synth_ok']:>5}/10 "
              f"{r['synth_err']:12.3f} {r['agree']:8.2f}")
    print(f"similarity search options, 250 ORB descriptors vs 250 frames: BFMatcher loop {t_bf:.1f} ms, "
          f"DescriptorBank (numba XOR-popcount top-2) {rows.get('orb', {}).get('s250', float('nan')):.1f} ms")
    print("paper: 30 ms/frame, 0.5 ms/pair (Xeon 3.5 GHz)")


if __name__ == "__main__":
    main()
