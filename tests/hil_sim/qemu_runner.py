"""Run the real STM32F405 firmware (`mcu/build/netduinoplus2/motor_ctrl.elf`) in QEMU for tests and the simulator.

    from tests.hil_sim.qemu_runner import QemuMcu

    with QemuMcu(tmp_path) as mcu:                     # boots the image in qemu-system-arm
        ser = serial.Serial(mcu.link_path, 115200)     # the computer's side of USART1 (a pty)
        mcu.send_plant(enc_a=0, enc_b=0)               # encoder counts / battery over USART2
        out = mcu.latest()                             # newest PLANT_OUT (every 1 ms tick) or None

`QemuMcu` mirrors `mcu_runner.HostMcu` (start(), link_path, send_plant/latest, stop(), context
manager) for the second MCU tier: the image cross-built for QEMU's `netduinoplus2` machine, run as

    qemu-system-arm -M netduinoplus2 -kernel IMAGE -nographic -monitor none
                    -qmp unix:QMP,server=on,wait=off              # pause()/resume()
                    -serial pty                                   # USART1: the link
                    -serial unix:SOCK,server=on,wait=on           # USART2: the plant port

QEMU runs in realtime only: `step()` raises McuError. IMAGE is an ELF, or a raw flash image (such
as the 1 MiB dump of the bootloader simulator): QEMU loads a file that is not an ELF at address 0,
where netduinoplus2 aliases its flash at 0x08000000, and the core starts from the vector table there.

USART1 is a pty: QEMU prints `char device redirected to /dev/pts/N (label serial0)`; the runner
holds the slave open itself (raw mode), so bytes the MCU sends before the computer opens
`link_path` (the boot HELLO) stay queued, as with the host board, and symlinks it at
`workdir/mcu_uart`. USART2 carries COBS-framed PLANT_IN/PLANT_OUT records with a CRC-16 (docs/qemu.md);
QEMU waits for the runner to connect to it before the guest starts. A thread reads PLANT_OUT
continuously (QEMU stalls the guest when its serial output is not read). PLANT_IN keeps only the
newest values: QEMU feeds the guest one byte per main-loop turn (about 15 kB/s, a 36-byte record in
~2 ms), so a record is written only when the previous one has been taken (socket queue empty) and a
newer one replaces a record still waiting (`plant_in_coalesced`), as a slow reader loses PLANT_OUT
records on the host board; the latest is repeated every `keepalive_s` (the firmware latches
PLANT_LOST after 500 ms of silence, which is how it notices a simulator that went away). `plant=False` sends no PLANT_IN at all: encoders read 0 and
the battery 12000 mV, as `--plant none` on the host board.

`stop()` ends QEMU (SIGTERM; the guest cannot act on it: the plant sees its port close), removes the
link symlink if it still points at this MCU's pty (as udev does on unplug) and returns QEMU's exit
code; it is safe to call twice, runs on context exit, and a finaliser kills a QEMU that a failing
test left behind. QEMU's stderr goes to `workdir/mcu_stderr.log` (`stderr_text()`).
"""
from __future__ import annotations

import array
import binascii
import fcntl
import json
import os
import re
import shutil
import socket
import struct
import tempfile
import termios
import threading
import time
import tty
from pathlib import Path

from tests.hil_sim.mcu_process import McuError, McuProcess
from tests.hil_sim.mcu_runner import PLANT_IN, PLANT_OUT, PLANT_OUTPUTS, PLANT_STEP, PlantOut, build

QEMU = "qemu-system-arm"
MACHINE = "netduinoplus2"
BOARD = "netduinoplus2"
UNIX_PATH_MAX = 100
_PTY_LINE = re.compile(r"char device redirected to (\S+) \(label serial0\)")
_CRC = struct.Struct("<H")
# PLANT_IN with the QEMU board's use of the last reserved word: hold_ms (offset 28, 0 = run free)
PLANT_IN_QEMU = struct.Struct("<B3xiiH2xQII")
assert PLANT_IN_QEMU.size == PLANT_IN.size


def missing_tools() -> str | None:
    """Why the QEMU tier cannot run here (qemu-system-arm or the ARM toolchain missing), or None."""
    missing = [t for t in (QEMU, "arm-none-eabi-gcc") if shutil.which(t) is None]
    if not missing:
        return None
    return ("%s not installed (Debian: apt-get install qemu-system-arm gcc-arm-none-eabi "
            "libnewlib-arm-none-eabi, or run tools/install_deps.sh as root)" % " and ".join(missing))


def plant_frame(record: bytes) -> bytes:
    """A plant-port record on the wire: COBS(record | CRC-16/CCITT-FALSE LE) 0x00."""
    from firmware.protocol import cobs_encode
    return cobs_encode(record + _CRC.pack(binascii.crc_hqx(record, 0xFFFF))) + b"\x00"


def plant_unframe(encoded: bytes, size: int) -> bytes | None:
    """The record inside one COBS frame (delimiter removed), or None if length or CRC is wrong."""
    from firmware.protocol import ProtocolError, cobs_decode
    try:
        raw = cobs_decode(encoded)
    except ProtocolError:
        return None
    if len(raw) != size + 2 or binascii.crc_hqx(raw[:size], 0xFFFF) != _CRC.unpack_from(raw, size)[0]:
        return None
    return raw[:size]


class QemuMcu(McuProcess):
    """The netduinoplus2 firmware in QEMU with its UART pty and plant port (see the module docstring)."""

    def __init__(self, workdir: Path, *, clock: str = "realtime", drive: str = "differential",
                 plant: bool = True, image: Path | None = None, start_timeout: float = 20.0,
                 keepalive_s: float = 0.02) -> None:
        if clock != "realtime":
            raise ValueError("QEMU runs in realtime only (clock=%r): its clock is not driven by the "
                             "simulator" % clock)
        if drive not in ("differential", "ackermann"):
            raise ValueError("drive must be differential or ackermann, not %r" % drive)
        # The image boots with differential drive (no command line on a chip); the computer selects
        # the drive with PARAM_SET drive_type after HELLO, as the loop's configure() does.
        super().__init__(workdir, start_timeout)
        self.clock = clock
        self.drive = drive
        self.plant = plant
        self.image = Path(image) if image else None
        self.keepalive_s = keepalive_s
        self.link_path = str(self.workdir / "mcu_uart")
        self.can_path: str | None = None
        self.uart_slave: str | None = None
        self.plant_address: str | None = None
        self.plant_out_count = 0          # PLANT_OUT records received
        self.plant_bad_frames = 0         # frames with a wrong length or CRC
        self.plant_in_sent = 0            # PLANT_IN records written (keepalives included)
        self.plant_in_coalesced = 0       # PLANT_IN replaced by a newer one before it was written
        self._pending_in: bytes | None = None
        self.paused = False
        self._paused_at = 0.0
        self._latest_at = 0.0
        self._qmp_path = ""
        self._qmp_sock: socket.socket | None = None
        self._qmp_file = None
        self._slave_fd: int | None = None
        self._sock_path = ""
        self._sockdir: str | None = None
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._latest: PlantOut | None = None
        self._fresh = False
        self._last_in: bytes | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---- lifecycle hooks (mcu_process.McuProcess) -------------------------------------------

    def _command(self) -> tuple[list[str], dict]:
        why = missing_tools() if self.image is None else (None if shutil.which(QEMU) else QEMU + " not installed")
        if why:
            raise McuError(why)
        image = self.image or build(BOARD)
        sock_path = str(self.workdir / "mcu_plant.sock")
        if len(sock_path) > UNIX_PATH_MAX:
            self._sockdir = tempfile.mkdtemp(prefix="ains-qemu-")
            sock_path = os.path.join(self._sockdir, "plant.sock")
        qmp_path = os.path.join(os.path.dirname(sock_path), "mcu_qmp.sock")
        for path in (sock_path, qmp_path):
            if os.path.exists(path):
                os.unlink(path)
        self.plant_address = "unix:" + sock_path
        self._sock_path, self._qmp_path = sock_path, qmp_path
        args = [QEMU, "-M", MACHINE, "-kernel", str(image), "-nographic", "-monitor", "none",
                "-qmp", "unix:%s,server=on,wait=off" % qmp_path,
                "-serial", "pty", "-serial", "unix:%s,server=on,wait=on" % sock_path]
        return args, {"start_new_session": True}

    def _ready(self) -> None:
        self._read_banner(self._pty_line, "pty from QEMU")
        self._attach_uart()
        self._connect_plant(self._sock_path)
        self._thread = threading.Thread(target=self._plant_loop, name="qemu-plant", daemon=True)
        self._thread.start()

    def _pty_line(self, line: str) -> bool:
        m = _PTY_LINE.search(line)
        if m:
            self.uart_slave = m.group(1)
        return m is not None

    def _attach_uart(self) -> None:
        """Hold serial0's pty slave open (raw) and link it at link_path."""
        assert self.uart_slave is not None
        self._slave_fd = os.open(self.uart_slave, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._slave_fd)
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)
        os.symlink(self.uart_slave, self.link_path)

    def _connect_plant(self, path: str) -> None:
        """Connect to USART2's socket (QEMU starts the guest once connected)."""
        deadline = time.monotonic() + self.start_timeout
        while True:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                s.connect(path)
                break
            except (FileNotFoundError, ConnectionRefusedError):
                s.close()
                if self.proc is not None and self.proc.poll() is not None:
                    raise McuError("QEMU exited at start (code %s); stderr: %s"
                                   % (self.proc.returncode, self.stderr_text())) from None
                if time.monotonic() > deadline:
                    raise McuError("QEMU's plant socket %s did not appear within %.1f s"
                                   % (path, self.start_timeout)) from None
                time.sleep(0.01)
        s.settimeout(self.keepalive_s)
        self._sock = s

    def _before_end(self) -> None:
        """The plant thread and the QMP socket go before QEMU does."""
        self._stop.set()
        if self._qmp_sock is not None:
            self._qmp_file.close()
            self._qmp_sock.close()
            self._qmp_sock = self._qmp_file = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def _after_end(self) -> None:
        """The pty slave, the link symlink (if still ours, as udev on unplug), the socket dir."""
        if self._slave_fd is not None:
            os.close(self._slave_fd)
            self._slave_fd = None
        try:
            if self.uart_slave and os.readlink(self.link_path) == self.uart_slave:
                os.unlink(self.link_path)
        except OSError:
            pass
        if self._sockdir is not None:
            shutil.rmtree(self._sockdir, ignore_errors=True)
            self._sockdir = None

    # ---- pause / resume (QMP) -------------------------------------------------------------

    def pause(self) -> None:
        """Stop the guest. QEMU's virtual clock stops with it (the MCU's uptime, SysTick and TIM2
        do not advance), so a simulator that fell behind can catch up without the MCU noticing."""
        self._qmp("stop")
        self.paused = True
        self._paused_at = time.monotonic()

    def resume(self) -> None:
        self._qmp("cont")
        self.paused = False

    def last_tick_us(self) -> int | None:
        """The MCU clock of the newest PLANT_OUT (its last control tick), or None before the first."""
        with self._lock:
            return None if self._latest is None else self._latest.time_us

    def clock_us(self) -> int | None:
        """The MCU's clock now, estimated from the newest PLANT_OUT (its tick time) plus the wall time
        since it arrived (frozen while paused); None before the first PLANT_OUT."""
        with self._lock:
            if self._latest is None:
                return None
            t, arrived = self._latest.time_us, self._latest_at
        now = self._paused_at if self.paused else time.monotonic()
        return t + max(0, int((now - arrived) * 1e6))

    def _qmp(self, command: str) -> None:
        if self._qmp_file is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(5.0)
            s.connect(self._qmp_path)
            self._qmp_sock = s
            self._qmp_file = s.makefile("rwb")
            self._qmp_file.readline()                                # the greeting
            self._qmp_call("qmp_capabilities")
        self._qmp_call(command)

    def _qmp_call(self, command: str) -> None:
        assert self._qmp_file is not None
        self._qmp_file.write(json.dumps({"execute": command}).encode() + b"\n")
        self._qmp_file.flush()
        while True:                                                  # skip events (STOP, RESUME)
            reply = json.loads(self._qmp_file.readline() or b"{}")
            if "return" in reply:
                return
            if "error" in reply or not reply:
                raise McuError("QMP %s failed: %r" % (command, reply))

    # ---- plant port -----------------------------------------------------------------------

    def step(self, time_us: int, enc_a: int, enc_b: int, battery_mv: int = 12000,
             link_rx_total: int = 0) -> PlantOut:
        raise McuError("QEMU runs in realtime only: use send_plant()/latest(), not step()")

    def send_plant(self, enc_a: int, enc_b: int, battery_mv: int = 12000, time_us: int | None = None,
                   hold_ms: int = 0) -> None:
        """Update the encoder counts and battery voltage the MCU reads (repeated as a keepalive).

        `time_us` is when the counts were true, on any clock that runs at the MCU's rate (the firmware
        estimates the offset): the simulator's time in the MCU's clock, or by default the wall clock
        (right for a plant integrated in wall time). `hold_ms` != 0 lets the MCU's clock run up to
        that millisecond and stop there until a later record moves it on (docs/qemu.md)."""
        if self._sock is None:
            raise McuError("QEMU MCU not started")
        t_us = time.monotonic_ns() // 1000 if time_us is None else time_us
        frame = plant_frame(PLANT_IN_QEMU.pack(PLANT_STEP, enc_a, enc_b, battery_mv, t_us, 0, hold_ms))
        with self._send_lock:
            self._last_in = frame
            if self._pending_in is not None:
                self.plant_in_coalesced += 1
            self._pending_in = frame
            self._flush_in()

    def stop_plant(self) -> None:
        """Stop sending PLANT_IN (the keepalive too): a simulator that went silent."""
        with self._send_lock:
            self._last_in = None
            self._pending_in = None

    def _queued(self) -> int:
        """Bytes written to the plant socket that QEMU has not read yet."""
        assert self._sock is not None
        buf = array.array("i", [0])
        fcntl.ioctl(self._sock.fileno(), termios.TIOCOUTQ, buf)
        return buf[0]

    def _flush_in(self, keepalive: bool = False) -> None:
        """Write the pending PLANT_IN (or, for a keepalive, the last one) if QEMU took the previous."""
        frame = self._pending_in or (self._last_in if keepalive else None)
        if frame is None or self._queued() > 0:
            return
        self._pending_in = None
        self.plant_in_sent += 1
        self._send(frame)

    def latest(self) -> PlantOut | None:
        """The newest PLANT_OUT received since the last call, or None if none arrived."""
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            return self._latest

    def _send(self, frame: bytes) -> None:
        assert self._sock is not None
        try:
            self._sock.sendall(frame)
        except socket.timeout:
            raise McuError("QEMU's plant port does not take input (guest stalled?)") from None
        except OSError as exc:
            raise McuError("plant port: %s; stderr: %s" % (exc, self.stderr_text())) from exc

    def _plant_loop(self) -> None:
        """Read PLANT_OUT records as they come; repeat the last PLANT_IN every keepalive_s."""
        assert self._sock is not None
        sock = self._sock
        pending = b""
        next_keepalive = time.monotonic() + self.keepalive_s
        sock.settimeout(0.002)
        while not self._stop.is_set():
            try:
                chunk = sock.recv(65536)
                if not chunk:
                    return                     # QEMU went away
                pending += chunk
            except socket.timeout:
                pass
            except OSError:
                return
            if b"\x00" in pending:
                *frames, pending = pending.split(b"\x00")
                newest = None
                bad = 0
                for enc in frames:
                    rec = plant_unframe(enc, PLANT_OUT.size) if enc else None
                    if rec is None or rec[0] != PLANT_OUTPUTS:
                        bad += enc != b""
                        continue
                    newest = rec
                    self.plant_out_count += 1
                self.plant_bad_frames += bad
                if newest is not None:
                    kind, state, faults, out_a, out_b, _flags, t = PLANT_OUT.unpack(newest)
                    with self._lock:
                        self._latest = PlantOut(state=state, faults=faults, out_a=out_a, out_b=out_b,
                                                time_us=t)
                        self._latest_at = time.monotonic()
                        self._fresh = True
            now = time.monotonic()
            keepalive = now >= next_keepalive
            if keepalive:
                next_keepalive = now + self.keepalive_s
            with self._send_lock:
                try:
                    self._flush_in(keepalive)
                except (McuError, OSError):
                    return
