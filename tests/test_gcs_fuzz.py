"""Garbage, truncated and mangled MAVLink sent to the endpoint never crashes the link thread, valid
input amid it is still acted on, and nothing the link hands the vehicle is out of range.

Valid input is counted through markers the fuzz never produces: MANUAL_CONTROL (250, -750), mode
HOLD (4) and PARAM_SET DRV_WHEEL_KI; every value adopted is checked against the limits
firmware/config.py declares for its key.
"""
from __future__ import annotations

import dataclasses
import random
import socket

import pytest

from firmware.config import Config
from firmware.gcs import GcsLink
from tests.test_gcs_support import Gcs, VehicleDouble, gcs_config, mav, wait_until

pytestmark = pytest.mark.timeout(120)
SEED = 20261213
DATAGRAMS = 4000
VALID_EVERY = 25                   # every 25th datagram of the storm is a valid marker message
MARK_STICK = (250, -750)           # MANUAL_CONTROL x, y → (0.25, -0.75)
MARK_PARAM = "DRV_WHEEL_KI"        # [drive] wheel_ki, 0..1000


def frames(m) -> list[bytes]:
    """A few valid MAVLink 2 frames of the messages the link handles, as raw bytes."""
    enc = [
        m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0),
        m.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        m.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 10, 0, 0, 0, 0, 0),
        m.manual_control_encode(1, 1000, -1000, 0, 0, 0),
        m.param_set_encode(1, 1, b"LOOP_SPEED", 1.0, mav.MAV_PARAM_TYPE_REAL32),
        m.param_request_list_encode(1, 1),
        m.statustext_encode(6, b"hello", 0, 0),
    ]
    return [bytes(e.pack(m)) for e in enc]


def mangle(rng: random.Random, valid: list[bytes]) -> bytes:
    kind = rng.randrange(7)
    f = rng.choice(valid)
    if kind == 0:                                 # random bytes
        return rng.randbytes(rng.randrange(0, 300))
    if kind == 1:                                 # truncated frame
        return f[:rng.randrange(0, len(f))]
    if kind == 2:                                 # bit flips
        b = bytearray(f)
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == 3:                                 # a v2 header with a hostile length / flags
        return bytes([0xFD, rng.randrange(256), rng.randrange(256), rng.randrange(256)]) + rng.randbytes(
            rng.randrange(0, 40))
    if kind == 4:                                 # signed flag set on an unsigned body
        b = bytearray(f)
        b[2] |= 0x01
        return bytes(b) + rng.randbytes(rng.randrange(0, 13))
    if kind == 5:                                 # several frames glued, one cut short
        return f + rng.choice(valid)[:rng.randrange(1, 12)] + rng.choice(valid)
    return bytes([0xFE]) + rng.randbytes(rng.randrange(0, 30))   # MAVLink 1 prefix + junk


class Markers:
    """Valid marker messages, encoded by `m` (a pymavlink MAVLink), and how many of each were made."""

    def __init__(self, m, rng: random.Random) -> None:
        self.m, self.rng = m, rng
        self.sticks = self.modes = 0
        self.param_values: list[float] = []

    def next(self, k: int):
        """The k-th marker message (kinds in turn); PARAM_SET values are exact in float32."""
        if k % 3 == 0:
            self.sticks += 1
            return self.m.manual_control_encode(1, *MARK_STICK, 0, 0, 0)
        if k % 3 == 1:
            self.modes += 1
            return self.m.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        value = self.rng.randrange(4001) * 0.25
        self.param_values.append(value)
        return self.m.param_set_encode(1, 1, MARK_PARAM.encode(), value, mav.MAV_PARAM_TYPE_REAL32)

    def check_acted_on(self, vehicle: VehicleDouble) -> None:
        """Every marker reached the vehicle, once."""
        stick = (MARK_STICK[0] / 1000, MARK_STICK[1] / 1000)
        assert sum(1 for s, t, _ in vehicle.manual if (s, t) == stick) == self.sticks > 0
        assert vehicle.calls.count(("mode", "HOLD")) == self.modes > 0
        adopted = [c["drive.wheel_ki"] for c, _ in vehicle.params if "drive.wheel_ki" in c]
        assert adopted == self.param_values and adopted


def declared_limits(cfg: Config, dotted: str) -> tuple[float | None, float | None]:
    """(lo, hi) of a config key as firmware/config.py declares it (its field's metadata)."""
    *parents, name = dotted.split(".")
    node = cfg
    for part in parents:
        node = node[part] if isinstance(node, dict) else getattr(node, part)
    meta = next(f.metadata for f in dataclasses.fields(node) if f.name == name)
    return meta.get("lo"), meta.get("hi")


def check_in_range(vehicle: VehicleDouble) -> None:
    """Every stick input handed over lies in −1..1, every adopted value within its key's limits."""
    assert vehicle.manual and all(-1.0 <= s <= 1.0 and -1.0 <= t <= 1.0 for s, t, _ in vehicle.manual)
    assert vehicle.params
    for changes, new_cfg in vehicle.params:
        for key, value in changes.items():
            lo, hi = declared_limits(new_cfg, key)
            for v in value if isinstance(value, tuple) else (value,):
                assert (lo is None or lo <= v) and (hi is None or v <= hi), (key, value, lo, hi)


def test_fuzzed_datagrams_do_not_crash_the_link(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=None) as link:
        target = link.local_address
        builder = Gcs(link, sysid=77)                     # only used to encode frames
        valid = frames(builder.m.mav)
        rng = random.Random(SEED)
        markers = Markers(builder.m.mav, rng)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = 0
        for i in range(DATAGRAMS):
            if i % VALID_EVERY == 0:
                data = bytes(markers.next(i // VALID_EVERY).pack(builder.m.mav))
            else:
                data = mangle(rng, valid)
            if data:
                sock.sendto(data, target)
                sent += 1
            if sent % 50 == 0:       # at most 50 in flight, so the kernel never drops one
                assert wait_until(lambda: link.stats()["rx_datagrams"] >= sent - 50, timeout=10)
        sock.close()
        builder.close()
        # every datagram was read and parsed
        assert wait_until(lambda: link.stats()["rx_datagrams"] == sent, timeout=10), link.stats()
        # after the storm a ground station still connects and is answered (and, the link being one
        # thread reading in order, everything sent before has been handled by then)
        gcs = Gcs(link)
        hb = gcs.connect()
        assert hb is not None and hb.type == mav.MAV_TYPE_GROUND_ROVER
        gcs.m.mav.param_request_read_send(1, 1, b"LOOP_SPEED", -1)
        assert gcs.param("LOOP_SPEED") is not None
        gcs.command(mav.MAV_CMD_NAV_TAKEOFF)
        assert gcs.ack(mav.MAV_CMD_NAV_TAKEOFF).result == mav.MAV_RESULT_UNSUPPORTED
        gcs.close()
        assert link.alive
        st = link.stats()
        assert st["internal_errors"] == 0, st
        assert st["rx_bad_data"] > 1000 and st["rx_truncated"] > 300, st
        markers.check_acted_on(vehicle)
        check_in_range(vehicle)


def test_fuzzed_field_values_in_valid_frames(tmp_path):
    """Well-formed messages with hostile contents: odd commands, NaN/inf, extremes, bad targets."""
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    rng = random.Random(SEED + 1)
    specials = [0.0, -0.0, 1.0, -1.0, float("nan"), float("inf"), -float("inf"), 3.4e38, -3.4e38, 1e-45]
    with GcsLink(cfg, vehicle, overlay=None) as link:
        gcs = Gcs(link)
        m = gcs.m.mav
        markers = Markers(m, rng)

        def handled(n: int) -> bool:
            return link.stats()["rx_messages"] >= n

        gcs.heartbeat()                                   # the link answers this peer from now on
        assert wait_until(lambda: handled(1))
        sent = 1
        for i in range(600):
            if i % 10 == 0:
                m.send(markers.next(i // 10))
            else:
                send_hostile(m, rng, specials)
            sent += 1
            if sent % 50 == 0:       # at most 50 in flight, so the kernel never drops one
                assert wait_until(lambda: handled(sent - 50), timeout=10), link.stats()
        gcs.heartbeat()              # handled last: every message before it has been handled
        assert wait_until(lambda: handled(sent + 1), timeout=10), link.stats()
        assert link.alive and link.stats()["internal_errors"] == 0, link.stats()
        markers.check_acted_on(vehicle)
        check_in_range(vehicle)
        assert any(abs(s) == 1.0 for s, _, _ in vehicle.manual)          # extremes clipped, not lost
        gcs.pending()                # the replies so far (a full receive buffer would drop the ACK)
        gcs.command(mav.MAV_CMD_NAV_TAKEOFF)
        assert gcs.ack(mav.MAV_CMD_NAV_TAKEOFF).result == mav.MAV_RESULT_UNSUPPORTED
        gcs.close()


def send_hostile(m, rng: random.Random, specials: list[float]) -> None:
    """One well-formed message of a kind the link handles, with hostile field values."""
    v = [rng.choice(specials) if rng.random() < 0.5 else rng.uniform(-1e6, 1e6) for _ in range(7)]
    k = rng.randrange(5)
    if k == 0:
        m.command_long_send(rng.choice([0, 1, 2]), rng.choice([0, 1, 5]), rng.randrange(65536), 0, *v)
    elif k == 1:
        m.command_int_send(1, 1, 0, rng.choice([176, 400, rng.randrange(65536)]), 0, 0,
                           v[0], v[1], v[2], v[3], rng.randrange(-2**31, 2**31), 0, v[6])
    elif k == 2:
        m.manual_control_send(1, *[rng.randrange(-32768, 32768) for _ in range(4)], 0)
    elif k == 3:
        pid = rng.choice([b"LOOP_SPEED", b"VIS_H_MIN", b"LOST_REACQ", rng.randbytes(16), b""])
        m.param_set_send(1, 1, pid, v[0], rng.randrange(256))
    else:
        m.param_request_read_send(1, 1, rng.randbytes(rng.randrange(17)), rng.randrange(-32768, 32768))
