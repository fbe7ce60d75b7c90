"""gapmap: online 2D optical mapping of the seafloor through trajectory gaps (Elibol et al. 2016).

The curated API (heavier modules load on first use, so ``import gapmap`` stays light):

- `OnlineMapper`: the paper's online loop, one frame at a time (live use).
- `KeyframeSelector`: video frames into an `OnlineMapper`, only those that add coverage (what ``gapmap run`` does
  for a video).
- `run_mapping`: map a folder, glob or video into an output folder (what ``gapmap run`` does).
- `simulate_survey`: a synthetic survey with exact ground truth (``gapmap simulate``).
- `open_frames`: read a folder, glob or video as frames.
- `load_config` / `default_config`: every tunable, from ``gapmap/data/default.toml``.
- Sub-packages: `gapmap.geometry` (similarity group, frames), `gapmap.estimator` (square-root EKF, link graph,
  trajectory correction, metrics), `gapmap.features` (front-end), `gapmap.simulate`, `gapmap.io`,
  `gapmap.tuning`.
"""

import importlib

from . import _threads  # noqa: F401  (one BLAS thread unless the user says otherwise, before numpy loads)
from . import _jaxsetup  # noqa: F401  (float64 and XLA flags before anything touches jax)
from ._config import default_config, load_config
from ._errors import ConfigError, GapmapError, InputError

_LAZY = {
    "OnlineMapper": "gapmap._mapper",
    "KeyframeSelector": "gapmap._keyframes",
    "run_mapping": "gapmap._run",
    "simulate_survey": "gapmap.simulate",
    "open_frames": "gapmap.io",
}

__all__ = ["default_config", "load_config", "GapmapError", "InputError", "ConfigError", *_LAZY]
__version__ = "0.1.0"


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'gapmap' has no attribute {name!r}")
