"""Ground-station link cost: CPU time of the link thread, and a 100 Hz timer loop's jitter beside it.

The link runs in the vehicle process beside the control loop, so what matters is (1) how much CPU
its thread takes at full telemetry with a ground station talking to it, and (2) how late a 100 Hz
timer loop in the same process wakes with the link active versus not started. The ground station
is a separate process (pymavlink), as on a real vehicle, so its own parsing does not share our GIL.
`loop_jitter_p99_us_gcs` proper needs the vehicle loop's bench (bench/loop.py); until it exists the
timer loop stands in for the control loop and the figure says so.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

from firmware.config import load_config, replace
from firmware.gcs import GcsLink, VehicleSnapshot

RUN_S = 5.0
TIMER_HZ = 100

# a ground station: heartbeats 1 Hz, MANUAL_CONTROL 20 Hz, a full parameter list every 2 s, reads all
GCS_SCRIPT = textwrap.dedent("""
    import os, sys, time
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil
    m = mavutil.mavlink_connection("udpout:127.0.0.1:" + sys.argv[1], source_system=255,
                                   source_component=190)
    end = time.monotonic() + float(sys.argv[2])
    nxt_hb = nxt_man = nxt_par = time.monotonic()
    got = 0
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= nxt_hb:
            m.mav.heartbeat_send(6, 8, 0, 0, 0); nxt_hb += 1.0
        if now >= nxt_man:
            m.mav.manual_control_send(1, 300, 100, 0, 0, 0); nxt_man += 0.05
        if now >= nxt_par:
            m.mav.param_request_list_send(1, 1); nxt_par += 2.0
        while m.recv_msg() is not None:
            got += 1
        time.sleep(0.005)
    print(got)
""")


class _Vehicle:
    """A VehiclePort that answers at once with a fixed, fully populated snapshot."""

    def __init__(self) -> None:
        self.snap = VehicleSnapshot(state="FOLLOWING", armed=True, mode="FOLLOW_LINE", battery_mv=11900,
                                    line_angle_deg=3.0, steering_deg=1.0, curvature=0.2, speed_m_s=0.5,
                                    line_found_ratio=1.0, loop_jitter_us=80.0, camera_ok=True,
                                    link_ok=True, mcu_ok=True)

    def snapshot(self) -> VehicleSnapshot:
        return self.snap

    def request_arm(self):
        return True, ""

    def request_disarm(self):
        return True, ""

    def request_mode(self, mode):
        return True, ""

    def manual_input(self, speed, steer, t_ns):
        pass

    def apply_params(self, changes, cfg):
        pass

    def gcs_failsafe(self, action):
        pass


def _timer_loop_lateness_us(seconds: float) -> list[float]:
    """Run a 100 Hz absolute-deadline loop; how late each wake-up was, µs."""
    period = 1_000_000_000 // TIMER_HZ
    late: list[float] = []
    nxt = time.monotonic_ns() + period
    end = nxt + int(seconds * 1e9)
    while nxt < end:
        delay = nxt - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / 1e9)
        late.append((time.monotonic_ns() - nxt) / 1000.0)
        nxt += period
    return late


def _p99(values: list[float]) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(0.99 * len(s)))]


def _active_run(telemetry_hz: float, with_timer: bool) -> dict[str, float]:
    cfg = replace(load_config(), "gcs", enabled=True, url="udpin:127.0.0.1:0", telemetry_hz=telemetry_hz)
    with GcsLink(cfg, _Vehicle()) as link:
        port = link.local_address[1]
        gcs = subprocess.Popen([sys.executable, "-c", GCS_SCRIPT, str(port), str(RUN_S + 1.0)],
                               stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
        time.sleep(1.0)                                  # connected, parameter list under way
        clock = time.pthread_getcpuclockid(link._thread.ident)
        cpu0, wall0 = time.clock_gettime(clock), time.monotonic()
        late = _timer_loop_lateness_us(RUN_S) if with_timer else (time.sleep(RUN_S) or [])
        cpu1, wall1 = time.clock_gettime(clock), time.monotonic()
        stats = link.stats()
        received = int((gcs.communicate(timeout=30)[0] or "0").strip() or 0)
    out = {"cpu_ms_per_s": 1000.0 * (cpu1 - cpu0) / (wall1 - wall0), "gcs_received": received,
           "rx_messages": stats["rx_messages"]}
    if late:
        out["p99_us"] = _p99(late)
        out["max_us"] = max(late)
    return out


def measure() -> dict[str, float | int | str]:
    idle = _timer_loop_lateness_us(RUN_S)
    active = _active_run(10.0, with_timer=True)
    fast = _active_run(50.0, with_timer=False)
    return {
        "gcs_thread_cpu_ms_per_s": round(active["cpu_ms_per_s"], 2),
        "gcs_thread_cpu_ms_per_s_50hz": round(fast["cpu_ms_per_s"], 2),
        "gcs_messages_to_gcs_per_s": round(active["gcs_received"] / (RUN_S + 1.0), 1),
        "gcs_timer100_jitter_p99_us_idle": round(_p99(idle), 1),
        "gcs_timer100_jitter_p99_us_active": round(active["p99_us"], 1),
        "gcs_timer100_jitter_max_us_active": round(active["max_us"], 1),
        "loop_jitter_p99_us_gcs": "not measured: needs the vehicle loop bench (bench/loop.py); "
                                  "see gcs_timer100_jitter_* for a 100 Hz timer loop beside the link",
    }


if __name__ == "__main__":
    for k, v in measure().items():
        print(f"{k:40s} {v}")
