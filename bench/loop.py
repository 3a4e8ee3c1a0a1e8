"""Main-loop figures: rate, jitter, tick CPU, frame-to-wire latency and allocation per tick.

Each run is `python -m firmware` with a replay camera (a folder of synthetic 640×480 frames played
at the loop rate, so every tick has a new frame) and the host build of the MCU program on a pty,
timer pacing, default scheduler (no SCHED_FIFO: what an unprivileged user gets). Figures are the
steady state after the first READY. A third run at 100 Hz with SCHED_FIFO (`_fifo` suffix) shows
what `[realtime] sched_priority` buys, where the OS permits it. `loop_alloc_bytes_per_tick` is from a separate run under
tracemalloc (bench/alloc_probe.py), which slows the tick, so it is not timed.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RATES = (100, 200)
SECONDS = 8.0


def _run(args: list[str], timeout: float, module: str = "firmware") -> dict:
    r = subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True,
                       text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError("python -m %s failed (exit %d): %s"
                           % (module, r.returncode, r.stderr.strip().splitlines()[-1:]))
    return json.loads(r.stdout.strip().splitlines()[-1])


def measure() -> dict[str, float | int | str]:
    sys.path.insert(0, str(REPO))
    from tests.hil_sim.mcu_runner import HostMcu, build
    from tests.support import write_config
    from tests.synth_frames import make_frames

    build("host")
    out: dict[str, float | int | str] = {}
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        tmp = Path(tmp)
        frames = make_frames(tmp / "f", "L" * 12)
        with HostMcu(tmp / "mcu", plant=False) as mcu:
            for hz in RATES:
                cfg = write_config(tmp / f"c{hz}.toml", frames, mcu.link_path,
                                   camera={"replay_fps": float(hz)},
                                   loop={"rate_hz": float(hz), "status_period_s": 2.0})
                ticks = int(hz * (SECONDS + 1.5))               # + boot and arming
                s = _run(["--config", str(cfg), "--max-ticks", str(ticks), "--stats-json",
                          "--quiet"], timeout=SECONDS * 4 + 30)["stats"]
                sfx = f"_{hz}hz"
                out["loop_hz" + sfx] = round(s["loop_hz"], 2)
                out["loop_jitter_p50_us" + sfx] = s["jitter_p50_us"]
                out["loop_jitter_p99_us" + sfx] = s["jitter_p99_us"]
                out["loop_jitter_max_us" + sfx] = s["jitter_max_us"]
                out["loop_tick_cpu_us" + sfx] = s["tick_cpu_p50_us"]
                out["frame_to_wire_p99_us" + sfx] = s["frame_to_wire_p99_us"]
                out["loop_missed_ticks" + sfx] = s["missed"]
                out["loop_control_overruns" + sfx] = s["overruns"]["control"]
            # the same at 100 Hz with [realtime] sched_priority (SCHED_FIFO), where permitted
            cfg = write_config(tmp / "fifo.toml", frames, mcu.link_path,
                               camera={"replay_fps": 100.0},
                               loop={"rate_hz": 100.0, "status_period_s": 2.0})
            cfg.write_text(cfg.read_text() + "[realtime]\nsched_priority = 50\n")
            s = _run(["--config", str(cfg), "--max-ticks", str(int(100 * (SECONDS + 1.5))),
                      "--stats-json", "--quiet"], timeout=SECONDS * 4 + 30)["stats"]
            if "sched_fifo" in s["realtime"]:
                out["loop_jitter_p99_us_100hz_fifo"] = s["jitter_p99_us"]
                out["loop_jitter_max_us_100hz_fifo"] = s["jitter_max_us"]
                out["frame_to_wire_p99_us_100hz_fifo"] = s["frame_to_wire_p99_us"]
                out["loop_tick_cpu_us_100hz_fifo"] = s["tick_cpu_p50_us"]
            else:
                out["loop_fifo_note"] = "SCHED_FIFO not permitted here"
            for name in ("loop_hz", "loop_jitter_p50_us", "loop_jitter_p99_us",
                         "loop_jitter_max_us", "loop_tick_cpu_us", "frame_to_wire_p99_us"):
                out[name] = out[name + "_100hz"]
            cfg = write_config(tmp / "alloc.toml", frames, mcu.link_path,
                               camera={"replay_fps": 500.0},
                               link={"baud": 1000000, "link_timeout_ms": 2000},
                               loop={"rate_hz": 500.0, "status_period_s": 1.0})
            a = _run(["--config", str(cfg), "--max-ticks", str(1000 + 2000 + 10000),
                      "--warmup", "1000"], timeout=240, module="bench.alloc_probe")["alloc"]
            # growth over the second half of the measured ticks (bench/alloc_probe.py alloc_check)
            out["loop_alloc_bytes_per_tick"] = round(a["bytes_per_tick"], 3)
            out["loop_alloc_growth_bytes"] = a["growth_bytes"]
            out["loop_alloc_growth_ticks"] = a["growth_ticks"]
            out["loop_alloc_net_bytes"] = a["net_bytes"] - a["pool_bytes"]
            out["loop_alloc_decoder_pool_bytes"] = a["pool_bytes"]
            out["loop_alloc_peak_bytes"] = a["peak_bytes"]
            out["loop_gc_collections_steady"] = a["gc_collections"]
    return out
