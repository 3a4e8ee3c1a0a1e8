"""COBS, once per language: mcu/cobs.c (through ctypes) and firmware/protocol/cobs.py give the same
bytes, the worst-case size docs/protocol.md states, and the same verdicts on malformed input."""
from __future__ import annotations

import ctypes
import random

import pytest

from firmware import protocol as P
from tests.hil_sim.mcu_runner import build

COBS_OK, COBS_OVERFLOW, COBS_MALFORMED = 0, 1, 2


class CobsResult(ctypes.Structure):
    _fields_ = [("len", ctypes.c_size_t), ("status", ctypes.c_uint8)]


@pytest.fixture(scope="module")
def lib():
    lib = ctypes.CDLL(str(build("lib")))
    for name in ("cobs_encode", "cobs_decode"):
        fn = getattr(lib, name)
        fn.restype = CobsResult
        fn.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_size_t]
    return lib


def c_call(lib, name: str, data: bytes, cap: int) -> tuple[int, bytes]:
    dst = ctypes.create_string_buffer(max(cap, 1))
    r = getattr(lib, name)(dst, cap, data, len(data))
    return r.status, dst.raw[:r.len]


def worst_case(n: int) -> int:
    """docs/protocol.md: n bytes encode to at most n + max(1, ceil(n / 254)) bytes."""
    return n + max(1, -(-n // 254))


@pytest.mark.parametrize("n", [0, 1, 10, 70, 253, 254, 255, 507, 508, 509, 1000])
def test_worst_case_overhead_formula(lib, n):
    data = b"\x01" * n                            # no zeros: the longest encoding
    assert P.cobs_max_encoded(n) == worst_case(n)
    assert len(P.cobs_encode(data)) == worst_case(n)
    status, enc = c_call(lib, "cobs_encode", data, worst_case(n))
    assert status == COBS_OK and enc == P.cobs_encode(data)
    assert c_call(lib, "cobs_encode", data, worst_case(n) - 1)[0] == COBS_OVERFLOW


def test_doc_example_ten_bytes_become_eleven():
    assert len(P.cobs_encode(bytes(range(1, 11)))) == 11


def test_c_and_python_agree_on_random_data(lib):
    rng = random.Random(20261217)
    for _ in range(2000):
        n = rng.choice([rng.randrange(0, 80), rng.randrange(0, 800)])
        zero_rate = rng.choice([0.0, 0.05, 0.5])
        data = bytes(0 if rng.random() < zero_rate else rng.randrange(1, 256) for _ in range(n))
        status, enc = c_call(lib, "cobs_encode", data, P.cobs_max_encoded(n))
        assert status == COBS_OK and enc == P.cobs_encode(data), data.hex()
        status, dec = c_call(lib, "cobs_decode", enc, max(n, 1))
        assert status == COBS_OK and dec == data


@pytest.mark.parametrize("bad", [b"\x05\x01\x02", b"\x03\x01\x00", b"\x00", b"\x02\x01\x09"])
def test_malformed_is_refused_by_both(lib, bad):
    with pytest.raises(P.CobsError):
        P.cobs_decode(bad)
    assert c_call(lib, "cobs_decode", bad, 64)[0] == COBS_MALFORMED


def test_c_decoder_never_writes_past_its_capacity(lib):
    enc = P.cobs_encode(b"\x11" * 40)
    status, out = c_call(lib, "cobs_decode", enc, 39)
    assert status == COBS_OVERFLOW and out == b""
    # malformed is judged before overflow, as the frame decoder's "cobs" verdict precedes "length"
    assert c_call(lib, "cobs_decode", enc + b"\x7f", 10)[0] == COBS_MALFORMED
