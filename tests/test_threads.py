"""`gapmap._threads`: one BLAS thread by default, a user's setting kept, nothing pretended after numpy loaded."""

import os
import subprocess
import sys

import pytest

_PROBE = "import os, gapmap; print(os.environ.get('OPENBLAS_NUM_THREADS'), gapmap._threads.blas_threads_pinned)"


def _run(code: str, **env) -> str:
    e = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, check=True,
                          timeout=120).stdout.strip()


@pytest.mark.parametrize("code, env, want", [
    (_PROBE, {}, "1 True"),                                     # the default: one thread
    (_PROBE, {"OPENBLAS_NUM_THREADS": "2"}, "2 True"),          # the user's value is kept
    ("import numpy; " + _PROBE, {}, "None False"),              # numpy first: its BLAS started, said so
])
def test_blas_threads(code, env, want):
    assert _run(code, **env) == want
