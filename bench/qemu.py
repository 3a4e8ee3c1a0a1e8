"""QEMU tier figures: the netduinoplus2 image's size (counted as bench/mcu.py counts the real image) and
the round-trip time of a setpoint through the firmware running in qemu-system-arm.

Setpoint RTT method: the link (firmware/hal/link.py, serial backend on the QEMU USART1 pty) with
telemetry at 200 Hz (the maximum); the MCU armed and fed; each sample sends one SETPOINT with a new
seq and polls (1 ms sleeps) until a TELEMETRY carries that seq as `last_seq`. The time is wall clock
on the computer, send to decode, so it includes the pty both ways, QEMU's byte-per-main-loop UART
delivery, the firmware's handling and the wait for the next telemetry period (up to 5 ms at 200 Hz:
about 2.5 ms of the median is that quantisation). 300 samples, 20 ms apart. The same
measurement on the host build (`qemu_host_tier_setpoint_rtt_ms_*`) shows what QEMU adds.
`qemu_boot_to_hello_ms`: QemuMcu.start() (QEMU launched) to the first HELLO on the link.
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from bench.mcu import elf_sections
from firmware import protocol as P
from firmware.config import load_config, replace
from firmware.hal.link import open_link
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.hil_sim.qemu_runner import BOARD, QemuMcu, missing_tools

SAMPLES = 300


def _pct(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q / 100.0 * (len(values) - 1))))]


def _rtt(mcu, cfg, t0: float) -> tuple[list[float], int, float]:
    """Setpoint -> telemetry last_seq round trips through `mcu` (see the module docstring)."""
    link_cfg = replace(cfg, "link", kind="serial", port=mcu.link_path).link
    with open_link(link_cfg) as lk:
        lk.wait_hello(10.0)
        hello_ms = (time.monotonic() - t0) * 1000.0
        lk.configure(cfg.drive, 5.0)
        lk.write_param(P.P_TELEMETRY_HZ, 200, 5.0)
        lk.arm()
        deadline = time.monotonic() + 5.0
        while lk.telemetry.state != P.STATE_ARMED:
            lk.send_setpoint(0, 0)
            lk.poll()
            time.sleep(0.005)
            if time.monotonic() > deadline:
                raise RuntimeError("the MCU did not arm")
        rtts = []
        lost = 0
        for _ in range(SAMPLES):
            seq = lk.send_setpoint(0, 0)
            t_send = time.monotonic()
            while lk.telemetry.last_seq != seq:
                lk.poll()
                if time.monotonic() - t_send > 1.0:
                    lost += 1
                    break
                time.sleep(0.001)
            else:
                rtts.append((time.monotonic() - t_send) * 1000.0)
            time.sleep(0.02)
        lk.disarm()
    return rtts, lost, hello_ms


def measure() -> dict[str, float | int]:
    why = missing_tools()
    if why:
        raise RuntimeError(why)
    elf = build(BOARD)
    sec = elf_sections(elf)
    figures: dict[str, float | int] = {
        "fw_qemu_text_bytes": sec[".isr_vector"] + sec[".text"] + sec.get(".ARM.exidx", 0),
    }
    cfg = load_config()
    with tempfile.TemporaryDirectory(prefix="bench-qemu-") as tmp:
        t0 = time.monotonic()
        with QemuMcu(Path(tmp) / "qemu", plant=False, image=elf) as mcu:
            rtts, lost, hello_ms = _rtt(mcu, cfg, t0)
        figures["qemu_boot_to_hello_ms"] = round(hello_ms, 1)
        figures.update({
            "qemu_setpoint_rtt_ms_p50": round(statistics.median(rtts), 2),
            "qemu_setpoint_rtt_ms_p99": round(_pct(rtts, 99), 2),
            "qemu_setpoint_rtt_samples": len(rtts),
            "qemu_setpoint_rtt_lost": lost,
        })
        # the same measurement on the host build (tier 1), for comparison
        with HostMcu(Path(tmp) / "host", clock="realtime", plant=False, binary=build("host")) as mcu:
            rtts, lost, _ = _rtt(mcu, cfg, time.monotonic())
        figures.update({
            "qemu_host_tier_setpoint_rtt_ms_p50": round(statistics.median(rtts), 2),
            "qemu_host_tier_setpoint_rtt_ms_p99": round(_pct(rtts, 99), 2),
        })
    return figures
