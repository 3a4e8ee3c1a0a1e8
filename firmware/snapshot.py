"""VehicleSnapshot: the vehicle's state at the end of one tick, published for every other thread.

The loop is the only writer: at the end of each control tick it fills the back record of a
`SnapshotBuffer` in place (plain attribute stores, no allocation that outlives the tick) and
publishes it by bumping a sequence number. Readers (the ground-station link, the console, the
recorder, tests) copy the front record into their own with `read_into()`; a copy that a publish
overtook is taken again, so a reader always gets one tick's values, and the loop never waits for a
reader, however slow or stalled (a seqlock over two records).

    buf = SnapshotBuffer(n_bands)
    snap = buf.back()              # writer (the tick): fill every field ...
    buf.publish()                  # ... then make it the front record
    mine = buf.read_into(VehicleSnapshot(n_bands))     # any thread
"""
from __future__ import annotations

import math

import numpy as np

from firmware import vehicle_state as VS

NAN = math.nan

# Every scalar field, in groups; the record's __slots__ are these plus `bands`.
FIELDS = (
    # the tick
    "seq", "t_ns", "ticks",
    # the vehicle state machine (firmware/vehicle_state.py numbers)
    "state", "causes", "armed", "mode", "camera_ok", "link_ok", "booted", "version_ok",
    # this tick's camera frame and detection (full-frame pixels, origin top-left; NaN = not found)
    "new_frame", "frame_ns", "found", "cx", "cy", "angle_deg", "area_px", "frames", "found_frames",
    # the steering law's outputs and what was sent to the MCU
    "ctl_speed_m_s", "ctl_curvature_1pm", "ctl_angle_deg", "ctl_steering_deg",
    "speed_mm_s", "curv_per_km",
    # MCU telemetry (docs/protocol.md TELEMETRY) and when it came
    "mcu_state", "mcu_flags", "mcu_faults", "mcu_last_seq", "wheel_left_mm_s", "wheel_right_mm_s",
    "out_a", "out_b", "battery_mv", "mcu_uptime_ms", "mcu_frames_ok", "mcu_crc_errors",
    "mcu_length_errors", "mcu_unknown_types", "mcu_stale_seq", "mcu_watchdog_trips",
    "telemetry_ns", "telemetry_count", "mcu_version",
    # the link's own counters
    "link_connected", "tx_frames", "tx_bytes", "rx_frames", "rx_errors", "reconnects", "io_errors",
    # loop timing: the previous control tick's CPU and wall time, this tick's start vs its deadline
    # (jitter_p99_ns: since the steady state began, refreshed at 10 Hz)
    "tick_cpu_ns", "tick_wall_ns", "jitter_ns", "jitter_p99_ns", "frame_to_wire_ns", "missed",
    "control_overruns",
    # the mission (0 / False without one)
    "mission_loaded", "mission_index", "mission_steps", "mission_stations", "mission_fault",
    "mission_done",
)

# the TELEMETRY record's field -> the snapshot's (the loop copies them in this order)
TELEMETRY_FIELDS = (
    ("state", "mcu_state"), ("flags", "mcu_flags"), ("faults", "mcu_faults"),
    ("last_seq", "mcu_last_seq"), ("wheel_left_mm_s", "wheel_left_mm_s"),
    ("wheel_right_mm_s", "wheel_right_mm_s"), ("out_a", "out_a"), ("out_b", "out_b"),
    ("battery_mv", "battery_mv"), ("uptime_ms", "mcu_uptime_ms"), ("frames_ok", "mcu_frames_ok"),
    ("crc_errors", "mcu_crc_errors"), ("length_errors", "mcu_length_errors"),
    ("unknown_types", "mcu_unknown_types"), ("stale_seq", "mcu_stale_seq"),
    ("watchdog_trips", "mcu_watchdog_trips"),
)

_FLOATS = frozenset(("cx", "cy", "angle_deg", "area_px", "ctl_speed_m_s", "ctl_curvature_1pm",
                     "ctl_angle_deg", "ctl_steering_deg"))


class VehicleSnapshot:
    """One tick's state (see FIELDS). `bands` is float32 (N, 2): the line's centroid in each ROI
    band, bottom band first, NaN where the line has no pixel (firmware/vision/record.py)."""

    __slots__ = FIELDS + ("bands",)

    def __init__(self, n_bands: int = 0) -> None:
        for name in FIELDS:
            setattr(self, name, NAN if name in _FLOATS else 0)
        self.bands = np.full((n_bands, 2), np.nan, np.float32)

    def copy_from(self, src: "VehicleSnapshot") -> None:
        for name in FIELDS:
            setattr(self, name, getattr(src, name))
        if self.bands.shape == src.bands.shape:
            np.copyto(self.bands, src.bands)
        else:
            self.bands = src.bands.copy()

    def as_dict(self) -> dict:
        """JSON-ready (NaN -> None); allocates: for readers, not for the tick."""
        out: dict = {}
        for name in FIELDS:
            v = getattr(self, name)
            out[name] = None if isinstance(v, float) and v != v else v
        out["bands"] = [[None if x != x else round(float(x), 2) for x in row] for row in self.bands]
        return out


class SnapshotBuffer:
    """Two records and a sequence number: the writer fills `back()`, `publish()` swaps."""

    __slots__ = ("_records", "seq")

    def __init__(self, n_bands: int = 0) -> None:
        self._records = (VehicleSnapshot(n_bands), VehicleSnapshot(n_bands))
        self.seq = 0                    # publishes so far; the front record is _records[seq & 1]

    def back(self) -> VehicleSnapshot:
        """The record the writer fills next (no reader copies it until publish())."""
        return self._records[(self.seq + 1) & 1]

    def publish(self) -> None:
        rec = self._records[(self.seq + 1) & 1]
        rec.seq = self.seq + 1
        self.seq += 1                   # one store: readers see the old front or the new one

    def read_into(self, dst: VehicleSnapshot) -> VehicleSnapshot:
        """Copy the newest published record into `dst` (any thread); never blocks the writer.

        The writer starts refilling the record a reader is copying only after the next publish,
        so a copy is whole when the sequence number did not move while it was taken."""
        while True:
            s0 = self.seq
            dst.copy_from(self._records[s0 & 1])
            if self.seq == s0:
                return dst

    def read(self) -> VehicleSnapshot:
        """A new copy of the newest record (allocates; for readers that keep it)."""
        return self.read_into(VehicleSnapshot(len(self._records[0].bands)))


def fill(o: VehicleSnapshot, loop, now: int, ts: int, f2w: int) -> None:
    """Fill `o` with the tick that just ran (firmware/loop.py, in its thread; plain stores only).
    `ts` is this tick's frame capture time (0: no new frame), `f2w` its frame-to-wire ns."""
    p = loop.p
    sm, sched, det, ctl, link, s = p.sm, loop.scheduler, p.detector.detection, p.controller, \
        p.link, p.session
    o.t_ns, o.ticks = now, sched.ticks
    o.state, o.causes, o.mode = sm.state, sm.causes, sm.mode
    o.armed = sm.state in VS.ARMED_STATES
    o.camera_ok, o.link_ok, o.booted, o.version_ok = p.camera.is_open, s.link_ok, s.booted, \
        s.version_ok
    o.new_frame, o.found, o.frames, o.found_frames = ts != 0, det.found, loop.frames, \
        loop.found_frames
    # every field is written every tick: the back record last held the tick before the previous
    o.frame_ns, o.cx, o.cy, o.angle_deg, o.area_px = loop.frame_ns, det.cx, det.cy, det.angle_deg, \
        det.area_px
    np.copyto(o.bands, det.bands)
    o.ctl_speed_m_s, o.ctl_curvature_1pm = ctl.speed_m_s, ctl.curvature_1pm
    o.ctl_angle_deg = getattr(ctl, "angle_deg", 0.0)
    o.ctl_steering_deg = getattr(ctl, "steering_deg", 0.0)
    o.speed_mm_s, o.curv_per_km = loop.speed_mm_s, loop.curv_per_km
    tel = link.telemetry
    for src, dst in TELEMETRY_FIELDS:
        setattr(o, dst, getattr(tel, src))
    o.telemetry_ns, o.telemetry_count, o.mcu_version = link.telemetry_ns, link.telemetry_count, \
        s.mcu_version
    c = link.counters
    o.link_connected, o.tx_frames, o.tx_bytes, o.rx_frames = link.connected, c.tx_frames, \
        c.tx_bytes, c.rx_frames
    o.rx_errors, o.reconnects, o.io_errors = c.rx_errors, c.reconnects, c.io_errors
    o.tick_cpu_ns, o.tick_wall_ns = sched.control.last_cpu_ns, sched.control.last_ns
    o.jitter_ns, o.jitter_p99_ns, o.frame_to_wire_ns = sched.last_jitter_ns, loop.jitter_p99_ns, f2w
    o.missed, o.control_overruns = sched.missed, sched.control.overruns
    m = p.mission
    if m is not None:
        o.mission_loaded, o.mission_index, o.mission_steps = True, m.index, m.n_steps
        o.mission_stations, o.mission_fault, o.mission_done = m.stations, m.fault, m.done
