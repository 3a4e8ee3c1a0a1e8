"""The run recorder (MCAP files for Foxglove, PlotJuggler and `python -m firmware.replay`).

    recorder = start_recorder(cfg, parts)    # None when [record] enabled = false
    ...                                      # the loop runs; the recorder reads parts' taps
    recorder.stop()                          # finishes the open file

See recorder.py for the threads, files.py for the files, schemas.py for the channels and
docs/recording.md for what a user sees.
"""
from __future__ import annotations

from firmware.record.files import RecordError
from firmware.record.recorder import Recorder, tap_slots

__all__ = ["RecordError", "Recorder", "start_recorder", "tap_slots"]


def start_recorder(cfg, parts) -> Recorder | None:
    """Start recording from the taps the composition root put into `parts` (RecordError: one line)."""
    if not cfg.record.enabled or parts.snapshot_tap is None:
        return None
    return Recorder(cfg, parts.frame_tap, parts.snapshot_tap).start()
