"""The protocol layer's errors: one base class, raised for anything that cannot be built or parsed."""
from __future__ import annotations

__all__ = ["ProtocolError", "CobsError"]


class ProtocolError(ValueError):
    """A frame or payload that cannot be built or parsed."""


class CobsError(ProtocolError):
    """Malformed COBS data (a code byte pointing past the end, or a 0x00 inside)."""
