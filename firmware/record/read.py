"""Reading a recording back: metadata, snapshots and frames, with one-line errors (RecordError).

    rec = Recording.open("run.mcap")        # RecordError: not MCAP, damaged, or not finished
    rec.snapshots                           # every tick's snapshot dict, in time order
    for t_ns, msg in rec.frames(): img = decode_frame(msg)

Times are the loop's clock (`t_ns`, `frame_ns` in the snapshots): a message's log time minus the
file's `clock_offset_ns`.
"""
from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np

from firmware.record import schemas
from firmware.record.files import PART, RecordError

MAGIC = b"\x89MCAP0\r\n"


class Recording:
    """A finished recording's metadata and snapshots (frames are read on demand)."""

    def __init__(self, path: Path, meta: dict, snapshots: list[dict], frame_index: list) -> None:
        self.path, self.meta, self.snapshots = path, meta, snapshots
        self._frames = frame_index            # (loop-clock capture ns, raw JSON bytes)

    @classmethod
    def open(cls, path: str | Path) -> "Recording":
        path = Path(path)
        try:
            with open(path, "rb") as fh:
                head = fh.read(len(MAGIC))
                if head != MAGIC:
                    raise RecordError(f"{path}: not an MCAP file")
                fh.seek(-len(MAGIC), 2)
                if fh.read() != MAGIC:
                    raise RecordError(f"{path}: truncated: it ends without the MCAP footer"
                                      f"{_unfinished(path)}")
                fh.seek(0)
                return cls._read(path, fh)
        except OSError as exc:
            raise RecordError(f"{path}: cannot read: {exc.strerror}") from None

    @classmethod
    def _read(cls, path: Path, fh) -> "Recording":
        from mcap.reader import make_reader
        hint = _unfinished(path) if path.name.endswith(PART) else ""
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise RecordError(f"{path}: truncated: no summary{hint}")
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            off = int(meta.get("ains.recording", {}).get("clock_offset_ns", "0"))
            snaps, frames = [], []
            for _, channel, msg in reader.iter_messages(
                    topics=[schemas.TOPIC_SNAPSHOT, schemas.TOPIC_CAMERA]):
                if channel.topic == schemas.TOPIC_SNAPSHOT:
                    snaps.append(json.loads(msg.data))
                else:
                    frames.append((msg.log_time - off, msg.data))
        except RecordError:
            raise
        except Exception as exc:            # the mcap reader's errors, zstd's, JSON's: damage
            raise RecordError(f"{path}: damaged MCAP file ({type(exc).__name__}: "
                              f"{str(exc)[:120]}){hint}") from None
        return cls(path, meta, snaps, frames)

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    def frames(self):
        """(loop-clock capture ns, the CompressedImage JSON bytes) for every recorded frame."""
        return iter(self._frames)

    @property
    def clock_offset_ns(self) -> int:
        return int(self.meta.get("ains.recording", {}).get("clock_offset_ns", "0"))

    def config_files(self) -> list[tuple[str, str]]:
        """The configuration files the vehicle ran with (laid over the defaults), name and text."""
        raw = self.meta.get("ains.recording", {}).get("config_files", "[]")
        return [tuple(x) for x in json.loads(raw)]


def _unfinished(path: Path) -> str:
    if path.name.endswith(PART):
        return (" (an unfinished recording: the next start of the vehicle program in its directory "
                "recovers it)")
    return " (a copy cut short, or a recording whose process died: see docs/recording.md)"


def decode_frame(msg: bytes) -> tuple[np.ndarray, dict]:
    """A CompressedImage message's BGR image and its other fields (RecordError when damaged)."""
    d = json.loads(msg)
    img = cv2.imdecode(np.frombuffer(base64.b64decode(d.pop("data")), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise RecordError(f"a {d.get('format')} frame (tick {d.get('tick')}) cannot be decoded")
    return img, d
