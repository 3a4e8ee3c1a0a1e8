"""Build and run the host build of the MCU program (`mcu/build/host/motor_ctrl`) for tests and the simulator.

    from tests.hil_sim.mcu_runner import HostMcu, build

    with HostMcu(tmp_path, clock="lockstep") as mcu:     # spawns it, connects the plant port
        ser = serial.Serial(mcu.link_path, 115200)      # the computer's side of the UART (a pty)
        out = mcu.step(1000, enc_a=0, enc_b=0)          # lockstep: run the MCU to t = 1 ms
        print(out.state, out.out_a, out.out_b)

`build(target)` runs `make -C mcu <target>` (once per process and target; serialised across
processes with a lock file) and returns the product's path; make's output is in the RuntimeError
when it fails.

`HostMcu(workdir, clock=, drive=, plant=, can=, binary=)` runs one MCU process (`can=True`: its CAN
side too, as an slcan adapter on a second pty symlinked to `workdir/mcu_can`, `can_path`, node 1;
in lockstep pass the CAN link's tx_bytes as `link_rx_total`). Its UART is a pty
whose slave is symlinked to `workdir/mcu_uart` (`link_path`). The plant port is a unix socket
`workdir/mcu_plant.sock` on which the MCU listens and this runner connects (TCP on 127.0.0.1 with
an ephemeral port when the path would be too long for a unix socket); `plant=False` runs with
`--plant none` (realtime only: encoders 0, battery 12 V). Records are PLANT_IN / PLANT_OUT of
docs/protocol.md:

- lockstep: `step(time_us, enc_a, enc_b, battery_mv, link_rx_total)` sends one STEP and returns the
  MCU's PLANT_OUT; the MCU clock only advances there. Pass `link_rx_total` = bytes written to the
  UART so far, so the MCU waits for them before running its ticks (deterministic runs).
- realtime: `send_plant(enc_a, enc_b, battery_mv)` updates the inputs; `latest()` drains the socket
  and returns the newest PLANT_OUT (sent every 1 ms), or None if none arrived yet.

`stop()` sends SIGTERM (the MCU zeroes its outputs and exits 0), waits and returns the exit code;
it is safe to call twice, runs on context exit, and a finaliser kills a process that a failing test
left behind. The MCU's stderr goes to `workdir/mcu_stderr.log` (`stderr_text()`).
"""
from __future__ import annotations

import fcntl
import socket
import struct
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

from tests.hil_sim.mcu_process import McuError, McuProcess

REPO = Path(__file__).resolve().parents[2]
MCU_DIR = REPO / "mcu"
BUILD_DIR = MCU_DIR / "build"

PRODUCTS = {
    "host": BUILD_DIR / "host" / "motor_ctrl",
    "host-asan": BUILD_DIR / "host-asan" / "motor_ctrl",
    "stm32f405": BUILD_DIR / "stm32f405" / "motor_ctrl.elf",
    "netduinoplus2": BUILD_DIR / "netduinoplus2" / "motor_ctrl.elf",
    "hil": BUILD_DIR / "hil" / "motor_ctrl.elf",
    "lib": BUILD_DIR / "lib" / "libmc_core.so",
    "lib-asan": BUILD_DIR / "lib-asan" / "libmc_core.so",
    "tools": BUILD_DIR / "tools" / "frametool",
    "fuzz": BUILD_DIR / "fuzz" / "fuzz_frames",
    "all": BUILD_DIR / "host" / "motor_ctrl",
}

PLANT_IN = struct.Struct("<B3xiiH2xQI4x")    # kind, enc_a, enc_b, battery_mv, time_us, link_rx_total
PLANT_OUT = struct.Struct("<BBHhhB7xQ")      # kind, state, faults, out_a, out_b, dir_flags, time_us
PLANT_OUT_UART_TX = struct.Struct("<I")      # ...and at offset 12 (host build): UART bytes written so far
PLANT_OUT_UART_TX_AT = 12
PLANT_STEP = 1
PLANT_OUTPUTS = 2
UNIX_PATH_MAX = 100

_built: dict[str, Path] = {}
_build_lock = threading.Lock()


def build(target: str = "host") -> Path:
    """Run `make -C mcu <target>` once per process; return the product path (RuntimeError on failure)."""
    with _build_lock:
        if target in _built:
            return _built[target]
        BUILD_DIR.mkdir(parents=True, exist_ok=True)
        with open(BUILD_DIR / ".make.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)      # other test processes may be building too
            proc = subprocess.run(["make", "-C", str(MCU_DIR), target], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError("make -C mcu %s failed (exit %d):\n%s%s"
                               % (target, proc.returncode, proc.stdout, proc.stderr))
        path = PRODUCTS.get(target, BUILD_DIR / target)
        _built[target] = path
        return path


def build_id(board: str = "host") -> int:
    """The build id the Makefile compiled into `board`'s image (from build/<board>/build_id.txt)."""
    build(board)                           # makes sure the file exists and is current
    return int((BUILD_DIR / board / "build_id.txt").read_text().strip(), 16)


@dataclass(frozen=True)
class PlantOut:
    state: int
    faults: int
    out_a: int
    out_b: int
    time_us: int
    uart_tx_total: int | None = None   # host build: bytes the MCU wrote to its UART (None: not known)


class HostMcu(McuProcess):
    """One host-build MCU process with its UART pty and plant port (see the module docstring)."""

    def __init__(self, workdir: Path, *, clock: str = "realtime", drive: str = "differential",
                 plant: bool = True, can: bool = False, binary: Path | None = None,
                 start_timeout: float = 10.0, step_timeout: float = 10.0) -> None:
        if clock not in ("realtime", "lockstep"):
            raise ValueError("clock must be realtime or lockstep, not %r" % clock)
        if drive not in ("differential", "ackermann"):
            raise ValueError("drive must be differential or ackermann, not %r" % drive)
        if clock == "lockstep" and not plant:
            raise ValueError("lockstep needs the plant port (it carries the clock)")
        super().__init__(workdir, start_timeout)
        self.clock = clock
        self.drive = drive
        self.plant = plant
        self.binary = Path(binary) if binary else None
        self.step_timeout = step_timeout
        self.link_path = str(self.workdir / "mcu_uart")
        self.can = can
        # can=True: the MCU's CAN side as an slcan adapter on a second pty, symlinked here
        # (python-can: can.Bus(interface="slcan", channel=can_path, bitrate=500000))
        self.can_path: str | None = str(self.workdir / "mcu_can") if can else None
        self.can_slave: str | None = None
        self.uart_slave: str | None = None     # the pty slave the symlink points to
        self.plant_address: str | None = None
        self._rxbuf = bytearray()

    # ---- lifecycle hooks (mcu_process.McuProcess) -------------------------------------------

    def _command(self) -> tuple[list[str], dict]:
        binary = self.binary or build("host")
        sock_path = str(self.workdir / "mcu_plant.sock")
        if not self.plant:
            plant_arg = "none"
        elif len(sock_path) <= UNIX_PATH_MAX:
            plant_arg = "unix:" + sock_path
        else:
            plant_arg = "tcp:0"
        args = [str(binary), "--uart", "pty:" + self.link_path, "--plant", plant_arg,
                "--clock", self.clock, "--drive", self.drive]
        if self.can:
            args += ["--can-slcan", "pty:" + self.can_path]
        return args, {}

    def _ready(self) -> None:
        self._read_banner(self._banner_line, "banner from the MCU")
        if self.plant:
            self._connect_plant()

    def _banner_line(self, line: str) -> bool:
        """The `uart <path>` (and `plant <address>`, `can <path>`) lines on the MCU's stdout."""
        word, _, rest = line.partition(" ")
        if word == "can":
            self.can_slave = rest
        elif word == "uart":
            self.uart_slave = rest
        elif word == "plant":
            self.plant_address = rest
        return (self.uart_slave is not None and (not self.plant or self.plant_address is not None)
                and (not self.can or self.can_slave is not None))

    def _connect_plant(self) -> None:
        assert self.plant_address is not None
        kind, _, where = self.plant_address.partition(":")
        if kind == "unix":
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(self.start_timeout)
            s.connect(where)
        else:
            host, _, port = where.rpartition(":")
            s = socket.create_connection((host, int(port)), timeout=self.start_timeout)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(self.step_timeout)
        self._sock = s

    # ---- plant port -----------------------------------------------------------------------

    def _plant(self) -> socket.socket:
        if self._sock is None:
            raise McuError("no plant port (plant=False or not started)")
        return self._sock

    def step(self, time_us: int, enc_a: int, enc_b: int, battery_mv: int = 12000,
             link_rx_total: int = 0) -> PlantOut:
        """Lockstep: run the MCU up to time_us with these inputs; return its PLANT_OUT."""
        if self.clock != "lockstep":
            raise McuError("step() is for clock='lockstep'")
        s = self._plant()
        s.sendall(PLANT_IN.pack(PLANT_STEP, enc_a, enc_b, battery_mv, time_us, link_rx_total))
        while len(self._rxbuf) < PLANT_OUT.size:
            chunk = s.recv(4096)
            if not chunk:
                raise McuError("plant port closed by the MCU; stderr: %s" % self.stderr_text())
            self._rxbuf += chunk
        rec = bytes(self._rxbuf[:PLANT_OUT.size])
        del self._rxbuf[:PLANT_OUT.size]
        return self._parse(rec)

    def send_plant(self, enc_a: int, enc_b: int, battery_mv: int = 12000) -> None:
        """Realtime: update the encoder counts and battery voltage the MCU reads."""
        self._plant().sendall(PLANT_IN.pack(PLANT_STEP, enc_a, enc_b, battery_mv, 0, 0))

    def latest(self) -> PlantOut | None:
        """Realtime: drain the plant socket; the newest PLANT_OUT, or None if none arrived."""
        s = self._plant()
        s.setblocking(False)
        try:
            while True:
                try:
                    chunk = s.recv(65536)
                except (BlockingIOError, InterruptedError):
                    break
                if not chunk:
                    break
                self._rxbuf += chunk
        finally:
            s.settimeout(self.step_timeout)
        n = len(self._rxbuf) // PLANT_OUT.size
        if n == 0:
            return None
        rec = bytes(self._rxbuf[(n - 1) * PLANT_OUT.size:n * PLANT_OUT.size])
        del self._rxbuf[:n * PLANT_OUT.size]
        return self._parse(rec)

    @staticmethod
    def _parse(rec: bytes) -> PlantOut:
        kind, state, faults, out_a, out_b, _flags, t = PLANT_OUT.unpack(rec)
        if kind != PLANT_OUTPUTS:
            raise McuError("bad PLANT_OUT record kind %d" % kind)
        tx = PLANT_OUT_UART_TX.unpack_from(rec, PLANT_OUT_UART_TX_AT)[0]
        return PlantOut(state=state, faults=faults, out_a=out_a, out_b=out_b, time_us=t, uart_tx_total=tx)
