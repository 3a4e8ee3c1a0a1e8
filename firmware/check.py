"""`python -m firmware check`: the preflight an operator runs after wiring, before enabling the service.

It opens the configured camera and MCU link, waits for the MCU's HELLO, then watches both for about
a second: versions (protocol, firmware, build id, board, drive type), the frame rate achieved, the
telemetry rate and the link counters. Each check prints one line; anything missing makes it exit 1
with the reason (the device, the port, the versions) and a hint. It never arms the MCU: it sends
only HELLO_REQUEST.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware import protocol as P
from firmware.config import Config, ConfigError, load_config
from firmware.install import UNIT_PATH

SNIFF_S = 0.5   # how long to listen for raw frames when HELLO does not come
UNIT_FILE = Path(UNIT_PATH)     # where `python -m firmware install` puts the unit


@dataclass
class Report:
    """The lines printed so far and the names of the checks that failed."""
    name: str = "check"
    failed: list[str] = field(default_factory=list)

    def ok(self, what: str, text: str) -> None:
        print(f"{self.name}: {what:<10} ok    {text}", flush=True)

    def fail(self, what: str, text: str) -> None:
        self.failed.append(what)
        print(f"{self.name}: {what:<10} FAIL  {text}", flush=True)

    def info(self, what: str, text: str) -> None:
        print(f"{self.name}: {what:<10}       {text}", flush=True)


def _wiring_hint(cfg: Config) -> str:
    link = cfg.link
    if link.kind == "can":
        return (f"check CANH/CANL and GND, 120 ohm termination at both ends, the bit rate "
                f"([link] bitrate = {link.bitrate}) and node id ([link] node_id = {link.node_id}), "
                "and that the MCU is powered and flashed (tools/flash.py)")
    return (f"check the wiring (MCU TX -> computer RX, MCU RX -> computer TX, common GND), the baud "
            f"rate ([link] baud = {link.baud}), that the MCU is powered and flashed (tools/flash.py), "
            "and that BOOT0 is low (the MCU is not sitting in its ROM bootloader)")


def _sniff_versions(port: str, baud: int, seconds: float) -> set[int]:
    """Protocol versions in CRC-valid frames on a serial port (the decoder drops foreign versions)."""
    from firmware.hal.serial_link import open_serial   # the link's DTR/RTS levels: no MCU reset
    seen: set[int] = set()
    try:
        with open_serial(port, baud, timeout=0.05) as ser:
            deadline = time.monotonic() + seconds
            buf = b""
            while time.monotonic() < deadline:
                buf += ser.read(4096)
            for chunk in buf.split(b"\0")[1:-1]:   # the first and last may be partial
                try:
                    content = P.cobs_decode(chunk)
                except Exception:
                    continue
                if len(content) >= 6 and P.crc16(content[:-2]) == int.from_bytes(content[-2:], "little"):
                    seen.add(content[0])
    except (OSError, ValueError):
        pass
    return seen


def _hello_line(hello: P.Hello, cfg: Config) -> tuple[str, str | None]:
    drive = {P.DRIVE_DIFFERENTIAL: "differential", P.DRIVE_ACKERMANN: "ackermann"}.get(
        hello.drive_type, str(hello.drive_type))
    board = P.BOARD_NAMES.get(hello.board, f"unknown ({hello.board})")
    text = (f"protocol {hello.protocol_version}, firmware {hello.fw_version}, build id "
            f"0x{hello.build_id:08x}, board {board}, drive type {drive}")
    note = None
    if drive != cfg.drive.type:
        note = (f"the MCU boots as {drive}, the config says [drive] type = {cfg.drive.type!r}; "
                "the loop sets it by PARAM_SET at start")
    return text, note


def _open_camera(cfg: Config, rep: Report):
    from firmware.hal.camera import CameraError, open_camera
    c = cfg.camera
    try:
        cam = open_camera(c)
    except CameraError as exc:
        hint = ""
        if c.backend == "v4l2":
            hint = " (list cameras with `v4l2-ctl --list-devices`; docs/deploy.md, Camera)"
        rep.fail("camera", f"{exc}{hint}")
        return None
    except ImportError as exc:
        rep.fail("camera", f"camera {c.backend} {c.device}: backend not available: {exc}")
        return None
    rep.ok("camera", f"{cam.label}: open")
    return cam


def _open_link(cfg: Config, rep: Report, hello_timeout_s: float):
    from firmware.hal.link import LinkClosed, LinkError, LinkTimeout, open_link
    where = cfg.link.port if cfg.link.kind == "serial" else f"{cfg.link.interface} {cfg.link.channel}"
    try:
        link = open_link(cfg.link)
    except LinkError as exc:
        hint = ""
        if "busy" in str(exc):
            hint = " (is the service running? `sudo systemctl stop ains` first)"
        rep.fail("link", f"{exc}{hint}")
        return None
    rep.ok("link", f"{cfg.link.kind} {where}" + (f" at {cfg.link.baud} baud" if cfg.link.kind == "serial" else ""))
    try:
        hello = link.wait_hello(hello_timeout_s)
    except LinkTimeout:
        rx_bad = link.counters.rx_errors
        versions: set[int] = set()
        if cfg.link.kind == "serial" and rx_bad:
            link.close()
            versions = _sniff_versions(cfg.link.port, cfg.link.baud, SNIFF_S) - {P.PROTOCOL_VERSION}
        if versions:
            v = ", ".join(str(x) for x in sorted(versions))
            rep.fail("mcu", f"{where}: the MCU speaks protocol version {v}, this program speaks "
                            f"{P.PROTOCOL_VERSION}: flash the matching MCU firmware (tools/flash.py)")
        else:
            seen = f" ({rx_bad} garbled frames received: wrong baud rate?)" if rx_bad else " (nothing received)"
            rep.fail("mcu", f"{where}: no HELLO from the MCU within {hello_timeout_s:g} s{seen}: "
                            + _wiring_hint(cfg))
        link.close()
        return None
    except LinkClosed as exc:  # the port went away while waiting (unplugged, hung up)
        rep.fail("mcu", f"{exc}: the port closed while waiting for HELLO (adapter unplugged, or "
                        "another program took it?)")
        link.close()
        return None
    except LinkError as exc:   # a HELLO of another protocol version: the link names both
        rep.fail("mcu", f"{exc}: flash the matching MCU firmware (tools/flash.py)")
        link.close()
        return None
    text, note = _hello_line(hello, cfg)
    rep.ok("mcu", "HELLO: " + text)
    if note:
        rep.info("mcu", note)
    return link


def _as_bgr(frame: np.ndarray, encoding: str, cfg: Config) -> np.ndarray:
    """The last frame as BGR (a camera's own bytes decoded), for its size and mean level."""
    if encoding == "BGR3":
        return frame
    from firmware.vision.decode import to_bgr
    bgr = np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8)
    to_bgr(frame, encoding, bgr)
    return bgr


def _watch(cam, link, cfg: Config, seconds: float, rep: Report) -> None:
    """Grab frames and poll telemetry side by side for `seconds`; report rates and counters."""
    frame = cam.frame_buffer() if cam is not None else None   # BGR, or the camera's own bytes
    frames, first, last = 0, 0, 0
    t0_telem = link.telemetry_count if link else 0
    start = time.monotonic_ns()
    end = start + int(seconds * 1e9)
    while True:
        now = time.monotonic_ns()
        if now >= end:
            break
        if cam is not None and cam.grab_into(frame):
            frames += 1
            last = now
            first = first or now
        if link is not None:
            link.poll()
        time.sleep(0.001)
    elapsed = (end - start) / 1e9
    if cam is not None:
        if frames == 0:
            rep.fail("frames", f"{cam.label}: opened but delivered no frame in {elapsed:.1f} s")
        else:
            fps = (frames - 1) / ((last - first) / 1e9) if frames > 1 and last > first else 0.0
            bgr = _as_bgr(frame, cam.encoding, cfg)
            what = "" if cam.encoding == "BGR3" else f" as {cam.encoding} bytes"
            rep.ok("frames", f"{frames} frames in {elapsed:.1f} s: {fps:.1f} fps achieved "
                             f"(asked {cfg.camera.fps}){what}, {bgr.shape[1]}x{bgr.shape[0]}, "
                             f"mean level {float(bgr.mean()):.0f}/255")
    if link is not None:
        n = link.telemetry_count - t0_telem
        t = link.telemetry
        if n == 0:
            rep.fail("telemetry", f"no TELEMETRY from the MCU in {elapsed:.1f} s after its HELLO")
        else:
            rep.ok("telemetry", f"{n / elapsed:.1f} Hz, state {P.MCU_STATE_NAMES.get(t.state, t.state)}, "
                                f"faults {P.fault_names(t.faults) if t.faults else 'none'}, battery {t.battery_mv / 1000:.2f} V, "
                                f"uptime {t.uptime_ms / 1000:.1f} s")
        c = link.counters
        rep.info("counters", "computer: " + ", ".join(f"{k} {v}" for k, v in c.as_dict().items()))
        if n:
            rep.info("counters", f"MCU: frames_ok {t.frames_ok}, crc_errors {t.crc_errors}, "
                                 f"length_errors {t.length_errors}, unknown_types {t.unknown_types}, "
                                 f"stale_seq {t.stale_seq}, watchdog_trips {t.watchdog_trips}")
        if c.rx_errors or (n and (t.crc_errors or t.length_errors)):
            rep.info("counters", "frames were dropped: check the baud rate, cable length and ground")


def next_step(unit: Path = UNIT_FILE) -> str:
    """What to do after a good check: enable the service, or install it first when it is not there."""
    if unit.exists():
        return "sudo systemctl enable --now ains"
    return ("install the service (sudo .venv/bin/python -m firmware install), then "
            "sudo systemctl enable --now ains; docs/deploy.md")


def main(argv: list[str], command: str = "check") -> int:
    p = argparse.ArgumentParser(prog=f"python -m firmware {command}", description=(
        "Preflight: open the camera and the MCU link, wait for HELLO, report versions, frame rate "
        "and link counters. Never arms the MCU."))
    p.add_argument("--config", help="configuration file (default: firmware/config.toml)")
    p.add_argument("--overlay", help="overlay laid over it (e.g. /etc/ains/config.toml)")
    p.add_argument("--seconds", type=float, default=1.0, help="how long to watch frames and telemetry")
    p.add_argument("--hello-timeout", type=float, default=None,
                   help="seconds to wait for HELLO (default: [link] hello_timeout_s)")
    args = p.parse_args(argv)
    rep = Report(command)
    try:
        cfg = load_config(args.config, args.overlay)
    except ConfigError as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return 2
    rep.ok("config", " + ".join(cfg.sources))
    cam = _open_camera(cfg, rep)
    link = _open_link(cfg, rep, args.hello_timeout or cfg.link.hello_timeout_s)
    try:
        if cam is not None or link is not None:
            _watch(cam, link, cfg, max(0.1, args.seconds), rep)
    finally:
        if cam is not None:
            cam.close()
        if link is not None:
            link.close()
    if rep.failed:
        print(f"{command}: FAILED: {', '.join(rep.failed)}", flush=True)
        return 1
    print(f"{command}: all checks passed; next: {next_step()}", flush=True)
    return 0
