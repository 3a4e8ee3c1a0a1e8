"""The computer <-> MCU link: one base class owning the rules, backends chosen by `[link] kind`.

python-can style: the public, non-virtual methods of `Link` do the shared work (sequence numbers,
message payloads in preallocated buffers, typed records updated in place, counters, connected /
disconnected state, reconnect with exponential backoff, link-timeout detection, shutdown), and a
backend overrides one small hook set at *message* level, so a byte-stream backend (serial: COBS
frames) and a frame backend (CAN: one CAN frame per message) fit equally:

    _open()                              open the port; raise LinkError("<port>: <reason>")
    _close()                             release it (never raises)
    _send(msg_type, seq, payload) -> int write one message; return the bytes put on the wire
    _receive(handler) -> None            non-blocking: handler(msg_type, seq, payload) per message
    _wait(timeout_s)                     optional: block until input may be waiting (default:
                                         select() on `self._fd` when a backend sets it, else sleep)

Hooks raise any exception in the backend's `IO_ERRORS` for I/O failures; the base turns those into
the disconnected state (counted), never into an exception from `poll()` or a send.

Every (re)open sends a HELLO_REQUEST (the MCU may have rebooted), and `hello` is None from a loss
until the next HELLO, so the owner knows to `configure()` again. `counters.tx_bytes` counts every
byte a backend put on the wire, including what it writes at open (the serial backend leads with
one 0x00), so it can serve as the simulator's `link_rx_total`.
"""
from __future__ import annotations

import importlib
import select
import struct
import time
from typing import Callable

from firmware import protocol as P

__all__ = ["Link", "LinkCounters", "LinkError", "LinkClosed", "LinkTimeout", "open_link", "BACKENDS"]


class LinkError(Exception):
    """The link cannot do what was asked: port missing or busy, MCU refused, bad kind."""


class LinkClosed(LinkError):
    """An operation that needs the link was called after close() (or while disconnected)."""


class LinkTimeout(LinkError):
    """The MCU did not answer in time."""


class LinkCounters:
    """Traffic counters; `rx_errors` = received frames dropped for any verdict other than ok."""
    __slots__ = ("tx_frames", "tx_bytes", "rx_frames", "rx_errors", "reconnects", "io_errors")

    def __init__(self) -> None:
        self.tx_frames = self.tx_bytes = self.rx_frames = 0
        self.rx_errors = self.reconnects = self.io_errors = 0

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}

    def __repr__(self) -> str:
        return "LinkCounters(%s)" % ", ".join("%s=%d" % kv for kv in self.as_dict().items())


# kind -> (module, class); imported only when that kind is opened
BACKENDS: dict[str, tuple[str, str]] = {
    "serial": ("firmware.hal.serial_link", "SerialLink"),
    "can": ("firmware.hal.can_link", "CanLink"),
}

_EMPTY = memoryview(b"")
_POLL_SLICE_S = 0.002
_RESEND_S = 0.25        # blocking exchanges repeat their request this often until the deadline


class Link:
    """Base class of the MCU link. Not thread-safe: one task owns it (the loop)."""

    kind = "?"
    IO_ERRORS: tuple[type[BaseException], ...] = (OSError,)

    def __init__(self, cfg, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.cfg = cfg
        self.port = getattr(cfg, "port", "?")      # what error messages name; backends refine it
        self._clock = clock_ns
        self.connected = False
        self.counters = LinkCounters()
        self.last_error = ""                       # one line: why the link was last lost
        # received state (records updated in place)
        self.telemetry = P.Telemetry()
        self.telemetry_ns = 0
        self.telemetry_count = 0
        self.hello: P.Hello | None = None
        self.hello_count = 0
        self.param_ack = P.ParamAck()
        self.param_acks = 0
        self.last_fault = P.FaultEvent()
        self.fault_events = 0
        self._hello = P.Hello()
        # transmit state
        self._seq = 0
        self._sp = bytearray(4)
        self._sp_mv = memoryview(self._sp)
        self._pl = bytearray(P.MAX_PAYLOAD)
        self._pl_mv = memoryview(self._pl)
        # connection management
        self._want_open = False
        self._opened_ns = 0
        self._delay_s = cfg.reconnect_min_s
        self._next_try_ns = 0
        self._handled = 0
        self._handler = self._on_message           # bound once: poll() allocates nothing for it
        self._ack_wait = -1                        # seq whose PARAM_ACK a blocking call awaits
        # optional observer(msg_type, seq, payload), called after each handled message (logging,
        # tests); payload is only valid during the call
        self.observer: Callable[[int, int, memoryview], None] | None = None
        self._ack_hit = False
        # called between the polls of a blocking exchange (HELLO, PARAM_SET at boot): the loop
        # pings the systemd watchdog from it, since a wait bounded by its timeout is not a hang
        self.on_wait: Callable[[], None] | None = None

    # ---- hooks (backends override) -----------------------------------------------------------

    def _open(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def _send(self, msg_type: int, seq: int, payload: memoryview) -> int:
        raise NotImplementedError

    def _receive(self, handler: Callable[[int, int, memoryview], None]) -> None:
        raise NotImplementedError

    _fd = -1                       # a backend's pollable file descriptor, when it has one

    def _wait(self, timeout_s: float) -> None:
        if self._fd >= 0:
            try:
                select.select([self._fd], [], [], timeout_s)
                return
            except (OSError, ValueError):
                pass                   # closed under us: the next poll reports it
        time.sleep(timeout_s)

    def _rx_error(self, n: int = 1) -> None:
        """Backends report dropped frames (bad CRC, length, COBS, version, unknown type) here."""
        self.counters.rx_errors += n

    # ---- connection --------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port now; LinkError("<port>: <reason>") if it cannot be. No-op when connected."""
        self._want_open = True
        if self.connected:
            return
        self._connect()

    def close(self) -> None:
        """Release the port and stop reconnecting. Safe to call twice."""
        self._want_open = False
        self._drop()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def service(self, now_ns: int) -> None:
        """Non-blocking: while disconnected, retry opening once the backoff delay has passed."""
        if self.connected or not self._want_open or now_ns < self._next_try_ns:
            return
        try:
            self._connect()
        except LinkError as exc:
            self.last_error = str(exc)
            self._next_try_ns = now_ns + int(self._delay_s * 1e9)
            self._delay_s = min(self._delay_s * 2.0, self.cfg.reconnect_max_s)
            return
        if self.connected:
            self.counters.reconnects += 1

    @property
    def next_retry_ns(self) -> int:
        """Clock time of the next reopen attempt `service()` will make while disconnected."""
        return self._next_try_ns

    def _connect(self) -> None:
        self._open()
        self.connected = True
        self._opened_ns = self._clock()
        self._delay_s = self.cfg.reconnect_min_s
        self.hello_request()                       # the MCU may have booted while we were away

    def _drop(self) -> None:
        if self.connected:
            self.connected = False
            self.hello = None                      # whoever answers next must say hello again
            try:
                self._close()
            except Exception:
                pass

    def _lost(self, exc: BaseException) -> None:
        """An I/O error: count it, go disconnected, schedule the first reconnect attempt."""
        self.counters.io_errors += 1
        self.last_error = "%s: %s" % (self.port, exc)
        self._drop()
        lo = self.cfg.reconnect_min_s
        self._next_try_ns = self._clock() + int(lo * 1e9)       # waits: min, 2 min, 4 min .. max
        self._delay_s = min(lo * 2.0, self.cfg.reconnect_max_s)

    def link_lost(self, now_ns: int) -> bool:
        """True when disconnected or no telemetry for `link_timeout_ms` (counted from the open)."""
        if not self.connected:
            return True
        ref = self.telemetry_ns if self.telemetry_ns > self._opened_ns else self._opened_ns
        return now_ns - ref > self.cfg.link_timeout_ms * 1_000_000

    # ---- receive -----------------------------------------------------------------------------

    def poll(self) -> int:
        """Non-blocking: handle every message waiting; return how many. I/O errors disconnect."""
        if not self.connected:
            return 0
        self._handled = 0
        try:
            self._receive(self._handler)
        except self.IO_ERRORS as exc:
            self._lost(exc)
        return self._handled

    def _on_message(self, msg_type: int, seq: int, payload: memoryview) -> None:
        if P.SIZE_BY_TYPE[msg_type] != len(payload):   # the serial decoder checked; CAN may not
            self.counters.rx_errors += 1
            return
        self.counters.rx_frames += 1
        self._handled += 1
        if msg_type == P.TELEMETRY:
            self.telemetry.decode(payload)
            self.telemetry_ns = self._clock()
            self.telemetry_count += 1
        elif msg_type == P.PARAM_ACK:
            self.param_ack.decode(payload, seq)
            self.param_acks += 1
            if seq == self._ack_wait:
                self._ack_hit = True
        elif msg_type == P.HELLO:
            self.hello = self._hello.decode(payload)
            self.hello_count += 1
        elif msg_type == P.FAULT:
            self.last_fault.decode(payload)
            self.fault_events += 1
        # computer->MCU types arriving here (a loopback) are framing-valid and ignored
        if self.observer is not None:
            self.observer(msg_type, seq, payload)

    # ---- send --------------------------------------------------------------------------------

    def _tx(self, msg_type: int, payload: memoryview) -> int:
        if not self.connected:
            return -1
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        try:
            n = self._send(msg_type, seq, payload)
        except self.IO_ERRORS as exc:
            self._lost(exc)
            return -1
        c = self.counters
        c.tx_frames += 1
        c.tx_bytes += n
        return seq

    def send_setpoint(self, speed_mm_s: int, curvature_per_km: int) -> int:
        """Send one SETPOINT (allocation-free); its seq, or -1 while disconnected."""
        try:
            P.SETPOINT_STRUCT.pack_into(self._sp, 0, speed_mm_s, curvature_per_km)
        except struct.error as exc:
            raise LinkError("setpoint out of int16 range: speed %r mm/s, curvature %r 1/km"
                            % (speed_mm_s, curvature_per_km)) from exc
        return self._tx(P.SETPOINT, self._sp_mv)

    def arm(self) -> int:
        return self._tx(P.ARM, _EMPTY)

    def disarm(self) -> int:
        return self._tx(P.DISARM, _EMPTY)

    def estop(self) -> int:
        return self._tx(P.ESTOP, _EMPTY)

    def clear_faults(self) -> int:
        return self._tx(P.CLEAR_FAULTS, _EMPTY)

    def hello_request(self) -> int:
        return self._tx(P.HELLO_REQUEST, _EMPTY)

    def param_set(self, pid: int, value: float) -> int:
        try:
            P.PARAM_SET_STRUCT.pack_into(self._pl, 0, pid, value)
        except (struct.error, OverflowError) as exc:
            raise LinkError("PARAM_SET %s = %r: not an u8 id and f32 value" % (pid, value)) from exc
        return self._tx(P.PARAM_SET, self._pl_mv[:5])

    def param_get(self, pid: int) -> int:
        try:
            P.PARAM_GET_STRUCT.pack_into(self._pl, 0, pid)
        except struct.error as exc:
            raise LinkError("PARAM_GET %r: not an u8 id" % (pid,)) from exc
        return self._tx(P.PARAM_GET, self._pl_mv[:1])

    # ---- blocking exchanges (boot time, tools; not for the tick) ------------------------------

    def _idle(self) -> None:
        if self.on_wait is not None:
            self.on_wait()
        self._wait(_POLL_SLICE_S)

    def _need_link(self, what: str) -> None:
        if not self.connected:
            if not self._want_open:
                raise LinkClosed("%s: %s: link is closed" % (self.port, what))
            self.service(self._clock())
            if not self.connected:
                raise LinkClosed("%s: %s: not connected (%s)" % (self.port, what,
                                                                 self.last_error or "port not open"))

    def wait_hello(self, timeout_s: float) -> P.Hello:
        """Send HELLO_REQUEST and wait for the MCU's HELLO; LinkTimeout after timeout_s."""
        self._need_link("HELLO")
        deadline = time.monotonic() + timeout_s
        count = self.hello_count
        next_req = 0.0
        while True:
            now = time.monotonic()
            if now >= next_req:
                self.hello_request()
                next_req = now + _RESEND_S
            self.poll()
            if self.hello_count != count and self.hello is not None:
                if self.hello.protocol_version != P.PROTOCOL_VERSION:
                    raise LinkError("%s: the MCU speaks protocol version %d, this program %d"
                                    % (self.port, self.hello.protocol_version, P.PROTOCOL_VERSION))
                return self.hello
            if now >= deadline:
                raise LinkTimeout("%s: no HELLO from the MCU within %g s%s" % (
                    self.port, timeout_s, "" if self.connected else " (%s)" % self.last_error))
            if not self.connected:
                self.service(self._clock())
            self._idle()

    def _exchange(self, send: Callable[[], int], what: str, timeout_s: float) -> P.ParamAck:
        """Send a PARAM_SET/PARAM_GET (again every 0.25 s) until its PARAM_ACK arrives."""
        self._need_link(what)
        deadline = time.monotonic() + timeout_s
        next_req = 0.0
        self._ack_hit = False
        try:
            while True:
                now = time.monotonic()
                if now >= next_req:
                    self._ack_wait = send()
                    next_req = now + _RESEND_S
                self.poll()
                if self._ack_hit:
                    return self.param_ack
                if not self.connected:
                    raise LinkClosed("%s: link lost during %s (%s)" % (self.port, what, self.last_error))
                if now >= deadline:
                    raise LinkTimeout("%s: no PARAM_ACK for %s within %g s" % (self.port, what, timeout_s))
                self._idle()
        finally:
            self._ack_wait = -1

    def read_param(self, pid: int, timeout_s: float) -> float:
        """PARAM_GET and wait: the parameter's value on the MCU."""
        name = P.param_name(pid)
        ack = self._exchange(lambda: self.param_get(pid), "PARAM_GET " + name, timeout_s)
        if ack.status != P.ACK_OK:
            raise LinkError("%s: MCU refused PARAM_GET %s: %s"
                            % (self.port, name, P.ACK_NAMES.get(ack.status, ack.status)))
        return ack.value

    def write_param(self, pid: int, value: float, timeout_s: float) -> float:
        """PARAM_SET and wait for the ack; LinkError naming the parameter and status on refusal."""
        name = P.param_name(pid)
        ack = self._exchange(lambda: self.param_set(pid, value), "PARAM_SET %s" % name, timeout_s)
        if ack.status != P.ACK_OK:
            raise LinkError("%s: MCU refused %s = %g: %s (value stays %g)"
                            % (self.port, name, value, P.ACK_NAMES.get(ack.status, ack.status),
                               ack.value))
        return ack.value

    def configure(self, drive, timeout_s: float) -> None:
        """Send every `[drive]` value (P.params_from_drive) with PARAM_SET, each acknowledged.

        The MCU keeps servo_min_us < servo_max_us at every step, so a range moved up past the
        current maximum is written maximum first (the minimum would cross it otherwise).
        """
        params = P.params_from_drive(drive)
        ids = [pid for pid, _ in params]
        if P.P_SERVO_MIN_US in ids and P.P_SERVO_MAX_US in ids:
            i, j = ids.index(P.P_SERVO_MIN_US), ids.index(P.P_SERVO_MAX_US)
            if params[i][1] >= self.read_param(P.P_SERVO_MAX_US, timeout_s):
                params[i], params[j] = params[j], params[i]
        for pid, value in params:
            self.write_param(pid, value, timeout_s)

    def __repr__(self) -> str:
        return "<%s %s %s>" % (type(self).__name__, self.port,
                               "connected" if self.connected else "disconnected")


def open_link(cfg, clock_ns: Callable[[], int] = time.monotonic_ns, connect: bool = True) -> Link:
    """Make the backend named by `cfg.kind` (imported on demand) and open it.

    With connect=False the link starts disconnected and `service()` opens it when the port appears.
    """
    kind = getattr(cfg, "kind", None)
    entry = BACKENDS.get(kind)
    if entry is None:
        raise LinkError("[link] kind: unknown link kind %r (have %s)" % (kind, ", ".join(sorted(BACKENDS))))
    module, cls_name = entry
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except ImportError as exc:
        raise LinkError("[link] kind %r: backend %s not available: %s" % (kind, module, exc)) from exc
    link = cls(cfg, clock_ns)
    if connect:
        link.open()
    else:
        link._want_open = True
    return link
