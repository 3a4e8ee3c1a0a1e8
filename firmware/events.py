"""The vehicle program's events: one table of codes, how each is packed, and how it is formatted.

The tick and the link task never format text: they push `(code, arg, value, text, t_ns)` into a
preallocated `EventRing` (integers, one float, and a reference to a string that already exists, such
as an exception's message), and the log task formats them later with `drain()`. Everything a line
prints was captured at the event; the formatter reads only what cannot change (the configuration's
device names, the mission's step list), never the live state.

    events.push(EV_LINK_UP, link.counters.reconnects, now)
    events.push(EV_PARAM_REFUSED, ack.id | ack.status << 8, now, value=ack.value)
    drain(events, log, context)                 # the log task: one line per event
"""
from __future__ import annotations

import logging
from array import array
from dataclasses import dataclass
from typing import Any, Callable

from firmware import vehicle_state as VS
from firmware.protocol import (ACK_NAMES, BOARD_NAMES, FAULT_NAMES, MCU_STATE_NAMES,
                               PROTOCOL_VERSION, fault_names, param_name)


class EventRing:
    """Events in a preallocated ring: the tick records, the log task formats. When full the oldest
    event is overwritten and `dropped` counts it. `text` slots hold references, never copies."""

    __slots__ = ("size", "codes", "args", "values", "texts", "times", "head", "tail", "dropped")

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self.codes = array("q", bytes(8 * size))
        self.args = array("q", bytes(8 * size))
        self.values = array("d", bytes(8 * size))
        self.texts: list[str] = [""] * size
        self.times = array("q", bytes(8 * size))
        self.head = 0               # next write
        self.tail = 0               # next read
        self.dropped = 0

    def push(self, code: int, arg: int, t_ns: int, value: float = 0.0, text: str = "") -> None:
        i = self.head % self.size
        self.codes[i] = code
        self.args[i] = arg
        self.values[i] = value
        self.texts[i] = text
        self.times[i] = t_ns
        self.head += 1
        if self.head - self.tail > self.size:
            self.tail += 1
            self.dropped += 1

    def pending(self) -> int:
        return self.head - self.tail

    def pop(self) -> tuple[int, int, float, str, int]:
        """The oldest unread event (call only when pending() > 0; allocates a tuple: log task only)."""
        i = self.tail % self.size
        self.tail += 1
        return self.codes[i], self.args[i], self.values[i], self.texts[i], self.times[i]


@dataclass(frozen=True)
class EventContext:
    """What never changes during a run and the formatter may read: the configuration and parts' names."""
    cfg: Any                        # firmware.config.Config (its device names, timeouts)
    camera_device: str = ""
    link_port: str = ""
    mission: Any = None             # firmware.mission.MissionRunner or None (its step list)


def mcu_state_name(state: int) -> str:
    return MCU_STATE_NAMES.get(state, str(state))


# ---- packing (the writers call these or pack inline, as documented in each row) -----------------

def pack_state(old: int, new: int, why: int, causes: int) -> int:
    return old | new << 4 | why << 8 | causes << 16


def pack_hello(hello) -> tuple[int, float]:
    """HELLO: protocol | board << 8 | drive << 16 | firmware major.minor.patch << 24.., build id."""
    return (hello.protocol_version | hello.board << 8 | hello.drive_type << 16
            | hello.fw_major << 24 | hello.fw_minor << 32 | hello.fw_patch << 40), float(hello.build_id)


def pack_mission(index: int, what: int, value: int) -> int:
    return (index & 0xFF) | what << 8 | (value & 0xFFFF) << 16


# ---- formatting: one function per code, (arg, value, text, ctx) -> (level, line) ----------------

Formatter = Callable[[int, float, str, EventContext], tuple[int, str]]
INFO, WARNING, ERROR = logging.INFO, logging.WARNING, logging.ERROR


def _state(a: int, mcu_version: float, text: str, ctx: EventContext) -> tuple[int, str]:
    old, new, why, causes = a & 0xF, a >> 4 & 0xF, a >> 8 & 0xFF, a >> 16
    line = "state %s -> %s (%s)" % (VS.STATE_NAMES[old], VS.STATE_NAMES[new], VS.WHY_NAMES[why])
    if new != VS.FAULT:
        return INFO, line
    line += ": " + ", ".join(VS.cause_names(causes))
    if causes & VS.CAUSE_VERSION:
        line += " (the MCU speaks protocol version %d, this program speaks %d: refusing to arm)" \
            % (int(mcu_version), PROTOCOL_VERSION)
    return WARNING, line


def _hello(a: int, build_id: float, text: str, ctx: EventContext) -> tuple[int, str]:
    return INFO, "link: HELLO from the MCU: protocol %d, board %s, drive %s, firmware %d.%d.%d " \
        "build %08x" % (a & 0xFF, BOARD_NAMES.get(a >> 8 & 0xFF, a >> 8 & 0xFF),
                        "ackermann" if a >> 16 & 0xFF else "differential", a >> 24 & 0xFF,
                        a >> 32 & 0xFF, a >> 40 & 0xFF, int(build_id))


def _mcu_fault(a: int, v: float, text: str, ctx: EventContext) -> tuple[int, str]:
    fault, faults, state = a & 0xFFFF, a >> 16 & 0xFFFF, a >> 32 & 0xFF
    return ERROR, "mcu: fault %s raised (latched: %s), MCU state %s" % (
        FAULT_NAMES.get(fault, hex(fault)), fault_names(faults, "+", "none"), mcu_state_name(state))


def _mcu_state(a: int, v: float, text: str, ctx: EventContext) -> tuple[int, str]:
    old, new = a & 0xFF, a >> 8 & 0xFF
    return INFO, "mcu: state %s -> %s" % ("?" if old == 0xFF else MCU_STATE_NAMES.get(old, "?"),
                                         mcu_state_name(new))


def _button(state: int, v: float, text: str, ctx: EventContext) -> tuple[int, str]:
    arming = not (state in VS.ARMED_STATES or state == VS.ARMING)
    return INFO, "button: GPIO %d pressed in %s: %s" % (ctx.cfg.loop.arm_gpio,
                                                        VS.STATE_NAMES[state],
                                                        "arm" if arming else "disarm")


def _mission(a: int, v: float, text: str, ctx: EventContext) -> tuple[int, str]:
    from firmware import mission as M
    idx, what, value = a & 0xFF, a >> 8 & 0xFF, a >> 16 & 0xFFFF
    r = ctx.mission
    n = r.n_steps
    step = r.steps[idx].describe() if idx < n else "end"
    lines = {
        M.M_STEP: "mission: step %d/%d: %s" % (idx + 1, n, step),
        M.M_MARKER_SEEN: "mission: step %d/%d: marker seen %d mm ahead: braking" % (idx + 1, n, value),
        M.M_STATION: "mission: station %d/%d reached (step %d)" % (value, r.mission.stations, idx + 1),
        M.M_DEPART: "mission: leaving station %d" % value,
        M.M_FINISHED: "mission: finished: %d/%d stations" % (value, r.mission.stations),
    }
    if what == M.M_FORK_TAKEN:
        return INFO, "mission: step %d/%d: fork seen, taking the %s line" % (
            idx + 1, n, r.sensor.names[value & 0xFF])
    if what in lines:
        return INFO, lines[what]
    return ERROR, "mission: step %d/%d (%s): %s after %.2f m: zero speed, holding" % (
        idx + 1, n, step, M.WHAT_NAMES[what], value / 100.0)


def _fixed(level: int, line: str) -> Formatter:
    return lambda a, v, text, ctx: (level, line)


def _text(level: int, pattern: str) -> Formatter:
    """A line around the text captured at the event."""
    return lambda a, v, text, ctx: (level, pattern % text)


# code: (name, formatter). The comment says what the writer puts in arg / value / text.
EVENTS: dict[int, tuple[str, Formatter]] = {}


def _event(code: int, name: str, fmt: Formatter) -> int:
    assert code not in EVENTS, code
    EVENTS[code] = (name, fmt)
    return code


EV_STATE = _event(1, "state", _state)         # arg: pack_state(); value: the MCU's protocol version
EV_CAMERA_LOST = _event(2, "camera_lost", lambda a, v, t, c: (           # arg: ms without a frame
    ERROR, "camera: %s %s: no frame for %d ms (frame_timeout_ms %d): zero speed"
    % (c.cfg.camera.backend, c.camera_device, a, c.cfg.camera.frame_timeout_ms)))
EV_CAMERA_ERROR = _event(3, "camera_error", _text(ERROR, "camera: %s"))   # text: the error
EV_CAMERA_REOPENED = _event(4, "camera_reopened", lambda a, v, t, c: (   # arg: opens so far
    INFO, "camera: %s %s reopened" % (c.cfg.camera.backend, c.camera_device)))
EV_CAMERA_RETRY = _event(5, "camera_retry", lambda a, v, t, c: (        # arg: next delay ms; text
    WARNING, "camera: reopen failed (%s); next try in %d ms" % (t, a)))
EV_LINK_LOST = _event(6, "link_lost", _text(                             # text: why (or the port)
    ERROR, "link: lost (%s); reconnecting with backoff, the MCU watchdog stops the motors meanwhile"))
EV_LINK_UP = _event(7, "link_up", lambda a, v, t, c: (                   # arg: reconnects
    INFO, "link: %s reconnected (%d reconnects)" % (c.link_port, a)))
EV_HELLO = _event(8, "hello", _hello)                                    # arg, value: pack_hello()
EV_VERSION = _event(9, "version", lambda a, v, t, c: (                   # arg: the MCU's version
    ERROR, "link: %s: the MCU speaks protocol version %d, this program speaks %d: refusing to arm "
    "(flash matching firmware)" % (c.link_port, a, PROTOCOL_VERSION)))
EV_CONFIGURED = _event(10, "configured", lambda a, v, t, c: (
    INFO, "link: [drive] sent to the MCU (%s)" % c.cfg.drive.type))
EV_BOOT_FAILED = _event(11, "boot_failed", _text(WARNING, "link: boot: %s; retrying"))   # text
EV_MCU_FAULT = _event(12, "mcu_fault", _mcu_fault)      # arg: fault | faults << 16 | state << 32
EV_MCU_STATE = _event(13, "mcu_state", _mcu_state)      # arg: old | new << 8 (old 0xFF: unknown)
EV_ARM = _event(14, "arm", _fixed(INFO, "mcu: ARM sent"))
EV_DISARM = _event(15, "disarm", _fixed(INFO, "mcu: DISARM sent"))
EV_CLEAR = _event(16, "clear", _fixed(INFO, "mcu: CLEAR_FAULTS sent"))
EV_GC = _event(17, "gc", lambda a, v, t, c: (           # arg: objects collected at a safe point
    INFO, "loop: garbage collected at a safe point (%d objects)" % a))
EV_LINK_STALE = _event(18, "link_stale", lambda a, v, t, c: (           # arg: ms since telemetry
    ERROR, "link: %s: no telemetry for %d ms (link_timeout_ms %d)"
    % (c.link_port, a, c.cfg.link.link_timeout_ms)))
EV_BUTTON = _event(19, "button", _button)               # arg: the vehicle state at the press
EV_MISSION = _event(20, "mission", _mission)            # arg: pack_mission(step, what, value)
EV_RETUNE = _event(21, "retune", lambda a, v, t, c: (   # arg: [drive] values sent to the MCU
    INFO, "loop: new tuning adopted (%d [drive] values sent to the MCU)" % a))
EV_PARAM_REFUSED = _event(22, "param_refused", lambda a, v, t, c: (   # arg: id | status << 8;
    ERROR, "mcu: refused %s: %s (value stays %g)"                     # value: the MCU's value
    % (param_name(a & 0xFF), ACK_NAMES.get(a >> 8, a >> 8), v)))


def format_event(code: int, arg: int, value: float, text: str, ctx: EventContext) -> tuple[int, str]:
    """(logging level, one line) for an event popped from the ring."""
    entry = EVENTS.get(code)
    if entry is None:
        return WARNING, "loop: unknown event code %d (arg %d)" % (code, arg)
    return entry[1](arg, value, text, ctx)


def drain(ring: EventRing, log: logging.Logger, ctx: EventContext) -> int:
    """Format and log every pending event (the log task); returns how many."""
    if not ring.pending():
        return 0
    if ring.dropped:
        log.warning("loop: %d events dropped (ring full)", ring.dropped)
        ring.dropped = 0
    n = 0
    while ring.pending():
        code, arg, value, text, _t = ring.pop()
        level, line = format_event(code, arg, value, text, ctx)
        log.log(level, "%s", line)
        n += 1
    return n
