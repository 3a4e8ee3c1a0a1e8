"""Notifier against a real AF_UNIX datagram socket, as systemd would hold it."""
from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path
from types import SimpleNamespace

import pytest

from firmware.hal import sdnotify
from firmware.hal.sdnotify import Notifier


def _recv_all(sock: socket.socket) -> list[bytes]:
    out = []
    sock.setblocking(False)
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


@pytest.fixture
def path_socket(tmp_path: Path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify")
    sock.bind(path)
    yield sock, path
    sock.close()


def test_messages_arrive_in_order(path_socket) -> None:
    sock, path = path_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    with Notifier(env) as n:
        assert n.enabled and n.watchdog_interval_ns == 2_000_000_000
        n.ready()
        n.status("FOLLOWING 30.0 Hz")
        n.watchdog()
        n.stopping()
    assert _recv_all(sock) == [b"READY=1", b"STATUS=FOLLOWING 30.0 Hz", b"WATCHDOG=1", b"STOPPING=1"]
    assert n.errors == 0


def test_abstract_namespace_socket() -> None:
    name = "ains-test-" + uuid.uuid4().hex
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.enabled
        n.ready()
        n.status("two\nlines")
        assert _recv_all(sock) == [b"READY=1", b"STATUS=two lines"]
        n.close()
        n.close()   # twice is fine
    finally:
        sock.close()


def test_watchdog_is_rate_limited_to_four_per_interval(path_socket) -> None:
    sock, path = path_socket
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "600000000"})  # 600 s: gap 150 s
    for _ in range(1000):
        n.watchdog()
    assert _recv_all(sock) == [b"WATCHDOG=1"]


def test_watchdog_every_call_when_interval_tiny(path_socket, monkeypatch) -> None:
    sock, path = path_socket
    # The notifier's clock, 300 ns a call: each call comes after the 250 ns gap, on any machine.
    ticks = iter(range(0, 300 * 50, 300))
    monkeypatch.setattr(sdnotify, "time", SimpleNamespace(monotonic_ns=lambda: next(ticks)))
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1"})   # 1 us interval: a 250 ns gap
    for call in range(50):
        n.watchdog()
        assert _recv_all(sock) == [b"WATCHDOG=1"], f"call {call} sent no ping (or more than one)"
    assert n.errors == 0


def test_no_watchdog_when_not_enabled_or_for_another_pid(path_socket) -> None:
    sock, path = path_socket
    for env in ({"NOTIFY_SOCKET": path},
                {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)},
                {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "junk"}):
        n = Notifier(env)
        assert n.watchdog_interval_ns == 0
        n.watchdog()
        n.close()
    assert _recv_all(sock) == []


def test_noop_without_notify_socket(monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and n.watchdog_interval_ns == 0
    n.ready(); n.status("x"); n.watchdog(); n.stopping(); n.close()
    assert n.errors == 0


def test_vanished_socket_is_counted_not_raised(tmp_path: Path) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "gone")
    sock.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path})
    sock.close()
    os.unlink(path)
    n.ready()
    assert n.errors == 1
    assert not Notifier({"NOTIFY_SOCKET": str(tmp_path / "never")}).enabled
