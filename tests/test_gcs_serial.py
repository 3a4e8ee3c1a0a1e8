"""A serial radio: the link on a pty (the stream path: frames split across reads, junk between)."""
from __future__ import annotations

import os
import select
import time
import tty

import pytest

from firmware.config import load_config, replace
from firmware.gcs import GcsLink
from tests.test_gcs_support import VehicleDouble, mav, wait_until

pytestmark = pytest.mark.timeout(60)


class RadioPeer:
    """The ground side of the pty: MAVLink encoded and parsed by pymavlink, bytes written raw."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.mav = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True

    def frame(self, msg) -> bytes:
        return bytes(msg.pack(self.mav))

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def read_until(self, mtype: str, cond=lambda m: True, timeout: float = 5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            for m in self.mav.parse_buffer(os.read(self.master, 4096)) or []:
                if m.get_type() == mtype and cond(m):
                    return m
        return None

    def close(self) -> None:
        os.close(self.master)
        os.close(self._slave)


def test_serial_link_with_split_frames_and_junk():
    peer = RadioPeer()
    cfg = replace(load_config(), "gcs", enabled=True, url=peer.path, baud=57600)
    vehicle = VehicleDouble()
    try:
        with GcsLink(cfg, vehicle) as link:
            hb = peer.read_until("HEARTBEAT")
            assert hb is not None and hb.type == mav.MAV_TYPE_GROUND_ROVER
            arm = peer.frame(peer.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                          1, 0, 0, 0, 0, 0, 0))
            # junk, then the ARM frame split in three writes, each read by the link before the next
            sent = link.stats()["rx_bytes"]
            for part in (b"\x00\x13junk\xfd\x05", arm[:5], arm[5:17], arm[17:]):
                peer.write(part)
                sent += len(part)
                assert wait_until(lambda: link.stats()["rx_bytes"] >= sent), link.stats()
            ack = peer.read_until("COMMAND_ACK", lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            assert wait_until(lambda: vehicle.armed)
            assert link.stats()["rx_bad_data"] >= 1 and link.stats()["internal_errors"] == 0
    finally:
        peer.close()


def test_radio_gone_is_counted_and_the_thread_lives():
    peer = RadioPeer()
    cfg = replace(load_config(), "gcs", enabled=True, url=peer.path, baud=57600)
    with GcsLink(cfg, VehicleDouble()) as link:
        assert peer.read_until("HEARTBEAT") is not None
        peer.close()                                  # the radio side of the pty disappears
        assert wait_until(lambda: link.stats()["io_errors"] >= 1, timeout=5), link.stats()
        # the thread lives on and retries (at 5 Hz)
        assert wait_until(lambda: link.stats()["io_errors"] >= 3, timeout=5), link.stats()
        assert link.alive and link.stats()["internal_errors"] == 0
