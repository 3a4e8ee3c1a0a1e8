"""`tests.hil_sim run --console [PORT]`: the vehicle program's browser console on the simulated vehicle.

The run switches to the realtime clock (a person drives it), runs the vehicle program in its own
process (the console is part of it) and stays disarmed until someone arms it from the page; it ends
on completion, leaving the course, the time limit or Ctrl-C. The console listens on loopback only;
its password is `[console] password` from --config when set, else a new random one per run.
"""
from __future__ import annotations

import secrets

DEFAULT_PORT = 8080
# The world renders in real time on a PC that also runs a browser (and, in CI, other jobs): a late
# frame or a stalled simulator process must not fault the vehicle a person is driving, so the
# timeouts are the lenient end of their ranges (the vehicle's defaults: 100, 250 and 300 ms).
LENIENT = {"camera": {"frame_timeout_ms": 500}, "drive": {"command_timeout_ms": 1000},
           "link": {"link_timeout_ms": 1000}}


def console_tables(cfg, port: int) -> tuple[dict, str]:
    """The vehicle overlay's [console] table and the password to print."""
    password = cfg.console.password or secrets.token_urlsafe(9)
    tables = {name: dict(keys) for name, keys in LENIENT.items()}
    tables["console"] = {"enabled": True, "bind": "127.0.0.1", "port": port, "password": password}
    return tables, password


def console_banner(port: int, password: str) -> str:
    return f"console: http://127.0.0.1:{port}/  (password: {password})"
