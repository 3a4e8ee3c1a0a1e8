"""`tests.hil_sim run --console [PORT]`: the vehicle program's browser console on the simulated vehicle.

The run switches to the realtime clock (a person drives it), runs the vehicle program in its own
process (the console is part of it) and stays disarmed until someone arms it from the page; it ends
on completion, leaving the course, the time limit or Ctrl-C. The console listens on loopback only;
its password is `[console] password` from --config when set, else a new random one per run.
"""
from __future__ import annotations

import secrets

DEFAULT_PORT = 8080


def console_tables(cfg, port: int) -> tuple[dict, str]:
    """The vehicle overlay's [console] table and the password to print."""
    password = cfg.console.password or secrets.token_urlsafe(9)
    return {"console": {"enabled": True, "bind": "127.0.0.1", "port": port,
                        "password": password}}, password


def console_banner(port: int, password: str) -> str:
    return f"console: http://127.0.0.1:{port}/  (password: {password})"
