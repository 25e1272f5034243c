"""The exceptions of twin. Every message says what was wrong and what would be valid."""

from __future__ import annotations


class TwinError(Exception):
    """Base class of every error twin raises on purpose; the CLI turns it into exit status 2."""


class AssetError(TwinError):
    """A model file is missing, unreadable or does not compile."""


class ConfigError(TwinError):
    """A setting or argument has an invalid value."""


class SceneError(TwinError):
    """A scene cannot be built as asked (unknown class, too many parts, placement failed)."""


class OutputError(TwinError):
    """An output file or folder cannot be written."""
