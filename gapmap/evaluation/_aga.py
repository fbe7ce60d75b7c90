"""Scores without ground truth (paper Table 1 on real data), on the correspondences of an AGA run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._errors import InputError
from ._align import align_components
from ._correspondences import correspondences_for, load_correspondences
from ._errors import centre_error, mosaic_error_on_correspondences, symmetric_transfer_error


def evaluate_against_aga(run_dir, aga_dir) -> dict:
    """Scores of the run in ``run_dir`` against an AGA run in ``aga_dir``:

    - ``aga_transfer_error``: the symmetric transfer error (Eq. 4) of the run's trajectory on every AGA
      correspondence (frame-invariant: the paper's main real-data number);
    - ``aga_mosaic_error``: Eq. 5 on the same correspondences, after aligning the run's first frame onto AGA's;
    - ``aga_centre_error``: image-centre distance to the AGA trajectory (first frames aligned).
    Frames are matched by file name; a run with several components is aligned part by part, like `gapmap eval`.
    """
    from ..io import read_trajectory

    run_dir, aga_dir = Path(run_dir), Path(aga_dir)
    for d in (run_dir, aga_dir):
        if not (d / "trajectory.csv").is_file():
            raise InputError(f"no trajectory.csv in {d} (is it an output folder of gapmap run / baseline?)")
    names, est, extra = read_trajectory(run_dir / "trajectory.csv")
    anames, aga, _ = read_trajectory(aga_dir / "trajectory.csv")
    corr = load_correspondences(aga_dir)
    w, h = corr["image_size"]
    pairs, pi, pj = correspondences_for(names, corr)
    where = {n: k for k, n in enumerate(anames)}
    common = [k for k, n in enumerate(names) if n in where]
    ref = aga[[where[names[k]] for k in common]]
    comps = np.asarray(extra.get("component", np.zeros(len(names))), np.int64)[common]
    aligned = align_components(est[common], ref, comps)  # each part onto AGA at its first frame
    full = est.copy()
    full[common] = aligned
    return {
        "aga_transfer_error": symmetric_transfer_error(est, pairs, pi, pj),
        "aga_mosaic_error": mosaic_error_on_correspondences(full, pairs, pi, pj),
        "aga_centre_error": centre_error(aligned, ref, w, h, align=False),
        "aga_pairs": int(len(pairs)), "aga_correspondences": int(sum(len(p) for p in pi)),
        "aga_dir": str(aga_dir),
    }
