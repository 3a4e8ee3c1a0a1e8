"""The soak's ground station: pymavlink on loopback UDP to the vehicle program's `udpin` link, in
its own thread. It sends HEARTBEATs (1 Hz) and drains what the vehicle sends; `lose()` closes the
connection (silence, as a ground station that crashed or went out of radio range), `come_back()`
opens a new one (a new source port: a new peer for the vehicle), and while `want_follow` is set it
asks for FOLLOW (MAV_CMD_DO_SET_MODE) twice a second: the documented recovery from the GCS
failsafe's HOLD (docs/gcs.md: the failsafe latches until a mode or arm request). The vehicle's
state comes from its HEARTBEAT (custom_mode, 1 Hz): in realtime the vehicle program publishes
its state to no simulator, so the soak watches it as a ground station does.
"""
from __future__ import annotations

import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (after MAVLINK20: pymavlink reads it at import)

from firmware.gcs.port import STATE_NUMBERS  # noqa: E402

GCS_SYSID, GCS_COMPID = 255, 190
# custom_mode -> state name; FOLLOW_LINE/HOLD share FOLLOWING/STOPPED's numbers (the states win)
STATE_BY_NUMBER = {n: name for name, n in STATE_NUMBERS.items() if name not in ("FOLLOW_LINE", "HOLD")}
MODE_FOLLOW = 10                 # the vehicle's FOLLOW custom mode (docs/gcs.md)
MODE_PERIOD_S = 0.5


class GroundStation:
    def __init__(self, port: int) -> None:
        self.port = port
        self.want_follow = False
        self.heartbeats_rx = 0           # the vehicle's HEARTBEATs, over every connection
        self.connections = 0
        self.vehicle_mode = -1           # the vehicle's last HEARTBEAT.custom_mode (its state)
        self.heartbeat_s = 0.0           # when it came (monotonic s)
        self.errors = 0
        self._conn = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.come_back()
        self._thread = threading.Thread(target=self._run, name="soak-gcs", daemon=True)
        self._thread.start()

    def _connect(self):
        return mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.port}", source_system=GCS_SYSID,
                                          source_component=GCS_COMPID)

    def lose(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def come_back(self) -> None:
        with self._lock:
            if self._conn is None:
                self._conn = self._connect()
                self.connections += 1

    def vehicle_state(self, now: float, max_age_s: float = 1.5) -> str | None:
        """The vehicle's state name from its last HEARTBEAT (firmware.gcs.port.STATE_NUMBERS),
        None when none came within max_age_s (lost, or not yet connected)."""
        if now - self.heartbeat_s > max_age_s:
            return None
        return STATE_BY_NUMBER.get(self.vehicle_mode)

    def _run(self) -> None:
        next_hb = next_mode = 0.0
        while not self._stop.wait(0.02):
            with self._lock:
                m = self._conn
                if m is None:
                    continue
                now = time.monotonic()
                try:
                    if now >= next_hb:
                        m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS,
                                             mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                        next_hb = now + 1.0
                    if self.want_follow and now >= next_mode:
                        m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                1, MODE_FOLLOW, 0, 0, 0, 0, 0)
                        next_mode = now + MODE_PERIOD_S
                    while (msg := m.recv_match(blocking=False)) is not None:
                        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() != GCS_SYSID:
                            self.heartbeats_rx += 1
                            self.vehicle_mode, self.heartbeat_s = msg.custom_mode, time.monotonic()
                except OSError:
                    self.errors += 1             # the vehicle's port not open yet: keep trying

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.lose()
