"""firmware/protocol/: COBS, CRC, frame encoding, streaming decoder, typed records, parameters."""
from __future__ import annotations

import gc
import math
import random
import struct
import tracemalloc

import pytest

from firmware import protocol as P
from firmware.config import load_config


def naive_cobs(data: bytes) -> bytes:
    """Textbook COBS (Cheshire & Baker; Wikipedia's examples): no code byte after a final full block."""
    out = bytearray()
    segs = (data + b"\x00").split(b"\x00")[:-1]
    for i, seg in enumerate(segs):
        while len(seg) >= 254:
            out += b"\xff" + seg[:254]
            seg = seg[254:]
            if not seg and i == len(segs) - 1:
                return bytes(out)
        out += bytes([len(seg) + 1]) + seg
    return bytes(out)


# ---- CRC and COBS --------------------------------------------------------------------------------

def test_crc_check_value():
    assert P.crc16(b"123456789") == 0x29B1


@pytest.mark.parametrize("data, enc", [
    (b"", b"\x01"), (b"\x00", b"\x01\x01"), (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"), (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    (bytes(range(1, 255)) + b"\x00", b"\xff" + bytes(range(1, 255)) + b"\x01\x01"),
    (b"\x01" * 508, b"\xff" + b"\x01" * 254 + b"\xff" + b"\x01" * 254),
])
def test_cobs_known_answers(data, enc):
    assert P.cobs_encode(data) == enc
    assert P.cobs_decode(enc) == data


def test_cobs_random_round_trips_fixed_seed():
    rng = random.Random(20261213)
    for i in range(3000):
        n = rng.choice([rng.randrange(0, 20), rng.randrange(0, 600)])
        zero_rate = rng.choice([0.0, 0.01, 0.3, 0.9])
        data = bytes(0 if rng.random() < zero_rate else rng.randrange(1, 256) for _ in range(n))
        enc = P.cobs_encode(data)
        assert b"\x00" not in enc
        assert len(enc) <= P.cobs_max_encoded(n)
        assert enc == naive_cobs(data), (i, data.hex())
        assert P.cobs_decode(enc) == data


def test_cobs_decode_rejects_malformed():
    with pytest.raises(P.CobsError):
        P.cobs_decode(b"\x05\x01\x02")
    with pytest.raises(P.CobsError):
        P.cobs_decode(b"\x03\x01\x00")


# ---- frames --------------------------------------------------------------------------------------

def test_setpoint_is_12_bytes_and_matches_encode_frame():
    rng = random.Random(5)
    a, b = bytearray(P.MAX_WIRE), bytearray(P.MAX_WIRE)
    for _ in range(2000):
        seq, sp, cv = rng.randrange(65536), rng.randrange(-32768, 32768), rng.randrange(-32768, 32768)
        n = P.encode_setpoint(a, seq, sp, cv)
        m = P.encode_frame(b, P.SETPOINT, seq, struct.pack("<hh", sp, cv))
        assert n == m == 12 == P.SETPOINT_WIRE_SIZE
        assert a[:n] == b[:m]
        assert a.index(0) == 11


def test_encode_frame_errors():
    with pytest.raises(P.ProtocolError, match="MAX_PAYLOAD"):
        P.encode_frame(bytearray(200), 0x40, 0, bytes(65))
    with pytest.raises(P.ProtocolError, match="too small"):
        P.encode_frame(bytearray(8), P.PARAM_SET, 0, bytes(5))
    with pytest.raises(P.ProtocolError, match="int16"):
        P.encode_setpoint(bytearray(16), 0, 40000, 0)


def random_frames(rng, count):
    types = list(P.PAYLOAD_SIZE)
    out = []
    for _ in range(count):
        t = rng.choice(types)
        payload = bytes(rng.choice([0, rng.randrange(256)]) for _ in range(P.PAYLOAD_SIZE[t]))
        out.append((t, rng.randrange(65536), payload))
    return out


def test_random_frames_round_trip_and_chunking_invariance():
    rng = random.Random(1234)
    frames = random_frames(rng, 500)
    stream = b"".join(P.frame_bytes(*f) for f in frames)
    whole = [(fr.type, fr.seq, bytes(fr.payload)) for fr in P.Decoder().feed(stream)]
    assert whole == frames
    dec = P.Decoder()
    one = []
    for i in range(len(stream)):
        one += [(fr.type, fr.seq, bytes(fr.payload)) for fr in dec.feed(stream[i:i + 1])]
    assert one == frames
    dec = P.Decoder()
    chunked, i = [], 0
    while i < len(stream):
        k = rng.randrange(1, 200)
        chunked += [(fr.type, fr.seq, bytes(fr.payload)) for fr in dec.feed(bytearray(stream[i:i + k]))]
        i += k
    assert chunked == frames
    assert dec.ok == len(frames) and dec.errors == 0


def test_list_of_frames_from_one_feed_stay_valid():
    frames = random_frames(random.Random(9), 40)
    got = list(P.Decoder().feed(b"".join(P.frame_bytes(*f) for f in frames)))
    assert [(f.type, f.seq, bytes(f.payload)) for f in got] == frames


def test_random_corruption_never_crashes_and_resyncs():
    """Garbage and bit flips cost only the frames they touch; the next clean frame decodes."""
    rng = random.Random(77)
    dec = P.Decoder()
    good = P.frame_bytes(P.SETPOINT, 7, struct.pack("<hh", 100, 200))
    for _ in range(1000):
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 120)))
        got = list(dec.feed(junk + b"\x00" + good))
        assert got and (got[-1].type, got[-1].seq, bytes(got[-1].payload)) == (
            P.SETPOINT, 7, struct.pack("<hh", 100, 200))


def test_a_lost_delimiter_costs_the_next_frame_too():
    """docs/protocol.md: a frame whose 0x00 is lost merges with the next one; both are lost (one
    count) and the frame after that decodes again."""
    dec = P.Decoder()
    a, b, c = (P.frame_bytes(P.SETPOINT, s, struct.pack("<hh", s, 0)) for s in (1, 2, 3))
    got = list(dec.feed(a[:-1] + b + c))
    assert [f.seq for f in got] == [3]
    assert dec.errors == 1


def test_doc_states_the_cobs_worst_case_the_code_uses():
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    assert "n + max(1, ⌈n/254⌉)" in doc and "1 + ⌈n/254⌉" not in doc
    for n in (0, 1, 10, 70, 253, 254, 255, 508):
        assert P.cobs_max_encoded(n) == n + max(1, math.ceil(n / 254))
    assert len(P.cobs_encode(bytes(range(1, 11)))) == 11      # the doc's 10 -> 11 example


def test_decoder_counts_each_verdict():
    dec = P.Decoder()
    sp = P.frame_bytes(P.SETPOINT, 1, bytes(4))
    bad_crc = bytearray(sp)
    bad_crc[3] ^= 0x40
    stream = (sp + bytes(bad_crc) + b"\x05\x01\x00" + b"\x7f" * 80 + b"\x00" + b"\x02\x01\x00"
              + P.frame_bytes(0x55, 2) + P.frame_bytes(P.ARM, 3, b"\x01") + b"\x00\x00\x00")
    list(dec.feed(stream))
    assert dec.counters() == {"ok": 1, "crc": 1, "length": 3, "cobs": 1, "version": 0, "unknown": 1}


# ---- allocation ----------------------------------------------------------------------------------

def _net_growth(fn, warm=200, runs=5000):
    for _ in range(warm):
        fn()
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        gc.collect()
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(runs):
            fn()
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return after - before, peak - before


def test_encode_setpoint_allocates_nothing_that_stays():
    buf = bytearray(P.MAX_WIRE)
    state = [0]

    def once():
        state[0] = (state[0] + 1) & 0xFFFF
        P.encode_setpoint(buf, state[0], 500, -120)

    net, peak = _net_growth(once)
    assert net < 1024, "encode_setpoint keeps %d bytes over 5000 frames" % net
    assert peak < 4096, "transient peak %d bytes" % peak


def test_decoder_steady_state_allocates_nothing_that_stays():
    tel = P.Telemetry()
    tel.state, tel.uptime_ms, tel.frames_ok, tel.battery_mv = 1, 123456, 999, 12000
    stream = (P.frame_bytes(P.TELEMETRY, 5, tel.encode())
              + P.frame_bytes(P.SETPOINT, 6, struct.pack("<hh", 300, -20))) * 4
    dec = P.Decoder()
    rec = P.Telemetry()
    handled = [0]

    def once():
        for fr in dec.feed(stream):
            if fr.type == P.TELEMETRY:
                rec.decode(fr.payload)
            handled[0] += 1

    net, peak = _net_growth(once, runs=2000)
    assert handled[0] > 16000 and rec.uptime_ms == 123456
    assert net < 2048, "decoder keeps %d bytes over 16000 frames" % net
    assert peak < 8192, "transient peak %d bytes" % peak


# ---- typed records and parameters ----------------------------------------------------------------

def test_telemetry_fields_in_layout_order():
    values = list(range(1, 17))
    payload = struct.pack("<BBHHhhhhHIIIIIII", *values)
    t = P.Telemetry().decode(memoryview(payload))
    assert [getattr(t, f) for f in P.Telemetry.FIELDS] == values
    assert t.uptime_ms == 10 and t.watchdog_trips == 16
    with pytest.raises(P.ProtocolError, match="TELEMETRY payload must be 44"):
        t.decode(payload[:43])


def test_records_update_in_place():
    h = P.Hello()
    assert h.decode(struct.pack("<BBBBIBB", 1, 2, 3, 4, 0xCAFEF00D, 2, 1)) is h
    assert (h.fw_version, h.build_id, h.board, h.drive_type) == ("2.3.4", 0xCAFEF00D, 2, 1)
    a = P.ParamAck().decode(struct.pack("<BBf", 7, 2, 160.0), seq=99)
    assert (a.id, a.status, a.value, a.seq) == (7, P.ACK_OUT_OF_RANGE, 160.0, 99)
    f = P.FaultEvent().decode(struct.pack("<HHB", 1, 3, 3))
    assert (f.fault, f.faults, f.state) == (1, 3, P.STATE_FAULT)
    assert P.fault_names(3) == "COMMAND_TIMEOUT|ESTOP"


def test_params_from_drive_defaults_in_wire_units():
    drive = load_config().drive
    got = dict(P.params_from_drive(drive))
    assert got == {1: 250.0, 2: 3000.0, 3: 5000.0, 4: 6000.0, 5: 0.8, 6: 8.0, 7: 160.0, 8: 140.0,
                   9: 4000.0, 10: 60.0, 11: 1000.0, 12: 2000.0, 13: 0.0, 14: 0.0, 15: 50.0,
                   16: 2500.0, 17: 30.0}
    for pid, value in got.items():
        p = P.PARAMS[pid]
        assert p.lo <= value <= p.hi, p.name
        assert math.isclose(value, p.default), "config.toml [drive] defaults match the MCU's"
        assert P.check_param(pid, value) == P.ACK_OK


def test_param_table_matches_spec_names():
    assert P.PARAM_IDS["cmd_timeout_ms"] == 1 and P.PARAM_IDS["undervoltage_mv"] == 18
    assert sorted(P.PARAMS) == list(range(1, 19))
    assert P.check_param(1, 10) == P.ACK_OUT_OF_RANGE
    assert P.check_param(99, 1) == P.ACK_UNKNOWN_ID
    assert P.check_param(2, float("nan")) == P.ACK_BAD_VALUE


def test_setpoint_units_rounds_clamps_and_drops_nan():
    u = P.setpoint_units
    assert u(0.5, 0.0) == (500, 0)
    assert u(1.2345, -2.0) == (1235, -2000)           # nearest
    assert u(0.0005, -0.0005) == (1, -1)                # halves away from zero, symmetric
    assert u(-0.0004, 0.0004) == (0, 0)
    assert u(0.1, 0.29) == (100, 290)                   # no binary noise (0.29 * 1000 = 289.99...)
    assert u(40.0, 1e9) == (32767, 32767)               # clamped
    assert u(-40.0, -1e9) == (-32767, -32767)           # symmetric: -32768 never sent
    assert u(math.inf, -math.inf) == (32767, -32767)
    assert u(math.nan, 1.0) == (0, 1000)
    assert u(1.0, math.nan) == (1000, 0)
    for speed, kappa in ((0.3, 1.5), (-2.5, -0.25), (math.nan, math.nan), (1e6, -1e6)):
        mm, km = u(speed, kappa)
        assert isinstance(mm, int) and isinstance(km, int)
        assert P.setpoint_payload(mm, km)                # always packs as int16


def test_protocol_doc_names_only_counters_that_exist():
    # every counter docs/protocol.md names in backticks is a TELEMETRY field or a link counter
    import re
    from pathlib import Path

    from firmware.hal.link import LinkCounters
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    named = set(re.findall(r"`([a-z_]+_(?:errors|types|seq|trips|version|dropped))`", doc))
    named |= set(re.findall(r"`(bad_[a-z_]+)`", doc))
    known = set(P.Telemetry.FIELDS) | set(LinkCounters.__slots__) | {"protocol_version"}
    assert named and named <= known, sorted(named - known)
    # STOPPING ramps at failsafe_decel after a fault, at decel after DISARM (mcu/motor_ctrl.c)
    row = next(line for line in doc.splitlines() if line.startswith("| 2 | STOPPING"))
    assert "`failsafe_decel`" in row and "`decel`" in row
