"""How the loop is doing: the status line and the steady-state figures.

The status line (logged and sent to systemd every status period) is built from the published
snapshot (state, MCU telemetry, link counters) and the scheduler's histograms; `rate`, `line` and
`frames` are over the period since the previous line. `steady_stats` is what `--stats-json` prints
and bench/loop.py reads.
"""
from __future__ import annotations

from firmware import vehicle_state as VS
from firmware.events import mcu_state_name
from firmware.protocol import fault_names
from firmware.scheduler import Histogram, Scheduler
from firmware.snapshot import VehicleSnapshot


def status_line(snap: VehicleSnapshot, sched: Scheduler, dt_s: float, ticks0: int, frames0: int,
                found0: int, mission=None) -> str:
    """`state=… rate=…Hz jitter_p50=…` (docs/loop.md); the counts since (ticks0, frames0, found0)."""
    rate = (sched.ticks - ticks0) / dt_s if dt_s > 0 else 0.0
    frames = snap.frames - frames0
    found = snap.found_frames - found0
    over = ",".join("%s:%d" % (t.name, t.overruns) for t in (sched.control,) + sched.tasks)
    text = ("state=%s rate=%.1fHz jitter_p50=%dus p99=%dus max=%dus tick_cpu_p50=%dus "
            "line=%.0f%% frames=%d missed=%d overruns=%s mcu=%s faults=%s out=%d/%d "
            "link tx=%d rx=%d err=%d reconnects=%d io_errors=%d"
            % (VS.STATE_NAMES[snap.state], rate, sched.jitter.percentile_ns(50) // 1000,
               sched.jitter.percentile_ns(99) // 1000, sched.jitter.max_ns // 1000,
               sched.tick_cpu.percentile_ns(50) // 1000, 100.0 * found / frames if frames else 0.0,
               frames, sched.missed, over, mcu_state_name(snap.mcu_state),
               fault_names(snap.mcu_faults, "+", "none"), snap.out_a, snap.out_b, snap.tx_frames,
               snap.rx_frames, snap.rx_errors, snap.reconnects, snap.io_errors))
    return text if mission is None else text + " " + mission.status()


def steady_stats(s: Scheduler, f2w: Histogram, seconds: float, ticks: int, state: str,
                 **extra) -> dict:
    """Rate, jitter, tick CPU, frame-to-wire and overruns since the steady state began."""
    def us(h: Histogram, q: float) -> float:
        return h.percentile_ns(q) / 1000.0

    return {"state": state, "pacing": s.pacing, "ticks": ticks, "seconds": seconds,
            "loop_hz": ticks / seconds if seconds > 0 else 0.0,
            "jitter_p50_us": us(s.jitter, 50), "jitter_p99_us": us(s.jitter, 99),
            "jitter_max_us": s.jitter.max_ns / 1000.0,
            "tick_cpu_p50_us": us(s.tick_cpu, 50), "tick_wall_p99_us": us(s.tick_wall, 99),
            "frame_to_wire_p50_us": us(f2w, 50), "frame_to_wire_p99_us": us(f2w, 99),
            "frame_to_wire_max_us": f2w.max_ns / 1000.0, "missed": s.missed,
            "overruns": {t.name: t.overruns for t in (s.control,) + s.tasks}, **extra}
