"""gapmap: online 2D optical mapping of the seafloor through trajectory gaps (Elibol et al. 2016)."""

from . import _jaxsetup  # noqa: F401  (float64 and XLA flags before anything touches jax)
from ._config import default_config, load_config
from ._errors import ConfigError, GapmapError, InputError

__all__ = ["default_config", "load_config", "GapmapError", "InputError", "ConfigError"]
__version__ = "0.1.0"
