"""The project's small exception tree. Foreign errors are mapped into it at the edges."""

from __future__ import annotations


class FormationError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(FormationError, ValueError):
    """A scenario or option is invalid. The message names the field and the value."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")


class GeometryError(FormationError, ValueError):
    """A geometric quantity is undefined (coincident agents, non-finite input, wrong shape)."""


class PayloadError(FormationError, ValueError):
    """A message received from the outside (MQTT, MAVLink) is malformed.

    `reason` is a short machine-readable tag used to count rejections by cause.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")
