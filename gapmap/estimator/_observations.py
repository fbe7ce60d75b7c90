"""A batch of relative observations, the unit every estimator back-end is updated with.

``Observations(i (K,), j (K,), z (K, 4), R (K, 4, 4), mask (K,))``: row m observes ``z[m] = params(iHj)`` (maps
frame ``j[m]``'s pixels into frame ``i[m]``, INTERFACE.md) with noise covariance ``R[m]``; rows with
``mask[m] = False`` are padding and have no effect. Host-side (numpy) and a pytree (an `eqx.Module`), so the same
batch goes to a jit-compiled update or to a sparse back-end. ``padded(K)`` gives the static shape a kernel
compiles once for (jaxls declares batched costs this way).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


class Observations(eqx.Module):
    """K relative observations (see the module docstring); build with `Observations.of`."""

    i: np.ndarray
    j: np.ndarray
    z: np.ndarray
    R: np.ndarray
    mask: np.ndarray

    @staticmethod
    def of(i: Sequence[int], j: Sequence[int], z, R) -> "Observations":
        """Unpadded rows: ``i, j`` ints, ``z (K, 4)``, ``R (K, 4, 4)`` (symmetrised: first-order covariances are
        symmetric only up to round-off)."""
        K = len(i)
        R = np.asarray(R, np.float64).reshape(K, 4, 4)
        return Observations(np.asarray(i, np.int32).reshape(K), np.asarray(j, np.int32).reshape(K),
                            np.asarray(z, np.float64).reshape(K, 4), 0.5 * (R + np.swapaxes(R, 1, 2)),
                            np.ones(K, bool))

    def __len__(self) -> int:
        return int(self.i.shape[0])

    @property
    def rows(self) -> int:
        """Rows in use (``mask`` true)."""
        return int(np.count_nonzero(self.mask))

    def padded(self, K: int) -> "Observations":
        """The first ``K`` rows, padded to exactly ``K`` with masked identity rows (``R = I``, ``i = j = 0``)."""
        n = min(len(self), K)
        i, j = np.zeros(K, np.int32), np.zeros(K, np.int32)
        z, R, mask = np.tile(_IDENTITY, (K, 1)), np.tile(np.eye(4), (K, 1, 1)), np.zeros(K, bool)
        i[:n], j[:n], z[:n], R[:n], mask[:n] = self.i[:n], self.j[:n], self.z[:n], self.R[:n], self.mask[:n]
        return Observations(i, j, z, R, mask)

    def valid(self) -> "Observations":
        """Only the rows in use."""
        m = np.asarray(self.mask, bool)
        return Observations(self.i[m], self.j[m], self.z[m], self.R[m], self.mask[m])
