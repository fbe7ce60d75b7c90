"""`gapmap eval OUT_DIR --truth groundtruth.csv`: the paper's three errors of a run against ground truth.

Rows of the run's ``trajectory.csv`` and of the truth are aligned by file name (any acquisition order); the
truth is re-expressed in the run's mosaic frame (its first frame). Errors (px, ``{"mean", "std", "max"}``,
`gapmap.estimator._metrics`):

- ``centre_error``: image-centre distance in the mosaic frame;
- ``transfer_error``: the symmetric transfer error (Eq. 4) of the estimate on exact correspondences of every
  truly overlapping pair (a 10 x 10 grid of frame j inside frame i, mapped by the truth);
- ``mosaic_error``: the error on the mosaic frame (Eq. 5).

An unconnected run (several connected components in ``trajectory.csv``) has no relative placement between
its parts: every component is aligned to the truth at its first frame before measuring (``components_aligned``).
Writes ``OUT_DIR/metrics.json`` and prints a table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ERRORS = (("centre_error", "image centre"), ("transfer_error", "symmetric transfer"),
          ("mosaic_error", "mosaic frame"))


def _metrics():
    try:
        from ..estimator import centre_error, mosaic_frame_error, overlapping_pairs, symmetric_transfer_error
    except ImportError:  # not exported by the curated estimator __init__ yet
        from ..estimator._metrics import (centre_error, mosaic_frame_error, overlapping_pairs,
                                          symmetric_transfer_error)
    return centre_error, symmetric_transfer_error, mosaic_frame_error, overlapping_pairs


def _matrix(p):
    s, t, tx, ty = np.moveaxis(np.asarray(p, np.float64), -1, 0)
    H = np.zeros(np.shape(s) + (3, 3))
    H[..., 0, 0], H[..., 0, 1], H[..., 0, 2] = s * np.cos(t), -s * np.sin(t), tx
    H[..., 1, 0], H[..., 1, 1], H[..., 1, 2] = s * np.sin(t), s * np.cos(t), ty
    H[..., 2, 2] = 1.0
    return H


def _params(H):
    return np.stack([np.hypot(H[..., 0, 0], H[..., 1, 0]), np.arctan2(H[..., 1, 0], H[..., 0, 0]),
                     H[..., 0, 2], H[..., 1, 2]], -1)


def _image_size(run_dir: Path, names: list[str]) -> tuple[int, int]:
    from ..io import read_json

    rep = run_dir / "report.json"
    if rep.is_file():
        size = read_json(rep).get("image_size")
        if size:
            return int(size[0]), int(size[1])
    from .._errors import InputError

    raise InputError(f"{rep} gives no image_size; cannot evaluate")


def _truth_correspondences(truth: np.ndarray, pairs: np.ndarray, w: int, h: int, grid: int = 10):
    g = np.stack(np.meshgrid(np.linspace(0, w - 1.0, grid), np.linspace(0, h - 1.0, grid)), -1).reshape(-1, 2)
    Ht = _matrix(truth)
    pi, pj = [], []
    for a, b in pairs:
        H_ab = np.linalg.inv(Ht[a]) @ Ht[b]
        q = g @ H_ab[:2, :2].T + H_ab[:2, 2]
        ok = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        pi.append(q[ok])
        pj.append(g[ok])
    return pi, pj


def guard_metrics(run_dir) -> None:
    """Refuse to replace a ``metrics.json`` gapmap did not write (gapmap never overwrites a user's file)."""
    import json

    from .._errors import InputError

    path = Path(run_dir) / "metrics.json"
    if not path.exists():
        return
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
        ours = isinstance(m, dict) and bool({"centre_error", "aga_centre_error"} & set(m))
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise InputError(f"{path} was not written by gapmap eval: not overwritten (move it away first)")


def evaluate_run(run_dir, truth_path, write: bool = True) -> dict:
    """The three errors of the run in ``run_dir`` against ``truth_path``; writes ``metrics.json``."""
    from .._errors import InputError
    from ..io import read_json, read_trajectory, write_json

    run_dir = Path(run_dir)
    if write:
        guard_metrics(run_dir)
    traj = run_dir / "trajectory.csv"
    if not traj.is_file():
        raise InputError(f"no trajectory.csv in {run_dir} (is it the output folder of gapmap run?)")
    names, est, extra = read_trajectory(traj)
    tnames, truth_all, _ = read_trajectory(truth_path)
    where = {n: k for k, n in enumerate(tnames)}
    missing = [n for n in names if n not in where]
    if missing:
        raise InputError(f"{len(missing)} frame(s) of the run are not in {truth_path} (first: {missing[0]})")
    truth = truth_all[[where[n] for n in names]]
    w, h = _image_size(run_dir, names)
    # the truth in the run's mosaic frame (its first frame), so a shuffled run compares directly
    truth = _params(np.linalg.inv(_matrix(truth[0])) @ _matrix(truth))
    comps = np.asarray(extra.get("component", np.zeros(len(names))), np.int64)
    aligned = 0
    if len(np.unique(comps)) > 1:
        He, Ht = _matrix(est), _matrix(truth)
        for c in np.unique(comps):
            idx = np.flatnonzero(comps == c)
            f = idx[0]
            He[idx] = Ht[f] @ np.linalg.inv(He[f]) @ He[idx]
            aligned += 1
        est = _params(He)
    centre_error, ste, mosaic_frame_error, overlapping_pairs = _metrics()
    pairs = overlapping_pairs(truth, w, h)
    pi, pj = _truth_correspondences(truth, pairs, w, h)
    metrics = {
        "centre_error": centre_error(est, truth, w, h),
        "transfer_error": ste(est, pairs, pi, pj),
        "mosaic_error": mosaic_frame_error(est, truth, w, h, pairs=pairs),
        "frames": len(names), "truth": str(truth_path), "overlapping_pairs": int(len(pairs)),
        "components_aligned": aligned,
    }
    rep = run_dir / "report.json"
    if rep.is_file():
        r = read_json(rep)
        for k in ("method", "successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added",
                  "virtual_links_removed", "corrections", "runtime_s"):
            if k in r:
                metrics[k] = r[k]
    if write:
        write_json(run_dir / "metrics.json", metrics)
    return metrics


def table(rows: dict[str, dict]) -> str:
    """A paper-style table (Table 1): one row per method."""
    head = (f"{'method':<10} {'matched':>8} {'failed':>7} | " +
            " | ".join(f"{label:^26}" for _, label in ERRORS))
    sub = f"{'':<10} {'pairs':>8} {'tries':>7} | " + " | ".join(f"{'mean':>8} {'std':>8} {'max':>8}" for _ in ERRORS)
    lines = [head, sub, "-" * len(head)]
    for name, m in rows.items():
        cells = " | ".join(f"{m[k]['mean']:8.2f} {m[k]['std']:8.2f} {m[k]['max']:8.2f}" for k, _ in ERRORS)
        lines.append(f"{name:<10} {m.get('successfully_matched_pairs', ''):>8} {m.get('unsuccessful_attempts', ''):>7}"
                     f" | {cells}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="output folder of gapmap run / baseline")
    parser.add_argument("--truth", default=None, metavar="CSV", help="groundtruth.csv (INTERFACE.md columns)")
    parser.add_argument("--aga", default=None, metavar="AGA_OUT_DIR",
                        help="score without truth: errors on the correspondences of a `gapmap baseline aga` run")


def main(args: argparse.Namespace) -> int:
    from .._errors import InputError

    if args.truth is None and args.aga is None:
        raise InputError("gapmap eval needs --truth groundtruth.csv or --aga AGA_OUT_DIR")
    if args.truth is None:
        return _main_aga(args)
    if not Path(args.truth).is_file():
        raise InputError(f"truth file not found: {args.truth}")
    guard_metrics(args.out_dir)
    m = evaluate_run(args.out_dir, args.truth, write=args.aga is None)
    if args.aga is not None:
        from .._offline import evaluate_against_aga
        from ..io import write_json

        m.update(evaluate_against_aga(args.out_dir, args.aga))
        write_json(Path(args.out_dir) / "metrics.json", m)
        _print_aga(m)
    print(table({m.get("method", Path(args.out_dir).name): m}))
    print(f"(px; {m['frames']} frames, {m['overlapping_pairs']} truly overlapping pairs; "
          f"written to {Path(args.out_dir) / 'metrics.json'})")
    return 0


# --- scoring without ground truth, on the correspondences of an AGA run (issue 6, gapmap._offline) ---------
AGA_ERRORS = (("aga_centre_error", "centre vs AGA"), ("aga_transfer_error", "symmetric transfer"),
              ("aga_mosaic_error", "mosaic frame"))


def _print_aga(m: dict) -> None:
    print("on AGA correspondences (px):        " + " | ".join(f"{label:^26}" for _, label in AGA_ERRORS))
    print("                                    " + " | ".join(
        f"{m[k]['mean']:8.2f} {m[k]['std']:8.2f} {m[k]['max']:8.2f}" for k, _ in AGA_ERRORS))
    print(f"({m['aga_pairs']} AGA pairs, {m['aga_correspondences']} correspondences from {m['aga_dir']})")


def _main_aga(args: argparse.Namespace) -> int:
    from .._offline import evaluate_against_aga
    from ..io import read_json, write_json

    guard_metrics(args.out_dir)
    m = evaluate_against_aga(args.out_dir, args.aga)
    rep = Path(args.out_dir) / "report.json"
    if rep.is_file():
        r = read_json(rep)
        for k in ("method", "frames", "successfully_matched_pairs", "unsuccessful_attempts", "runtime_s"):
            if k in r:
                m[k] = r[k]
    write_json(Path(args.out_dir) / "metrics.json", m)
    _print_aga(m)
    print(f"(written to {Path(args.out_dir) / 'metrics.json'})")
    return 0
