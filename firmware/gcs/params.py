"""The MAVLink parameter table: 16-character ids ↔ tunable config keys, validated and persisted.

A PARAM_SET is checked exactly as a restart would check it (firmware/tuning.py, the path the browser
console uses too): what the loader refuses is refused (with its message), what it accepts is saved
atomically to the param file and handed to the loop. So a value that is live is also one the next
boot accepts.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware.config import Config
from firmware.tuning import Tuner, TuningError, get_key

from .errors import GcsError


@dataclass(frozen=True)
class ParamDef:
    pid: str            # MAVLink param_id (≤ 16 characters)
    key: str            # dotted config key; {track} = the tracked colour profile
    index: int | None   # element of a [lo, hi] pair, or None for a scalar
    integer: bool       # the config key is an integer (the value must be whole)


def _p(pid: str, key: str, index: int | None = None, integer: bool = False) -> ParamDef:
    assert len(pid) <= 16, pid
    return ParamDef(pid, key, index, integer)


TRACK = "vision.colors.{track}"
PARAMS: tuple[ParamDef, ...] = (
    _p("VIS_H_MIN", TRACK + ".h", 0, True),
    _p("VIS_H_MAX", TRACK + ".h", 1, True),
    _p("VIS_S_MIN", TRACK + ".s", 0, True),
    _p("VIS_S_MAX", TRACK + ".s", 1, True),
    _p("VIS_V_MIN", TRACK + ".v", 0, True),
    _p("VIS_V_MAX", TRACK + ".v", 1, True),
    _p("VIS_MIN_AREA", "vision.min_area_px", None, True),
    _p("STR_IN_MIN", "steering.input_range_deg", 0),
    _p("STR_IN_MAX", "steering.input_range_deg", 1),
    _p("STR_OUT_MIN", "steering.output_range_deg", 0),
    _p("STR_OUT_MAX", "steering.output_range_deg", 1),
    _p("LOOP_SPEED", "loop.speed_m_s"),
    _p("LOST_TIMEOUT", "loop.line_lost_timeout_s"),
    _p("LOST_SPD_FACT", "loop.line_lost_speed_factor"),
    _p("LOST_REACQ", "loop.reacquire_frames", None, True),
    _p("DRV_MAX_SPEED", "drive.max_speed_m_s"),
    _p("DRV_ACCEL", "drive.accel_m_s2"),
    _p("DRV_DECEL", "drive.decel_m_s2"),
    _p("DRV_WHEEL_KP", "drive.wheel_kp"),
    _p("DRV_WHEEL_KI", "drive.wheel_ki"),
)


def as_float32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def shortest_float32(x: float) -> float:
    """The shortest decimal that is the same float32: 0.699999988 from the wire → 0.7 in the file."""
    want = struct.pack("<f", x)
    for digits in range(1, 10):
        cand = float("%.*g" % (digits, x))
        if struct.pack("<f", cand) == want:
            return cand
    return as_float32(x)


def label(dotted: str) -> str:
    table, _, key = dotted.rpartition(".")
    return f"[{table}] {key}"


class ParamStore:
    """Current values, validation and persistence of the parameters. Used by the link thread only;
    the checking and saving is firmware/tuning.py's, shared with the browser console."""

    def __init__(self, cfg: Config, param_file: str | Path | None) -> None:
        try:
            self._tuner = Tuner(cfg, param_file)
        except TuningError as exc:
            raise GcsError(f"[gcs] {exc}") from None
        self.ids = [p.pid for p in PARAMS]
        self._index = {p.pid: i for i, p in enumerate(PARAMS)}

    @property
    def cfg(self) -> Config:
        return self._tuner.cfg

    @property
    def param_file(self) -> Path | None:
        return self._tuner.param_file

    @property
    def persistent(self) -> bool:
        return self._tuner.persistent

    def __len__(self) -> int:
        return len(PARAMS)

    def index_of(self, pid: str) -> int | None:
        return self._index.get(pid)

    def key_of(self, i: int) -> str:
        return PARAMS[i].key.format(track=self.cfg.vision.track)

    def value(self, i: int) -> float:
        p = PARAMS[i]
        v = get_key(self.cfg, self.key_of(i))
        return float(v if p.index is None else v[p.index])

    def set(self, i: int, raw: float) -> tuple[bool, str, dict[str, Any]]:
        """Validate and persist one value: (accepted, reason when refused, changes for the loop)."""
        p, key = PARAMS[i], self.key_of(i)
        if not math.isfinite(raw):
            return False, f"{p.pid} ({label(key)}): not a finite number", {}
        v: Any = shortest_float32(raw)
        if p.integer and v == int(v):
            v = int(v)
        new = v
        if p.index is not None:
            pair = list(get_key(self.cfg, key))
            pair[p.index] = v
            new = tuple(pair)
        ok, reason, cfg = self._tuner.set({key: new})
        if not ok:
            return False, f"{p.pid} {reason}", {}
        return True, "", {key: get_key(cfg, key)}
