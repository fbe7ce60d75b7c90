"""``iti``: image-to-image. Consecutive pairs only; ``H_k = H_{k-1} @ (k-1)H_k``; a failed pair is bridged by the
identity (the trajectory jumps back onto the previous frame: the drift the paper's Table 1 shows). The covariance
is chained to first order (each link's `PairResult.cov`, ``filter.virtual_std`` for a gap)."""

from __future__ import annotations

import time
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import CachedFrontEnd
from .._config import Config
from .._errors import InputError
from .._records import MapResult, PairRow, percentiles_ms
from ..geometry import compose
from ._method import Baseline, Outcome
from ._report import empty_report


@jax.jit
def _chain_step(p_prev, P_prev, z, R):
    """``H_k = H_{k-1} H(z)`` with its first-order covariance (z independent of the chain so far)."""
    Ja, Jb = jax.jacfwd(compose, argnums=(0, 1))(p_prev, z)
    return compose(p_prev, z), Ja @ P_prev @ Ja.T + Jb @ R @ Jb.T


def run_iti(frames: Iterable, cfg: Config, frontend: CachedFrontEnd) -> MapResult:
    """Image-to-image: consecutive pairs only, identity across gaps (see the module docstring)."""
    t0 = time.perf_counter()
    virtual_R = np.diag(np.asarray(cfg["filter"]["virtual_std"], np.float64) ** 2)
    names: list[str] = []
    params: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    rows: list[PairRow] = []
    report = empty_report()
    latencies: list[float] = []
    prev = None
    size = None
    skipped: list[tuple[str, str]] = []
    for fr in frames:
        t = time.perf_counter()
        img = np.asarray(fr.image)
        try:
            if size is not None and (img.shape[1], img.shape[0]) != size:
                raise InputError(f"size {img.shape[1]}x{img.shape[0]} differs from the survey's {size[0]}x{size[1]}")
            ff = frontend.features(fr.name, img)
        except InputError as e:
            skipped.append((fr.name, str(e)))
            continue
        size = (int(img.shape[1]), int(img.shape[0]))
        k = len(names)
        if prev is None:
            p, P = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros((4, 4))
        else:
            r = frontend.match(prev, ff)
            if r.success:
                z, R = np.asarray(r.params), 0.5 * (r.cov + r.cov.T)
                rows.append(PairRow(k - 1, k, "consecutive", "matched", int(r.inliers)))
                report["successfully_matched_pairs"] += 1
            else:
                z, R = np.array([1.0, 0.0, 0.0, 0.0]), virtual_R
                rows.append(PairRow(k - 1, k, "consecutive", "failed", 0))
                rows.append(PairRow(k - 1, k, "virtual", "failed", 0))
                report["unsuccessful_attempts"] += 1
                report["virtual_links_added"] += 1
            p, P = (np.asarray(a) for a in _chain_step(jnp.asarray(params[-1]), jnp.asarray(covs[-1]),
                                                       jnp.asarray(z), jnp.asarray(R)))
        names.append(fr.name)
        params.append(p)
        covs.append(P)
        prev = ff
        latencies.append(time.perf_counter() - t)
    if not names:
        raise InputError("no frame could be mapped" + (f" ({skipped[0][0]}: {skipped[0][1]})" if skipped else ""))
    marg = np.stack(covs)
    report.update(frames=len(names), runtime_s=time.perf_counter() - t0, latency_ms=percentiles_ms(latencies),
                  components=1, component_sizes=[len(names)], connected=True, image_size=list(size),
                  method="iti", rejected_frames=[{"name": n, "reason": r} for n, r in skipped])
    std = np.sqrt(np.maximum(np.diagonal(marg, axis1=1, axis2=2), 0.0))
    return MapResult(names, np.stack(params), std, marg, np.zeros(len(names), np.int64), rows, size, report)


ITI = Baseline("iti", "image-to-image: consecutive pairs only, the identity across gaps",
               lambda frames, cfg, frontend, workers: Outcome(run_iti(frames, cfg, frontend)))
