"""CAN link figures (host tier): setpoint latency over python-can's slcan backend to the host build.

`can_setpoint_latency_us_p50/_p99`: from the loop's write (`link.send_setpoint()`) until the MCU has
accepted the setpoint, measured as a round trip: a PARAM_GET goes out right behind each SETPOINT;
the MCU handles frames in arrival order and answers the PARAM_GET at once, so the PARAM_ACK's
arrival bounds "accepted" from above (one-way ~ half of it when both directions cost the same).
`can_setpoint_telemetry_us_*`: until a TELEMETRY (200 Hz) shows the setpoint's seq as `last_seq`
(adds up to 5 ms of telemetry period). The same figures over the UART link (`uart_*`) for comparison.
The MCU runs in realtime on this machine; both ends are processes on one host, with ptys between.
The MCU handles link input at its 1 kHz control tick, so both figures include up to 1 ms of waiting
for the tick; sends are spread over the tick's phase (a random part of the send period) so the
percentiles are not a phase-locking artefact.
"""
from __future__ import annotations

import random
import tempfile
import time
from pathlib import Path

from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import open_link
from tests.hil_sim.mcu_runner import HostMcu, build

SAMPLES = 400
PERIOD_S = 0.005


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return round(v[min(len(v) - 1, int(q * len(v)))], 1)


def _run(kind: str) -> tuple[list[float], list[float], int, int]:
    cfg = load_config()
    with tempfile.TemporaryDirectory(prefix="ains-bench-can-") as d:
        with HostMcu(Path(d), clock="realtime", plant=False, can=kind == "can", binary=build("host")) as mcu:
            if kind == "can":
                lcfg = replace(cfg, "link", kind="can", interface="slcan", channel=mcu.can_path).link
            else:
                lcfg = replace(cfg, "link", kind="serial", port=mcu.link_path).link
            with open_link(lcfg) as link:
                link.wait_hello(5.0)
                link.configure(cfg.drive, 5.0)
                link.write_param(P.P_TELEMETRY_HZ, 200, 5.0)
                link.arm()
                rtt: list[float] = []
                tel: list[float] = []
                missed = 0
                trips = 0
                rnd = random.Random(1)
                acked = {"seq": -1, "ns": 0}

                def observe(t, s, p):
                    if t == P.PARAM_ACK:
                        acked["seq"], acked["ns"] = s, time.perf_counter_ns()

                link.observer = observe
                for i in range(SAMPLES + 20):
                    t0 = time.perf_counter_ns()
                    sp = link.send_setpoint(100, 0)
                    q = link.param_get(P.P_CMD_TIMEOUT_MS)
                    t_tel = 0
                    deadline = time.monotonic() + 2.0
                    while (acked["seq"] != q or not t_tel) and time.monotonic() < deadline:
                        link.poll()
                        if not t_tel and link.telemetry.last_seq == sp and link.telemetry.state == P.STATE_ARMED:
                            t_tel = time.perf_counter_ns()
                        link._wait(0.0001)
                    if acked["seq"] != q or not t_tel:
                        missed += 1
                        if link.telemetry.state == P.STATE_FAULT:   # a stall on a loaded machine
                            trips += 1                                # tripped the watchdog: re-arm
                            link.clear_faults()
                            link.arm()
                    if i >= 20 and acked["seq"] == q and t_tel:           # 20 warm-up rounds
                        rtt.append((acked["ns"] - t0) / 1000.0)
                        tel.append((t_tel - t0) / 1000.0)
                    time.sleep(PERIOD_S + rnd.uniform(0.0, 0.001))  # every phase of the MCU's 1 ms tick
                link.disarm()
                if len(rtt) < SAMPLES // 2:
                    raise RuntimeError("%s: only %d of %d round trips completed" % (kind, len(rtt), SAMPLES))
                return rtt, tel, missed, trips


def measure() -> dict:
    out: dict[str, object] = {}
    for kind, prefix in (("can", "can"), ("serial", "uart")):
        rtt, tel, missed, trips = _run(kind)
        out[prefix + "_setpoint_rounds_missed"] = missed
        out[prefix + "_bench_watchdog_trips"] = trips
        out[prefix + "_setpoint_latency_us_p50"] = _pct(rtt, 0.50)
        out[prefix + "_setpoint_latency_us_p99"] = _pct(rtt, 0.99)
        out[prefix + "_setpoint_telemetry_us_p50"] = _pct(tel, 0.50)
        out[prefix + "_setpoint_telemetry_us_p99"] = _pct(tel, 0.99)
    out["can_setpoint_latency_method"] = ("host build, realtime, slcan pty: send_setpoint -> PARAM_ACK of "
                                          "a PARAM_GET sent right behind it (round trip, upper bound)")
    return out


if __name__ == "__main__":
    for k, v in measure().items():
        print(k, v)
