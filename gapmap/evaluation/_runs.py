"""Evaluating an output folder of ``gapmap run`` / ``baseline``: what ``gapmap eval`` writes to ``metrics.json``.

Rows of the run's ``trajectory.csv`` and of the truth are aligned by file name (any acquisition order), or by
``frame`` (the input frame index) when the names differ (a video of the survey's frames); the
truth is re-expressed in the run's mosaic frame (its first frame). Errors (px, ``{"mean", "std", "max"}``):
``centre_error``, ``transfer_error`` (Eq. 4 on exact correspondences of every truly overlapping pair: a 10 x 10
grid of frame j inside frame i, mapped by the truth), ``mosaic_error`` (Eq. 5). An unconnected run (several
components in ``trajectory.csv``) has no relative placement between its parts: every component is aligned to
the truth at its first frame before measuring (``components_aligned``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._errors import InputError
from ._aga import evaluate_against_aga
from ._align import align_components
from ._errors import centre_error, mosaic_frame_error, overlapping_pairs, symmetric_transfer_error
from ._truth import truth_correspondences, truth_for

METRICS = "metrics.json"
_REPORT_KEYS = ("method", "successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added",
                "virtual_links_removed", "corrections", "runtime_s")
_AGA_REPORT_KEYS = ("method", "frames", "successfully_matched_pairs", "unsuccessful_attempts", "runtime_s")


def guard_metrics(run_dir) -> None:
    """Refuse to replace a ``metrics.json`` gapmap did not write (gapmap never overwrites a user's file)."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
        ours = isinstance(m, dict) and bool({"centre_error", "aga_centre_error"} & set(m))
    except (OSError, ValueError):
        ours = False
    if not ours:
        raise InputError(f"{path} was not written by gapmap eval: not overwritten (move it away first)")


def _report(run_dir: Path) -> dict | None:
    """The run's ``report.json`` (None: there is none); anything but a JSON object is an `InputError`."""
    from ..io import read_json

    rep = run_dir / "report.json"
    if not rep.is_file():
        return None
    r = read_json(rep)
    if not isinstance(r, dict):
        raise InputError(f"{rep} is not a gapmap report (a JSON object), it holds a {type(r).__name__}")
    return r


def _image_size(run_dir: Path) -> tuple[int, int]:
    rep, size = run_dir / "report.json", (_report(run_dir) or {}).get("image_size")
    if size is None:
        raise InputError(f"{rep} gives no image_size; cannot evaluate")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2 ** 20 for v in size)):
        raise InputError(f"{rep}: image_size must be [width, height] in whole pixels, got {json.dumps(size)[:60]}")
    return int(size[0]), int(size[1])


def errors_against_truth(est, truth, width: int, height: int, components=None) -> dict:
    """The three errors of ``est (N, 4)`` against ``truth (N, 4)`` (same frames, same mosaic frame), each
    component of ``components (N,)`` aligned on its own when there are several; plus ``overlapping_pairs`` and
    ``components_aligned`` (counts)."""
    est = np.asarray(est, np.float64)
    comps = np.zeros(len(est), np.int64) if components is None else np.asarray(components, np.int64)
    aligned = 0
    if len(np.unique(comps)) > 1:
        est = align_components(est, truth, comps)
        aligned = len(np.unique(comps))
    pairs = overlapping_pairs(truth, width, height)
    pi, pj = truth_correspondences(truth, pairs, width, height)
    return {"centre_error": centre_error(est, truth, width, height),
            "transfer_error": symmetric_transfer_error(est, pairs, pi, pj),
            "mosaic_error": mosaic_frame_error(est, truth, width, height, pairs=pairs),
            "overlapping_pairs": int(len(pairs)), "components_aligned": aligned}


def _with_report(metrics: dict, run_dir: Path, keys) -> dict:
    r = _report(run_dir)
    if r is not None:
        for k in keys:
            if k in r:
                metrics[k] = r[k]
    return metrics


def evaluate_run(run_dir, truth_path, write: bool = True) -> dict:
    """The three errors of the run in ``run_dir`` against ``truth_path``; writes ``metrics.json``."""
    from ..io import read_trajectory, write_json

    run_dir = Path(run_dir)
    if write:
        guard_metrics(run_dir)
    traj = run_dir / "trajectory.csv"
    if not traj.is_file():
        raise InputError(f"no trajectory.csv in {run_dir} (is it the output folder of gapmap run?)")
    names, est, extra = read_trajectory(traj)
    truth = truth_for(names, truth_path, extra["frame"])
    w, h = _image_size(run_dir)
    e = errors_against_truth(est, truth, w, h, extra.get("component", np.zeros(len(names))))
    metrics = {"centre_error": e["centre_error"], "transfer_error": e["transfer_error"],
               "mosaic_error": e["mosaic_error"], "frames": len(names), "truth": str(truth_path),
               "overlapping_pairs": e["overlapping_pairs"], "components_aligned": e["components_aligned"]}
    _with_report(metrics, run_dir, _REPORT_KEYS)
    if write:
        write_json(run_dir / METRICS, metrics)
    return metrics


def evaluate_folder(run_dir, truth=None, aga=None) -> dict:
    """``gapmap eval``: the errors against ``truth`` (a groundtruth.csv) and / or the scores on the
    correspondences of the AGA run in ``aga``, written to ``run_dir/metrics.json`` and returned."""
    from ..io import write_json

    if truth is None and aga is None:
        raise InputError("gapmap eval needs --truth groundtruth.csv or --aga AGA_OUT_DIR")
    run_dir = Path(run_dir)
    if truth is None:
        guard_metrics(run_dir)
        m = _with_report(evaluate_against_aga(run_dir, aga), run_dir, _AGA_REPORT_KEYS)
        write_json(run_dir / METRICS, m)
        return m
    if not Path(truth).is_file():
        raise InputError(f"truth file not found: {truth}")
    guard_metrics(run_dir)
    m = evaluate_run(run_dir, truth, write=aga is None)
    if aga is not None:
        m.update(evaluate_against_aga(run_dir, aga))
        write_json(run_dir / METRICS, m)
    return m
