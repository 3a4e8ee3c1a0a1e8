"""Ground-station link cost: CPU time of the link thread, and a 100 Hz timer loop's jitter beside it.

The link runs in the vehicle process beside the control loop, so what matters is (1) how much CPU
its thread takes at full telemetry with a ground station talking to it, and (2) how late a 100 Hz
timer loop in the same process wakes with the link active versus not started. The ground station
is a separate process (pymavlink), as on a real vehicle, so its own parsing does not share our GIL.
`loop_jitter_p99_us_gcs` is the real loop's: VehicleLoop in this process at 100 Hz (replay camera,
host build of the MCU on a pty, as bench/loop.py runs it), once without the link and once with
GcsLink over LoopPort and that ground station talking to it.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from firmware.config import load_config, replace
from firmware.gcs import GcsLink, GcsView
from firmware.gcs.loop_port import LoopPort
from bench._rig import gc_back, replay_rig

REPO = Path(__file__).resolve().parents[1]
LOOP_HZ = 100
LOOP_SECONDS = 8.0
PAIRS = 2                        # runs without / with the link, interleaved; figures are means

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
        self.snap = GcsView(state="FOLLOWING", armed=True, mode="FOLLOW_LINE", battery_mv=11900,
                                    line_angle_deg=3.0, steering_deg=1.0, curvature=0.2, speed_m_s=0.5,
                                    line_found_ratio=1.0, loop_jitter_us=80.0, camera_ok=True,
                                    link_ok=True, mcu_ok=True)

    def snapshot(self) -> GcsView:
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
        clock = time.pthread_getcpuclockid(link.thread.ident)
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


def _start_gcs_client(port: int, seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", GCS_SCRIPT, str(port), str(seconds)],
                            stdout=subprocess.PIPE, text=True, cwd=REPO)


def _loop_run(cfg_path: Path, with_gcs: bool) -> dict:
    """One steady-state run of the real loop; its own stats(), plus the link's when active."""
    from firmware.__main__ import build_vehicle, release
    overlay = cfg_path.with_name("gcs.toml")
    overlay.write_text('[gcs]\nenabled = true\nurl = "udpin:127.0.0.1:0"\n')
    cfg = load_config(cfg_path, overlay)
    loop = build_vehicle(cfg)
    link = client = None
    try:
        if with_gcs:
            link = GcsLink(cfg, LoopPort(loop), overlay=overlay).start()
            client = _start_gcs_client(link.local_address[1], LOOP_SECONDS + 3.0)
        loop.run(int(LOOP_HZ * (LOOP_SECONDS + 1.5)))      # + boot and arming
        stats = loop.stats()
        if link is not None:
            stats["gcs"] = link.stats()
        return stats
    finally:
        release(loop, "bench")             # first: zero and DISARM while the MCU still hears us
        if link is not None:
            link.stop()
        if client is not None:
            client.wait(30)
        gc_back(loop)


def loop_jitter() -> dict[str, float | int | str]:
    with replay_rig("bench-gcs-", LOOP_HZ) as (tmp, cfg):
        fifo = cfg.with_name("fifo.toml")
        fifo.write_text(cfg.read_text() + "[realtime]\nsched_priority = 50\n")
        out: dict[str, float | int | str] = {}
        for path, sfx in ((cfg, ""), (fifo, "_fifo")):
            runs: dict[bool, list[dict]] = {False: [], True: []}
            for _ in range(PAIRS):               # interleaved, so a load change hits both sides
                for with_gcs in (False, True):
                    runs[with_gcs].append(_loop_run(path, with_gcs))
            if sfx and "sched_fifo" not in runs[True][0].get("realtime", ()):
                out["loop_jitter_p99_us_gcs_fifo_error"] = "SCHED_FIFO not permitted here"
                continue

            def mean(with_gcs: bool, key: str) -> float:
                return round(sum(r[key] for r in runs[with_gcs]) / len(runs[with_gcs]), 1)

            out.update({
                "loop_jitter_p99_us_nogcs" + sfx: mean(False, "jitter_p99_us"),
                "loop_jitter_p99_us_gcs" + sfx: mean(True, "jitter_p99_us"),
                "loop_jitter_max_us_nogcs" + sfx: mean(False, "jitter_max_us"),
                "loop_jitter_max_us_gcs" + sfx: mean(True, "jitter_max_us"),
                "loop_tick_cpu_us_gcs" + sfx: mean(True, "tick_cpu_p50_us"),
                "loop_missed_ticks_gcs" + sfx: sum(r["missed"] for r in runs[True]),
                "gcs_loop_rx_messages" + sfx: sum(r["gcs"]["rx_messages"] for r in runs[True]),
            })
    out["gcs_bench_loadavg_1min"] = round(os.getloadavg()[0], 2)
    return out


def param_set_ms(n: int = 20) -> float:
    """Median wall time of one accepted PARAM_SET (validate by loading + atomic save), ms: the
    longest single piece of work the link thread does, i.e. its worst GIL hold against the tick."""
    from firmware.gcs import ParamStore
    with tempfile.TemporaryDirectory(prefix="bench-gcs-p-") as tmp:
        overlay = Path(tmp) / "overlay.toml"
        overlay.write_text("[loop]\nspeed_m_s = 0.5  # cruise\n")
        store = ParamStore(load_config(overlay=overlay), overlay)
        i = store.index_of("LOOP_SPEED")
        times = []
        for k in range(n):
            t0 = time.perf_counter()
            ok, why, _ = store.set(i, 0.5 + 0.01 * (k % 5))
            times.append(time.perf_counter() - t0)
            assert ok, why
    return sorted(times)[n // 2] * 1000.0


def measure() -> dict[str, float | int | str]:
    idle = _timer_loop_lateness_us(RUN_S)
    active = _active_run(10.0, with_timer=True)
    fast = _active_run(50.0, with_timer=False)
    out: dict[str, float | int | str] = {
        "gcs_thread_cpu_ms_per_s": round(active["cpu_ms_per_s"], 2),
        "gcs_thread_cpu_ms_per_s_50hz": round(fast["cpu_ms_per_s"], 2),
        "gcs_messages_to_gcs_per_s": round(active["gcs_received"] / (RUN_S + 1.0), 1),
        "gcs_timer100_jitter_p99_us_idle": round(_p99(idle), 1),
        "gcs_timer100_jitter_p99_us_active": round(active["p99_us"], 1),
        "gcs_timer100_jitter_max_us_active": round(active["max_us"], 1),
        "gcs_param_set_ms": round(param_set_ms(), 2),
    }
    try:
        out.update(loop_jitter())
    except Exception as exc:     # e.g. the MCU host build failing: say so instead of a figure
        out["loop_jitter_p99_us_gcs_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
    return out


if __name__ == "__main__":
    for k, v in measure().items():
        print(f"{k:40s} {v}")
