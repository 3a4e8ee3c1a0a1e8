"""firmware/protocol/ against the shared vectors in tests/vectors/frames.txt (the C suite reads them too)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from firmware import protocol as P

VECTORS = Path(__file__).parent / "vectors" / "frames.txt"
ROOT = Path(__file__).resolve().parents[1]


def load_vectors():
    out = []
    for lineno, line in enumerate(VECTORS.read_text().splitlines(), 1):
        if not line or line.startswith("#"):
            continue
        verdict, t, seq, payload, wire = line.split(" ")
        out.append((lineno, verdict, None if t == "-" else int(t, 16), None if seq == "-" else int(seq),
                    b"" if payload == "-" else bytes.fromhex(payload), bytes.fromhex(wire)))
    return out


VECTOR_LIST = load_vectors()


class Recorder:
    """Decoder wrapper collecting every verdict in stream order."""

    def __init__(self):
        self.events = []
        self.dec = P.Decoder(on_reject=self.reject)

    def reject(self, verdict, frame):
        if frame is None:
            self.events.append((verdict, None, None, None))
        else:
            self.events.append((verdict, frame.type, frame.seq, bytes(frame.payload)))

    def feed(self, data):
        for fr in self.dec.feed(data):
            self.events.append(("ok", fr.type, fr.seq, bytes(fr.payload)))
        return self.events


def expected(v):
    _, verdict, t, seq, payload, _ = v
    if verdict in ("ok", "unknown"):
        return (verdict, t, seq, payload)
    return (verdict, None, None, None)


def test_generator_reproduces_file_byte_for_byte():
    r = subprocess.run([sys.executable, str(VECTORS.with_name("make_vectors.py")), "--check"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_file_format_and_coverage():
    verdicts = {v[1] for v in VECTOR_LIST}
    assert verdicts == set(P.VERDICTS)
    ok_types = {v[2] for v in VECTOR_LIST if v[1] == "ok"}
    assert ok_types == set(P.PAYLOAD_SIZE), "every message type in both directions"
    seqs = {v[3] for v in VECTOR_LIST if v[1] == "ok"}
    assert {0, 65535} <= seqs
    assert any(len(v[4]) == P.MAX_PAYLOAD for v in VECTOR_LIST)
    for lineno, verdict, t, seq, payload, wire in VECTOR_LIST:
        assert wire.endswith(b"\x00"), lineno
    text = VECTORS.read_text()
    for line in text.splitlines():
        if not line.startswith("#"):
            assert line == line.strip() and "  " not in line and line.lower() == line


@pytest.mark.parametrize("vec", VECTOR_LIST, ids=[f"line{v[0]}-{v[1]}" for v in VECTOR_LIST])
def test_vector_fresh_decoder(vec):
    rec = Recorder()
    events = rec.feed(vec[5])
    assert events == [expected(vec)]
    counts = rec.dec.counters()
    assert counts[vec[1]] == 1 and sum(counts.values()) == 1


@pytest.mark.parametrize("vec", [v for v in VECTOR_LIST if v[1] == "ok"],
                         ids=[f"line{v[0]}" for v in VECTOR_LIST if v[1] == "ok"])
def test_ok_vectors_encode_identically(vec):
    _, _, t, seq, payload, wire = vec
    buf = bytearray(P.MAX_WIRE)
    n = P.encode_frame(buf, t, seq, payload)
    assert bytes(buf[:n]) == wire.lstrip(b"\x00")
    if t == P.SETPOINT:
        speed, curv = __import__("struct").unpack("<hh", payload)
        buf2 = bytearray(16)
        assert P.encode_setpoint(buf2, seq, speed, curv) == P.SETPOINT_WIRE_SIZE
        assert bytes(buf2[:12]) == wire.lstrip(b"\x00")


def test_all_vectors_concatenated_resync():
    stream = b"".join(v[5] for v in VECTOR_LIST)
    want = [expected(v) for v in VECTOR_LIST]
    assert Recorder().feed(stream) == want
    # byte at a time, and in awkward chunk sizes: same verdicts
    rec = Recorder()
    for i in range(len(stream)):
        rec.feed(stream[i:i + 1])
    assert rec.events == want
    for chunk in (2, 3, 7, 13, 64, 100):
        rec = Recorder()
        for i in range(0, len(stream), chunk):
            rec.feed(memoryview(stream)[i:i + chunk])
        assert rec.events == want, chunk


def test_typed_records_decode_vectors():
    seen = set()
    for _, verdict, t, seq, payload, _ in VECTOR_LIST:
        if verdict != "ok":
            continue
        if t == P.TELEMETRY:
            rec = P.Telemetry().decode(payload)
            assert rec.encode() == payload
        elif t == P.HELLO:
            rec = P.Hello().decode(payload)
            assert rec.encode() == payload and rec.protocol_version == 1
        elif t == P.PARAM_ACK:
            rec = P.ParamAck().decode(payload, seq)
            assert rec.encode() == payload and rec.seq == seq
        elif t == P.FAULT:
            rec = P.FaultEvent().decode(payload)
            assert rec.encode() == payload
        else:
            continue
        seen.add(t)
    assert seen == {P.HELLO, P.TELEMETRY, P.PARAM_ACK, P.FAULT}
