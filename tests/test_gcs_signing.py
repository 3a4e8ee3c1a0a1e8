"""MAVLink 2 signing: with a key set, only correctly signed, fresh frames command the vehicle."""
from __future__ import annotations

import hashlib
import time

import pytest

from firmware.gcs import GcsLink
from firmware.gcs.signing import signing_now
from tests.test_gcs_support import FakeClock, Gcs, VehicleDouble, gcs_config, mav, poll_until, wait_until

pytestmark = pytest.mark.timeout(60)

KEY = hashlib.sha256(b"ains test passphrase").digest()     # what `signing key <passphrase>` derives
OTHER = hashlib.sha256(b"someone else").digest()


@pytest.fixture
def signed(tmp_path):
    keyfile = tmp_path / "gcs.key"
    keyfile.write_text(KEY.hex() + "\n")
    cfg, overlay = gcs_config(tmp_path, key_file=str(keyfile))
    vehicle = VehicleDouble()
    link = GcsLink(cfg, vehicle, overlay=overlay).start()
    clients: list[Gcs] = []

    def client(key=None) -> Gcs:
        c = Gcs(link, key=key)
        clients.append(c)
        return c

    yield link, vehicle, client
    for c in clients:
        c.close()
    link.stop()
    assert link.stats()["internal_errors"] == 0


ARM = (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)


def test_unsigned_arm_is_refused_and_counted(signed):
    link, vehicle, client = signed
    gcs = client()                 # no key
    for _ in range(3):
        gcs.heartbeat()
        gcs.command(*ARM)
        gcs.m.mav.manual_control_send(1, 500, 0, 0, 0, 0)
        gcs.m.mav.param_set_send(1, 1, b"LOOP_SPEED", 2.0, mav.MAV_PARAM_TYPE_REAL32)
    assert wait_until(lambda: link.stats()["unsigned_refused"] >= 12)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, timeout=1.0) is None
    assert vehicle.count("arm") == 0 and not vehicle.armed
    assert vehicle.manual == [] and vehicle.params == []


def test_wrongly_signed_arm_is_refused_and_counted(signed):
    link, vehicle, client = signed
    gcs = client(OTHER)
    for _ in range(3):
        gcs.heartbeat()
        gcs.command(*ARM)
    assert wait_until(lambda: link.stats()["badsig_refused"] >= 6)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, timeout=1.0) is None
    assert vehicle.count("arm") == 0 and not vehicle.armed


def test_correctly_signed_arm_is_accepted_and_replay_refused(signed):
    link, vehicle, client = signed
    gcs = client(KEY)
    hb = gcs.connect()
    assert hb is not None
    # our telemetry is signed with the same key (the client verifies it)
    assert gcs.m.mav.signing.goodsig_count > 0 and gcs.m.mav.signing.badsig_count == 0
    frame = gcs.m.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    raw = bytes(frame.pack(gcs.m.mav))               # signed with the next timestamp
    assert raw[2] & 0x01                              # incompat flag: signed
    gcs.m.write(raw)
    ack = gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED and vehicle.armed
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
    assert not vehicle.armed
    replays = link.stats()["replay_refused"]
    gcs.m.write(raw)                                  # the captured ARM, byte for byte
    assert wait_until(lambda: link.stats()["replay_refused"] == replays + 1)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, timeout=1.0) is None
    assert vehicle.count("arm") == 1 and not vehicle.armed
    # the genuine GCS is not locked out by the refused replay
    gcs.command(*ARM)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED


def test_forged_future_timestamp_does_not_lock_out_the_real_gcs(signed):
    """pymavlink's own check stores a stream's timestamp before checking the signature."""
    link, vehicle, client = signed
    gcs = client(KEY)
    assert gcs.connect() is not None
    forger = client(OTHER)
    forger.m.mav.signing.link_id = gcs.m.mav.signing.link_id      # same stream id as the real GCS
    forger.m.mav.signing.timestamp = gcs.m.mav.signing.timestamp + 10 ** 9
    forger.command(*ARM)
    assert wait_until(lambda: link.stats()["badsig_refused"] >= 1)
    gcs.command(*ARM)
    ack = gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED


def test_unsigned_telemetry_peers_get_nothing(signed):
    """Only a peer that sent a correctly signed frame is added to the udpin client list."""
    link, vehicle, client = signed
    gcs = client()
    for _ in range(3):
        gcs.heartbeat()
    assert wait_until(lambda: link.stats()["unsigned_refused"] >= 3)
    # the link sends a HEARTBEAT every second: none in 1.5 s reaches the unsigned peer
    assert gcs.recv("HEARTBEAT", timeout=1.5) is None


class FakeWall:
    """Wall-clock seconds that move only when the test says (`GcsLink(wall_clock=...)`)."""

    def __init__(self) -> None:
        self.t = time.time()

    def __call__(self) -> float:
        return self.t


def _stamp(msg) -> int:
    """The signature timestamp of a received signed message (10 µs units since 2015)."""
    buf = msg.get_msgbuf()
    assert buf[2] & 0x01, "unsigned"
    return int.from_bytes(buf[-12:-6], "little")


def test_signing_clock_keeps_to_the_wall_clock_through_a_silent_minute(tmp_path):
    """After 90 s with no ground station, a new stream 65, 75 or 90 s behind the wall clock is a
    replay, one 30 s behind is accepted, and our own frames are stamped no earlier than the wall
    clock (pymavlink's clock would have stood still at its start value)."""
    keyfile = tmp_path / "gcs.key"
    keyfile.write_text(KEY.hex() + "\n")
    cfg, overlay = gcs_config(tmp_path, key_file=str(keyfile))
    clock, wall = FakeClock(), FakeWall()
    vehicle = VehicleDouble(clock=clock)
    link = GcsLink(cfg, vehicle, overlay=overlay, clock=clock, wall_clock=wall).open()
    gcs = Gcs(link, key=KEY)
    try:
        gcs.heartbeat()                    # a signed frame: from now on this peer gets telemetry
        assert poll_until(link, lambda: link.stats()["rx_messages"] >= 1)
        gcs.pending()
        clock.advance(90.0)
        wall.t += 90.0                     # 90 s of silence: nothing sent, nothing received
        now = signing_now(wall)
        link.poll(0)                       # the heartbeat due now is signed at the wall clock
        beats = [m for m in gcs.pending() if m.get_type() == "HEARTBEAT"]
        assert beats and _stamp(beats[-1]) >= now
        for link_id, behind_s in ((65, 65), (75, 75), (90, 90)):
            replays = link.stats()["replay_refused"]
            gcs.m.mav.signing.link_id = link_id             # a new stream …
            gcs.m.mav.signing.timestamp = now - behind_s * 100_000     # … started behind_s ago
            gcs.command(*ARM)
            assert poll_until(link, lambda: link.stats()["replay_refused"] == replays + 1), behind_s
        assert vehicle.count("arm") == 0 and not vehicle.armed
        gcs.m.mav.signing.link_id = 30
        gcs.m.mav.signing.timestamp = now - 30 * 100_000
        gcs.command(*ARM)
        assert poll_until(link, lambda: vehicle.count("arm") == 1)
        assert link.stats()["replay_refused"] == 3
        gcs.pending()
        clock.advance(1.0)
        wall.t += 5.0
        link.poll(0)                        # a later frame is stamped later, at the wall clock again
        later = [m for m in gcs.pending() if m.get_msgbuf()[2] & 0x01]
        assert later and _stamp(later[-1]) >= signing_now(wall)
    finally:
        gcs.close()
        link.stop()
    assert link.stats()["internal_errors"] == 0
