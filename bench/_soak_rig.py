"""The soak's rig: the simulator's realtime HIL (tests/hil_sim: World, LinkProxy, LoopProcess,
HostMcu) run lap after lap with the same processes, a ground station, and the fault rotation.

Why not `run_hil`: it ends at the course's end and owns its MCU, so it can neither chain laps on one
vehicle program (growth would hide in per-run processes) nor kill and restart the MCU. This module
drives the same parts the way run_hil's realtime branch does (the world steps 1 ms per millisecond
of wall time, the MCU runs its own 1 kHz clock, the vehicle program its monotonic clock), and adds:
laps (at the course's end, or off it, the vehicle is put back at the start: the plant, its encoders
and every process carry on), the faults of bench/_soak_faults.py, and the checks of what reached
the MCU. Not a bench module; bench/soak.py runs it.
"""
from __future__ import annotations

import math
import os
import signal
import socket
import sys
import time
from collections import OrderedDict
from pathlib import Path

from bench._soak_faults import CORRUPT_RATE, DURATION_S, KINDS, RECOVER_TIMEOUT_S, FaultRecord, LiveFaults
from bench._soak_gcs import GroundStation
from bench._soak_report import proc_sample

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from firmware.config import load_config  # noqa: E402
from firmware.protocol import STATE_ARMED, STATE_STOPPING  # noqa: E402
from firmware.protocol.frame import Decoder  # noqa: E402
from tests.hil_sim.link_proxy import LinkProxy  # noqa: E402
from tests.hil_sim.loop_process import LoopProcess  # noqa: E402
from tests.hil_sim.course import load_course  # noqa: E402
from tests.hil_sim.direct import course_config  # noqa: E402
from tests.hil_sim.mcu_runner import HostMcu, PlantOut, build  # noqa: E402
from tests.hil_sim.metrics import Recorder  # noqa: E402
from tests.hil_sim.world import World  # noqa: E402

DRIVING = ("FOLLOWING", "LINE_LOST", "MANUAL")
MOVING_M_S = 0.1               # "driving again" needs the simulated vehicle to move at least this fast
STOP_GRACE_S = 2.0             # an output may lag the vehicle's stop by the MCU's ramp (0.5 m/s at
                               # 6 m/s² = 0.08 s), a tick, and the 1 Hz HEARTBEAT that tells us the
                               # state; beyond this it is wrong
CLEAN_S = 3.0                  # at least this much fault-free driving between two faults
STUCK_S = 15.0                 # standing still this long with no fault active: the lap is over
SAMPLE_S = 10.0                # process samples (RSS, fds, CPU)
LINK_PUMP_US = 2000           # the proxy moves link bytes every 2 ms (a UART FIFO's worth of delay)
ZERO = PlantOut(state=0, faults=0, out_a=0, out_b=0, time_us=0)


class TcpMcu(HostMcu):
    """The MCU host build with its UART on TCP (`--uart tcp:0`, banner `uart socket://...`)."""

    def _command(self) -> tuple[list[str], dict]:
        args, popen = super()._command()
        args[args.index("--uart") + 1] = "tcp:0"
        return args, popen


def _tcp_connect(url: str) -> socket.socket:
    host, _, port = url.removeprefix("socket://").rpartition(":")
    s = socket.create_connection((host, int(port)), timeout=5.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    s.setblocking(False)
    return s


class SoakProxy(LinkProxy):
    """The simulator's link proxy (its fault filter and pumps), the vehicle program's side a pty
    (`path`, as a UART), the MCU's side its TCP UART port: every read of a pty with nothing waiting
    waits for the kernel's tty flush work (a kworker thread), and on the loaded machine two ptys'
    waits added up to seconds of stall. (The vehicle's side stays a pty: pyserial's socket:// URL
    reads a byte per poll.) Plus: it follows a restarted MCU to its new port (the vehicle
    program's side stays open, as a UART stays wired), drops what the computer sends while no MCU
    is there, and checks every frame the MCU's side receives against the frames the vehicle
    program sent: one that decodes (its CRC passed) but was never sent is a corrupted frame the
    MCU would accept."""

    RECENT = 4096

    def __init__(self, mcu_url: str, workdir: Path, faults, seed: int) -> None:
        super().__init__(mcu_url, workdir, faults, seed)
        self.sent_dec, self.recv_dec = Decoder(), Decoder()
        self.recent: OrderedDict[tuple, None] = OrderedDict()
        self.frames_checked = 0
        self.sent_types: dict[int, int] = {}
        self.forged: list[tuple[float, int]] = []       # (monotonic s, frame type)
        self.dead = False

    def _open_mcu(self, mcu_url: str, baud: int | None) -> int:
        self.mcu_sock = _tcp_connect(mcu_url)
        return self.mcu_sock.fileno()

    def _filter(self, data: bytes, t_s: float) -> bytes:
        for fr in self.sent_dec.feed(data):
            self.sent_types[fr.type] = self.sent_types.get(fr.type, 0) + 1
            self.recent[(fr.type, fr.seq, bytes(fr.payload))] = None
            if len(self.recent) > self.RECENT:
                self.recent.popitem(last=False)
        out = super()._filter(data, t_s)
        for fr in self.recv_dec.feed(out):
            self.frames_checked += 1
            if (fr.type, fr.seq, bytes(fr.payload)) not in self.recent:
                self.forged.append((time.monotonic(), fr.type))
        return out

    def pump_to_mcu(self, t_us: int, expect_total: int) -> None:
        if not self.dead:
            return super().pump_to_mcu(t_us, expect_total)
        try:
            while chunk := os.read(self.master, 65536):     # no MCU on the wire: lost
                self.dropped += len(chunk)
        except OSError:
            pass

    def pump_from_mcu(self, t_us: int) -> None:
        if not self.dead:
            super().pump_from_mcu(t_us)

    def mcu_gone(self) -> None:
        self.dead = True
        self.mcu_sock.close()

    def reattach(self, mcu_url: str) -> None:
        self.mcu_sock = _tcp_connect(mcu_url)
        self.mcu_fd = self.mcu_sock.fileno()
        self.recv_dec.reset()
        self.dead = False

    def close(self) -> None:
        self.mcu_sock.close()
        for fd in (self.master, self.slave):
            os.close(fd)
        self.path.unlink(missing_ok=True)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Soak:
    """One soak: `run()` drives for `minutes` after the first arming, then returns the raw results."""

    def __init__(self, workdir: Path, minutes: float, fault_period_s: float, seed: int = 1,
                 log=lambda text: print(text, file=sys.stderr, flush=True)) -> None:
        self.workdir, self.minutes, self.period_s, self.seed, self.log = workdir, minutes, fault_period_s, seed, log
        self.rec_dir = workdir / "recordings"
        self.faults = LiveFaults()
        self.records: list[FaultRecord] = []
        self.current: FaultRecord | None = None
        self.samples: list[tuple] = []        # (monotonic s, process name, RSS kB, fds, CPU s)
        self.wrong_outputs: list[float] = []  # monotonic s of each non-zero output while stopped
        self.laps: list[dict] = []
        self.mcu_restarts = 0
        self.lag_max_ns = 0                   # how far the world fell behind wall time, worst

    # ---- set-up ---------------------------------------------------------------------------------

    def _start(self) -> None:
        build("host")
        cfg = load_config()
        self.course = load_course(None)
        self.cfg = course_config(cfg, self.course)
        self.world = World(self.course, self.cfg, self.faults, seed=self.seed)
        self.world.max_time_s = math.inf
        self.mcu = TcpMcu(self.workdir, clock="realtime", drive=self.cfg.drive.type).start()
        self.proxy = SoakProxy(self.mcu.uart_slave, self.workdir, self.faults, self.seed)
        port = free_udp_port()
        self.gcs = GroundStation(port)
        tables = {"gcs": {"required": True, "failsafe_action": "hold"},
                  # the recorder stays on (as on the vehicle): snapshots of every tick, frames only
                  # around events; its files give the per-window jitter and tick CPU
                  "record": {"enabled": True, "file": "", "directory": str(self.rec_dir),
                             "frame_fps": 0.0, "max_total_mb": 2000.0, "min_free_mb": 500.0}}
        self.loop = LoopProcess(self.cfg, "ains", self.proxy.path, self.workdir, self.world,
                                f"udpin:127.0.0.1:{port}", realtime=True, vehicle_tables=tables)

    def _stop(self) -> None:
        for part in ("loop", "gcs", "proxy", "mcu"):
            obj = getattr(self, part, None)
            if obj is not None:
                (obj.close if part != "mcu" else obj.stop)()

    # ---- the faults -----------------------------------------------------------------------------

    def _inject(self, kind: str, now: float) -> None:
        self.current = FaultRecord(kind, now)
        self.records.append(self.current)
        self.log(f"soak: +{now - self.t0:7.1f} s  fault {len(self.records)}: {kind}")
        if kind == "link_cut":
            self.faults.cut = True
        elif kind == "corrupt":
            self.faults.corrupt = CORRUPT_RATE
        elif kind == "freeze":
            self.faults.frozen = True
        elif kind == "gcs_loss":
            self.gcs.lose()
        else:                                   # mcu_restart: SIGKILL, as a brown-out or a crash
            os.kill(self.mcu.proc.pid, signal.SIGKILL)
            self.proxy.mcu_gone()
            self.mcu.stop()
            self.mcu_dead = True
            self.current.zero_s = now           # a dead MCU drives nothing (its PWM pins go idle)

    def _end(self, kind: str) -> None:
        self.faults.cut, self.faults.corrupt, self.faults.frozen = False, 0.0, False
        if kind == "gcs_loss":
            self.gcs.come_back()
            self.gcs.want_follow = True        # the documented recovery from the failsafe's HOLD
        elif kind == "mcu_restart":
            self.mcu = TcpMcu(self.workdir, clock="realtime", drive=self.cfg.drive.type).start()
            self.proxy.reattach(self.mcu.uart_slave)
            self.mcu_dead = False
            self.mcu_restarts += 1

    def _faults_step(self, now: float, out: PlantOut, driving: bool) -> None:
        f = self.current
        if f is None:
            if now >= self.next_fault and driving and now < self.t_end:
                self._inject(KINDS[len(self.records) % len(KINDS)], now)
            return
        if f.zero_s is None and out.out_a == 0 and out.out_b == 0:
            f.zero_s = now
        if f.end_s is None:
            if now >= f.start_s + DURATION_S[f.kind]:
                f.end_s = now
                self._end(f.kind)
            return
        if driving or now > f.end_s + RECOVER_TIMEOUT_S:
            if driving:
                f.recovered_s = now
            else:
                self.log(f"soak: fault {len(self.records)} ({f.kind}) NOT recovered in {RECOVER_TIMEOUT_S:g} s")
            self.gcs.want_follow = False
            self.current = None
            self.next_fault = max(f.start_s + self.period_s, now + CLEAN_S)

    # ---- checks, laps, samples ------------------------------------------------------------------

    def _check_output(self, now: float, out: PlantOut, loop_state: str | None) -> None:
        """A non-zero output while the MCU is not driving, or longer than STOP_GRACE_S while the
        vehicle program reports a state that does not drive, is a wrong output (one count per
        episode). No state known (the GCS lost): only the MCU's own state is checked."""
        moving = out.out_a != 0 or out.out_b != 0
        bad_mcu = moving and out.state not in (STATE_ARMED, STATE_STOPPING)
        if moving and (bad_mcu or (loop_state is not None and loop_state not in DRIVING)):
            if self._stop_since is None:
                self._stop_since = now
            if not self._counted and (bad_mcu or now - self._stop_since > STOP_GRACE_S):
                self.wrong_outputs.append(now)
                self._counted = True
        else:
            self._stop_since, self._counted = None, False

    def _lap_step(self, now: float, driving: bool) -> None:
        """A new lap at the course's end, off it, or after STUCK_S standing still with no fault
        (the vehicle lost the line beside the tape: STOPPED is where it safely stays)."""
        w = self.world
        r = w.recorder
        if driving or self.current is not None:
            self._still_since = None
        elif self._still_since is None:
            self._still_since = now
        stuck = self._still_since is not None and now - self._still_since > STUCK_S
        if not (r.completed or r.off_course or stuck):
            return
        end = "completed" if r.completed else "off_course" if r.off_course else "stuck"
        if end == "stuck":
            self.log(f"soak: +{now - self.t0:7.1f} s  not driving for {STUCK_S:g} s: back to the start")
        self._still_since = None
        self.laps.append({"end": end, "seconds": round(now - self.lap_t0, 1)})
        self.lap_t0 = now
        v = w.vehicle
        v.x, v.y, v.heading = self.course.start      # back to the start; the plant runs on
        w.recorder = Recorder(w.delivery.route_course)

    def _sample(self, now: float) -> None:
        pids = {"loop": self.loop.proc.pid, "sim": os.getpid()}
        if not self.mcu_dead and self.mcu.proc is not None:
            pids["mcu"] = self.mcu.proc.pid
        for name, pid in pids.items():
            try:
                self.samples.append((now, name, *proc_sample(pid)))
            except (OSError, StopIteration):
                pass                                    # it just died (a restart)

    # ---- the run --------------------------------------------------------------------------------

    def run(self) -> dict:
        try:
            self._start()
            return self._drive()
        finally:
            self._stop()

    def _drive(self) -> dict:
        world, loop, proxy = self.world, self.loop, self.proxy
        battery = world.vehicle.plant.battery_mv
        out, self.mcu_dead = ZERO, False
        wall0 = time.monotonic_ns()
        loop.wall0_ns = wall0
        self.t0 = self.t_end = None
        self._stop_since, self._counted, self._still_since = None, False, None
        next_slow = next_sample = 0.0
        start_deadline = time.monotonic() + 120.0
        while True:
            world.step(out.out_a, out.out_b)
            t = world.t_us
            loop.step(world, out.state)
            pump = t % LINK_PUMP_US == 0
            if pump:
                proxy.pump_to_mcu(t, 0)
            if not self.mcu_dead:
                enc_a, enc_b = world.vehicle.encoders()
                self.mcu.send_plant(enc_a, enc_b, battery)
                out = self.mcu.latest() or out
            else:
                out = ZERO
            ahead_ns = wall0 + t * 1000 - time.monotonic_ns()
            if ahead_ns > 0:
                time.sleep(ahead_ns * 1e-9)
            elif ahead_ns < -self.lag_max_ns:
                self.lag_max_ns = -ahead_ns
            if pump:
                proxy.pump_from_mcu(t)
            now = time.monotonic()
            state = self.gcs.vehicle_state(now)
            driving = (state == "FOLLOWING" and out.state == STATE_ARMED
                       and world.vehicle.speed > MOVING_M_S)
            if self.t0 is None:
                if now >= next_slow:
                    next_slow = now + 2.0
                    self.log(f"soak: waiting to drive: vehicle {state}, "
                             f"MCU state {out.state} out {out.out_a}/{out.out_b}, speed {world.vehicle.speed:.2f} m/s")
                if not driving:
                    if now > start_deadline:
                        raise RuntimeError(f"soak: the vehicle did not drive within 120 s (world behind wall "
                                       f"time by up to {self.lag_max_ns / 1e6:.0f} ms); "
                                           f"log: {loop.log_tail()}")
                    continue
                self.t0 = self.lap_t0 = now
                self.t_end = now + self.minutes * 60.0
                self.next_fault = now + self.period_s
                self.log(f"soak: driving; {self.minutes:g} min, a fault every {self.period_s:g} s")
            self._check_output(now, out, state)
            self._faults_step(now, out, driving)
            if now >= next_slow:
                self._lap_step(now, driving)
                if now >= next_sample:
                    self._sample(now)
                    next_sample = now + SAMPLE_S
                next_slow = now + 0.1
            if now >= self.t_end and self.current is None:
                break
        self._sample(now)
        return self._results(now)

    def _results(self, now: float) -> dict:
        return {"t0": self.t0, "t_end": now, "records": self.records, "samples": self.samples,
                "wrong_outputs": self.wrong_outputs, "forged": list(self.proxy.forged),
                "frames_checked": self.proxy.frames_checked, "laps": self.laps,
                "mcu_restarts": self.mcu_restarts, "gcs_connections": self.gcs.connections,
                "gcs_heartbeats_rx": self.gcs.heartbeats_rx, "rec_dir": self.rec_dir,
                "link_bytes_corrupted": self.proxy.corrupted, "link_bytes_dropped": self.proxy.dropped,
                "sim_lag_max_ms": round(self.lag_max_ns / 1e6, 1), "loop_log": self.loop.log_tail(600)}
