"""User-facing errors: the CLI prints `gapmap: <message>` on one line and exits non-zero."""


class GapmapError(Exception):
    """An error caused by the user's input or options; its message is one clear line."""


class InputError(GapmapError):
    """A missing, unreadable, empty or corrupt input."""


class ConfigError(GapmapError):
    """A nonsense option or config file."""
