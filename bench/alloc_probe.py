"""`python -m bench.alloc_probe --config F [--overlay F] --max-ticks N --warmup W`: allocation per tick.

Builds the real vehicle program (firmware/__main__.py `build_vehicle`), runs W ticks, then the rest
of N under tracemalloc, and prints one JSON line `{"alloc": {...}}` on stdout (what stayed
allocated; see `alloc_check`). Lives in bench/, not in the vehicle program: it is a measurement.
bench/loop.py reports its figures; tests/test_loop_alloc.py runs it as a command.
"""
from __future__ import annotations

import argparse
import fnmatch
import gc
import inspect
import json
import linecache
import logging
import sys
import tracemalloc

from firmware import protocol as P
from firmware import vehicle_state as VS
from firmware.__main__ import StartError, build_vehicle, release, start_readers
from firmware.config import ConfigError, load_config
from firmware.logs import setup_logging


def alloc_check(loop, warmup: int, max_ticks: int, other_threads: tuple[str, ...] = ()) -> dict:
    """Run `warmup` ticks, then the rest of `max_ticks` under tracemalloc; what stayed allocated.

    Values the tick keeps (ints and floats in records: timestamps, counters, centroids) are replaced
    every tick; those made before tracing began are untraced, so the first traced ticks look like
    growth. A traced warm-up of up to 2000 ticks (a third of the rest at most) runs first.
    `net_bytes` is the change of live memory (snapshot difference, tracemalloc's own objects
    excluded) over the measured ticks;
    `growth_bytes` the change over their second half only, where the values held at either
    snapshot are the same kinds at the same lines: per-tick allocation shows there, phase noise
    (which value object happens to be alive) mostly cancels. `other_threads`: file patterns of
    code that runs in other threads of the process (the console's), left out of the account
    (tracemalloc traces every thread). `pool_bytes` is the part that went
    into the link decoder's lazily grown Frame pool (bounded by Decoder.POOL, grows when a poll
    meets a bigger burst than ever before, e.g. after a stall).
    """
    loop.run(warmup)
    rest = max(max_ticks - warmup, 3)
    traced_warmup = min(2000, rest // 3)
    measured = rest - traced_warmup                  # so the whole run is max_ticks
    half = measured // 2
    gc_before = loop.gc_collections
    frame_bytes = loop.frame.nbytes
    fnmatch.fnmatch(tracemalloc.__file__, tracemalloc.__file__)   # compile the filter's regex
    tracemalloc.start(TRACE_FRAMES)                              # before tracing: not ours
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__),
              # the recorder's threads allocate (JSON, JPEG, MCAP) by design, beside the tick
              tracemalloc.Filter(False, READER_FILES, all_frames=True)] + [
        tracemalloc.Filter(False, pattern, all_frames=True) for pattern in other_threads]
    tracemalloc.take_snapshot().filter_traces(ignore)            # warms isinstance caches: not ours
    loop.run(traced_warmup)
    events0 = loop.p.events.head
    ticks0 = loop.scheduler.ticks
    snap0 = _snapshot()
    base, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    loop.run(half)
    _, peak1 = tracemalloc.get_traced_memory()         # before a snapshot adds its own memory
    snap_mid = _snapshot()
    ticks_mid = loop.scheduler.ticks
    base_mid, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    loop.run(measured - half)
    _, peak2 = tracemalloc.get_traced_memory()
    snap1 = _snapshot()
    tracemalloc.stop()
    snap0, snap_mid, snap1 = (s.filter_traces(ignore) for s in (snap0, snap_mid, snap1))
    ran = loop.scheduler.ticks - ticks0
    second = loop.scheduler.ticks - ticks_mid
    events = loop.p.events.head - events0
    diff = snap1.compare_to(snap0, "lineno")
    net = sum(st.size_diff for st in diff)
    pool = sum(st.size_diff for st in diff if _in_decoder_pool(st.traceback))
    diff2 = snap1.compare_to(snap_mid, "lineno")
    growth = sum(st.size_diff for st in diff2 if not _in_decoder_pool(st.traceback))
    top = ["%+d B %+d blocks at %s:%d" % (st.size_diff, st.count_diff,
                                          st.traceback[-1].filename.rsplit("/", 2)[-1],
                                          st.traceback[-1].lineno)
           for st in diff[:6] if st.size_diff]
    return {"ticks": ran, "warm": loop.warm, "state": VS.STATE_NAMES[loop.p.sm.state],
            "net_bytes": net, "pool_bytes": pool, "peak_bytes": max(peak1 - base, peak2 - base_mid),
            "growth_bytes": growth, "growth_ticks": second,
            "frame_bytes": frame_bytes, "bytes_per_tick": growth / second if second else 0.0,
            "gc_collections": loop.gc_collections - gc_before, "gc_enabled": gc.isenabled(),
            "frames": loop.frames, "events": events, "top": top}


def _snapshot() -> tracemalloc.Snapshot:
    """A snapshot, filtered only at the end (filtering a reader's many traces takes long enough
    to trip the MCU's command watchdog between two runs), its objects frozen so that they do not
    count towards the loop's GC safe point (they are the probe's, not the loop's)."""
    snap = tracemalloc.take_snapshot()
    gc.freeze()
    return snap


TRACE_FRAMES = 16          # deep enough that a reader thread's allocation shows its own frame
READER_FILES = "*/firmware/record/*"


def _in_decoder_pool(traceback) -> bool:
    """An allocation made growing the link decoder's Frame pool (Frame() and the pool's append)."""
    lines, first = inspect.getsourcelines(P.Frame.__init__)
    src = inspect.getsourcefile(P.Frame)
    for f in traceback:
        if f.filename == src and (first <= f.lineno < first + len(lines)
                                  or "Frame()" in linecache.getline(src, f.lineno)):
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.alloc_probe", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--overlay")
    ap.add_argument("--max-ticks", type=int, required=True, metavar="N")
    ap.add_argument("--warmup", type=int, required=True, metavar="W")
    args = ap.parse_args(argv)
    setup_logging(logging.WARNING)
    try:
        loop = build_vehicle(load_config(args.config, args.overlay))
    except (ConfigError, StartError) as exc:
        print(f"alloc_probe: {exc}", file=sys.stderr)
        return 1
    recorder = start_readers(loop.cfg, loop)         # as `python -m firmware` runs (if enabled)
    try:
        rep = alloc_check(loop, args.warmup, args.max_ticks)
        rep["recording"] = recorder is not None
        print(json.dumps({"alloc": rep}), flush=True)
    finally:
        release(loop, "max ticks")
        if recorder is not None:
            recorder.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
