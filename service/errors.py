"""The service's typed errors, each answered with one status by the app's handlers."""

from __future__ import annotations

__all__ = ["ServiceInputError", "UnknownScene", "UnknownModel", "CapacityFull"]


class ServiceInputError(ValueError):
    """A request the service cannot serve as asked (answered 422 with this message)."""


class UnknownScene(LookupError):
    """The ``scene`` field names no registered scene (answered 404)."""


class UnknownModel(ServiceInputError):
    """A model name that is malformed or not in the model folder (answered 422)."""


class CapacityFull(RuntimeError):
    """The scene store or the scene memory budget is full (answered 409)."""
