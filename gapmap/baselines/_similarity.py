"""The visual-similarity matrix of a survey (the paper's Fig. 6): ratio-test match counts between all frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._cache import FrameFeatures
from ..features import DescriptorBank


def similarity_matrix(frames: list[FrameFeatures], ratio: float) -> np.ndarray:
    """``(N, N)`` int: entry ``(i, j)`` = ratio-test matches of frame i's descriptors against frame j's (the
    paper's Fig. 6, no outlier rejection), symmetrised by the smaller of the two directions; diagonal 0."""
    bank = DescriptorBank(max(len(frames), 1))
    for f in frames:
        bank.add(f.features)
    S = np.stack([bank.similarity(f.features, ratio) for f in frames]) if frames else np.zeros((0, 0), np.int64)
    S = np.minimum(S, S.T)
    np.fill_diagonal(S, 0)
    return S.astype(np.int64)


def plot_similarity_matrix(S: np.ndarray, path: str | Path, title: str | None = None) -> None:
    """Write the similarity matrix as an image (frames on both axes, colour = matched descriptors)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(S)
    fig, ax = plt.subplots(figsize=(6.4, 5.4), dpi=150)
    im = ax.imshow(S, cmap="viridis", interpolation="nearest", origin="upper", extent=(-0.5, n - 0.5, n - 0.5, -0.5))
    fig.colorbar(im, ax=ax, label="matched descriptors (ratio test)")
    ax.set_xlabel("frame")
    ax.set_ylabel("frame")
    ax.set_title(title or f"Initial similarity matrix, {n} frames (max {int(S.max()) if n else 0})")
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)
