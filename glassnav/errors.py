"""glassnav's exception types.

Every error raised on purpose by glassnav derives from :class:`GlassnavError`, so a nav loop can catch
one type. Messages name the offending input and what was expected.
"""

from __future__ import annotations


class GlassnavError(Exception):
    """Base class of every error glassnav raises on purpose."""


class InputError(GlassnavError, ValueError):
    """An argument handed to the API has the wrong type, shape, dtype or value."""


class ConfigError(GlassnavError, ValueError):
    """A configuration is malformed: unknown key, wrong type or out-of-range value."""


class SessionError(GlassnavError):
    """A recorded session on disk is malformed; the message names the file, line and field."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None,
                 field: str | None = None):
        where = []
        if path is not None:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if field is not None:
            where.append(f"field '{field}'")
        super().__init__(f"{': '.join([', '.join(where), message]) if where else message}")
        self.path, self.line, self.field = path, line, field


class MapFileError(GlassnavError):
    """A saved map (nav2 YAML/PGM or .npz) cannot be read back."""


class MissingExtraError(GlassnavError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""

    def __init__(self, module: str, extra: str):
        super().__init__(f"this feature needs the '{module}' package: pip install 'glassnav[{extra}]'")


class ModelError(GlassnavError):
    """A model or weights file cannot be used: unknown format, missing or unexpected keys, bad card."""


class CheckpointError(GlassnavError):
    """A saved costmap state cannot be used: unreadable, another format, or another configuration."""
