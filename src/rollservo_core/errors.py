"""Exceptions shared by the rollservo core packages."""

from __future__ import annotations


class ParameterError(ValueError):
    """A parameter is missing, unknown, of the wrong type or out of range.

    The message names the key and, when known, the file it came from.
    """

    def __init__(self, key: str, reason: str, source: str | None = None) -> None:
        self.key = key
        self.reason = reason
        self.source = source
        where = f" in {source}" if source else ""
        super().__init__(f"{key}{where}: {reason}")


class ConfigError(ValueError):
    """A configuration file cannot be read or has the wrong shape."""
