"""Recordings in the simulator: `run --record F.mcap` and `run --camera-replay F.mcap` (docs/recording.md).

--record          the vehicle program records the whole run into F (its own recorder, `[record]
                  file`); afterwards the simulator adds its ground truth as extra channels:
                  `/sim/pose` (foxglove.PoseInFrame, the vehicle reference point on the floor) and
                  `/sim/truth` (position, heading, speed, distance along the course, cross-track error).
--camera-replay   the recording's camera frames replace the renderer (open loop: the loop sees the
                  recorded drive whatever the simulated vehicle does).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from firmware.record import RecordError, schemas
from firmware.record.read import Recording, decode_frame

TOPIC_POSE = "/sim/pose"
TOPIC_TRUTH = "/sim/truth"
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "build" / "sim" / "recordings"

POSE_IN_FRAME = {
    "title": "foxglove.PoseInFrame", "description": "A timestamped pose in a named frame",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {
            "position": {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}},
            "orientation": {"type": "object", "properties": {a: {"type": "number"} for a in "xyzw"}}}},
    },
}
TRUTH = {
    "title": "ains.SimTruth", "description": "The simulator's ground truth (tests/hil_sim)",
    "type": "object",
    "properties": {k: {"type": "number"} for k in
                   ("t_s", "x_m", "y_m", "heading_rad", "speed_m_s", "s_m", "cte_m")},
}


class RecordingError(Exception):
    """A recording the simulator cannot use; one line."""


def record_keys(record: str | None) -> dict:
    """The vehicle program's `[record]` keys for this run: the one file of --record, or (the
    simulator records by default, as the vehicle does) a file per armed period in build/sim/recordings."""
    if record:
        return {"enabled": True, "file": str(Path(record).resolve())}
    return {"enabled": True, "directory": str(DEFAULT_DIR), "max_total_mb": 500.0}


def _open_reader(path: Path):
    """The vehicle's finished recording (checked whole first: RecordingError in one line)."""
    from mcap.reader import make_reader
    try:
        Recording.open(path)
    except RecordError as exc:
        raise RecordingError(str(exc)) from None
    fh = open(path, "rb")
    return fh, make_reader(fh)


def add_ground_truth(path: str | Path, world) -> int:
    """Rewrite the vehicle's recording with the world's samples as `/sim/pose` and `/sim/truth`;
    returns how many samples were added."""
    from mcap.writer import CompressionType, Writer
    path = Path(path)
    fh, reader = _open_reader(path)
    tmp = path.with_name(path.name + ".tmp")
    with fh, open(tmp, "wb") as out:
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        offset = int(meta.get("ains.recording", {}).get("clock_offset_ns", "0"))
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start("", "ains-hil-sim")
        sids, cids = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in cids:
                cids[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                      sids[schema.id], channel.metadata)
            w.add_message(cids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        for name, data in meta.items():
            w.add_metadata(name, data)
        n = _write_truth(w, world, offset)
        w.add_metadata("ains.sim", {"course": world.course.name, "samples": str(n),
                                    "end_reason": str(world.recorder.end_reason)})
        w.finish()
    os.replace(tmp, path)
    return n


def _write_truth(w, world, offset: int) -> int:
    r = world.recorder.series()
    t, x, y = r["t"], r["x"], r["y"]
    if t.size == 0:
        return 0
    heading = np.arctan2(np.gradient(y), np.gradient(x)) if t.size > 1 else np.zeros(1)
    pose_c = w.register_channel(TOPIC_POSE, "json", w.register_schema(
        POSE_IN_FRAME["title"], "jsonschema", schemas.schema_bytes(POSE_IN_FRAME)))
    truth_c = w.register_channel(TOPIC_TRUTH, "json", w.register_schema(
        TRUTH["title"], "jsonschema", schemas.schema_bytes(TRUTH)))
    for i in range(t.size):
        ns = int(round(t[i] * 1e9)) + offset
        h = float(heading[i])
        pose = {"timestamp": schemas.stamp(ns), "frame_id": "floor",
                "pose": {"position": {"x": float(x[i]), "y": float(y[i]), "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(h / 2), "w": math.cos(h / 2)}}}
        truth = {"t_s": float(t[i]), "x_m": float(x[i]), "y_m": float(y[i]), "heading_rad": h,
                 "speed_m_s": float(r["v"][i]), "s_m": float(r["s"][i]), "cte_m": float(r["cte"][i])}
        w.add_message(pose_c, ns, json.dumps(pose).encode(), ns, i)
        w.add_message(truth_c, ns, json.dumps(truth).encode(), ns, i)
    return int(t.size)


class RecordedCamera:
    """Stands in for the renderer (`world.renderer`): the recorded frame for the world's time,
    the recording's first frame at the world's time 0 (open loop)."""

    def __init__(self, path: str | Path, world, camera_cfg) -> None:
        try:
            rec = Recording.open(path)
        except RecordError as exc:
            raise RecordingError(str(exc)) from None
        self.world = world
        self.times = [t for t, _ in rec.frames()]
        self.data = [m for _, m in rec.frames()]
        if not self.data:
            raise RecordingError(f"{path}: no {schemas.TOPIC_CAMERA} frames to replay")
        self.t0 = self.times[0]
        first = decode_frame(self.data[0])[0]
        if first.shape != (camera_cfg.height, camera_cfg.width, 3):
            raise RecordingError(f"{path}: frames are {first.shape[1]}x{first.shape[0]}, the camera "
                                 f"is {camera_cfg.width}x{camera_cfg.height}")
        self._k, self._img = 0, first

    def render(self, x: float, y: float, heading: float, exposure: float = 1.0,
               black: bool = False) -> np.ndarray:
        t = self.t0 + self.world.t_us * 1000
        k = self._k
        while k + 1 < len(self.times) and self.times[k + 1] <= t:
            k += 1
        if k != self._k:
            self._k, self._img = k, decode_frame(self.data[k])[0]
        return self._img
