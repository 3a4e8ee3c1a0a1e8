"""Open the ground-station endpoint named by one URL string, the way MAVProxy and QGC name links.

pymavlink's `mavlink_connection` guesses: a string it does not recognise may become a log file it
creates, so the URL is checked against the forms we support first and any failure to open becomes a
GcsError naming the URL.
"""
from __future__ import annotations

import re

from .errors import GcsError
from .pymav import mavutil

NET_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
UDP_CLIENT_TIMEOUT_S = 10     # udpin: stop sending to a ground station silent for this long
SERIAL = re.compile(r"(/dev/\S+|COM\d+)")


def check_url(url: str) -> str:
    """The URL's kind ('udpin', 'udpout', 'tcp', 'serial', …), or GcsError naming it."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in NET_SCHEMES:
        host, sep2, port = rest.rpartition(":")
        if not sep2 or not host or not port.isdigit() or int(port) > 65535:
            raise GcsError(f"[gcs] url {url!r}: expected {scheme}:HOST:PORT")
        return scheme
    if SERIAL.fullmatch(url):
        return "serial"
    raise GcsError(f"[gcs] url {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                   f"tcpin:HOST:PORT or a serial device (/dev/ttyUSB0)")


def open_endpoint(url: str, baud: int, system_id: int, component_id: int):
    """A pymavlink connection (mavfile) for `url`, MAVLink 2, robust parsing (bad bytes → BAD_DATA)."""
    kind = check_url(url)
    try:
        conn = mavutil.mavlink_connection(url, baud=baud, source_system=system_id,
                                          source_component=component_id, robust_parsing=True,
                                          udp_timeout=UDP_CLIENT_TIMEOUT_S, retries=1)
    except Exception as exc:   # socket.gaierror, OSError, serial.SerialException, ValueError …
        raise GcsError(f"[gcs] url {url!r}: cannot open: {exc}") from exc
    if kind == "serial" and not hasattr(conn, "port"):
        raise GcsError(f"[gcs] url {url!r}: not a serial device")
    conn.mav.robust_parsing = True
    return conn
