"""The numpy twins' old names (``*_np``, aliases of `gapmap.geometry.host`), kept while modules outside the
geometry still import them: ``estimator/_ekf.py``, ``_active.py``, ``correction/_correct.py``, ``features/_prior.py``,
``io/_tables.py``, ``simulate/_problem.py``, ``simulate/_overlap.py``, ``benchmarks/bench_ekf.py``,
``bench_backend.py`` and ``tests/test_sparse_backend.py``. New code uses `gapmap.geometry.host`."""

from .host import (  # noqa: F401
    canonical as canonical_np,
    compose as compose_np,
    difference as difference_np,
    from_matrix as params_np,
    inverse as inverse_np,
    overlap_fraction as overlap_fraction_np,
    relative as relative_np,
    to_matrix as matrix_np,
    transform_points as transform_points_np,
    wrap_angle as wrap_angle_np,
)
