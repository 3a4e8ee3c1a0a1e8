"""Read the MAVLink 2 signing key from the file named by `[gcs] key_file` (never from the config)."""
from __future__ import annotations

import binascii
from pathlib import Path

from .errors import GcsError

KEY_LEN = 32


def load_key(path: str | Path) -> bytes:
    """32 raw bytes, or 64 hex characters (surrounding whitespace allowed) → the 32-byte key."""
    where = f"[gcs] key_file {str(path)!r}"
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise GcsError(f"{where}: no such file") from None
    except OSError as exc:
        raise GcsError(f"{where}: cannot read: {exc.strerror}") from None
    if len(data) == KEY_LEN:
        key = data
    else:
        text = data.strip()
        if len(text) != 2 * KEY_LEN:
            raise GcsError(f"{where}: expected 32 raw bytes or 64 hex characters, got {len(data)} bytes")
        try:
            key = binascii.unhexlify(text)
        except (binascii.Error, ValueError):
            raise GcsError(f"{where}: 64 characters but not hexadecimal") from None
    if key == bytes(KEY_LEN):
        raise GcsError(f"{where}: the all-zero key means 'signing off' in MAVLink; use a real key")
    return key
