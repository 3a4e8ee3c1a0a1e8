"""COBS (consistent overhead byte stuffing): the frame layer's zero-free encoding, mirror of mcu/cobs.c.

Caller-owned buffers as in mcu/cobs.h: `cobs_encode_into` / `cobs_decode_into` write into a
`bytearray` the caller sized with `cobs_max_encoded`; `cobs_encode` / `cobs_decode` are the
allocating conveniences for tests and tools. `cobs_stuff_in_place` and `cobs_unstuff_into` are the
frame layer's hot-path forms (short blocks, no copies beyond the payload).
"""
from __future__ import annotations

from firmware.protocol.errors import CobsError, ProtocolError

__all__ = ["cobs_max_encoded", "cobs_encode_into", "cobs_decode_into", "cobs_encode", "cobs_decode",
           "cobs_stuff_in_place", "cobs_unstuff_into"]


def cobs_max_encoded(n: int) -> int:
    """Worst-case COBS size of n bytes (without the delimiter): n + max(1, ceil(n / 254))."""
    return n + max(1, (n + 253) // 254)


def cobs_encode_into(dst: bytearray, src) -> int:
    """COBS-encode `src` (any length) into `dst` at offset 0; returns the length (no delimiter)."""
    n = len(src)
    if len(dst) < cobs_max_encoded(n):
        raise ProtocolError("COBS output buffer too small: %d < %d" % (len(dst), cobs_max_encoded(n)))
    code_pos = 0
    out = 1
    code = 1
    full = False                  # the last block was a full 254-byte one (code 0xFF)
    for b in src:
        full = False
        if b == 0:
            dst[code_pos] = code
            code_pos = out
            out += 1
            code = 1
            continue
        dst[out] = b
        out += 1
        code += 1
        if code == 0xFF:
            dst[code_pos] = code
            code_pos = out
            out += 1
            code = 1
            full = True
    if full:                      # data ended right after a full block: no trailing code byte
        return out - 1
    dst[code_pos] = code
    return out


def cobs_unstuff_into(dst, src, n: int) -> int:
    """Decode `src[:n]`, known to hold no 0x00, into `dst` (both memoryviews, or bytearrays).

    Returns the decoded length, -1 when a code byte points past the end, -2 when `dst` is too small.
    The Decoder's per-frame step: one slice copy per block.
    """
    cap = len(dst)
    i = 0
    o = 0
    while i < n:
        code = src[i]
        j = i + code
        if j > n:
            return -1
        k = code - 1
        if o + k > cap:
            return -2
        if k:
            dst[o:o + k] = src[i + 1:j]
            o += k
        i = j
        if code != 0xFF and i < n:
            if o >= cap:
                return -2
            dst[o] = 0
            o += 1
    return o


def cobs_decode_into(dst: bytearray, src) -> int:
    """COBS-decode `src` (no delimiter) into `dst` at offset 0; returns the length; CobsError if bad."""
    src = bytes(src)
    z = src.find(0)
    if z >= 0:
        raise CobsError("0x00 inside COBS data at offset %d" % z)
    with memoryview(dst) as dmv, memoryview(src) as smv:
        n = cobs_unstuff_into(dmv, smv, len(src))
    if n == -1:
        raise CobsError("a COBS code byte points past the end")
    if n == -2:
        raise ProtocolError("COBS output buffer too small")
    return n


def cobs_encode(data) -> bytes:
    """COBS-encode to a new bytes object (no delimiter). Convenience, not for hot paths."""
    buf = bytearray(cobs_max_encoded(len(data)))
    n = cobs_encode_into(buf, data)
    return bytes(buf[:n])


def cobs_decode(data) -> bytes:
    """COBS-decode to a new bytes object (no delimiter). CobsError if malformed."""
    buf = bytearray(len(data))
    n = cobs_decode_into(buf, data)
    return bytes(buf[:n])


def cobs_stuff_in_place(buf: bytearray, n: int) -> int:
    """COBS in place: content at buf[1:1+n] (n <= 253) becomes the encoding at buf[0:n+1], then the
    0x00 delimiter; returns the wire length n + 2. The frame builders' allocation-free form."""
    last = 0
    end = n + 1
    i = buf.find(0, 1, end)
    while i >= 0:
        buf[last] = i - last
        last = i
        i = buf.find(0, i + 1, end)
    buf[last] = end - last
    buf[end] = 0
    return n + 2
