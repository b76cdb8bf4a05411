"""Exceptions of the controller package."""

from rollservo_core.errors import ParameterError


class ControllerError(ValueError):
    """A controller cannot be built as asked (unknown name, inconsistent options)."""


__all__ = ["ControllerError", "ParameterError"]
