"""Errors of the shim (independent of the companion package)."""

from __future__ import annotations


class ShimConfigError(ValueError):
    """A scenario field the shim reads is invalid; the message names the field and the value."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")
