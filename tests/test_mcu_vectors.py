"""The C frame decoder/encoder (mcu/protocol.c) against the shared vectors tests/vectors/frames.txt.

Two routes: the C vector checker (mcu/tests/frametool.c, built under ASan/UBSan) reads the file
itself, and the ctypes library decodes each vector here, so a disagreement shows the exact line.
"""
from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import pytest

from tests.hil_sim.mcu_runner import BUILD_DIR, build

VECTORS = Path(__file__).with_name("vectors") / "frames.txt"
VERDICTS = {1: "ok", 2: "crc", 3: "length", 4: "cobs", 5: "version", 6: "unknown"}


class FrameT(ctypes.Structure):
    _fields_ = [("type", ctypes.c_uint8), ("seq", ctypes.c_uint16), ("len", ctypes.c_uint8),
                ("payload", ctypes.c_uint8 * 64)]


class DecoderT(ctypes.Structure):
    _fields_ = [("buf", ctypes.c_uint8 * 72), ("n", ctypes.c_uint8), ("overflow", ctypes.c_bool)]


def load_vectors() -> list[tuple[str, str, str, str, bytes, str]]:
    out = []
    for line in VECTORS.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        verdict, typ, seq, payload, wire = line.split(" ")
        out.append((verdict, typ, seq, payload, bytes.fromhex(wire), line))
    return out


@pytest.fixture(scope="module")
def lib():
    lib = ctypes.CDLL(str(build("lib")))
    lib.proto_decode_byte.argtypes = [ctypes.POINTER(DecoderT), ctypes.c_uint8, ctypes.POINTER(FrameT)]
    lib.proto_build.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_uint8, ctypes.c_uint16,
                                ctypes.c_char_p, ctypes.c_size_t]
    lib.proto_build.restype = ctypes.c_size_t
    return lib


def decode_all(lib, data: bytes, dec: DecoderT | None = None) -> list[tuple[str, FrameT]]:
    dec = dec or DecoderT()
    out = []
    for b in data:
        fr = FrameT()
        v = lib.proto_decode_byte(ctypes.byref(dec), b, ctypes.byref(fr))
        if v:
            out.append((VERDICTS[v], fr))
    return out


def test_vector_file_is_there_and_covers_every_verdict():
    vecs = load_vectors()
    assert len(vecs) >= 30
    assert {v[0] for v in vecs} == set(VERDICTS.values())


@pytest.mark.parametrize("vec", load_vectors(), ids=lambda v: v[5][:60])
def test_each_vector_on_a_fresh_decoder(lib, vec):
    verdict, typ, seq, payload, wire, _ = vec
    got = decode_all(lib, wire)
    assert len(got) == 1, "one verdict per vector"
    v, fr = got[0]
    assert v == verdict
    if verdict in ("ok", "unknown"):
        assert fr.type == int(typ, 16) and fr.seq == int(seq)
        assert bytes(fr.payload[:fr.len]).hex() == ("" if payload == "-" else payload)


def test_all_vectors_concatenated_resync(lib):
    vecs = load_vectors()
    got = decode_all(lib, b"".join(v[4] for v in vecs))
    assert [g[0] for g in got] == [v[0] for v in vecs]


@pytest.mark.parametrize("vec", [v for v in load_vectors() if v[0] in ("ok", "unknown")],
                         ids=lambda v: v[5][:60])
def test_encoder_reproduces_valid_vectors(lib, vec):
    _, typ, seq, payload, wire, _ = vec
    p = b"" if payload == "-" else bytes.fromhex(payload)
    buf = ctypes.create_string_buffer(80)
    n = lib.proto_build(buf, len(buf), int(typ, 16), int(seq), p, len(p))
    assert buf.raw[:n] == wire.lstrip(b"\x00")      # some vectors lead with flushing 0x00 bytes


def test_c_vector_checker_under_asan():
    build("tools")
    tool = BUILD_DIR / "tools" / "frametool-asan"
    proc = subprocess.run([str(tool), "vectors", str(VECTORS)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "mismatches 0" in proc.stdout


def test_c_vector_checker_catches_a_wrong_vector(tmp_path):
    """The checker is not a rubber stamp: a vector with a wrong verdict fails it."""
    build("tools")
    vecs = load_vectors()
    first_ok = next(v for v in vecs if v[0] == "ok")
    bad = tmp_path / "bad.txt"
    bad.write_text(first_ok[5].replace("ok ", "crc ", 1).split(" ")[0] + " - - - "
                   + first_ok[4].hex() + "\n")
    proc = subprocess.run([str(BUILD_DIR / "tools" / "frametool-asan"), "vectors", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and "MISMATCH" in proc.stdout
