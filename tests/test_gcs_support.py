"""Shared pieces of the ground-station tests: a vehicle double for the loop, a pymavlink GCS, a fake
clock and the waits.

The double stands in for firmware/loop.py only; the MAVLink side (sockets, pymavlink on both ends,
MAVProxy) is real. The one test here checks the double keeps to the VehiclePort interface, so the
other tests exercise the interface the loop will implement and not an invented one. (These are
fixtures shared by the tests/test_gcs_*.py files; they stay here rather than in tests/conftest.py.)
"""
from __future__ import annotations

import inspect
import threading
import time
from pathlib import Path
from typing import Any, Callable

from firmware.config import Config, load_config
from firmware.gcs import GcsLink, VehiclePort, GcsView
from firmware.gcs.pymav import mavutil

mav = mavutil.mavlink
GCS_SYSID, GCS_COMPID = 255, 190
S = 1_000_000_000


class FakeClock:
    """Monotonic nanoseconds that move only when the test says (`GcsLink(clock=...)`)."""

    def __init__(self, start_ns: int = 1000 * S) -> None:
        self.ns = start_ns

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> int:
        self.ns += round(seconds * S)
        return self.ns


class VehicleDouble:
    """Implements VehiclePort like the loop will: a lock-protected state, requests recorded."""

    def __init__(self, state: str = "READY", clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.lock = threading.Lock()
        self.clock = clock             # stamps the failsafe calls (the link's clock in clocked tests)
        self.state, self.armed, self.mode = state, False, "HOLD"
        self.arm_refusal = ""          # non-empty: request_arm refuses with this reason
        self.calls: list[tuple[Any, ...]] = []
        self.manual: list[tuple[float, float, int]] = []
        self.params: list[tuple[dict[str, Any], Config]] = []
        self.failsafes: list[tuple[str, int]] = []    # (action, clock ns when called)
        self.faults: tuple[str, ...] = ()

    def snapshot(self) -> GcsView:
        with self.lock:
            return GcsView(state=self.state, armed=self.armed, mode=self.mode, battery_mv=7400,
                                   line_angle_deg=12.5, steering_deg=4.2, curvature=0.8,
                                   line_found_ratio=0.9, loop_jitter_us=150.0, camera_ok=True,
                                   link_ok=True, mcu_ok=not self.faults, faults=self.faults,
                                   mcu_crc_errors=3, mcu_watchdog_trips=1)

    def request_arm(self) -> tuple[bool, str]:
        with self.lock:
            self.calls.append(("arm",))
            if self.arm_refusal:
                return False, self.arm_refusal
            self.armed = True
            return True, ""

    def request_disarm(self) -> tuple[bool, str]:
        with self.lock:
            self.calls.append(("disarm",))
            self.armed = False
            return True, ""

    def request_mode(self, mode: str) -> tuple[bool, str]:
        with self.lock:
            self.calls.append(("mode", mode))
            self.mode = self.state = mode
            return True, ""

    def manual_input(self, speed: float, steer: float, t_ns: int) -> None:
        with self.lock:
            self.manual.append((speed, steer, t_ns))

    def apply_params(self, changes: dict[str, Any], cfg: Config) -> None:
        with self.lock:
            self.params.append((dict(changes), cfg))

    def gcs_failsafe(self, action: str) -> None:
        with self.lock:
            self.failsafes.append((action, self.clock()))
            self.mode = self.state = "HOLD"

    def count(self, name: str) -> int:
        with self.lock:
            return sum(1 for c in self.calls if c[0] == name)


def gcs_config(tmp_path: Path, **gcs: Any) -> tuple[Config, Path]:
    """The defaults plus an overlay enabling the link on a free loopback port, and that overlay."""
    lines = ["# test overlay", "[gcs]"]
    gcs.setdefault("enabled", True)
    if "url" not in gcs:
        lines.append('url = "udpin:127.0.0.1:0"  # any free port')
    for key, value in gcs.items():
        lines.append(f"{key} = " + (f'"{value}"' if isinstance(value, str) else
                                    str(value).lower() if isinstance(value, bool) else repr(value)))
    overlay = tmp_path / "overlay.toml"
    overlay.write_text("\n".join(lines) + "\n")
    return load_config(overlay=overlay), overlay


class Gcs:
    """A ground station on loopback UDP: pymavlink, optionally signing with `key`."""

    def __init__(self, link: GcsLink | int, key: bytes | None = None, sysid: int = GCS_SYSID) -> None:
        """`link`: a GcsLink in this process, or the UDP port of a vehicle program listening on
        127.0.0.1 (`udpin:127.0.0.1:PORT`)."""
        port = link if isinstance(link, int) else link.local_address[1]
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                            source_component=GCS_COMPID)
        if key is not None:
            self.m.setup_signing(key, sign_outgoing=True)
        self.texts: list[str] = []          # every STATUSTEXT seen, chunks joined
        self._chunks: dict[int, list[str]] = {}

    def close(self) -> None:
        self.m.close()

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, mtype: str | list[str], cond=lambda m: True, timeout: float = 5.0) -> Any:
        """The first message of `mtype` satisfying `cond` within `timeout` s, else None."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.m.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            self._note(m)
            types = [mtype] if isinstance(mtype, str) else mtype
            if m.get_type() in types and cond(m):
                return m
        return None

    def connect(self, timeout: float = 5.0) -> Any:
        """Send heartbeats until the vehicle's HEARTBEAT comes back; that HEARTBEAT."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.heartbeat()
            hb = self.recv("HEARTBEAT", timeout=0.3)
            if hb is not None:
                return hb
        return None

    def drain(self, seconds: float = 0.2) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.m.recv_match(blocking=True, timeout=0.05)
            if m is not None:
                self._note(m)

    def pending(self) -> list[Any]:
        """Every message already arrived (loopback UDP delivers within the sender's call)."""
        out = []
        while (m := self.m.recv_match(blocking=False)) is not None:
            self._note(m)
            out.append(m)
        return out

    def _note(self, m: Any) -> None:
        if m.get_type() != "STATUSTEXT":
            return
        if m.id == 0:
            self.texts.append(m.text)
            return
        parts = self._chunks.setdefault(m.id, [])
        parts.append(m.text)
        if len(m.text.encode()) < 50:
            self.texts.append("".join(self._chunks.pop(m.id)))

    def text(self, pred, timeout: float = 5.0) -> str | None:
        """A STATUSTEXT (seen before or arriving within `timeout`) for which pred(text) holds."""
        end = time.monotonic() + timeout
        while True:
            for t in self.texts:
                if pred(t):
                    return t
            if time.monotonic() >= end:
                return None
            m = self.m.recv_match(blocking=True, timeout=0.1)
            if m is not None:
                self._note(m)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)

    def ack(self, cmd: int, timeout: float = 5.0) -> Any:
        return self.recv("COMMAND_ACK", lambda m: m.command == cmd, timeout)

    def param(self, pid: str, timeout: float = 5.0) -> Any:
        return self.recv("PARAM_VALUE", lambda m: m.param_id == pid, timeout)


def wait_until(pred, timeout: float = 5.0, step: float = 0.02) -> bool:
    """Poll `pred` every `step` s until it holds (True) or `timeout` s of real time pass (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def poll_until(link: GcsLink, pred, timeout: float = 5.0) -> bool:
    """Run a thread-less link (`GcsLink.open()`) pass by pass until `pred` holds (True) or `timeout`
    s of real time pass (False). Its clock does not move: only the input it reads changes it."""
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() >= end:
            return False
        link.poll(0.01)
    return True


def test_double_implements_the_vehicle_port() -> None:
    methods = [(n, f) for n, f in inspect.getmembers(VehiclePort, inspect.isfunction) if not n.startswith("_")]
    assert {n for n, _ in methods} == {"snapshot", "request_arm", "request_disarm", "request_mode",
                                       "manual_input", "apply_params", "gcs_failsafe"}
    for name, proto in methods:
        impl = getattr(VehicleDouble, name, None)
        assert impl is not None, f"VehicleDouble lacks {name}"
        assert list(inspect.signature(impl).parameters) == list(inspect.signature(proto).parameters), name
