"""Environment variables that make numba or JAX fail deep inside a run: checked once, before a command starts.

- ``NUMBA_NUM_THREADS``: numba raises a bare ``ValueError`` when it is imported with a value below 1 (and warns,
  then ignores, one that is not a number); gapmap imports numba lazily, so the failure came mid-command.
- ``JAX_PLATFORMS``: naming a platform this machine lacks (``cuda`` without a GPU) fails at the first array
  with an ``AssertionError`` or a ``RuntimeError`` of several lines. Only checked when it is set: starting
  the default backend is JAX's own business and costs nothing here.

Each is one `ConfigError` line that names the variable and what to do.
"""

from __future__ import annotations

import os

from ._errors import ConfigError


def check_environment(environ=os.environ) -> None:
    """Raise `ConfigError` (one line) when ``NUMBA_NUM_THREADS`` or ``JAX_PLATFORMS`` cannot work here."""
    threads = environ.get("NUMBA_NUM_THREADS", "").strip()
    if threads:
        try:
            n = int(threads)
        except ValueError:
            n = None
        if n is None or n < 1:
            raise ConfigError(f"NUMBA_NUM_THREADS={threads} in the environment: numba needs a whole number >= 1 "
                              "(unset it, or set it to the number of threads to use)")
    platforms = environ.get("JAX_PLATFORMS", "").strip()
    if platforms:
        import jax

        try:
            jax.devices()
        except (RuntimeError, AssertionError, ValueError) as e:
            why = (str(e).strip().splitlines() or ["no such backend here"])[0][:160]
            raise ConfigError(f"JAX_PLATFORMS={platforms} in the environment, but JAX cannot start it ({why}); "
                              "unset it, or set JAX_PLATFORMS=cpu") from None
