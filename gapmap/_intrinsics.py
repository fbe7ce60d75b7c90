"""LLVM intrinsics for the numba kernels that repeat numpy's arithmetic bit for bit (a leaf module)."""

from __future__ import annotations

from numba import types
from numba.extending import intrinsic


@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (LLVM fma), as numpy's FMA loops and OpenBLAS's small products compute it."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen
