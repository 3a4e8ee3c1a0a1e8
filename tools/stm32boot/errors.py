"""The flasher's exceptions: every one carries a single line a user can act on."""
from __future__ import annotations


class FlashError(Exception):
    """Base: the CLI prints str(exc) and exits non-zero."""
    exit_code = 1


class UsageError(FlashError):
    exit_code = 2


class ImageError(FlashError):
    """The firmware file cannot be read, is malformed, or does not fit the chip."""


class PortError(FlashError):
    """The serial port cannot be opened or driven."""


class LinkError(FlashError):
    """The bootloader conversation failed (no answer, NACK, garbage)."""


class SyncError(LinkError):
    """Nothing answered 0x7F."""


class BootTimeout(LinkError):
    """The bootloader stopped answering in the middle of a command."""


class NackError(LinkError):
    """The bootloader refused a command (0x1F)."""


class ChipError(FlashError):
    """The chip is not the one the image is for."""


class VerifyError(FlashError):
    """Flash does not hold what was written."""
