"""Replay of the online estimator from its event log, as a pure, jit-compiled JAX function of noise parameters.

The online mapper records what it observed (``OnlineMapper.events``, typed events of `gapmap._events`; legacy
dict logs are read through `as_event`): augmentations, stacked updates with real correspondences or virtual
links, and trajectory corrections. Everything DECIDED online (which pairs were attempted, which matched, when a
correction ran) is frozen in the log; what the replay recomputes is everything that depends on the noise model:
the means and square-root covariances of the EKF, the innovations and their likelihood, and the corrections'
optima (the weighted cost) and covariances.

Shape discipline: the log is cut at every correction into segments. Each segment is one ``lax.scan`` over a
fixed-shape event array (``K`` = most rows of any update, padded rows masked; an optional augmentation and one
stacked update per step). A correction between segments is `estimator.corrected_params` (optimistix LM with the
implicit adjoint) with its static frame count and fixed frames, then the correction's first-order covariance from
the SAME normal blocks and covariance functions as the online correction (`estimator.correction`: `linearise`,
`dense_normal`, `sqrt_covariance_jax`, `place_sqrt`), each held frame (``fixed[1:]``) given its filter marginal
before the correction exactly as `DenseEKF.correct` does.

The EKF steps are the estimator's own functions (`estimator.augment`, `_ekf.update_with_innovation`), so the
replay is the online filter, not a re-implementation, and the innovation likelihood reuses the update's own
factor: for the stacked rows ``y (4K,)`` with ``Sigma = H P H^T + R = L L^T``, ``-log p = 0.5 |L^-1 y|^2 +
sum log diag L + 2K log 2 pi``. By the chain rule of the Cholesky factor, the rows' terms are the sequential
conditionals ``p(y_r | y_<r)``; rows that initialise a frame (its first observation: the innovation is only the
diffuse generic prior) are put first and left out of the sum.

Noise model (`NoiseParams`, log-parameters, the config's meaning and units):

- real observation ``R = (sigma_px / sigma_px0)^2 D C D``: ``C`` the recorded first-order covariance at the
  recording's pixel noise ``sigma_px0`` without its observation scale (the log's ``R = D0 C D0`` divided by the
  recording's ``tune.observation_scale`` ``D0``; first-order propagation of i.i.d. pixel noise is exactly linear
  in ``sigma^2``: ``features._covariance``), ``D = diag(obs_scale)`` a per-component std scale; the same
  ``R`` is each link's ``pair_cov`` in the weighted correction;
- virtual link ``R = diag(virtual_std^2)``; augmentation with ``generic_mean``, ``diag(generic_std^2)``;
- ``robust_scale``: the weighted correction's robust-loss scale (``correction.robust_scale``).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import estimator, geometry
from ..geometry import host
from .._errors import InputError
from .._schema import choices
from .._events import Augment, Correction as CorrectionEvent, Init, Recentre, Update, as_event
from ..estimator import _ekf
from ._replay_active import (ACTIVE_BACKENDS, ActiveState, Schedule, active_correct as _active_correct,
                             active_plan, active_update as _active_update, plan_steps,
                             run_ops as _replay_active_ops)
from ..estimator.correction import (corrected_params, dense_normal, linearise, linearise_weighted, place_sqrt,
                                    sqrt_covariance_jax, whitening)

TUNABLE = choices("tune.params")  # the NoiseParams fields `field_name` maps these names to


class NoiseParams(eqx.Module):
    """The noise model of the replay; every field but ``generic_mean`` is a natural log.

    ``log_pixel_noise ()``: correspondence noise std, processing px (``matching.pixel_noise_std_proc_px``);
    ``log_obs_scale (4,)``: per-component std scale of real-observation noise (``tune.observation_scale``);
    ``log_virtual_std (4,)``, ``log_generic_std (4,)``, ``generic_mean (4,)``: ``[s, theta, tx, ty]``;
    ``log_robust_scale ()``: the weighted correction's robust scale (``correction.robust_scale``).
    """

    log_pixel_noise: jax.Array
    log_obs_scale: jax.Array
    log_virtual_std: jax.Array
    log_generic_std: jax.Array
    generic_mean: jax.Array
    log_robust_scale: jax.Array

    @staticmethod
    def from_config(cfg: dict) -> "NoiseParams":
        f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
        return NoiseParams(jnp.log(f(cfg["matching"]["pixel_noise_std_proc_px"])),
                           f(np.log(cfg["tune"]["observation_scale"]) if "tune" in cfg else np.zeros(4)),
                           jnp.log(f(cfg["filter"]["virtual_std"])), jnp.log(f(cfg["filter"]["generic_std"])),
                           f(cfg["filter"]["generic_mean"]), jnp.log(f(cfg["correction"]["robust_scale"])))

    def values(self) -> dict[str, Any]:
        """Natural-unit values, keyed by `TUNABLE` names (floats / lists)."""
        ex = lambda a: np.exp(np.asarray(a)).tolist()  # noqa: E731
        return {"pixel_noise": float(np.exp(np.asarray(self.log_pixel_noise))), "obs_scale": ex(self.log_obs_scale),
                "virtual_std": ex(self.log_virtual_std), "generic_std": ex(self.log_generic_std),
                "generic_mean": np.asarray(self.generic_mean).tolist(),
                "robust_scale": float(np.exp(np.asarray(self.log_robust_scale)))}

    def config_overrides(self) -> dict[str, dict[str, Any]]:
        """The tuned values as config overrides (``load_config(overrides=...)``)."""
        v = self.values()
        return {"matching": {"pixel_noise_std_proc_px": v["pixel_noise"]},
                "filter": {"virtual_std": v["virtual_std"], "generic_std": v["generic_std"],
                           "generic_mean": v["generic_mean"]},
                "tune": {"observation_scale": v["obs_scale"]},
                "correction": {"robust_scale": v["robust_scale"]}}


_FIELD = {"pixel_noise": "log_pixel_noise", "obs_scale": "log_obs_scale", "virtual_std": "log_virtual_std",
          "generic_std": "log_generic_std", "generic_mean": "generic_mean", "robust_scale": "log_robust_scale"}
# where the mapper reads each tunable (what `gapmap tune` writes back)
CONFIG_KEYS = {"pixel_noise": ("matching", "pixel_noise_std_proc_px"), "obs_scale": ("tune", "observation_scale"),
               "virtual_std": ("filter", "virtual_std"), "generic_std": ("filter", "generic_std"),
               "generic_mean": ("filter", "generic_mean"), "robust_scale": ("correction", "robust_scale")}


def field_name(name: str) -> str:
    """The `NoiseParams` field of a tunable name (``"virtual_std"`` -> ``"log_virtual_std"``)."""
    return _FIELD[name]


# ------------------------------------------------------------------------------------------- the log
class Segment(eqx.Module):
    """``E`` scan steps of at most ``K`` rows: ``augment (E,)`` bool (append a frame first), then one stacked
    update over the rows ``i, j (E, K)`` int, ``z (E, K, 4)``, ``cov (E, K, 4, 4)`` (the recorded covariance
    of real rows without the observation scale, zeros elsewhere), ``virtual, mask, in_nll (E, K)`` bool. An
    all-masked step is a no-op. ``recentre (E,)`` bool: before the update, frame ``recentre_frame``'s mean is set
    to ``x[recentre_from] (+) recentre_z`` (the mapper's re-linearisation of a new frame after a failed consecutive
    match, or of a bridged frame), and the frames ``recentre_first..recentre_last`` around it (its piece; itself
    alone for a new frame) move rigidly with it (`gapmap._events.Recentre`).
    """

    augment: jax.Array
    recentre: jax.Array
    recentre_from: jax.Array
    recentre_z: jax.Array
    recentre_frame: jax.Array
    recentre_first: jax.Array
    recentre_last: jax.Array
    i: jax.Array
    j: jax.Array
    z: jax.Array
    cov: jax.Array
    virtual: jax.Array
    mask: jax.Array
    in_nll: jax.Array


class Correction(eqx.Module):
    """A correction of the first ``n`` frames over real ``pairs (M, 2)`` with observations ``z (M, 4)`` and their
    recorded covariances ``cov (M, 4, 4)`` (without the observation scale, like `Segment.cov`)."""

    pairs: jax.Array
    z: jax.Array
    cov: jax.Array
    n: int = eqx.field(static=True)
    fixed: tuple[int, ...] = eqx.field(static=True)
    final: bool = eqx.field(static=True, default=False)


class ReplayLog(eqx.Module):
    """A recorded run in fixed shapes: ``segments[s]`` is followed by ``corrections[s]`` (None: none).

    ``last_event (F,)``: for frame k, the global step index after which its ONLINE estimate is read (the
    last step before frame k+1 is augmented, or before a bridge integrated as frame k+1 arrives; after the
    correction that may follow it, unless final).
    ``capacity`` >= frames; ``width, height`` original px; ``pixel_noise0``: the recording's
    ``matching.pixel_noise_std_proc_px``; ``corner_noise``, ``lm``, ``cost``, ``robust_loss``: the correction's
    settings.
    """

    segments: tuple[Segment, ...]
    corrections: tuple[Correction | None, ...]
    last_event: jax.Array
    n_frames: int = eqx.field(static=True)
    capacity: int = eqx.field(static=True)
    width: float = eqx.field(static=True)
    height: float = eqx.field(static=True)
    pixel_noise0: float = eqx.field(static=True)
    corner_noise: float = eqx.field(static=True)
    lm: tuple[int, float, float] = eqx.field(static=True)
    iterations: int = eqx.field(static=True, default=1)  # the recording's filter.iterations
    cost: str = eqx.field(static=True, default="paper")
    robust_loss: str = eqx.field(static=True, default="none")
    active: Any = None  # an active-set run's `_replay_active.ActivePlan` (None: the dense EKF ran)


def _legacy_cov(ev: dict) -> dict:
    """A legacy dict update without ``"cov"``: its real rows' covariance from the correspondences at the
    recorded ``"pixel_std"`` (ORIGINAL px; refused when absent rather than guessed)."""
    if "cov" in ev or "points_i" not in ev:
        return ev
    from ..features._covariance import similarity_covariance  # the front-end's own propagation

    sigma = ev.get("pixel_std")
    if sigma is None:
        raise InputError("event log: an update has correspondences but neither 'cov' nor 'pixel_std'")
    k = len(ev["i"])
    z = np.asarray(ev.get("z", [[1.0, 0.0, 0.0, 0.0]] * k), np.float64).reshape(k, 4)
    virtual = list(ev.get("virtual", [False] * k))
    vstd = np.asarray(ev.get("virtual_std", [1.0] * 4), np.float64)
    cov = [np.diag(vstd**2) if virtual[r] else
           similarity_covariance(np.asarray(ev["points_i"][r]), np.asarray(ev["points_j"][r]), z[r], float(sigma))
           for r in range(k)]
    return {**ev, "z": z, "cov": np.asarray(cov)}


def _rows(ev: Update, d0: np.ndarray) -> list[dict]:
    """The rows of an update; real rows' ``cov`` with the recording's observation scale ``d0 (4,)`` removed."""
    obs, virtual = ev.obs.valid(), ev.virtual
    rows = []
    for r in range(len(obs)):
        cov = np.zeros((4, 4)) if virtual[r] else np.asarray(obs.R[r], np.float64) / (d0[:, None] * d0[None, :])
        if not virtual[r] and not np.all(np.isfinite(cov)):
            raise InputError(f"event log: observation ({obs.i[r]}, {obs.j[r]}) has a non-finite covariance")
        rows.append({"i": int(obs.i[r]), "j": int(obs.j[r]), "z": np.asarray(obs.z[r], np.float64), "cov": cov,
                     "virtual": bool(virtual[r])})
    return rows


def _inverse_cov(z: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Covariance of ``inverse(z)`` from that of ``z`` (first order)."""
    J = np.asarray(jax.jacfwd(geometry.inverse)(jnp.asarray(z)))
    return J @ C @ J.T


def build_log(events: Sequence, width: float, height: float, cfg: dict, *, max_rows: int | None = None,
              capacity: int | None = None, final_correction: bool = True) -> ReplayLog:
    """Fixed-shape `ReplayLog` from an event log (typed events of `gapmap._events`, or legacy dicts).

    ``cfg``: the config of the recorded run (pixel noise and observation scale it used, correction settings).
    ``max_rows`` / ``capacity`` pad further (to share shapes, e.g. for ``vmap`` over surveys).
    ``final_correction=False`` leaves out the end-of-run correction (it changes neither the online estimates nor
    the likelihood, and costs a compilation).
    """
    events = [as_event(_legacy_cov(ev) if isinstance(ev, dict) else ev) for ev in events]
    events = [ev for ev in events if final_correction or not (isinstance(ev, CorrectionEvent) and ev.final)]
    d0 = np.asarray(cfg["tune"]["observation_scale"], np.float64) if "tune" in cfg else np.ones(4)
    parsed: list[tuple[str, Any]] = []
    n_frames, K = 1, 1
    sched = None  # an active-set run: its slots' schedule (`_replay_active`)
    seen: set[int] = {0}  # frames with information (frame 0 is known exactly)
    real: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for ev in events:
        if isinstance(ev, Init):
            if ev.backend in ACTIVE_BACKENDS:  # the filter that ran: the active set, in its square-root form
                sched = Schedule(ev.active_frames or int(cfg["filter"]["active_frames"]))
            continue  # frame 0: the identity with zero covariance (every replay starts there)
        if isinstance(ev, Recentre):
            first, last = (int(ev.frame), int(ev.frame)) if ev.piece is None else ev.piece
            parsed.append(("recentre", (int(ev.frame), int(ev.source), int(first), int(last))))
        elif isinstance(ev, Augment):
            parsed.append(("augment", int(ev.frame)))
            n_frames = max(n_frames, int(ev.frame) + 1)
        elif isinstance(ev, Update):
            rows = _rows(ev, d0)
            if not rows:
                continue
            for r in rows:  # a row whose frames are both known already is informative; the first of a frame is not
                r["in_nll"] = r["i"] in seen and r["j"] in seen
                seen.update((r["i"], r["j"]))
                if not r["virtual"]:
                    real[(r["i"], r["j"])] = (r["z"], r["cov"])
            rows.sort(key=lambda r: r["in_nll"])  # stable: initialising rows first (see module docstring)
            parsed.append(("update", (int(ev.frame), rows)))
            K = max(K, len(rows))
        elif isinstance(ev, CorrectionEvent):
            pairs = np.asarray(ev.pairs, np.int64).reshape(-1, 2)
            zs, covs = [], []
            for a, b in pairs:  # the links as the updates saw them (z and the noise without its scale)
                if (int(a), int(b)) in real:
                    zz, cc = real[(int(a), int(b))]
                elif (int(b), int(a)) in real:
                    zb, cb = real[(int(b), int(a))]
                    zz = np.asarray(geometry.inverse(jnp.asarray(zb)))
                    cc = _inverse_cov(zb, cb)
                else:
                    raise InputError(f"event log: correction pair ({a}, {b}) was never observed")
                zs.append(zz)
                covs.append(cc)
            if len(ev.z) == len(pairs):
                zs = list(np.asarray(ev.z, np.float64).reshape(-1, 4))  # what the correction used
            n = int(ev.frame) + 1
            parsed.append(("correction", (pairs, np.asarray(zs).reshape(-1, 4), np.asarray(covs).reshape(-1, 4, 4), n,
                                          tuple(int(f) for f in ev.fixed), bool(ev.final))))
        else:
            raise InputError(f"event log: unknown event {ev!r}")
    K = max(K, int(max_rows or 0))
    C = max(n_frames, int(capacity or 0))

    # One scan step = an optional augmentation followed by one stacked update (every augmentation is followed
    # by the frame's virtual or stacked update, so this halves the steps and needs no branch in the scan).
    segments, corrections, current = [], [], []
    act_steps, act_corr = [], []
    global_index, last_event = 0, np.zeros(n_frames, np.int64)
    newest = 0

    def flush(corr):
        nonlocal current
        E = max(len(current), 1)
        aug = np.zeros(E, bool)
        rec, rec_from, rec_z = np.zeros(E, bool), np.zeros(E, np.int32), np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (E, 1))
        rec_frame, rec_first, rec_last = (np.zeros(E, np.int32) for _ in range(3))
        ii, jj = np.zeros((E, K), np.int32), np.zeros((E, K), np.int32)
        z = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (E, K, 1))
        cov = np.zeros((E, K, 4, 4))
        virt, mask, nll = (np.zeros((E, K), bool) for _ in range(3))
        for e, step in enumerate(current):
            aug[e] = step["augment"]
            if step.get("recentre") is not None:
                frame, src, first, last = step["recentre"]
                match = [r["z"] for r in step["rows"] if r["i"] == src and r["j"] == frame and not r["virtual"]]
                # a bridge's piece may be the one of its mapped frame: the row is (frame, src), its inverse places it
                match += [host.inverse(r["z"]) for r in step["rows"]
                          if r["i"] == frame and r["j"] == src and not r["virtual"]]
                if not match:
                    raise InputError(f"event log: frame {frame} was recentred on frame {src} without that observation")
                if not first <= frame <= last:
                    raise InputError(f"event log: frame {frame} was recentred with the piece {first}..{last}")
                rec[e], rec_from[e], rec_z[e] = True, src, match[0]
                rec_frame[e], rec_first[e], rec_last[e] = frame, first, last
            for r, row in enumerate(step["rows"]):
                ii[e, r], jj[e, r], z[e, r], cov[e, r] = row["i"], row["j"], row["z"], row["cov"]
                virt[e, r], mask[e, r], nll[e, r] = row["virtual"], True, row["in_nll"]
        segments.append(Segment(*(jnp.asarray(a) for a in (aug, rec, rec_from, rec_z, rec_frame, rec_first, rec_last,
                                                           ii, jj, z, cov, virt, mask, nll))))
        corrections.append(corr)
        if sched is not None:
            act_steps.append(plan_steps(sched, current, K))
            act_corr.append(None if corr is None else sched.correction(corr.n, np.asarray(corr.pairs), corr.fixed))
        current = []

    pending_recentre = None
    closed = -1  # the newest frame whose online estimate was read already: an update of a later frame came
    for t, payload in parsed:
        if t == "recentre":
            pending_recentre = payload  # applies to the next update, in the same step
            continue
        if t == "correction":
            pairs, zs, covs, n, fixed, final = payload
            flush(Correction(jnp.asarray(pairs, jnp.int32), jnp.asarray(zs), jnp.asarray(covs), n, fixed, final))
            global_index = sum(sg.augment.shape[0] for sg in segments)
            continue
        if t == "augment":
            if payload > 0 and closed != payload - 1:
                last_event[payload - 1] = global_index - 1
            newest = payload
            current.append({"augment": True, "rows": []})
            global_index += 1
            continue
        frame, rows = payload
        if frame > newest and closed != newest:
            # a bridge integrated as frame `frame` arrives (or at the end, frame = count): the newest frame's
            # online estimate was what the map showed before it (gapmap._bridges)
            last_event[newest] = global_index - 1
            closed = newest
        if current and current[-1]["augment"] and not current[-1]["rows"] and pending_recentre is None:
            current[-1]["rows"] = rows
        else:
            current.append({"augment": False, "rows": rows, "recentre": pending_recentre})
            global_index += 1
            pending_recentre = None
    last_event[newest + (closed == newest):] = global_index - 1
    flush(None)
    cc = cfg["correction"]
    cost = str(cc["cost"])
    active = None if sched is None else active_plan(sched, act_steps, act_corr, C)
    return ReplayLog(tuple(segments), tuple(corrections), jnp.asarray(np.maximum(last_event, 0)), n_frames, C,
                     float(width), float(height), float(cfg["matching"]["pixel_noise_std_proc_px"]),
                     float(cc["corner_noise_px"]), (int(cc["max_steps"]), float(cc["rtol"]), float(cc["atol"])),
                     int(cfg["filter"]["iterations"]), cost, str(cc["robust_loss"]) if cost == "weighted" else "none",
                     active)


# ------------------------------------------------------------------------------------------- the replay
class ReplayResult(eqx.Module):
    """``mean (C, 4)`` the filter's trajectory at the end; ``online (F, 4)`` every frame's online estimate
    (before the next frame arrived); ``nll ()`` summed innovation negative log-likelihood over ``nll_dims ()``
    innovation components; ``state`` the final `FilterState`; ``corrected``: the state right after each
    correction, in order (what the online filter held then)."""

    mean: jax.Array
    online: jax.Array
    nll: jax.Array
    nll_dims: jax.Array
    state: estimator.FilterState
    corrected: tuple[estimator.FilterState, ...] = ()


def _real_noise(p: NoiseParams, cov, pixel_noise0):
    """``(..., 4, 4)`` ``(sigma / sigma0)^2 D C D`` of recorded covariances ``cov`` (module docstring)."""
    scale = jnp.exp(2.0 * (p.log_pixel_noise - jnp.log(pixel_noise0)))
    d = jnp.exp(p.log_obs_scale)
    return scale * cov * d[:, None] * d[None, :]


def _observation_noise(p: NoiseParams, seg_cov, virtual, pixel_noise0):
    R_virt = jnp.diag(jnp.exp(2.0 * p.log_virtual_std))
    return jnp.where(virtual[..., None, None], R_virt, _real_noise(p, seg_cov, pixel_noise0))


def _innovation_nll(inn: _ekf.Innovation, mask, in_nll):
    """The update's own whitened innovation -> NLL terms of the informative rows, and their dimension."""
    per_row = 0.5 * jnp.sum(inn.white**2, -1) + jnp.sum(inn.log_diag, -1) + 2.0 * math.log(2.0 * math.pi)
    use = mask & in_nll
    return jnp.sum(jnp.where(use, per_row, 0.0)), 4 * jnp.sum(use).astype(jnp.int32)


def _augment_where(state: estimator.FilterState, flag, mean, std) -> estimator.FilterState:
    """`estimator.augment` when ``flag``, else ``state`` (cheap: one 4x4 block and one row)."""
    new = estimator.augment(state, mean, std)
    return jax.tree.map(lambda a, b: jnp.where(flag, a, b), new, state)


def _recentred(mean, recentre, rec_from, rec_z, rec_frame, rec_first, rec_last):
    """``mean (C, 4)`` after a `Segment` step's recentring (when ``recentre``): the piece moves rigidly with the
    recentred frame; the frame itself is set exactly (as the mapper does)."""
    target = geometry.compose(mean[rec_from], rec_z)
    shift = geometry.compose(target, geometry.inverse(mean[rec_frame]))
    frames = jnp.arange(mean.shape[0])
    in_piece = (frames >= rec_first) & (frames <= rec_last)
    moved = jnp.where(in_piece[:, None], geometry.compose(shift, mean), mean).at[rec_frame].set(target)
    return jnp.where(recentre, moved, mean)


def _scan_segment(p: NoiseParams, log: ReplayLog, state, seg: Segment):
    gen_std = jnp.exp(p.log_generic_std)

    def step(state, ev):
        augment, recentre, rec_from, rec_z, rec_frame, rec_first, rec_last, i, j, z, cov, virtual, mask, in_nll = ev
        state = _augment_where(state, augment, p.generic_mean, gen_std)
        mean = _recentred(state.mean, recentre, rec_from, rec_z, rec_frame, rec_first, rec_last)
        state = estimator.FilterState(mean, state.sqrt_cov, state.count)
        R = _observation_noise(p, cov, virtual, log.pixel_noise0)
        state, inn = _ekf.update_with_innovation(state, i, j, z, R, mask, iterations=log.iterations)
        nll, dims = _innovation_nll(inn, mask, in_nll)
        newest = state.mean[jnp.maximum(state.count - 1, 0)]
        return state, (newest, nll, dims)

    xs = (seg.augment, seg.recentre, seg.recentre_from, seg.recentre_z, seg.recentre_frame, seg.recentre_first,
          seg.recentre_last, seg.i, seg.j, seg.z, seg.cov, seg.virtual, seg.mask, seg.in_nll)
    return lax.scan(step, state, xs)


def _solver(p: NoiseParams, log: ReplayLog, pairs, z, cov, fixed):
    """``(solve(x0) -> params, covariance(params) -> (4f, 4f))`` of a correction over ``pairs``, ``fixed`` held:
    the LM optimum (implicit adjoint) and the first-order covariance of the free frames (`DenseEKF.correct`)."""
    max_steps, rtol, atol = log.lm
    pts = geometry.corners(log.width, log.height)
    weighted = log.cost == "weighted"
    pair_cov = _real_noise(p, cov, log.pixel_noise0) if weighted else None
    scale = jnp.exp(p.log_robust_scale)

    def solve(x0):
        params = corrected_params(x0, pairs, z, log.width, log.height, fixed=tuple(fixed), cost=log.cost,
                                  pair_cov=pair_cov, robust_loss=log.robust_loss, robust_scale=scale,
                                  max_steps=max_steps, rtol=rtol, atol=atol)
        return params.at[:, 1].set(geometry.wrap_angle(params[:, 1]))

    def sqrt_cov(params):
        n = params.shape[0]
        ones = jnp.ones(pairs.shape[0])
        if weighted:
            white = whitening(z, pair_cov, pts)
            _, blocks, _, _ = linearise_weighted(params, pairs, z, ones, pts, white, log.robust_loss, scale)
            noise = 1.0
        else:
            _, blocks, _ = linearise(params, pairs, z, ones, pts)
            noise = log.corner_noise
        free_mask = np.ones(n, bool)
        free_mask[list(fixed)] = False
        free = np.flatnonzero(free_mask)
        idx = (4 * free[:, None] + np.arange(4)).reshape(-1)
        return free, sqrt_covariance_jax(dense_normal(blocks, pairs, n)[np.ix_(idx, idx)], noise)

    return solve, sqrt_cov


def _replay_active(p: NoiseParams, log: ReplayLog) -> ReplayResult:
    """`_replay` of an active-set run (`_replay_active`): the slots' recorded operations, the update on the active
    block, the bounded corrections; the final one then solves every pair for the means (`_online_correction`)."""
    plan, C = log.active, log.capacity
    A1 = plan.active_frames + 1
    x = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (C, 1))
    marg, S = jnp.zeros((C, 4, 4)), jnp.zeros((4 * A1, 4 * (A1 + plan.spare)))
    gen_std = jnp.exp(p.log_generic_std)
    n = jnp.asarray(1, jnp.int32)
    newest_all, nll, dims = [], jnp.zeros(()), jnp.zeros((), jnp.int32)
    for seg, steps, corr, acorr in zip(log.segments, plan.steps, log.corrections, plan.corrections):
        def step(carry, ev):
            x, marg, S, n = carry
            (augment, recentre, rec_from, rec_z, rec_frame, rec_first, rec_last, i, j, z, cov, virtual, mask,
             in_nll, ops, bf, bi, bj) = ev
            x = x.at[n].set(jnp.where(augment, p.generic_mean, x[n]), mode="drop")
            n = n + augment.astype(n.dtype)
            x = _recentred(x, recentre, rec_from, rec_z, rec_frame, rec_first, rec_last)
            marg, S = _replay_active_ops(marg, S, ops, plan.orders, plan.compact_rows, gen_std)
            R = _observation_noise(p, cov, virtual, log.pixel_noise0)
            x, S, inn = _active_update(x, S, bf, bi, bj, z, R, mask, log.iterations)
            e_nll, e_dims = _innovation_nll(inn, mask, in_nll)
            return (x, marg, S, n), (x[n - 1], e_nll, e_dims)

        xs = (seg.augment, seg.recentre, seg.recentre_from, seg.recentre_z, seg.recentre_frame, seg.recentre_first,
              seg.recentre_last, seg.i, seg.j, seg.z, seg.cov, seg.virtual, seg.mask, seg.in_nll, steps.ops,
              steps.block_frame, steps.bi, steps.bj)
        (x, marg, S, n), (newest, n_e, d_e) = lax.scan(step, (x, marg, S, n), xs)
        newest_all.append(newest)
        nll, dims = nll + jnp.sum(n_e), dims + jnp.sum(d_e)
        if corr is None:
            continue
        use = np.asarray(acorr.sel.use, bool)
        solve, sqrt_cov = _solver(p, log, acorr.sub_pairs, corr.z[use], corr.cov[use], acorr.sel.held)
        x, marg, S = _active_correct(x, marg, S, acorr.sel, solve, lambda prm: _gram(sqrt_cov(prm)[1]))
        if corr.final:  # the paper's correction over every pair for the means (the marginals stay)
            solve_all, _ = _solver(p, log, corr.pairs, corr.z, corr.cov, corr.fixed)
            x = x.at[: corr.n].set(solve_all(x[: corr.n])).at[0].set(geometry.identity())
        else:
            newest_all[-1] = newest_all[-1].at[-1].set(x[corr.n - 1])
    online = jnp.concatenate(newest_all, 0)[log.last_event].at[0].set(geometry.identity())
    return ReplayResult(x, online, nll, dims, ActiveState(x, marg, S, plan.final_blocks), ())


def _gram(Sf):
    return Sf @ Sf.T


def _correct(p: NoiseParams, log: ReplayLog, state: estimator.FilterState, corr: Correction) -> estimator.FilterState:
    """The online correction (`DenseEKF.correct`): LM on the correction's cost, its first-order square-root
    covariance over the free frames, each held frame's block the Cholesky factor of its filter marginal."""
    n, C = corr.n, log.capacity
    solve, sqrt_cov = _solver(p, log, corr.pairs, corr.z, corr.cov, corr.fixed)
    # The online mapper starts LM from its current means; the optimum (and so the implicit gradient) does not
    # depend on the start (for a convex loss), only the number of steps does.
    params = solve(state.mean[:n])
    free, Sf = sqrt_cov(params)
    held = tuple(corr.fixed[1:])
    Sr = state.sqrt_cov.reshape(C, 4, 4 * C)
    marg = jnp.stack([Sr[f] @ Sr[f].T for f in held]) if held else None  # the filter's marginals before
    S = place_sqrt(Sf, free, held, marg, 4 * C)
    mean = jnp.zeros((C, 4)).at[:n].set(params)
    return estimator.FilterState(mean, S, jnp.asarray(n, jnp.int32))


def _replay(p: NoiseParams, log: ReplayLog) -> ReplayResult:
    if log.active is not None:
        return _replay_active(p, log)
    state = estimator.init_filter(log.capacity)
    newest_all, nll, dims, corrected = [], jnp.zeros(()), jnp.zeros((), jnp.int32), []
    for seg, corr in zip(log.segments, log.corrections):
        state, (newest, n_e, d_e) = _scan_segment(p, log, state, seg)
        newest_all.append(newest)
        nll, dims = nll + jnp.sum(n_e), dims + jnp.sum(d_e)
        if corr is not None:
            state = _correct(p, log, state, corr)
            corrected.append(state)
            if not corr.final:  # the online map after frame n-1 showed the corrected estimate
                newest_all[-1] = newest_all[-1].at[-1].set(state.mean[corr.n - 1])
    online = jnp.concatenate(newest_all, 0)[log.last_event].at[0].set(geometry.identity())  # frame 0: exact
    return ReplayResult(state.mean, online, nll, dims, state, tuple(corrected))


@eqx.filter_jit
def replay(p: NoiseParams, log: ReplayLog) -> ReplayResult:
    """`ReplayResult` of the recorded run under noise ``p`` (`NoiseParams`); jit-compiled per log shape.

    Differentiable in ``p`` (reverse mode through the scans, the square-root updates and the corrections'
    implicit adjoint). ``jax.vmap(replay_fn, in_axes=(0, None))`` of `replay_fn` replays a batch of
    parameter sets."""
    return _replay(p, log)


replay_fn = _replay
