"""Checks of a survey before it is mapped: frames large enough to hold keypoints, a filter and features that fit
this machine's memory (a MemoryError hours into a run is refused at the start instead)."""

from __future__ import annotations

from ._config import Config
from ._errors import InputError
from ._outdir import note
from ._schema import physical_memory
from .estimator import choose_backend

MIN_FRAME_PX = 16    # smaller frames hold no usable keypoint (the smallest detector filter is 9 px)
SMALL_FRAME_PX = 64  # below this a frame holds few keypoints: mapped, with a warning


# What a mapped frame keeps beside the filter (features for the similarity search and the loop path, its pair
# records, its row of the tables), measured on the 10,000-frame dive preset at 256x192 processing: ~1.8 GiB.
FRAME_BYTES = 180 << 10


def check_survey_memory(n_frames: int | None, cfg: Config, memory: int | None = None) -> None:
    """Refuse a survey that cannot fit in memory before mapping it (a MemoryError hours into a run).

    Sized for the back-end ``filter.backend`` picks for ``n_frames`` (`estimator.choose_backend`): the dense
    EKF's square-root factor is ``4C x 4C`` float64 with ``C`` the capacity (``filter.initial_capacity`` doubled
    until it holds every frame), with a working copy in the update: ``2 (4C)^2 8`` bytes; the active-set EKF's
    covariance is bounded by ``filter.active_frames`` (the same formula at that size) plus a mean and a marginal
    per frame. Every frame also keeps ``FRAME_BYTES`` of features and records.
    """
    if not n_frames:
        return
    memory = physical_memory() if memory is None else memory
    f = cfg["filter"]
    if choose_backend(f, n_frames) in ("active_set", "active_sqrt"):
        slots = min(int(f["active_frames"]), n_frames)
        filt = 2 * (4 * slots) ** 2 * 8 + n_frames * 20 * 8
    else:
        cap = max(int(f["initial_capacity"]), 2)
        while cap < n_frames:
            cap *= 2
        filt = 2 * (4 * cap) ** 2 * 8
    need = filt + n_frames * FRAME_BYTES
    if need > 0.8 * memory:
        gib = 1 << 30
        raise InputError(f"{n_frames} frames need about {need / gib:.1f} GiB ({filt / gib:.1f} GiB for the filter), "
                         f"more than this machine's {memory / gib:.1f} GiB allows: map the survey in parts "
                         "(--start/--end) or use --every")


def check_frame_size(source) -> None:
    """Refuse frames too small to hold a keypoint (a 1x1 image), warn about very small ones."""
    w, h = source.image_size
    if min(w, h) < MIN_FRAME_PX:
        raise InputError(f"frames of {w}x{h} px are too small to map (at least {MIN_FRAME_PX}x{MIN_FRAME_PX} px)")
    if min(w, h) < SMALL_FRAME_PX:
        note(f"frames of {w}x{h} px are very small: expect few keypoints and failed matches")
