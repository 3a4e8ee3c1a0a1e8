"""The simulator's shared-memory block (/dev/shm/ains-sim-PID-N, ~900 KB) goes on every exit path.

The simulator runs as a process (`python -m tests.hil_sim run`) and is stopped mid-drive with
SIGTERM or SIGINT; a failed start of the vehicle program (an exception) is tested in process.
Only SIGKILL can leave the block behind (no code runs); docs/reliability.md says so.
"""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tests.hil_sim import loop_process
from tests.hil_sim.course import load_course
from tests.hil_sim.mcu_runner import build
from tests.support import REPO, wait_until

pytestmark = pytest.mark.timeout(90)
SHM = Path("/dev/shm") if Path("/dev/shm").is_dir() else None


def _blocks(pid: int) -> list[Path]:
    return sorted(SHM.glob(f"ains-sim-{pid}-*")) if SHM is not None else []


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] == "Z"   # a zombie is gone too
    except (OSError, IndexError):
        return True


@pytest.mark.skipif(SHM is None, reason="no /dev/shm")
@pytest.mark.parametrize("sig, rc", [(signal.SIGTERM, 128 + signal.SIGTERM), (signal.SIGINT, 130)],
                         ids=["SIGTERM", "SIGINT"])
def test_signal_mid_run_removes_the_shm_block_and_stops_the_children(sig, rc):
    build("host")
    proc = subprocess.Popen([sys.executable, "-m", "tests.hil_sim", "run", "--clock", "lockstep"],
                            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    seen: list[str] = []
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stderr], daemon=True).start()
    try:
        def driving() -> bool:              # the second progress line: 10 % of the course driven
            while not lines.empty():
                seen.append(lines.get())
            return sum("m/s" in ln for ln in seen) >= 2 or proc.poll() is not None
        wait_until(driving, 60, lambda: "no progress:\n" + "".join(seen))
        assert proc.poll() is None, "".join(seen)
        blocks, children = _blocks(proc.pid), _children(proc.pid)
        assert blocks, "no /dev/shm/ains-sim-%d-* while driving" % proc.pid
        assert len(children) >= 2, children          # the MCU host build and the vehicle program
        proc.send_signal(sig)
        assert proc.wait(30) == rc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert [b for b in blocks if b.exists()] == []
    wait_until(lambda: all(_gone(c) for c in children), 10, lambda: "children left: %s" % children)


@pytest.mark.skipif(SHM is None, reason="no /dev/shm")
def test_failed_vehicle_program_start_removes_the_shm_block(tmp_path, monkeypatch):
    """The vehicle program exits before attaching (here: `false` instead of Python)."""
    from firmware.config import load_config
    from tests.hil_sim.faults import parse_faults
    from tests.hil_sim.world import World
    cfg = load_config()
    world = World(load_course(None), cfg, parse_faults(""), seed=1)
    monkeypatch.setattr(sys, "executable", "/bin/false")
    before = _blocks(os.getpid())
    with pytest.raises(RuntimeError, match="exited"):
        loop_process.LoopProcess(cfg, "ains", tmp_path / "no-link", tmp_path, world, None)
    assert _blocks(os.getpid()) == before
