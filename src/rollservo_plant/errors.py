"""Exceptions of the plant package."""

from rollservo_core.errors import ParameterError


class PlantError(ValueError):
    """The plant cannot be built or stepped as asked."""


__all__ = ["ParameterError", "PlantError"]
