"""The recording's channels: topics, schema names and JSON schemas (docs/recording.md).

Every channel is JSON-encoded (MCAP message encoding "json", schema encoding "jsonschema"). Images
and log lines use Foxglove's well-known schemas, so Foxglove shows them without setup; the snapshot
is one flat JSON object per tick, which Foxglove's Plot panel and PlotJuggler plot by field name.
"""
from __future__ import annotations

import json

from firmware.snapshot import FIELDS

TOPIC_SNAPSHOT = "/vehicle/snapshot"
TOPIC_CAMERA = "/camera/image"
TOPIC_LOG = "/vehicle/log"

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}

# foxglove.CompressedImage (github.com/foxglove/schemas), plus two fields of ours Foxglove ignores
COMPRESSED_IMAGE = {
    "title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image."},
        "data": {"type": "string", "contentEncoding": "base64",
                 "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format: jpeg or png"},
        "tick": {"type": "integer", "description": "AINS: seq of the snapshot of the tick that used it"},
        "why": {"type": "string", "description": "AINS: rate (frame_fps) or event (near a fault or "
                                                 "line-lost event)"},
    },
}

# foxglove.Log: the vehicle state machine's transitions, as lines in Foxglove's Log panel
LOG = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
    },
}

SNAPSHOT = {
    "title": "ains.VehicleSnapshot",
    "description": "One control tick (firmware/snapshot.py FIELDS); null = not a number (NaN)",
    "type": "object",
    "properties": {
        **{name: {"type": ["number", "boolean", "null"]} for name in FIELDS},
        "state_name": {"type": "string"},
        "bands": {"type": "array", "description": "the line's centroid (x, y) per ROI band, bottom first",
                  "items": {"type": "array", "items": {"type": ["number", "null"]}}},
    },
}

# topic -> (schema name, schema); the writer registers them in this order
CHANNELS = {
    TOPIC_SNAPSHOT: SNAPSHOT,
    TOPIC_CAMERA: COMPRESSED_IMAGE,
    TOPIC_LOG: LOG,
}


def schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


def stamp(t_ns: int) -> dict:
    """A Foxglove time from nanoseconds."""
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
