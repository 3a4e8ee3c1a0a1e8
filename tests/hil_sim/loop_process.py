"""The real vehicle program (`python -m firmware`) as the simulator's vehicle computer: its own
process, the sim camera and clock over the shared-memory bridge (firmware/hal/sim_shm.py)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from firmware import vehicle_state as VS
from firmware.protocol import STATE_ARMED
from firmware.hal.sim_shm import SimBridge
from tests.hil_sim.link_proxy import link_keys

LOOP_ATTACH_S = 60.0            # the vehicle program's start-up (imports OpenCV, numpy) on a busy machine
LOOP_TICK_S = 20.0              # one tick of the vehicle program may take this long (wall) before we give up
TICK_SLICE_S = 0.1              # ...checking that it still runs this often


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def write_overlay(path: Path, tables: dict[str, dict]) -> None:
    """A TOML overlay of plain tables (the vehicle program's --overlay)."""
    lines = []
    for name, keys in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in keys.items()]
        lines.append("")
    path.write_text("\n".join(lines))


class LoopProcess:
    """The real vehicle program (`python -m firmware`) with the sim camera and clock; ticks, frames and
    virtual time go through the sim bridge, its setpoints through the link proxy to the MCU."""

    def __init__(self, cfg, controller: str, port: Path, workdir: Path, world, gcs: str | None,
                 link: str = "uart", realtime: bool = False, wait_arm: bool = False,
                 vehicle_tables: dict | None = None, record: str | None = None) -> None:
        self.world = world
        shm_dir = Path("/dev/shm") if Path("/dev/shm").is_dir() else workdir
        self.shm_path = shm_dir / f"ains-sim-{os.getpid()}-{id(self) & 0xffff:x}"
        self.bridge = SimBridge.create(self.shm_path, cfg.camera.width, cfg.camera.height)
        try:
            self._start(cfg, controller, port, workdir, gcs, link, realtime, wait_arm,
                        vehicle_tables, record)
        except BaseException:        # a failed start, or a signal while it waits: the block goes too
            self.bridge.close()
            if getattr(self, "proc", None) is not None and self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            raise

    def _start(self, cfg, controller, port, workdir, gcs, link, realtime, wait_arm,
               vehicle_tables, record) -> None:
        """Write the overlay, start the vehicle program and wait until it attached to the bridge."""
        world = self.world
        tables = {
            "camera": {"backend": "sim", "device": str(self.shm_path)},
            # realtime: the loop's own monotonic clock, a tick per arriving frame (as on the vehicle)
            "loop": {"clock": "monotonic", "pacing": "camera"} if realtime else {"clock": "sim"},
            "link": link_keys(link, port),
            "vision": {"track": cfg.vision.track, "detect": list(cfg.vision.detect)},
        }
        tables["loop"].update({"auto_arm": not wait_arm, "controller": controller,
                               "speed_m_s": cfg.loop.speed_m_s})
        if gcs:
            tables["gcs"] = {"enabled": True, "url": gcs}
        if cfg.record.enabled:
            from tests.hil_sim.record import record_keys
            tables["record"] = record_keys(record)
        for name, keys in (vehicle_tables or {}).items():
            tables.setdefault(name, {}).update(keys)
        self.overlay = workdir / "vehicle_overlay.toml"
        write_overlay(self.overlay, tables)
        args = [sys.executable, "-m", "firmware"]
        user = [s for s in cfg.sources[1:]]
        if user:
            args += ["--config", user[0]]
        args += ["--overlay", str(self.overlay)]
        self.log_path = workdir / "vehicle.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     cwd=str(Path(__file__).resolve().parents[2]))
        deadline = time.monotonic() + LOOP_ATTACH_S
        while True:
            try:
                self.bridge.wait_loop_attached(0.2)
                break
            except Exception:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the vehicle program exited ({self.proc.returncode}) before attaching; "
                                       f"log: {self.log_tail()}") from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the vehicle program did not attach within {LOOP_ATTACH_S:g} s; "
                                       f"log: {self.log_tail()}") from None
        self.period_us = world.frame_period_us
        self.next_tick_us = 0
        self.ticks = 0
        self._waiting = 0
        self._blocked = False
        self.realtime = realtime
        self.wall0_ns = 0             # realtime: monotonic time of virtual time 0
        self._state = -1
        self.lost_events = 0

    def log_tail(self, n: int = 1200) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:].strip()
        except OSError:
            return "(no log)"

    @property
    def blocked(self) -> bool:
        """The loop is inside a blocking MCU exchange (boot): step the MCU without waiting for bytes."""
        return self._blocked

    def _tick_done(self, seq: int) -> bool:
        """Wait until the loop finished tick `seq` (True) or blocked inside it (False); the bridge
        sleeps until the loop's store wakes it."""
        deadline = time.monotonic() + LOOP_TICK_S
        while True:
            done = self.bridge.wait_done_or_blocked(seq, TICK_SLICE_S)
            if done is not None:
                return done
            if self.proc.poll() is not None:
                raise RuntimeError(f"the vehicle program exited ({self.proc.returncode}); "
                                   f"log: {self.log_tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the vehicle program did not finish tick {seq} within "
                                   f"{LOOP_TICK_S:g} s; log: {self.log_tail()}")

    def step(self, world, mcu_state: int) -> int:
        """Tick the loop when a frame arrives (or a frame period passed without one); returns its tx total."""
        if self.proc.poll() is not None:
            raise RuntimeError(f"the vehicle program exited ({self.proc.returncode}); log: {self.log_tail()}")
        b = self.bridge
        t = world.t_us
        if mcu_state != STATE_ARMED and world.recorder.moving_since is None:
            world.armed_us = t
        if self.realtime:
            # No handshake: publish each frame when it is due, stamped on the shared monotonic clock.
            got = world.take_frame()
            if got is not None:
                frame, cap_ns = got
                b.publish(frame, self.wall0_ns + cap_ns, self.wall0_ns + t * 1000)
                self.ticks += 1
            self._watch_state()
            return 0
        if self._waiting:
            self._blocked = not self._tick_done(self._waiting)
            if not self._blocked:
                self._waiting = 0
                self._watch_state()
            return b.tx_bytes_total
        if b.loop_blocked:
            self._blocked = True
            return b.tx_bytes_total
        got = world.take_frame()
        if got is not None:
            frame, cap_ns = got
            seq = b.publish(frame, cap_ns, t * 1000)
        elif t >= self.next_tick_us:
            seq = b.advance(t * 1000)
        else:
            self._blocked = False
            return b.tx_bytes_total
        self.next_tick_us = t + self.period_us
        self.ticks += 1
        self._waiting = seq
        self._blocked = not self._tick_done(seq)
        if not self._blocked:
            self._waiting = 0
            self._watch_state()
        return b.tx_bytes_total

    def _watch_state(self) -> None:
        """Count the vehicle program's own line-lost episodes (its state machine, via the bridge)."""
        s = self.bridge.loop_state
        if s != self._state:
            if s == VS.LINE_LOST:
                self.lost_events += 1
            self._state = s

    def stats(self) -> dict:
        s = self.bridge.loop_state
        return {"loop_ticks": self.ticks, "loop_state": s,
                "loop_state_name": VS.STATE_NAMES[s] if 0 <= s < len(VS.STATE_NAMES) else str(s),
                "detector_lost_events": self.lost_events}

    def close(self) -> None:
        try:
            self.bridge.close()
        except Exception:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
