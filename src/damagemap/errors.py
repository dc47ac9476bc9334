"""Errors a user can act on. The CLI prints them as one line and exits non-zero."""


class DamagemapError(Exception):
    """A problem with the user's input or settings (never a bug): shown without a traceback."""


class InputError(DamagemapError):
    """Bad or missing input data (folder, photo, reference file)."""


class ConfigError(DamagemapError):
    """An invalid setting, TOML file or CLI override."""
