"""Recorder cost: the real loop with the recorder on versus off, in the same run, interleaved pairs.

VehicleLoop in this process at the defaults' 30 Hz (replay camera at 30 fps, host build of the MCU
on a pty, as bench/gcs.py runs it), `[record]` at its defaults (every tick's snapshot, JPEG at 10 fps)
or `enabled = false`. Figures: loop jitter p99, tick CPU p50 and tick wall p99 with and without, the
recorder's two threads' CPU, bytes per minute of recording, and what was dropped (0 expected here).
The replay camera's synthetic frames (tests/synth_frames.py) compress better than a real floor's,
so bytes per minute is a lower bound for a real camera (the simulator's floor: about 7 MB per
minute at the defaults, docs/recording.md).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from bench._rig import gc_back, replay_rig
from firmware.config import load_config

LOOP_HZ = 30
LOOP_SECONDS = 12.0
PAIRS = 2                        # off / on, interleaved, so a load change hits both sides


def _loop_run(cfg_path: Path, recording: bool, directory: Path) -> dict:
    """One steady-state run of the real loop; its stats(), plus the recorder's figures when on."""
    from firmware.__main__ import build_vehicle, release, start_readers
    from firmware.record.read import Recording
    overlay = cfg_path.with_name("record.toml")
    overlay.write_text(f'[record]\nenabled = {"true" if recording else "false"}\n'
                       f'directory = "{directory}"\n')
    cfg = load_config(cfg_path, overlay)
    loop = build_vehicle(cfg)
    recorder = start_readers(cfg, loop) if recording else None
    t0 = time.monotonic()
    try:
        loop.run(int(LOOP_HZ * (LOOP_SECONDS + 1.5)))      # + boot and arming
        stats = loop.stats()
    finally:
        release(loop, "bench")
        if recorder is not None:
            recorder.stop()
        elapsed = time.monotonic() - t0
        gc_back(loop)
    if recorder is not None:
        size = sum(p.stat().st_size for p in recorder.files)
        span_s = 0.0
        for p in recorder.files:
            snaps = Recording.open(p).snapshots
            span_s += (snaps[-1]["t_ns"] - snaps[0]["t_ns"]) / 1e9 if snaps else 0.0
        t = recorder.total
        stats["record"] = {"bytes": size, "span_s": span_s, "files": len(recorder.files),
                           "elapsed_s": elapsed,
                           "cpu_ns": recorder.collector_cpu_ns + recorder.writer_cpu_ns,
                           "frames": t.frames, "snapshots": t.snapshots,
                           "frames_dropped": t.frames_dropped_tap + t.frames_dropped_queue,
                           "snapshots_dropped": t.snapshots_dropped_tap + t.snapshots_dropped_queue}
    return stats


def measure() -> dict[str, float | int | str]:
    runs: dict[bool, list[dict]] = {False: [], True: []}
    with replay_rig("bench-record-", LOOP_HZ, fps=LOOP_HZ) as (tmp, cfg):
        for k in range(PAIRS):
            for recording in (False, True):
                runs[recording].append(_loop_run(cfg, recording, tmp / f"rec{k}"))

    def mean(recording: bool, key: str) -> float:
        return round(sum(r[key] for r in runs[recording]) / len(runs[recording]), 1)

    rec = [r["record"] for r in runs[True]]
    span = sum(r["span_s"] for r in rec)
    wall = sum(r["elapsed_s"] for r in rec)
    return {
        "record_loop_jitter_p99_us_off": mean(False, "jitter_p99_us"),
        "record_loop_jitter_p99_us_on": mean(True, "jitter_p99_us"),
        "record_tick_cpu_p50_us_off": mean(False, "tick_cpu_p50_us"),
        "record_tick_cpu_p50_us_on": mean(True, "tick_cpu_p50_us"),
        "record_tick_wall_p99_us_off": mean(False, "tick_wall_p99_us"),
        "record_tick_wall_p99_us_on": mean(True, "tick_wall_p99_us"),
        "record_thread_cpu_ms_per_s": round(sum(r["cpu_ns"] for r in rec) / 1e6 / max(wall, 1e-9), 2),
        "record_bytes_per_min": int(sum(r["bytes"] for r in rec) / max(span, 1e-9) * 60),
        "record_frames_per_s": round(sum(r["frames"] for r in rec) / max(span, 1e-9), 2),
        "record_frames_dropped": sum(r["frames_dropped"] for r in rec),
        "record_snapshots_dropped": sum(r["snapshots_dropped"] for r in rec),
        "record_missed_ticks_on": sum(r["missed"] for r in runs[True]),
        "record_bench_loadavg_1min": round(os.getloadavg()[0], 2),
    }


if __name__ == "__main__":
    for k, v in measure().items():
        print(f"{k:40s} {v}")
