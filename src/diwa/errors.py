"""User-facing errors: raised by the library, printed as one line by the CLI and stages."""
from __future__ import annotations


class DiwaError(Exception):
    """An error caused by the user's input (params, data files); shown without a traceback."""


class ConfigError(DiwaError):
    """params.yaml (or an override) is invalid."""


class DataError(DiwaError):
    """A dataset file is missing, truncated or does not follow the schema."""
