"""LLVM intrinsics, and the small products built on them, for the numba kernels that repeat numpy's arithmetic
operation for operation (a leaf module)."""

from __future__ import annotations

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic


@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (LLVM fma), as numpy's FMA loops and OpenBLAS's small products compute it."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True, nogil=True)
def matmul(a, b):  # pragma: no cover - compiled
    """``a @ b`` as numpy's matmul (OpenBLAS) rounds small products here: one FMA chain over k per entry
    (numba's own matmul costs ~1 s of first compilation)."""
    out = np.empty((a.shape[0], b.shape[1]))
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            acc = a[i, 0] * b[0, j]
            for k in range(1, a.shape[1]):
                acc = fma(a[i, k], b[k, j], acc)
            out[i, j] = acc
    return out
