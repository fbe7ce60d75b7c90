"""The numpy twins' old names (``*_np``), for the modules that still import them: `gapmap._mapper`,
`gapmap._cache`'s neighbours in ``features/`` (`_prior`, `_guided`, `_pair`), `estimator._ekf` /
`_correction`, `io._tables`, `simulate` and two benchmarks. New code uses `gapmap.geometry.host`."""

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
