"""tcpin: a ground station connects over TCP, disconnects, and connects again."""
from __future__ import annotations

import time

import pytest

from firmware.gcs import GcsLink
from firmware.gcs.pymav import mavutil
from tests.test_gcs_support import VehicleDouble, gcs_config, mav, wait_until

pytestmark = pytest.mark.timeout(60)


def tcp_gcs(port: int):
    return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)


def test_tcpin_serves_one_gcs_after_another(tmp_path):
    cfg, overlay = gcs_config(tmp_path, url="tcpin:127.0.0.1:0")
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=overlay) as link:
        port = link.local_address[1]
        for round_ in range(2):
            c = tcp_gcs(port)
            c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb is not None and hb.type == mav.MAV_TYPE_GROUND_ROVER
            c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            c.close()
            assert wait_until(lambda: link.stats()["tcp_disconnects"] == round_ + 1)
        # after the last disconnect the thread idles instead of spinning on the closed socket
        clock = time.pthread_getcpuclockid(link.thread.ident)
        cpu0 = time.clock_gettime(clock)
        time.sleep(1.0)             # a measuring window, not a wait: CPU time over one real second
        assert time.clock_gettime(clock) - cpu0 < 0.2
        assert vehicle.count("arm") == 2 and link.stats()["internal_errors"] == 0
