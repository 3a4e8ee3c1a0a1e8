"""The conversation with the MCU over the link: boot, configure, watch, retune, shut down.

    session = McuSession(cfg, link, events, pacer, notifier, clock)
    session.service(now, in_boot)      # the link task: reconnect, drain telemetry, boot when due,
                                       # MCU state changes, refused parameters, FAULT messages
    session.act(ACT_* bits, now)       # what the state machine decided: ARM / DISARM / CLEAR_FAULTS
    session.send_drive_changes(old_drive, new_drive)   # a retune: PARAM_SET of what changed
    session.shutdown(reason)           # zero speed and DISARM, wait briefly for the MCU to confirm

Boot (only in the vehicle state BOOT, so the vehicle is disarmed): wait for HELLO, check the
protocol version, send every `[drive]` value (PARAM_SET, each acknowledged). It blocks; the pacer
is told, and the systemd watchdog is fed meanwhile through the link's `on_wait`. Everything seen is
pushed as an event with the values of that moment (firmware/events.py).
"""
from __future__ import annotations

import logging
import time

from firmware import events as E
from firmware import protocol as P
from firmware import vehicle_state as VS
from firmware.config import Config
from firmware.hal.link import Link, LinkError

log = logging.getLogger("ains")

BOOT_RETRY_NS = 1_000_000_000


class McuSession:
    """What the loop knows about the MCU beyond one telemetry record; owned by the loop's thread."""

    __slots__ = ("cfg", "link", "events", "pacer", "notifier", "clock", "booted", "version_ok",
                 "mcu_version", "link_ok", "_connected", "_boot_retry_ns", "_ready_sent",
                 "_mcu_state", "_fault_events", "_param_acks")

    def __init__(self, cfg: Config, link: Link, events: E.EventRing, pacer, notifier, clock) -> None:
        self.cfg = cfg
        self.link = link
        self.events = events
        self.pacer = pacer
        self.notifier = notifier
        self.clock = clock
        self.booted = False             # HELLO seen and [drive] sent since the link last came up
        self.version_ok = True          # False: the MCU speaks another protocol version
        self.mcu_version = 0            # the protocol version of the MCU's last HELLO (0: none yet)
        self.link_ok = False            # connected and telemetry fresh
        self._connected = True
        self._boot_retry_ns = 0
        self._ready_sent = False
        self._mcu_state = -1
        self._fault_events = 0
        self._param_acks = 0
        link.on_wait = notifier.watchdog    # the boot's HELLO and PARAM_SET waits

    def service(self, now: int, in_boot: bool) -> bool:
        """The link task's MCU part; True when it blocked (booted or tried to)."""
        link = self.link
        if not link.connected:
            link.service(now)
            if link.connected:
                self.events.push(E.EV_LINK_UP, link.counters.reconnects, now)
        link.poll()
        connected = link.connected
        if self._connected and not connected:
            self.events.push(E.EV_LINK_LOST, 0, now, text=link.last_error or link.port)
        if not connected:
            self.booted = False                 # whoever answers next must be booted again
            self.version_ok = True
        self._connected = connected
        ok = connected and not link.link_lost(now)
        if self.link_ok and connected and not ok:
            self.events.push(E.EV_LINK_STALE, (now - link.telemetry_ns) // 1_000_000, now)
            self.booted = False                 # a UART stays open while the MCU restarts: an MCU
            self.version_ok = True              # silent this long is booted again when it speaks
        self.link_ok = ok
        blocked = False
        if connected and not self.booted and self.version_ok and in_boot \
                and now >= self._boot_retry_ns:
            self._boot(now)
            blocked = True
        self._watch(now)
        return blocked

    def _watch(self, now: int) -> None:
        """MCU state changes, refused parameters and FAULT messages since the last call."""
        link = self.link
        state = link.telemetry.state
        if state != self._mcu_state and link.telemetry_count:
            self.events.push(E.EV_MCU_STATE, (self._mcu_state & 0xFF) | state << 8, now)
            self._mcu_state = state
        if link.param_acks != self._param_acks:     # the boot's own exchanges check theirs
            self._param_acks = link.param_acks
            ack = link.param_ack                    # (the newest, when several came in one poll)
            if ack.status != P.ACK_OK and self.booted:
                self.events.push(E.EV_PARAM_REFUSED, ack.id | ack.status << 8, now,
                                 value=ack.value)
        if link.fault_events != self._fault_events:
            self._fault_events = link.fault_events
            f = link.last_fault
            self.events.push(E.EV_MCU_FAULT, f.fault | f.faults << 16 | f.state << 32, now)

    def _boot(self, now: int) -> None:
        """HELLO, version check, PARAM_SET of [drive]: blocking, only in BOOT (vehicle disarmed)."""
        link = self.link
        cfg = self.cfg
        self.pacer.blocked(True)
        try:
            hello = link.wait_hello(cfg.link.hello_timeout_s)
            arg, build_id = E.pack_hello(hello)
            self.events.push(E.EV_HELLO, arg, now, value=build_id)
            self.mcu_version = hello.protocol_version       # the snapshot shows what it speaks
            link.configure(cfg.drive, cfg.link.hello_timeout_s)
        except LinkError as exc:
            hello = link.hello
            if hello is not None and hello.protocol_version != P.PROTOCOL_VERSION:
                self.version_ok = False
                self.mcu_version = hello.protocol_version
                self.events.push(E.EV_VERSION, hello.protocol_version, now)
            else:
                self.events.push(E.EV_BOOT_FAILED, 0, now, text=str(exc))
                self._boot_retry_ns = now + BOOT_RETRY_NS
            return
        finally:
            self.pacer.blocked(False)
        self.booted = True
        self.link_ok = not link.link_lost(self.clock.now_ns())
        self.events.push(E.EV_CONFIGURED, 0, now)
        if not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready()

    def act(self, act: int, now: int) -> None:
        """Send what the state machine decided this tick (ACT_* bits)."""
        link = self.link
        if act & VS.ACT_DISARM:
            link.disarm()
            self.events.push(E.EV_DISARM, 0, now)
        if act & VS.ACT_CLEAR:
            link.clear_faults()
            self.events.push(E.EV_CLEAR, 0, now)
        if act & VS.ACT_ARM:
            link.arm()
            self.events.push(E.EV_ARM, 0, now)

    def send_drive_changes(self, old_drive, new_drive) -> int:
        """PARAM_SET each [drive] value that a retune changed; how many were sent. When the link is
        down nothing is sent: the boot after the reconnect sends all of [drive]. Their PARAM_ACKs
        are checked by service()."""
        if not self.link.connected:
            return 0
        before = dict(P.params_from_drive(old_drive))
        sent = 0
        for pid, value in P.params_from_drive(new_drive):
            if before[pid] != value:
                self.link.param_set(pid, value)
                sent += 1
        return sent

    def shutdown(self, reason: str) -> None:
        """Zero speed and DISARM, wait up to 0.5 s for the MCU to leave ARMED/STOPPING."""
        link = self.link
        if not link.connected:
            return
        self.pacer.blocked(True)
        for _ in range(3):
            link.send_setpoint(0, 0)
        link.disarm()
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            link.poll()
            t = link.telemetry
            if link.telemetry_ns and t.state != P.STATE_ARMED and t.state != P.STATE_STOPPING:
                break
            time.sleep(0.005)               # paces polling the MCU's reply, not a test wait
        self.pacer.blocked(False)
        log.info("loop: %s: zero speed and DISARM sent (MCU %s)", reason,
                 E.mcu_state_name(link.telemetry.state))
