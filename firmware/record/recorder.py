"""The run recorder: every tick's snapshot and the camera frames into MCAP files, off the control thread.

Two threads, neither of which the loop ever waits for (it only copies into the taps, firmware/taps.py):

  collector  reads the taps every POLL_S, opens and closes recording periods (one per armed period,
             or the whole run into `[record] file`), turns each tick's snapshot into JSON, picks the
             frames to keep (`frame_fps`, plus every frame within `event_window_s` of a fault or
             line-lost event; a frame is decided once the window after it has been seen), encodes
             them (JPEG/PNG) and puts messages into a bounded queue: a message that finds it full
             is dropped and counted, as is anything a tap overwrote before it was read;
  writer     drains the queue into the open file (files.py), keeps the directory under its size
             cap (oldest first), stops with a warning below the free-space floor, and writes the
             drop counts into each file's `ains.statistics` metadata when it closes.
"""
from __future__ import annotations

import base64
import dataclasses
import json
import logging
import queue
import threading
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from firmware import vehicle_state as VS
from firmware.record import schemas
from firmware.record.files import (PART, McapFile, RecordError, build_id, file_name, free_mb, prune,
                                   recordings, recover, unused)
from firmware.snapshot import VehicleSnapshot

log = logging.getLogger("ains")

POLL_S = 0.02                # the collector's period; the taps hold more than a second
YIELD_S = 0.0002             # the pause after every item (both threads): ~2000 items/s at most
STOP_TIMEOUT_S = 10.0        # stop(): how long to wait for the writer to finish the file
TAP_SLACK_S = 1.0            # how far the collector may fall behind before the frame tap overwrites
SNAPSHOT_SLACK_S = 0.25      # ...and the snapshot tap (it reads every POLL_S; its records hold ints
                             # alive, so a bigger ring only adds memory noise to the alloc probe)
_EVENT_STATES = (VS.FAULT, VS.LINE_LOST)
_LOG_LEVEL = {VS.FAULT: 4, VS.LINE_LOST: 3}


def _yield() -> None:
    """Let the loop's thread have the GIL if it waits for it: our work comes in small items, and
    between two we sleep (a bare release would be taken back before the woken loop thread runs,
    and it would wait the interpreter's 5 ms switch interval per acquisition while we are busy)."""
    time.sleep(YIELD_S)


def tap_slots(cfg) -> tuple[int, int]:
    """(frame slots, snapshot slots) the recorder needs in the taps: the event window plus slack."""
    r = cfg.record
    frames = int(cfg.camera.fps * (r.event_window_s + TAP_SLACK_S)) + 4
    ticks = max(32, int(cfg.control_rate_hz * SNAPSHOT_SLACK_S) + 16)
    return frames, ticks


@dataclasses.dataclass
class Counts:
    """One file's figures, written into its `ains.statistics` metadata."""
    snapshots: int = 0                   # put into the writer's queue
    frames: int = 0
    event_frames: int = 0
    snapshots_dropped_tap: int = 0       # overwritten in the tap before the collector read them
    frames_dropped_tap: int = 0
    snapshots_dropped_queue: int = 0     # the writer's queue was full
    frames_dropped_queue: int = 0
    log_dropped_queue: int = 0
    events: int = 0

    def dropped(self) -> int:
        return (self.snapshots_dropped_tap + self.frames_dropped_tap + self.snapshots_dropped_queue
                + self.frames_dropped_queue + self.log_dropped_queue)


class Recorder:
    """Records from the taps into `[record] directory` (or `file`); start() / stop()."""

    def __init__(self, cfg, frame_tap, snapshot_tap) -> None:
        self.cfg, self.r = cfg, cfg.record
        self.frame_tap, self.snap_tap = frame_tap, snapshot_tap
        self.fixed = Path(self.r.file) if self.r.file else None
        self.directory = self.fixed.parent if self.fixed else Path(self.r.directory)
        self.queue: queue.Queue = queue.Queue(self.r.queue_messages)
        self.counts = Counts()
        self.total = Counts()                        # every file of this run
        self.files: list[Path] = []                  # finished this run
        self.stopped_why = ""                         # the writer gave up (free space, an I/O error)
        self._stop = threading.Event()
        self._snap = VehicleSnapshot(cfg.vision.bands)
        self._img = np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8)
        self._snap_next = self._frame_next = 0
        self._open = False
        self._offset_ns = 0                           # wall-clock ns - loop-clock ns, per file
        self._last_t = 0
        self._disarmed_at = -1
        self._next_rate_ns = 0
        self._period_ns = int(1e9 / self.r.frame_fps) if self.r.frame_fps > 0 else 0
        self._window_ns = int(self.r.event_window_s * 1e9)
        self._events: deque[int] = deque()
        self._state = -1
        self._build = ""
        self._static_meta: dict = {}
        fmt = self.r.frame_format
        self._ext, self._params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, self.r.jpeg_quality]) \
            if fmt == "jpeg" else (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])
        self._collector = threading.Thread(target=self._collect, name="ains-record", daemon=True)
        self._writer = threading.Thread(target=self._write, name="ains-record-writer", daemon=True)
        self.writer_cpu_ns = self.collector_cpu_ns = 0

    # ---- lifecycle ------------------------------------------------------------------------------

    def start(self) -> "Recorder":
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordError(f"[record] directory: cannot create {self.directory}: "
                              f"{exc.strerror}") from exc
        self._build = build_id()
        self._static_meta = self._meta()              # once, before the loop runs: ~2 ms of GIL
        self._writer.start()
        self._collector.start()
        return self

    def stop(self) -> None:
        """Record what the taps still hold, finish the file; safe twice."""
        self._stop.set()
        if self._collector.is_alive():
            self._collector.join(STOP_TIMEOUT_S)
        if self._writer.is_alive():
            self._writer.join(STOP_TIMEOUT_S)

    # ---- the collector thread -------------------------------------------------------------------

    def _collect(self) -> None:
        t_cpu = time.thread_time_ns()
        try:
            while not self._stop.is_set():
                if not self._drain():
                    time.sleep(POLL_S)
                self.collector_cpu_ns = time.thread_time_ns() - t_cpu
            self._drain()
            if self._open:
                self._frames(1 << 62)
                self._close()
        finally:
            self._put(("stop",), control=True)
            self.collector_cpu_ns = time.thread_time_ns() - t_cpu

    def _drain(self) -> int:
        """Handle every snapshot the tap holds that we have not; returns how many."""
        tap, snap = self.snap_tap, self._snap
        n = 0
        while self._snap_next < tap.head:
            i = self._snap_next
            self._snap_next += 1
            if not tap.read(i, snap):
                if self._open:
                    self.counts.snapshots_dropped_tap += 1
                continue
            n += 1
            self._tick(snap)
            _yield()
        return n

    def _tick(self, s: VehicleSnapshot) -> None:
        if self.stopped_why:             # the writer gave up (free space): no more encoding
            return
        t = s.t_ns
        self._last_t = t
        active = s.armed or s.state == VS.ARMING        # an armed period begins with the request
        if not self._open:
            if self.fixed is not None or active:
                self._begin(s)
            else:
                self._state = s.state
                self._frames(t - self._window_ns)       # decided, not kept: no period is open
                return
        if s.state != self._state:
            self._transition(s)
        if self._put(("msg", schemas.TOPIC_SNAPSHOT, t + self._offset_ns, self._snapshot_json(s))):
            self.counts.snapshots += 1
        self._frames(t - self._window_ns)
        if self.fixed is None:
            if active:
                self._disarmed_at = -1
            elif self._disarmed_at < 0:
                self._disarmed_at = t
            elif t - self._disarmed_at >= self._window_ns:   # the window after the stop is in
                self._frames(t)
                self._close()

    def _transition(self, s: VehicleSnapshot) -> None:
        old, new = self._state, s.state
        self._state = new
        if new in _EVENT_STATES and old >= 0:
            self._events.append(s.t_ns)
            self.counts.events += 1
        if old < 0:
            return
        why = VS.STATE_NAMES[new]
        if s.causes:
            why += " (" + ", ".join(VS.cause_names(s.causes)) + ")"
        msg = {"timestamp": schemas.stamp(s.t_ns + self._offset_ns), "level": _LOG_LEVEL.get(new, 2),
               "message": "state %s -> %s" % (VS.STATE_NAMES[old], why), "name": "ains",
               "file": "", "line": 0}
        self._put(("msg", schemas.TOPIC_LOG, s.t_ns + self._offset_ns, json.dumps(msg).encode()))

    def _snapshot_json(self, s: VehicleSnapshot) -> bytes:
        d = s.as_dict()
        d["state_name"] = VS.STATE_NAMES[s.state]
        return json.dumps(d, separators=(",", ":")).encode()

    def _frames(self, until_ns: int) -> None:
        """Decide every frame captured up to `until_ns` (its window after has been seen)."""
        tap = self.frame_tap
        if tap is None:
            return
        lost = tap.head - tap.size + 1 - self._frame_next
        if lost > 0:                              # overwritten before they were decided
            self._frame_next += lost
            if self._open:
                self.counts.frames_dropped_tap += lost
        while self._frame_next < tap.head:
            i = self._frame_next
            t = tap.time_of(i)
            if t > until_ns:
                return
            self._frame_next += 1
            why = self._why(t)
            if why and self._open:
                tick = tap.tick_of(i)
                if not tap.read(i, self._img):
                    self.counts.frames_dropped_tap += 1
                    continue
                self._frame(self._img, t, tick, why)
                _yield()

    def _why(self, t: int) -> str:
        ev, w = self._events, self._window_ns
        while ev and ev[0] + w < t:
            ev.popleft()
        if ev and ev[0] - w <= t:
            return "event"
        if self._period_ns and t >= self._next_rate_ns:
            nxt = self._next_rate_ns + self._period_ns       # keep the rate...
            if self._next_rate_ns < 0 or nxt <= t:          # ...or start it here, a little early
                nxt = t + self._period_ns - self._period_ns // 10   # so 99.999 ms counts as 100
            self._next_rate_ns = nxt
            return "rate"
        return ""

    def _frame(self, img: np.ndarray, t: int, tick: int, why: str) -> None:
        ok, buf = cv2.imencode(self._ext, img, self._params)
        if not ok:
            return
        wall = t + self._offset_ns
        head = ('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"camera","format":"%s","tick":%d,'
                '"why":"%s","data":"' % (wall // 1_000_000_000, wall % 1_000_000_000,
                                         self.r.frame_format, tick, why)).encode()
        data = head + base64.b64encode(buf) + b'"}'
        if self._put(("msg", schemas.TOPIC_CAMERA, wall, data)):
            self.counts.frames += 1
            if why == "event":
                self.counts.event_frames += 1

    def _begin(self, s: VehicleSnapshot) -> None:
        self._open = True
        self._disarmed_at = -1
        self.counts = Counts()
        self._offset_ns = time.time_ns() - s.t_ns
        self._next_rate_ns = -1
        meta = {**self._static_meta, "clock_offset_ns": str(self._offset_ns)}
        self._put(("open", self._offset_ns, meta), control=True)

    def _close(self) -> None:
        self._open = False
        c = self.counts
        for f in dataclasses.fields(Counts):
            setattr(self.total, f.name, getattr(self.total, f.name) + getattr(c, f.name))
        self._put(("close", {k: str(v) for k, v in dataclasses.asdict(c).items()}), control=True)

    def _meta(self) -> dict:
        cfg = self.cfg
        files = []
        for src in cfg.sources[1:]:
            try:
                files.append([src, Path(src).read_text()])
            except OSError:
                files.append([src, ""])
        return {"build": self._build, "clock": cfg.loop.clock,
                "control_rate_hz": repr(cfg.control_rate_hz), "camera_fps": str(cfg.camera.fps),
                "frame_fps": repr(self.r.frame_fps), "frame_format": self.r.frame_format,
                "event_window_s": repr(self.r.event_window_s),
                "config_files": json.dumps(files),
                "config": json.dumps(dataclasses.asdict(cfg), default=str)}

    def _put(self, item: tuple, control: bool = False) -> bool:
        if control:                  # opens and closes must arrive; the collector may wait here
            while True:
                try:
                    self.queue.put(item, timeout=1.0)
                    return True
                except queue.Full:
                    if not self._writer.is_alive():
                        return False
        try:
            self.queue.put_nowait(item)
            return True
        except queue.Full:
            if item[1] == schemas.TOPIC_CAMERA:
                self.counts.frames_dropped_queue += 1
            elif item[1] == schemas.TOPIC_SNAPSHOT:
                self.counts.snapshots_dropped_queue += 1
            else:
                self.counts.log_dropped_queue += 1
            return False

    # ---- the writer thread ----------------------------------------------------------------------

    def _write(self) -> None:
        t_cpu = time.thread_time_ns()
        self._recover()
        f: McapFile | None = None
        period = 0
        while True:
            item = self.queue.get()
            kind = item[0]
            try:
                if kind == "msg":
                    if f is not None and f.add(item[1], item[2], item[3]):
                        f = self._caps(f, period)       # a chunk went to the disk
                    _yield()
                elif kind == "open":
                    period += 1
                    f = self._open_file(item[1], item[2], period, 1)
                elif kind == "close":
                    if f is not None:
                        f.metadata("ains.statistics", item[1])
                        self._finish(f)
                    f = None
                else:
                    if f is not None:
                        self._finish(f)
                    break
            except (OSError, RecordError) as exc:
                self._give_up(f, f"cannot write: {exc}")
                f = None
            finally:
                self.writer_cpu_ns = time.thread_time_ns() - t_cpu
        self.writer_cpu_ns = time.thread_time_ns() - t_cpu

    def _recover(self) -> None:
        for part in recordings(self.directory):
            if not part.name.endswith(".part"):
                continue
            out = None
            if self.fixed is not None and part.name == self.fixed.name + PART:
                # the fixed file is about to be written again: keep the killed run beside it
                out = self.fixed.with_name(self.fixed.stem + "-recovered" + self.fixed.suffix)
            try:
                out, kept, why = recover(part, self.r.chunk_kib * 1024, out)
            except (OSError, RecordError) as exc:
                log.warning("record: %s: cannot recover: %s", part, exc)
                continue
            if out is None:
                log.warning("record: %s: killed before its first chunk; nothing readable (kept as "
                            ".unreadable)", part)
            else:
                log.warning("record: %s: recovered %d messages from a killed recording into %s "
                            "(stopped at: %s)", part, kept, out.name, why)

    def _open_file(self, offset_ns: int, meta: dict, period: int, piece: int) -> McapFile | None:
        if self.stopped_why:
            return None
        if not self._space_ok():
            return None
        if self.fixed is not None:
            path = self.fixed if piece == 1 else self.fixed.with_name(
                f"{self.fixed.stem}-{piece}{self.fixed.suffix}")
        else:
            name = file_name(offset_ns + self._last_t, self._build)
            path = self.directory / name
            if piece > 1:
                path = path.with_name(f"{path.stem}-part{piece}{path.suffix}")
            path = unused(path)
        f = McapFile(path, self.r.chunk_kib * 1024, piece, meta)
        f.metadata("ains.recording", {**meta, "piece": str(piece)})
        log.info("record: recording to %s", path)
        return f

    def _finish(self, f: McapFile) -> None:
        path = f.finish()
        self.files.append(path)
        log.info("record: finished %s (%d messages, %.1f MB)", path, f.messages, path.stat().st_size / 1e6)

    def _caps(self, f: McapFile, period: int) -> McapFile | None:
        """Free space and the size cap, checked as chunks reach the disk."""
        if not self._space_ok():
            self._give_up(f, "")
            return None
        cap = int(self.r.max_total_mb * 1e6)
        gone = prune(self.directory, cap, f.path, f.size) if self.fixed is None else []
        for p in gone:
            log.info("record: deleted %s ([record] max_total_mb = %g)", p.name, self.r.max_total_mb)
        total = f.size + sum(p.stat().st_size for p in recordings(self.directory)
                             if p.name.endswith(".mcap") and p != f.path) if self.fixed is None \
            else f.size
        if total <= cap:
            return f
        # this file alone is at the cap: finish it and go on in a new piece (the next check
        # deletes this one first), or, with a fixed file, stop
        f.metadata("ains.statistics", {k: str(v) for k, v in dataclasses.asdict(self.counts).items()})
        self._finish(f)
        if self.fixed is not None:
            self._give_up(None, "the file reached [record] max_total_mb = %g" % self.r.max_total_mb)
            return None
        return self._open_file(int(f.meta["clock_offset_ns"]), f.meta, period, f.piece + 1)

    def _space_ok(self) -> bool:
        free = free_mb(self.directory)
        if free >= self.r.min_free_mb:
            return True
        self._give_up(None, "free space %.0f MB on %s is below [record] min_free_mb = %g"
                      % (free, self.directory, self.r.min_free_mb))
        return False

    def _give_up(self, f: McapFile | None, why: str) -> None:
        if f is not None:
            try:
                f.metadata("ains.statistics",
                           {k: str(v) for k, v in dataclasses.asdict(self.counts).items()})
                self._finish(f)
            except (OSError, RecordError) as exc:
                log.warning("record: %s: cannot finish: %s", f.part, exc)
        if why and not self.stopped_why:
            self.stopped_why = why
            log.warning("record: stopped: %s", why)
