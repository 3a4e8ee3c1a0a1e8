"""pymavlink as the link uses it: the one import of it, and every workaround for its behaviour.

Each function below reaches into a pymavlink object (a `mavfile` connection or its `MAVLink`
parser) because pymavlink's public API does not do what the link needs; its docstring names the
pymavlink behaviour it works around (pymavlink 2.4.x). Nothing else in firmware/gcs touches
pymavlink's private state.
"""
from __future__ import annotations

import os
import select
import time
from typing import Any, Callable

# pymavlink picks its wire protocol from MAVLINK20 when it first loads a dialect, so the variable
# must be set before the import; we speak MAVLink 2
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil                 # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    # someone imported pymavlink earlier without MAVLINK20: its dialect is the MAVLink 1 one
    mavutil.set_dialect("common")

mavlink = mavutil.mavlink


def wait_readable(conn: Any, timeout_s: float) -> bool:
    """Wait up to `timeout_s` for input on `conn`; False on timeout or a closed descriptor.

    `mavfile.select` returns True at once (after a sleep) when `fd` is None and swallows only
    `select.error`; a TCP connection whose peer we dropped (`drop_tcp_peer`) keeps a stale `fd`,
    on which `select` raises ValueError. Here every such case is a plain wait of `timeout_s`.
    """
    sock = getattr(conn, "port", None)
    try:
        ready, _, _ = select.select([conn.fd if conn.fd is not None else sock], [], [], timeout_s)
    except (OSError, ValueError, TypeError):
        time.sleep(timeout_s)
        return False
    return bool(ready)


def is_udp(conn: Any) -> bool:
    """A UDP connection (`mavudp`): read datagram by datagram with `udp_socket`, not `conn.recv`."""
    return isinstance(conn, mavutil.mavudp)


def udp_socket(conn: Any) -> Any:
    """The socket of a UDP connection, for `recvfrom` of whole datagrams.

    `mavudp.recv` adds every sender to the telemetry list (`clients`), signed or not, valid or
    not; the link reads the socket itself and adds a peer with `add_udp_peer` only after a good
    frame from it.
    """
    return conn.port


def add_udp_peer(conn: Any, addr: tuple[str, int]) -> None:
    """Send our telemetry to `addr` too (udpin only; no-op otherwise).

    What `mavudp.recv` would have done for the peer; the stamp is wall-clock time because
    `mavudp.write` ages its clients with `time.time()` ([gcs] udpin drops a peer silent for 10 s).
    """
    if conn.udp_server:
        conn.clients.add(addr)
        conn.clients_last_alive[addr] = time.time()


def tcp_connected(conn: Any) -> bool:
    """A TCP connection (`tcp:` or `tcpin:`) with a live peer socket."""
    return (isinstance(conn, (mavutil.mavtcp, mavutil.mavtcpin)) and conn.port is not None
            and conn.fd == conn.port.fileno())


def drop_tcp_peer(conn: Any) -> None:
    """Close the TCP peer socket after it was readable but empty (the peer closed).

    `mavtcpin.recv` and `mavtcp.recv` (without autoreconnect) return b"" for a closed peer on
    every call while `select` keeps reporting it readable: a busy loop. Dropping the socket makes
    `tcpin` accept the next ground station (its `fd` back on the listening socket); for `tcp`
    `wait_readable` then just waits.
    """
    conn.port.close()
    conn.port = None
    if isinstance(conn, mavutil.mavtcpin):
        conn.fd = conn.listen.fileno()


def reset_parser(parser: Any) -> None:
    """Empty a `MAVLink` parser's buffer, as a new one would start.

    pymavlink has no reset: after an exception from `parse_char` (a hostile length, a struct
    error) or a dropped TCP peer its buffer holds a partial frame that would swallow the start of
    the next input.
    """
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


def rescan_after(parser: Any, bad: Any) -> None:
    """After a BAD_DATA frame `bad`, parse again from the byte after its start byte.

    The robust parser consumes a bad frame whole: a false start byte (0xFD in noise) takes the
    next bytes as its frame, and a real frame among them is lost. Putting back all but the first
    byte lets the next `parse_char(b"")` find it.
    """
    parser.buf = bytearray(bad.data[1:]) + parser.buf[parser.buf_index:]
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2


def replace_signature_check(conn: Any, check: Callable[[bytearray, int, int], bool]) -> None:
    """Make `conn`'s parser call `check(msgbuf, src_system, src_component)` for signed frames.

    `MAVLink.check_signature` stores a stream's timestamp before it compares the signature (one
    forged far-future frame locks the real ground station out; firmware/gcs/signing.py). The
    parser's `decode` calls `self.check_signature`, so an instance attribute replaces it.
    """
    conn.mav.check_signature = check


def keep_signing_clock(conn: Any, floor: Callable[[], int]) -> None:
    """Make `conn`'s signing timestamp read never below `floor()` (10 µs units since 2015).

    pymavlink sets `MAVLinkSigning.timestamp` once (`setup_signing`'s `initial_timestamp`) and then
    only adds one per frame signed or raises it to a newer accepted incoming one: on a vehicle that
    no ground station talks to it stands still, so its "new stream at most 60 s behind us" check
    never closes the replay window. Both the signer (`sign_packet`) and our signature check read
    the attribute, so a property on the signing state keeps both on the wall clock.
    """
    old = conn.mav.signing
    if isinstance(old, _FlooredSigning):
        old._floor = floor
        return
    new = _FlooredSigning.__new__(_FlooredSigning)
    state = dict(vars(old))
    new._stamp = state.pop("timestamp", 0)
    new.__dict__.update(state)
    new._floor = floor
    conn.mav.signing = new


class _FlooredSigning(mavlink.MAVLinkSigning):
    """pymavlink's signing state whose `timestamp` is at least the floor clock's (keep_signing_clock)."""

    @property
    def timestamp(self) -> int:
        return max(self._stamp, self._floor())

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._stamp = value


def local_address(conn: Any) -> tuple[str, int] | None:
    """The bound address of a UDP or TCP connection (`tcpin`: its listening socket), else None."""
    sock = getattr(conn, "listen", None) or getattr(conn, "port", None)
    try:
        return sock.getsockname() if sock is not None and hasattr(sock, "getsockname") else None
    except OSError:
        return None
