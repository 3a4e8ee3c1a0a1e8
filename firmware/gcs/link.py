"""GcsLink: the MAVLink ground-station link, in its own thread beside the control loop.

Out: HEARTBEAT, SYS_STATUS and the MCU counters at 1 Hz, NAMED_VALUE_FLOAT at `[gcs] telemetry_hz`,
STATUSTEXT on state changes and faults. In: arm/disarm, mode changes, MANUAL_CONTROL, the parameter
protocol. The loop is reached only through `VehiclePort` (firmware/gcs/port.py): the link reads its
snapshot and calls its request methods from this thread, so the control tick never waits for the
radio. Every timeout and rate runs on the injected `clock` (monotonic ns), so tests step it instead of
sleeping. docs/gcs.md documents every number.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

from firmware.config import Config

from . import pymav, telemetry
from .endpoint import check_url, open_endpoint
from .errors import GcsError  # noqa: F401  (raised by start(); re-exported)
from .keyfile import load_key
from .params import ParamStore
from .port import MODE_BY_NUMBER, VehiclePort, GcsView
from .signing import SignatureGuard
from .telemetry import SEV_CRITICAL, SEV_INFO, SEV_NOTICE, SEV_WARNING, StatusText

log = logging.getLogger("firmware.gcs")
mav = pymav.mavlink

S = 1_000_000_000                    # ns per second
POLL_S = 0.02                        # longest wait for input: housekeeping runs at least at 50 Hz
SNAPSHOT_MIN_NS = 10_000_000         # read the loop's snapshot at most every 10 ms
MAX_RESYNC = 4                       # rescans after a bad frame per read (see _parse)
MAX_DATAGRAMS = 64                   # per wake-up, so a flood cannot starve the telemetry schedule
NOTICE_PERIOD_NS = 5 * S             # repeated warnings (unsigned frames) at most this often


class GcsLink:
    """Start with `start()` (or `with GcsLink(...)`); `stop()` is safe to call twice.

    `clock` returns monotonic nanoseconds; it drives every timeout and rate of the link (only
    MAVLink signing and pymavlink's UDP client ageing use wall-clock time, as they must);
    `wall_clock` (seconds, `time.time`) is the one signing keeps to.
    """

    def __init__(self, cfg: Config, port: VehiclePort, overlay: str | Path | None = None,
                 clock: Callable[[], int] = time.monotonic_ns,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self._clock = clock
        self._wall_clock = wall_clock
        self.g = cfg.gcs
        self.port = port
        check_url(self.g.url)
        self.key = load_key(self.g.key_file) if self.g.key_file else None
        self.params = ParamStore(cfg, self.g.param_file or overlay)
        self.sysid, self.compid = self.g.system_id, self.g.component_id
        self.counters: dict[str, int] = dict.fromkeys((
            "rx_bytes", "rx_datagrams", "rx_messages", "rx_bad_data", "rx_truncated", "unsigned_refused", "badsig_refused",
            "replay_refused", "commands", "commands_denied", "manual_inputs", "manual_timeouts",
            "params_set", "params_refused", "gcs_failsafes", "tcp_disconnects", "io_errors",
            "internal_errors"), 0)
        self._conn: Any = None
        self._guard: SignatureGuard | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._handlers: dict[str, Callable[[Any], None]] = {
            "HEARTBEAT": self._on_heartbeat, "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command, "SET_MODE": self._on_set_mode,
            "MANUAL_CONTROL": self._on_manual, "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read, "PARAM_SET": self._on_param_set,
            "SETUP_SIGNING": self._on_setup_signing, "MISSION_REQUEST_LIST": self._on_mission_list,
        }

    # ---- lifecycle -------------------------------------------------------------------------------

    def start(self) -> "GcsLink":
        """Open the endpoint (GcsError names the URL on failure) and start the link thread.
        With `[gcs] enabled = false` this does nothing (no socket, no thread)."""
        if self._thread is not None:
            return self
        if not self.g.enabled:
            log.info("gcs link: off ([gcs] enabled = false)")
            return self
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="gcs-link", daemon=True)
        self._thread.start()
        return self

    def open(self) -> "GcsLink":
        """Open the endpoint and start the schedule without a thread: the caller runs `poll()`.
        (`start()` does this and polls in the link thread; tests poll themselves with a fake clock.)"""
        if self._conn is None:
            self._conn = open_endpoint(self.g.url, self.g.baud, self.sysid, self.compid)
            if self.key is not None:
                self._guard = SignatureGuard(self._conn, self.key, wall_clock=self._wall_clock)
            self._reset_state(self._clock())
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None

    def __enter__(self) -> "GcsLink":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def thread(self) -> threading.Thread | None:
        """The link thread while started (tests and the bench read its ids for CPU and policy)."""
        return self._thread

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound UDP/TCP address (tests bind port 0 and ask)."""
        return pymav.local_address(self._conn)

    def stats(self) -> dict[str, int]:
        """Counters (a copy; safe from any thread): refused frames, commands, timeouts, failsafes."""
        if self._guard is not None:
            self.counters["unsigned_refused"] = self._guard.unsigned
            self.counters["badsig_refused"] = self._guard.bad
            self.counters["replay_refused"] = self._guard.replay
        return dict(self.counters)

    # ---- the thread ------------------------------------------------------------------------------

    def poll(self, wait_s: float = POLL_S) -> None:
        """One pass of the link thread: take the input arriving within `wait_s` (less when a send
        is due sooner), then send what is due and check the timeouts."""
        due_in_s = max(0, min(self._hb_due, self._tel_due) - self._clock()) / S
        self._receive(min(wait_s, due_in_s))
        self._housekeeping(self._clock())

    def _reset_state(self, now: int) -> None:
        """The link's state at open: every send due now, the ground station's silence counted from now."""
        self._t0 = now
        self._hb_due = self._tel_due = now
        self._tel_period = int(S / self.g.telemetry_hz)
        self._snap = GcsView()
        self._snap_at = 0
        self._snap_told = False                # the first snapshot read is told whole
        self._gcs_seen_ns = now                # silence is counted from start: see docs/gcs.md
        self._gcs_present = False
        self._gcs_check_at_boot = True         # no GCS within timeout_s of start counts as a loss
        self._failsafe_latched = False
        self._manual_at = 0
        self._manual_active = False
        self._notice_at: dict[str, int] = {}
        self._status_text = StatusText()
        self._said_live_only = False
        self._bad_logged = 0

    def _run(self) -> None:
        _default_scheduler()
        while not self._stop.is_set():
            try:
                self.poll()
            except OSError:     # the endpoint failed (serial radio unplugged …): counted, retried
                self.counters["io_errors"] += 1
                if self.counters["io_errors"] in (1, 10, 100, 1000):
                    log.warning("gcs link: %s: I/O error (%d so far)", self.g.url,
                                self.counters["io_errors"], exc_info=True)
                time.sleep(0.2)
            except Exception:   # a bug or a vehicle-side error: counted and logged, the link lives on
                self._internal_error()
                time.sleep(POLL_S)

    # ---- input -----------------------------------------------------------------------------------

    def _receive(self, wait_s: float) -> None:
        conn = self._conn
        if not pymav.wait_readable(conn, wait_s):
            return
        if pymav.is_udp(conn):
            self._receive_datagrams(conn)
        else:
            self._receive_stream(conn)

    def _receive_datagrams(self, conn: Any) -> None:
        sock = pymav.udp_socket(conn)
        for _ in range(MAX_DATAGRAMS):
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:       # nothing left, or ICMP port unreachable from a vanished client
                return
            self.counters["rx_datagrams"] += 1
            self.counters["rx_bytes"] += len(data)
            msgs = self._parse(data, datagram=True)
            if msgs:
                # only a peer that sent a valid (and, with a key, signed) frame gets telemetry
                pymav.add_udp_peer(conn, addr)
            for m in msgs:
                self._dispatch(m)

    def _receive_stream(self, conn: Any) -> None:
        was_connected = pymav.tcp_connected(conn)
        data = conn.recv(4096)
        if data:
            self.counters["rx_bytes"] += len(data)
            for m in self._parse(data if isinstance(data, (bytes, bytearray)) else data.encode(),
                                 datagram=False):
                self._dispatch(m)
        elif was_connected:
            # readable but empty: the TCP peer closed; tcpin listens again, tcp waits
            self.counters["tcp_disconnects"] += 1
            pymav.reset_parser(conn.mav)
            pymav.drop_tcp_peer(conn)

    def _parse(self, data: bytes, datagram: bool) -> list[Any]:
        """Whole messages in `data`; BAD_DATA and parser exceptions are counted, never raised."""
        parser = self._conn.mav
        out: list[Any] = []
        resyncs = 0
        try:
            m = parser.parse_char(data)
            while m is not None:
                if m.get_type() == "BAD_DATA":
                    reason = str(getattr(m, "reason", ""))
                    if "signature" not in reason:                # those the guard counts
                        self.counters["rx_bad_data"] += 1
                        if reason != "Bad prefix" and len(m.data) > 1 and resyncs < MAX_RESYNC:
                            # a real frame may hide behind a false start byte (bounded, so a
                            # stream of 0xFD costs a few extra parses, not one per byte)
                            resyncs += 1
                            pymav.rescan_after(parser, m)
                else:
                    out.append(m)
                m = parser.parse_char(b"")
        except Exception:             # MAVError, struct.error on hostile lengths …
            self.counters["rx_bad_data"] += 1
            pymav.reset_parser(parser)
        if datagram and parser.buf_len():
            # MAVLink never splits a frame across datagrams: a tail is a truncated frame, and
            # keeping it would swallow the start of the next datagram
            self.counters["rx_truncated"] += 1
            pymav.reset_parser(parser)
        return out

    def _dispatch(self, m: Any) -> None:
        if m.get_srcSystem() == self.sysid and m.get_srcComponent() == self.compid:
            return                    # our own frames echoed back (broadcast, loops)
        self.counters["rx_messages"] += 1
        handler = self._handlers.get(m.get_type())
        if handler is not None:
            try:
                if self._for_us(m):
                    handler(m)
            except Exception:   # one bad message must not cost the others in the datagram
                self._internal_error()

    def _internal_error(self) -> None:
        self.counters["internal_errors"] += 1
        if self._bad_logged < 5:
            self._bad_logged += 1
            log.exception("gcs link: error in the link thread (counted)")

    def _for_us(self, m: Any) -> bool:
        """Addressed to our system (or broadcast 0) and, where the message names one, component
        (or 0). MANUAL_CONTROL names its system `target`; HEARTBEAT is addressed to no one."""
        system = getattr(m, "target_system", getattr(m, "target", None))
        if system is None:
            return True
        component = getattr(m, "target_component", None)
        return system in (0, self.sysid) and (component is None or component in (0, self.compid))

    def _on_heartbeat(self, m: Any) -> None:
        if m.type != mav.MAV_TYPE_GCS:
            return
        self._gcs_seen_ns = self._clock()
        if not self._gcs_present:
            self._gcs_present = True
            if self._failsafe_latched:
                self._text(SEV_WARNING, "GCS back; failsafe holds until a mode change or arm")

    # commands

    def _on_set_mode(self, m: Any) -> None:
        # the legacy SET_MODE message: ArduPilot answers it with a COMMAND_ACK for command 11
        result, why = self._set_mode(m.custom_mode)
        self._ack(m, mav.MAVLINK_MSG_ID_SET_MODE, result, why, "mode change")

    def _on_command(self, m: Any) -> None:
        """COMMAND_LONG and COMMAND_INT alike: the commands we take use only param1..param4,
        floats in both."""
        self.counters["commands"] += 1
        cmd, p = m.command, (m.param1, m.param2, m.param3, m.param4)
        why = ""
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            what = "arm" if p[0] == 1 else "disarm"
            if p[0] == 1:
                ok, why = self.port.request_arm()
                if ok:
                    self._failsafe_latched = False
            elif p[0] == 0:
                ok, why = self.port.request_disarm()
            else:
                ok, why = False, "param1 must be 1 (arm) or 0 (disarm)"
            result = mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            what = "mode change"
            result, why = self._set_mode(_whole(p[1]))
        elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or (
                cmd == mav.MAV_CMD_REQUEST_MESSAGE and _whole(p[0]) == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            what = "request"
            telemetry.send_autopilot_version(self._conn.mav)
            result = mav.MAV_RESULT_ACCEPTED
        else:
            what, result = "command", mav.MAV_RESULT_UNSUPPORTED
        self._ack(m, cmd, result, why, what)

    def _set_mode(self, number: int | None) -> tuple[int, str]:
        name = MODE_BY_NUMBER.get(number) if number is not None else None
        if name is None:
            return mav.MAV_RESULT_DENIED, f"unknown mode {number} (HOLD 4, FOLLOW_LINE 10, MANUAL 0)"
        ok, why = self.port.request_mode(name)
        if ok:
            self._failsafe_latched = False
            return mav.MAV_RESULT_ACCEPTED, ""
        return mav.MAV_RESULT_DENIED, why

    def _ack(self, m: Any, cmd: int, result: int, why: str, what: str) -> None:
        self._conn.mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if result == mav.MAV_RESULT_DENIED:
            self.counters["commands_denied"] += 1
            self._text(SEV_WARNING, f"{what} refused: {why or 'denied'}")

    # manual control

    def _on_manual(self, m: Any) -> None:
        now = self._clock()
        speed = max(-1.0, min(1.0, m.x / 1000.0))
        steer = max(-1.0, min(1.0, m.y / 1000.0))
        self.port.manual_input(speed, steer, now)
        self.counters["manual_inputs"] += 1
        self._manual_at = now
        self._manual_active = True

    # parameters

    def _on_param_list(self, m: Any) -> None:
        for i in range(len(self.params)):
            self._send_param(i)

    def _on_param_read(self, m: Any) -> None:
        i = m.param_index if m.param_index >= 0 else self.params.index_of(_pid(m.param_id))
        if i is None or i >= len(self.params):
            self._text(SEV_INFO, f"no parameter {_pid(m.param_id) or m.param_index}")
            return
        self._send_param(i)

    def _on_param_set(self, m: Any) -> None:
        pid = _pid(m.param_id)
        i = self.params.index_of(pid)
        if i is None:
            self._text(SEV_WARNING, f"PARAM_SET: no parameter {pid}")
            return
        ok, why, changes = self.params.set(i, float(m.param_value))
        if ok:
            self.counters["params_set"] += 1
            self.port.apply_params(changes, self.params.cfg)
            if not self.params.persistent and not self._said_live_only:
                self._said_live_only = True
                self._text(SEV_NOTICE, "params live only: no [gcs] param_file or --overlay")
        else:
            self.counters["params_refused"] += 1
            self._text(SEV_WARNING, f"refused {why}")
        self._send_param(i)           # the new value, or the old one on refusal

    def _send_param(self, i: int) -> None:
        self._conn.mav.param_value_send(self.params.ids[i].encode("ascii"), self.params.value(i),
                                        mav.MAV_PARAM_TYPE_REAL32, len(self.params), i)

    def _on_mission_list(self, m: Any) -> None:
        # no missions, fences or rally points: say so at once, or QGC retries and warns on connect
        self._conn.mav.mission_count_send(m.get_srcSystem(), m.get_srcComponent(), 0,
                                          getattr(m, "mission_type", 0))

    def _on_setup_signing(self, m: Any) -> None:
        self._notice("setup", SEV_WARNING, "SETUP_SIGNING ignored: the key comes from [gcs] key_file")

    # ---- output ----------------------------------------------------------------------------------

    def _housekeeping(self, now: int) -> None:
        if now - self._snap_at >= SNAPSHOT_MIN_NS:
            old = self._snap if self._snap_told else None
            self._snap, self._snap_at, self._snap_told = self.port.snapshot(), now, True
            for severity, text in telemetry.status_changes(old, self._snap):
                self._text(severity, text)
        if now >= self._hb_due:
            telemetry.send_slow(self._conn.mav, self._snap, self.stats(), self._boot_ms(now))
            self._hb_due = max(self._hb_due + S, now + S // 2)
        if now >= self._tel_due:
            telemetry.send_fast(self._conn.mav, self._snap, self._boot_ms(now))
            self._tel_due = max(self._tel_due + self._tel_period, now + self._tel_period // 2)
        if self._manual_active and now - self._manual_at > self.g.manual_timeout_s * S:
            self._manual_active = False
            self.counters["manual_timeouts"] += 1
            self.port.manual_input(0.0, 0.0, now)
            self._text(SEV_WARNING, f"MANUAL_CONTROL timeout ({self.g.manual_timeout_s} s): zero speed")
        if now - self._gcs_seen_ns > self.g.timeout_s * S and (self._gcs_present or self._gcs_check_at_boot):
            self._gcs_present = self._gcs_check_at_boot = False
            self._gcs_lost()

    def _gcs_lost(self) -> None:
        """Once per loss of the ground station's heartbeat (and once at boot if none came)."""
        if not self.g.required:
            log.info("gcs link: no ground-station heartbeat for %.1f s", self.g.timeout_s)
        elif not self._failsafe_latched:
            self._failsafe_latched = True
            self.counters["gcs_failsafes"] += 1
            self.port.gcs_failsafe(self.g.failsafe_action)
            self._text(SEV_CRITICAL, f"GCS lost for {self.g.timeout_s} s: failsafe {self.g.failsafe_action}")

    def _text(self, severity: int, text: str) -> None:
        self._status_text.send(self._conn.mav, severity, text)

    def _notice(self, key: str, severity: int, text: str) -> None:
        now = self._clock()
        if now - self._notice_at.get(key, -NOTICE_PERIOD_NS) >= NOTICE_PERIOD_NS:
            self._notice_at[key] = now
            self._text(severity, text)

    def _boot_ms(self, now: int) -> int:
        return ((now - self._t0) // 1_000_000) & 0xFFFFFFFF


def _default_scheduler() -> None:
    """Put the calling (link) thread on the default scheduler.

    A thread inherits its creator's policy: started by a loop running SCHED_FIFO ([realtime]
    sched_priority), the link would compete with the tick at real-time priority. Lowering one's own
    priority is always permitted.
    """
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):     # not Linux, or a sandbox that forbids the call
        pass


def _whole(x: float) -> int | None:
    """A float command parameter as an integer, or None for NaN, infinities and fractions."""
    return int(x) if math.isfinite(x) and x == int(x) else None


def _pid(raw: Any) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = raw.decode("ascii", "replace")
    return raw.rstrip("\x00").strip()


__all__ = ["GcsLink", "GcsError"]
