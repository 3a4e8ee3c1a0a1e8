"""Recording files: names, one open MCAP file, the directory's size cap and recovery of killed files.

A file is written as `NAME.mcap.part` and renamed to `NAME.mcap` when it is finished (summary and
footer written), so a `.part` file is one whose process died. MCAP chunks reach the disk whole (the
file is flushed to the OS after every chunk, fdatasync at most once a second), so a
killed file reads up to its last completed chunk; `recover()` rewrites it as a finished file with
an `ains.recovered` metadata record, the next time a recorder starts in that directory.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path

from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from firmware.record import schemas

PART = ".part"
SYNC_EVERY_NS = 1_000_000_000
PROFILE = ""                                 # no ROS profile: plain JSON channels
LIBRARY = "ains-recorder"


class RecordError(Exception):
    """A recording cannot be written or read; one line naming the file."""


def build_id() -> str:
    """The vehicle program's version and git commit (when it runs from a checkout), e.g. 0.1.0-gd42f6f6."""
    try:
        from importlib.metadata import version
        ver = version("ains")
    except Exception:                        # not installed as a package: the source tree's
        ver = "0"
    repo = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=2.0)
        if out.returncode == 0 and out.stdout.strip():
            return f"{ver}-g{out.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return ver


def file_name(wall_ns: int, build: str) -> str:
    """`YYYYmmddTHHMMSSZ_BUILD.mcap` (UTC): sorts by time, says which program wrote it."""
    t = datetime.fromtimestamp(wall_ns / 1e9, timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{t}_{re.sub(r'[^A-Za-z0-9.+-]', '_', build)}.mcap"


def unused(path: Path) -> Path:
    """`path`, or `stem-2.mcap`, `stem-3.mcap`... when it (or its .part) exists."""
    n, cand = 1, path
    while cand.exists() or cand.with_name(cand.name + PART).exists():
        n += 1
        cand = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return cand


def recordings(directory: Path) -> list[Path]:
    """The directory's recordings (finished and unfinished), oldest first."""
    try:
        found = [p for p in directory.iterdir()
                 if p.is_file() and (p.name.endswith(".mcap") or p.name.endswith(".mcap" + PART))]
    except FileNotFoundError:
        return []
    return sorted(found, key=lambda p: (p.stat().st_mtime_ns, p.name))


def free_mb(directory: Path) -> float:
    return shutil.disk_usage(directory).free / 1e6


class McapFile:
    """One recording being written: `NAME.mcap.part` until `finish()` renames it `NAME.mcap`."""

    def __init__(self, path: Path, chunk_bytes: int, piece: int = 1, meta: dict | None = None) -> None:
        self.path, self.piece, self.meta = path, piece, meta or {}
        self.part = path.with_name(path.name + PART)
        try:
            self.fh = open(self.part, "wb")
        except OSError as exc:
            raise RecordError(f"{self.part}: cannot create: {exc.strerror}") from exc
        self.writer = Writer(self.fh, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self.writer.start(PROFILE, LIBRARY)
        self.channels: dict[str, int] = {}
        for topic, schema in schemas.CHANNELS.items():
            self.add_channel(topic, schema)
        self.written = self.fh.tell()
        self.synced_ns = time.monotonic_ns()
        self.messages = 0

    def add_channel(self, topic: str, schema: dict) -> int:
        sid = self.writer.register_schema(schema["title"], "jsonschema", schemas.schema_bytes(schema))
        cid = self.writer.register_channel(topic, "json", sid)
        self.channels[topic] = cid
        return cid

    def add(self, topic: str, log_time: int, data: bytes) -> bool:
        """Add one message; True when a chunk went to the disk with it (the caller checks the caps)."""
        self.writer.add_message(self.channels[topic], log_time, data, log_time, self.messages)
        self.messages += 1
        pos = self.fh.tell()
        if pos == self.written:
            return False
        self.written = pos
        self.fh.flush()                              # the chunk goes to the OS whole
        now = time.monotonic_ns()
        if now - self.synced_ns >= SYNC_EVERY_NS:     # a power cut loses at most about a second
            os.fdatasync(self.fh.fileno())
            self.synced_ns = now
        return True

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    @property
    def size(self) -> int:
        return self.written

    def finish(self) -> Path:
        """Write the summary and footer, close, and rename `.part` away; safe twice."""
        if self.fh.closed:
            return self.path
        try:
            self.writer.finish()
            self.fh.flush()
            os.fdatasync(self.fh.fileno())
        finally:
            self.fh.close()
        os.replace(self.part, self.path)
        return self.path


def recover(part: Path, chunk_bytes: int = 256 * 1024,
            out: Path | None = None) -> tuple[Path | None, int, str]:
    """Rewrite a killed recording (`NAME.mcap.part`) as a finished `NAME.mcap` holding every whole
    record up to where it broke, with metadata `ains.recovered`; the `.part` is removed.
    `out` names the new file instead. Returns (the new file or None when nothing was readable,
    messages kept, why it stopped)."""
    out = out or part.with_name(part.name[:-len(PART)])
    if out.exists():
        out = unused(out)
    kept, why = 0, "end of file"
    records: list = []
    try:
        with open(part, "rb") as fh:
            try:
                for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                    records.append(rec)
            except Exception as exc:        # any damage ends the readable part; say which
                why = f"{type(exc).__name__}: {exc}"[:200]
    except OSError as exc:
        raise RecordError(f"{part}: cannot read: {exc.strerror}") from exc
    if not any(isinstance(r, Message) for r in records):
        bad = part.with_name(part.name[:-len(PART)] + ".unreadable")
        os.replace(part, bad)
        return None, 0, why
    w_fh = open(out.with_name(out.name + PART), "wb")
    w = Writer(w_fh, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
    w.start(PROFILE, LIBRARY)
    sids: dict[int, int] = {}
    cids: dict[int, int] = {}
    for r in records:
        if isinstance(r, Schema):
            sids[r.id] = w.register_schema(r.name, r.encoding, r.data)
        elif isinstance(r, Channel) and r.schema_id in sids:
            cids[r.id] = w.register_channel(r.topic, r.message_encoding, sids[r.schema_id],
                                            r.metadata)
        elif isinstance(r, Message) and r.channel_id in cids:
            w.add_message(cids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
            kept += 1
        elif isinstance(r, Metadata):
            w.add_metadata(r.name, r.metadata)
    w.add_metadata("ains.recovered", {"from": part.name, "messages": str(kept), "stopped_at": why})
    w.finish()
    w_fh.close()
    os.replace(out.with_name(out.name + PART), out)
    os.unlink(part)
    return out, kept, why


def prune(directory: Path, cap_bytes: int, keep: Path | None, extra_bytes: int = 0) -> list[Path]:
    """Delete the oldest finished recordings until the directory's total (plus `extra_bytes`, the
    open file) fits `cap_bytes`; never `keep` (the file being written). Returns what was deleted."""
    files = [p for p in recordings(directory) if p.name.endswith(".mcap") and p != keep]
    total = sum(p.stat().st_size for p in files) + extra_bytes
    gone = []
    for p in files:
        if total <= cap_bytes:
            break
        size = p.stat().st_size
        try:
            p.unlink()
        except FileNotFoundError:
            pass
        total -= size
        gone.append(p)
    return gone
