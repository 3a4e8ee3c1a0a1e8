"""The browser console (docs/console.md): live view, telemetry, drive, tune and STOP from a browser.

    server = ConsoleServer(cfg, loop.snapshots, loop.commands, frame_tap, tuner)
    server.start()          # its own thread (aiohttp on asyncio) and a live-view encoder thread
    server.stop()

It reads only the published snapshot and the frame tap and acts only through the command interface
and the shared tuning path (firmware/tuning.py), so the control loop never waits on it.
"""
from firmware.console.errors import ConsoleError
from firmware.console.server import ConsoleServer

__all__ = ["ConsoleError", "ConsoleServer"]
