"""The recorder's files on their own (firmware/record): a SIGKILLed recording stays readable up to its
last chunk and the next start recovers it; the directory's size cap deletes the oldest first; the
free-space floor stops recording with a warning; queue drops are counted into the file.

The recorder reads taps that a small feeder fills the way the loop's tick does (tests/hil_sim runs
the whole vehicle program: tests/test_record_hil.py)."""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Message
from mcap.stream_reader import StreamReader

from firmware import vehicle_state as VS
from firmware.__main__ import taps
from firmware.config import load_config
from firmware.record import Recorder, schemas
from firmware.record.files import recordings
from firmware.record.read import Recording
from firmware.snapshot import VehicleSnapshot
from tests.support import REPO, wait_until

RATE_HZ = 50


def record_config(tmp_path: Path, **record):
    """A small camera (160x120) and `[record]` keys for this test."""
    keys = {"directory": str(tmp_path / "rec"), "event_window_s": 0.2, "chunk_kib": 16, **record}
    lines = ["[camera]", "width = 160", "height = 120", "fps = 50", "[vision]", "roi = [0, 0, 160, 120]",
             "[loop]", f"rate_hz = {RATE_HZ}.0", "[record]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in keys.items()]
    path = tmp_path / "record.toml"
    path.write_text("\n".join(lines) + "\n")
    return load_config(path)


class Feeder:
    """Fills the taps as the loop's tick does: a snapshot per tick, a (noise) frame per tick."""

    def __init__(self, cfg) -> None:
        t = taps(cfg)
        self.frame_tap, self.snapshot_tap = t["frame_tap"], t["snapshot_tap"]
        self.snap = VehicleSnapshot(cfg.vision.bands)
        self.rng = np.random.default_rng(7)
        self.img = np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8)
        self.seq = 0

    def ticks(self, n: int, state: int) -> None:
        s = self.snap
        for _ in range(n):
            self.seq += 1
            t = self.seq * (1_000_000_000 // RATE_HZ)
            self.img[:] = self.rng.integers(0, 256, self.img.shape, np.uint8)   # incompressible
            self.frame_tap.offer(self.img, t, self.seq)
            s.seq, s.t_ns, s.ticks, s.state = self.seq, t, self.seq, state
            s.armed, s.new_frame, s.frame_ns = state in VS.ARMED_STATES, True, t
            self.snapshot_tap.push(s)
            time.sleep(1.0 / RATE_HZ)            # the loop's pace: the recorder polls at 50 Hz


def test_size_cap_deletes_the_oldest_recordings_first(tmp_path):
    cfg = record_config(tmp_path, max_total_mb=1.0, min_free_mb=0.0, frame_fps=50.0)
    feed = Feeder(cfg)
    rec = Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
    for _ in range(5):                           # five armed periods of ~0.4 MB each
        feed.ticks(25, VS.FOLLOWING)
        feed.ticks(15, VS.READY)                 # disarmed past the 0.2 s window: the file closes
    rec.stop()
    assert len(rec.files) >= 5, rec.files        # each period (and piece) was finished
    left = [p for p in recordings(tmp_path / "rec")]
    total = sum(p.stat().st_size for p in left)
    assert total <= 1.0e6 + 16 * 1024, (total, left)          # the cap, within one chunk
    assert len(left) < len(rec.files)                         # some were deleted...
    assert left == rec.files[-len(left):]                     # ...the oldest ones
    for p in left:
        assert Recording.open(p).snapshots                     # what is left opens whole


def test_a_long_wait_disarmed_is_neither_recorded_nor_counted_as_drops(tmp_path):
    cfg = record_config(tmp_path, frame_fps=10.0)
    feed = Feeder(cfg)
    rec = Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
    feed.ticks(150, VS.READY)                    # 3 s: more than the frame tap holds
    feed.ticks(25, VS.FOLLOWING)
    rec.stop()
    (path,) = rec.files
    r = Recording.open(path)
    st = {k: int(v) for k, v in r.meta["ains.statistics"].items()}
    assert st["frames_dropped_tap"] == st["snapshots_dropped_tap"] == 0, st
    assert [s["seq"] for s in r.snapshots] == list(range(151, 176))
    first = min(t for t, _ in r.frames())
    assert first >= (151 - 0.2 * RATE_HZ) * (1_000_000_000 // RATE_HZ)   # at most the window before


def test_free_space_floor_stops_recording_with_a_warning(tmp_path, caplog, monkeypatch):
    import firmware.record.recorder as R
    free = iter([1000.0] + [10.0] * 1000)                      # MB: enough at the start, then not
    monkeypatch.setattr(R, "free_mb", lambda d: next(free))
    cfg = record_config(tmp_path, min_free_mb=100.0, frame_fps=50.0)
    feed = Feeder(cfg)
    with caplog.at_level(logging.WARNING, logger="ains"):
        rec = Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
        feed.ticks(40, VS.FOLLOWING)
        wait_until(lambda: rec.stopped_why, 10.0, "the recorder to notice the free-space floor")
        feed.ticks(10, VS.FOLLOWING)
        rec.stop()
    assert "below [record] min_free_mb = 100" in rec.stopped_why
    assert any("record: stopped: free space" in r.getMessage() for r in caplog.records)
    (path,) = rec.files                          # the file open at the floor was finished
    r = Recording.open(path)
    assert 0 < len(r.snapshots) < 50
    assert "ains.statistics" in r.meta


def test_below_the_floor_at_the_start_nothing_is_written(tmp_path, caplog):
    cfg = record_config(tmp_path, min_free_mb=1e7)        # 10 TB free: not on this machine
    feed = Feeder(cfg)
    with caplog.at_level(logging.WARNING, logger="ains"):
        rec = Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
        feed.ticks(10, VS.FOLLOWING)
        rec.stop()
    assert rec.files == [] and recordings(tmp_path / "rec") == []
    assert [r for r in caplog.records if "min_free_mb" in r.getMessage()]


def test_a_full_queue_drops_and_counts_into_the_file(tmp_path, monkeypatch):
    import firmware.record.recorder as R
    slow_add = R.McapFile.add

    def stalled(self, topic, t, data):           # a disk that stalls: 20 ms per message
        time.sleep(0.02)
        return slow_add(self, topic, t, data)

    monkeypatch.setattr(R.McapFile, "add", stalled)
    cfg = record_config(tmp_path, queue_messages=8, frame_fps=50.0)
    feed = Feeder(cfg)
    rec = Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
    feed.ticks(60, VS.FOLLOWING)
    rec.stop()
    (path,) = rec.files
    r = Recording.open(path)
    st = {k: int(v) for k, v in r.meta["ains.statistics"].items()}
    assert st["snapshots_dropped_queue"] + st["frames_dropped_queue"] > 0, st
    assert st["snapshots"] == len(r.snapshots)                 # counted = written
    assert st["snapshots"] + st["snapshots_dropped_queue"] + st["snapshots_dropped_tap"] == 60, st
    assert st["frames"] == r.n_frames


KILL_SCRIPT = """
import sys, time
from pathlib import Path
sys.path.insert(0, %(repo)r)
from tests.test_record import Feeder, record_config
from firmware import vehicle_state as VS
from firmware.record import Recorder
cfg = record_config(Path(%(tmp)r), frame_fps=50.0, min_free_mb=0.0)
feed = Feeder(cfg)
Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
print("recording", flush=True)
feed.ticks(100000, VS.FOLLOWING)
"""


def test_sigkill_leaves_a_file_readable_to_its_last_chunk_and_the_next_start_recovers_it(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT % {"repo": str(REPO), "tmp": str(tmp_path)}],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        def part_size() -> int:
            parts = [p for p in recordings(tmp_path / "rec") if p.name.endswith(".part")]
            return parts[0].stat().st_size if parts else 0
        wait_until(lambda: part_size() > 200_000 or proc.poll() is not None, 25.0,
                   "the recording to grow past a dozen chunks")
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    (part,) = recordings(tmp_path / "rec")
    assert part.name.endswith(".mcap.part")
    seqs, err = [], None
    try:                                     # read it as it is: records until the torn chunk
        for r in StreamReader(open(part, "rb"), emit_chunks=False).records:
            if isinstance(r, Message) and r.channel_id == 1:
                seqs.append(json.loads(r.data)["seq"])
    except Exception as exc:                 # noqa: BLE001 (the torn end, whatever it raises)
        err = exc
    assert err is not None                   # it was killed: no footer
    assert len(seqs) >= 20 and seqs == list(range(1, len(seqs) + 1)), seqs[:5]
    cfg = record_config(tmp_path)
    feed = Feeder(cfg)
    Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start().stop()   # the next start
    (fixed,) = recordings(tmp_path / "rec")
    assert fixed.name == part.name[:-len(".part")]
    r = Recording.open(fixed)
    assert [s["seq"] for s in r.snapshots] == seqs
    rec_meta = r.meta["ains.recovered"]
    assert rec_meta["from"] == part.name and int(rec_meta["messages"]) >= len(seqs)
    assert "ains.recording" in r.meta                           # its own metadata came along
    assert os.path.exists(fixed) and not part.exists()


def test_channels_use_foxglove_schemas(tmp_path):
    cfg = record_config(tmp_path, frame_fps=10.0)
    feed = Feeder(cfg)
    rec = Recorder(cfg, feed.frame_tap, feed.snapshot_tap).start()
    feed.ticks(20, VS.FOLLOWING)
    feed.ticks(2, VS.LINE_LOST)
    rec.stop()
    from mcap.reader import make_reader
    with open(rec.files[0], "rb") as fh:
        summ = make_reader(fh).get_summary()
    by_topic = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
    assert by_topic == {schemas.TOPIC_SNAPSHOT: "ains.VehicleSnapshot",
                        schemas.TOPIC_CAMERA: "foxglove.CompressedImage",
                        schemas.TOPIC_LOG: "foxglove.Log"}
    assert all(c.message_encoding == "json" for c in summ.channels.values())
    r = Recording.open(rec.files[0])
    whys = [json.loads(m)["why"] for _, m in r.frames()]
    assert whys.count("event") >= 10                            # every frame 0.2 s before the loss
    assert whys.count("rate") == 2                              # 10 fps until the window: 20, 120 ms
