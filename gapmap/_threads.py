"""BLAS threads: one by default, set before numpy loads OpenBLAS (imported first by `gapmap/__init__.py`).

OpenBLAS's worker threads spin after every call; in the online loop the filter's small matrix products (the
active set's 1536-wide factor) gain nothing from a second thread, and the spinning thread takes the core the
numba kernels (the similarity rerank) and OpenCV need. Measured on the 1000-frame dive cut (2 cores, back to back,
the same map): median / p95 frame latency 58.4 / 146 ms with OpenBLAS's default, 43.2 / 108 ms with one thread
(visual similarity 15.3 -> 9.5 ms, loop matching 7.4 -> 4.7, update 6.9 -> 5.2 ms).

A value the user set (``OPENBLAS_NUM_THREADS``) is kept; when numpy was imported before gapmap, its BLAS has
started already and this changes nothing (`blas_threads_pinned` says so).
"""

import os
import sys

blas_threads_pinned = "numpy" not in sys.modules
if blas_threads_pinned:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
