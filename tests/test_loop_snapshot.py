"""The published snapshot (firmware/snapshot.py), the command interface and the event table."""
from __future__ import annotations

import logging
import threading
import tracemalloc

from firmware import events as E
from firmware import vehicle_state as VS
from firmware.commands import Commands
from firmware.config import load_config
from firmware.snapshot import FIELDS, SnapshotBuffer, VehicleSnapshot

INTS = [f for f in FIELDS if f not in ("cx", "cy", "angle_deg", "area_px")]


def _write(buf: SnapshotBuffer, n: int) -> None:
    """The writer's pattern: every field of the back record = the publish number."""
    for i in range(1, n + 1):
        o = buf.back()
        for name in INTS:
            setattr(o, name, i)
        o.bands[:] = i
        buf.publish()


def test_a_reader_always_gets_one_tick_while_the_writer_never_waits():
    buf = SnapshotBuffer(4)
    done = threading.Event()
    torn: list = []
    reads = [0]

    def reader() -> None:
        mine = VehicleSnapshot(4)
        while not done.is_set():
            buf.read_into(mine)
            if mine.seq == 0:
                continue                 # nothing published yet: the blank record
            values = {getattr(mine, name) for name in INTS if name != "seq"} | set(mine.bands.ravel())
            if len(values) != 1 or mine.seq != values.pop():
                torn.append(mine.as_dict())
            reads[0] += 1

    threads = [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    _write(buf, 20000)
    done.set()
    for t in threads:
        t.join(10)
    assert reads[0] > 100 and torn == []
    assert buf.read().seq == 20000


def test_publishing_allocates_nothing():
    buf = SnapshotBuffer(8)
    _write(buf, 10)                      # small ints: no int objects made by the pattern itself
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(2000):
        o = buf.back()
        o.state = 3
        o.found = True
        buf.publish()
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(st.size_diff for st in after.compare_to(before, "lineno")
                if "snapshot.py" in st.traceback[0].filename)
    # the sequence numbers are ints that are replaced, a few live at a time; one object kept per
    # publish would be >= 56 kB
    assert grown < 256, grown


def test_commands_reach_the_state_machine_and_the_loop():
    cfg = load_config()
    sm = VS.VehicleStateMachine(cfg.loop)
    stopped = []
    cmd = Commands(sm, lambda c: (c, "det", "ctl"), lambda: stopped.append(True))
    cmd.arm()
    assert sm._req_arm
    cmd.disarm()
    assert sm._req_disarm
    cmd.mode("manual")
    assert sm._req_mode == VS.MODE_MANUAL
    cmd.manual(0.5, -0.25, 123)
    assert cmd.manual_input == (0.5, -0.25, 123)
    cmd.retune(cfg)
    cmd.retune(cfg)                      # the newest wins: one slot
    assert len(cmd.retunes) == 1 and cmd.retunes[0] == (cfg, "det", "ctl")
    cmd.stop()
    assert stopped == [True]
    try:
        cmd.mode("warp")
    except ValueError as exc:
        assert "follow" in str(exc)
    else:
        raise AssertionError("an unknown mode must be refused")


def test_every_event_formats_the_values_captured_at_the_event(caplog):
    cfg = load_config()
    ctx = E.EventContext(cfg, "/dev/video0", "/dev/ttyAMA0")
    ring = E.EventRing(64)
    for code in E.EVENTS:
        if code != E.EV_MISSION:         # needs a mission (tests/test_mission_*.py)
            ring.push(code, 1, 0)
    reason = "gone: the adapter was unplugged"
    ring.push(E.EV_LINK_LOST, 0, 0, text=reason)
    ring.push(E.EV_PARAM_REFUSED, 2 | 2 << 8, 0, value=1.5)
    ring.push(E.EV_STATE, E.pack_state(VS.READY, VS.FAULT, VS.WHY_FAULT, VS.CAUSE_VERSION), 0,
              value=7)
    ring.push(999, 5, 0)
    reason = "something else"            # the line keeps what was captured
    with caplog.at_level(logging.INFO, logger="t"):
        n = E.drain(ring, logging.getLogger("t"), ctx)
    lines = [r.getMessage() for r in caplog.records]
    assert n == len(E.EVENTS) - 1 + 4 and len(lines) == n
    assert any("lost (gone: the adapter was unplugged)" in t for t in lines), lines
    assert any("refused MCU_ACCEL" in t or "value stays 1.5" in t for t in lines), lines
    assert any("protocol version 7" in t for t in lines), lines
    assert any("unknown event code 999" in t for t in lines), lines
    assert not any("something else" in t for t in lines)


def test_the_vehicle_program_imports_no_simulator_backend_unless_configured():
    import subprocess
    import sys
    code = ("import sys, firmware.__main__, firmware.loop, firmware.mcu_session, firmware.hal.clock, "
            "firmware.hal.camera, firmware.hal.camera_v4l2, firmware.hal.serial_link, "
            "firmware.gcs.loop_port, firmware.console.tune, firmware.console.server\n"
            "bad = [m for m in sys.modules if m.startswith(('tests', 'bench', 'tools')) "
            "or m in ('firmware.hal.sim_shm', 'firmware.hal.sim_pacer', 'firmware.hal.camera_sim')]\n"
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_taps_hand_over_every_item_and_say_when_one_was_overwritten():
    import numpy as np

    from firmware.taps import FrameTap, SnapshotTap
    tap = FrameTap(4, 6, 8)
    mine = np.zeros((6, 8, 3), np.uint8)
    assert not tap.read(0, mine)                     # nothing written yet
    for i in range(6):
        tap.offer(np.full((6, 8, 3), i, np.uint8), 1000 + i, 50 + i)
    assert not tap.read(1, mine)                     # overwritten: the reader fell behind
    assert tap.read(3, mine) and mine[0, 0, 0] == 3 and tap.time_of(3) == 1003 and tap.tick_of(3) == 53
    assert tap.read(5, mine) and mine[5, 7, 2] == 5
    assert not tap.read(2, mine)                     # size - 1 behind at most: slot 2 is being refilled
    snaps = SnapshotTap(3, 2)
    buf = SnapshotBuffer(2)
    for i in range(1, 5):
        rec = buf.back()
        rec.t_ns, rec.state = i * 10, i % 8
        buf.publish()
        snaps.push(rec)
    out = VehicleSnapshot(2)
    assert not snaps.read(1, out)
    assert snaps.read(3, out) and out.seq == 4 and out.t_ns == 40 and out.state == 4


def test_no_module_of_the_vehicle_program_imports_tests_bench_or_tools():
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "firmware"
    bad = re.compile(r"^\s*(from|import)\s+(tests|bench|tools)(\.|\s|$)", re.M)
    found = [str(p) for p in root.rglob("*.py") if bad.search(p.read_text())]
    assert found == []
