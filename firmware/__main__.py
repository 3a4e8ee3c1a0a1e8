"""`python -m firmware [run|check|install|uninstall] ...`: the vehicle program's composition root.

With no sub-command (or `run`) it runs the vehicle: arguments, logging, configuration, building the
parts (`build_vehicle`), signals, the run, shutdown and the exit code (0 ok, 1 start failed or the
simulator went away, 2 a configuration error). Sub-commands are imported only when used, so the
vehicle's start-up pays only for the loop. Test option: `--max-ticks N` ends the run after N ticks,
`--stats-json` prints the steady-state figures `{"stats": {...}}` at the end (bench/loop.py);
bench/alloc_probe.py measures allocation per tick on the same parts.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

import numpy as np

from firmware.config import Config, ConfigError, load_config
from firmware.logs import log, setup_logging

COMMANDS = {
    "check": "firmware.check",
    "install": "firmware.install",
    "uninstall": "firmware.install",
}


class StartError(Exception):
    """A start-up problem the user must fix; one line, exit 1."""


def warm_up(detector, controller, blank: np.ndarray, camera=None) -> None:
    """Run a new detector and controller on a blank frame (and on a blank buffer of what `camera`
    delivers, when that is its own bytes), so their lazy buffers exist before the first tick uses
    them; the controller then forgets that history."""
    raw = None
    if camera is not None and camera.encoding != "BGR3":
        raw = camera.frame_buffer()
        if camera.encoding == "MJPG":         # a decodable frame, so the sampler gets built
            import cv2
            jpeg = cv2.imencode(".jpg", blank)[1].ravel()
            raw[:jpeg.size] = jpeg
    for _ in range(3):
        controller.update(detector.detect(blank), blank, 0)
        if raw is not None:
            controller.update(detector.detect_encoded(raw, camera.encoding), blank, 0)
    controller.reset()


def _retune_builder(cfg0: Config):
    """Commands.retune's builder: a detector and controller for a new configuration, warmed up."""
    blank = np.zeros((cfg0.camera.height, cfg0.camera.width, 3), np.uint8)

    def build(cfg: Config) -> tuple:
        from firmware.controllers import make_controller
        from firmware.vision import LineDetector
        det, ctl = LineDetector(cfg), make_controller(cfg)
        warm_up(det, ctl, blank)
        return cfg, det, ctl

    return build


def _open_parts(cfg: Config, opened: list, notifier):
    """Open the devices in start-up order; `opened` collects what must be released on failure."""
    from firmware import vehicle_state as VS
    from firmware.controllers import make_controller
    from firmware.events import EventRing
    from firmware.hal.camera import camera_class
    from firmware.hal.clock import open_clock
    from firmware.hal.link import open_link
    from firmware.hal.pacer import Pacer
    from firmware.loop import Parts
    from firmware.mcu_session import McuSession
    from firmware.realtime import apply_realtime
    from firmware.vision import LineDetector       # its import is the slow one
    lp = cfg.loop
    if lp.clock == "sim" and cfg.camera.backend != "sim":
        raise StartError(f"[loop] clock = \"sim\" needs [camera] backend = \"sim\" "
                         f"(got {cfg.camera.backend!r})")
    realtime = apply_realtime(cfg.realtime, log)
    button = None
    if lp.arm_gpio >= 0:
        from firmware.hal.gpio import GpioButton
        button = GpioButton(lp.arm_gpio, lp.arm_gpio_active_low)
        button.open()
        opened.append(button)
    events = EventRing(256)
    detector, controller = LineDetector(cfg), make_controller(cfg)
    mission = _mission(cfg, events)
    bridge, kwargs = None, {}
    if lp.clock == "sim":                  # the HIL simulator: imported only when configured
        bridge = _attach_simulator(cfg)
        opened.append(bridge)
        kwargs = {"bridge": bridge}
    clock = open_clock(lp.clock, bridge, lp.spin_us)
    camera = camera_class(cfg.camera.backend)(cfg.camera, clock.now_ns, **kwargs)
    camera.open()
    opened.append(camera)
    link = open_link(cfg.link, clock.now_ns)
    opened.append(link)
    if bridge is not None:
        from firmware.hal.sim_pacer import SimPacer
        pacer = SimPacer(bridge, lambda: link.counters.tx_bytes)
    else:
        pacer = Pacer()
    warm_up(detector, controller, np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8),
            camera)
    session = McuSession(cfg, link, events, pacer, notifier, clock)
    return Parts(clock=clock, camera=camera, link=link, session=session, detector=detector,
                 controller=controller, sm=VS.VehicleStateMachine(cfg.loop), events=events,
                 pacer=pacer, notifier=notifier, mission=mission, button=button,
                 realtime_applied=realtime, **taps(cfg))


def taps(cfg: Config) -> dict:
    """The taps (firmware/taps.py) the enabled readers need, one of each shared by all of them,
    sized for the most demanding; None = no reader wants it (the tick then skips the copy)."""
    from firmware.taps import FrameTap, SnapshotTap
    frames = ticks = 0
    if cfg.record.enabled:
        from firmware.record import tap_slots
        f, t = tap_slots(cfg)
        frames, ticks = max(frames, f), max(ticks, t)
    if cfg.console.enabled:
        frames = max(frames, 4)             # the live view takes the newest frame only
    cam = cfg.camera
    return {"frame_tap": FrameTap(frames, cam.height, cam.width) if frames else None,
            "snapshot_tap": SnapshotTap(ticks, cfg.vision.bands) if ticks else None}


def start_readers(cfg: Config, loop):
    """The snapshot readers that run beside the loop in this process: the recorder (docs/recording.md).
    A reader that cannot start is logged and left out: it must not keep the vehicle from running."""
    from firmware.record import RecordError, start_recorder
    try:
        return start_recorder(cfg, loop.p)
    except RecordError as exc:
        log.warning("record: not recording: %s", exc)
        return None


def _mission(cfg: Config, events):
    if not cfg.mission.file:
        return None
    from firmware.mission import MissionError, MissionRunner, load_mission
    try:
        return MissionRunner(cfg, load_mission(cfg.mission.file, cfg), events)
    except MissionError as exc:
        raise StartError(f"[mission] file: {exc}") from exc


def _attach_simulator(cfg: Config):
    from firmware.hal.sim_shm import SimBridge, SimBridgeError
    try:
        return SimBridge.attach(cfg.camera.device, cfg.camera.open_timeout_s)
    except SimBridgeError as exc:
        raise StartError(str(exc)) from exc


def build_vehicle(cfg: Config, notifier=None):
    """Open every part and build the loop; StartError (or a part's own error) with one line, and
    what was opened is released again."""
    from firmware.controllers import ControllerError
    from firmware.hal.camera import CameraError
    from firmware.hal.gpio import GpioError
    from firmware.hal.link import LinkError
    from firmware.hal.sdnotify import Notifier
    from firmware.loop import VehicleLoop
    notifier = notifier or Notifier()
    opened: list = []
    try:
        parts = _open_parts(cfg, opened, notifier)
    except (StartError, CameraError, LinkError, ControllerError, GpioError, ValueError,
            OSError) as exc:
        for part in reversed(opened):
            part.close()
        raise StartError(str(exc)) from exc
    loop = VehicleLoop(cfg, parts, _retune_builder(cfg))
    log.info("loop: started: camera %s %s %dx%d, link %s %s, controller %s, %s pacing at %g Hz, "
             "clock %s", cfg.camera.backend, parts.camera.device, cfg.camera.width,
             cfg.camera.height, cfg.link.kind, parts.link.port, cfg.loop.controller,
             loop.scheduler.pacing, cfg.control_rate_hz, cfg.loop.clock)
    return loop


def release(loop, reason: str) -> None:
    """Zero speed and DISARM (loop.shutdown), then close every part; safe twice."""
    loop.shutdown(reason)
    p = loop.p
    p.notifier.stopping()
    for part in (p.link, p.camera, p.button, p.pacer):
        if part is not None:
            part.close()


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m firmware", description="Run the vehicle loop.")
    ap.add_argument("--config", help="configuration file laid over firmware/config.toml")
    ap.add_argument("--overlay", help="a second file laid over that (only the keys it changes)")
    ap.add_argument("--max-ticks", type=int, default=0, metavar="N",
                    help="test option: stop after N control ticks (0 = run until a signal)")
    ap.add_argument("--stats-json", action="store_true",
                    help="test option: at the end print one JSON line {\"stats\": ...} on stdout "
                         "(steady-state rate, jitter, tick CPU, frame-to-wire)")
    ap.add_argument("--quiet", action="store_true", help="log warnings and errors only")
    return ap.parse_args(argv)


def _gcs(cfg: Config, overlay):
    """The ground-station link (docs/gcs.md), settings checked before any device is opened."""
    from firmware.gcs import GcsLink
    from firmware.gcs.loop_port import LoopPort
    return GcsLink(cfg, LoopPort(), overlay=overlay)


def build_console(cfg: Config, loop, overlay):
    """The browser console (docs/console.md): the loop's frame tap (`taps()` sized it), the shared
    tuning path."""
    from firmware.console import ConsoleServer
    from firmware.tuning import Tuner
    tuner = Tuner(cfg, cfg.console.param_file or cfg.gcs.param_file or overlay)
    return ConsoleServer(cfg, loop.snapshots, loop.commands, loop.p.frame_tap, tuner)


def run(argv: list[str]) -> int:
    args = _parse(argv)
    setup_logging(logging.WARNING if args.quiet else logging.INFO)
    try:
        cfg = load_config(args.config, args.overlay)
    except ConfigError as exc:
        log.error("config: %s", exc)
        return 2
    gcs = None
    if cfg.gcs.enabled:
        from firmware.gcs import GcsError
        try:
            gcs = _gcs(cfg, args.overlay)
        except GcsError as exc:
            log.error("config: %s", exc)
            return 2
    try:
        loop = build_vehicle(cfg)
    except StartError as exc:
        log.error("start: %s", exc)
        return 1
    if gcs is not None:
        from firmware.gcs import GcsError
        gcs.port.bind(loop)
        try:
            gcs.start()
        except GcsError as exc:
            log.error("start: %s", exc)
            release(loop, "start failed")
            return 1
    console = None
    if cfg.console.enabled:
        from firmware.console import ConsoleError
        from firmware.tuning import TuningError
        try:
            console = build_console(cfg, loop, args.overlay)
            console.start()
        except (ConsoleError, TuningError) as exc:
            log.error("start: console: %s", exc)
            if gcs is not None:
                gcs.stop()
            release(loop, "start failed")
            return 1
        log.info("console: %s", console.url)
    signal.signal(signal.SIGTERM, lambda signum, frame: loop.commands.stop())
    signal.signal(signal.SIGINT, lambda signum, frame: loop.commands.stop())
    try:
        return _run_loop(loop, gcs, args, start_readers(cfg, loop))
    finally:
        if console is not None:
            console.stop()


def _run_loop(loop, gcs, args, recorder=None) -> int:
    from firmware.hal.pacer import PacerError
    rc, reason = 0, "signal"
    try:
        ran = loop.run(args.max_ticks)
        if args.max_ticks and ran >= args.max_ticks:
            reason = "max ticks"
        if args.stats_json:
            print(json.dumps({"stats": loop.stats()}), flush=True)
    except PacerError as exc:
        log.error("sim: %s", exc)
        reason, rc = "simulator gone", 1
    finally:
        if gcs is not None:
            gcs.stop()
        release(loop, reason)
        if recorder is not None:
            recorder.stop()                 # after release: the shutdown ticks are in the taps
    return rc


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in COMMANDS:
        module = __import__(COMMANDS[argv[0]], fromlist=["main"])
        return module.main(argv[1:], command=argv[0])
    if argv and argv[0] == "run":
        argv = argv[1:]
    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
