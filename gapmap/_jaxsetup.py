"""JAX set-up shared by every module that uses JAX: imported first by `gapmap/__init__.py`.

- float64: the state mixes scales (s ~ 1, t ~ 1e3 px, virtual-link variances ~ 1e5) and the filter
  covariance must stay symmetric positive semi-definite over 1000s of updates.
- The scheduler flag: jaxlib 0.10.2 was seen to stall for good (0 % CPU) in jit programs on this kind of
  machine without it (../shared/notes/measured-backend.md); it must be set before jax is imported.
"""

import os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
