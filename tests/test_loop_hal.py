"""The loop's HAL: camera backends (replay, v4l2 error paths, sim), the sim bridge from both sides,
the controller registry and the paper law, and the real-time settings' refusal path."""
from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
import time

import cv2
import numpy as np
import pytest

from firmware.config import load_config, replace
from firmware.controllers import ControllerError, make_controller
from firmware.hal.camera import CameraError, open_camera
from firmware.hal.sim_shm import SimBridge, SimBridgeError
from tests.support import PacedCapture
from tests.synth_frames import line_frame

MS = 1_000_000
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Now:
    def __init__(self) -> None:
        self.t = 5_000 * MS

    def __call__(self) -> int:
        return self.t


def folder(tmp_path, n=4, w=64, h=48):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(n):
        img = np.full((h, w, 3), i * 10, np.uint8)
        cv2.imwrite(str(d / f"{i:03d}.png"), img)
    return d


def cam_cfg(**kw):
    base = {"backend": "replay", "width": 64, "height": 48, "fps": 10, "replay_fps": 0.0,
            "replay_loop": True}
    base.update(kw)
    return replace(load_config(), "camera", **base).camera


def test_replay_folder_plays_at_its_rate_and_loops(tmp_path):
    now = Now()
    cam = open_camera(cam_cfg(replay_path=str(folder(tmp_path))), now)
    frame = np.zeros((48, 64, 3), np.uint8)
    got = []
    for _ in range(100):                        # 10 fps over 1 s of virtual time in 10 ms steps
        ts = cam.grab_into(frame)
        if ts:
            got.append((ts, int(frame[0, 0, 0])))
        now.t += 10 * MS
    assert [v for _, v in got] == [0, 10, 20, 30, 0, 10, 20, 30, 0, 10]
    assert all(b[0] - a[0] == 100 * MS for a, b in zip(got, got[1:]))
    assert cam.frames == 10
    cam.close()
    cam.close()                                 # safe twice


def test_replay_without_loop_stops_delivering_and_reopen_starts_again(tmp_path):
    now = Now()
    cam = open_camera(cam_cfg(replay_path=str(folder(tmp_path, n=3)), replay_loop=False,
                              replay_fps=100.0), now)
    frame = np.zeros((48, 64, 3), np.uint8)
    n = 0
    for _ in range(20):
        n += bool(cam.grab_into(frame))
        now.t += 10 * MS
    assert n == 3 and cam.ended
    cam.close()
    cam.open()
    assert cam.grab_into(frame) and int(frame[0, 0, 0]) == 0


def test_replay_resizes_images_of_another_size_and_plays_a_video(tmp_path):
    d = folder(tmp_path, n=2, w=128, h=96)
    now = Now()
    cam = open_camera(cam_cfg(replay_path=str(d)), now)
    frame = np.zeros((48, 64, 3), np.uint8)
    assert cam.grab_into(frame)
    cam.close()
    video = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(5):
        wr.write(np.full((48, 64, 3), 40 * i, np.uint8))
    wr.release()
    cam = open_camera(cam_cfg(replay_path=str(video)), now)
    vals = []
    for _ in range(12):
        if cam.grab_into(frame):
            vals.append(int(frame[24, 32, 0]))
        now.t += 40 * MS                        # the file's own 25 fps
    assert len(vals) == 12 and abs(vals[1] - 40) < 8 and abs(vals[5] - vals[0]) < 8   # looped
    cam.close()


@pytest.mark.parametrize("path,msg", [("", "replay_path is empty"),
                                      ("/nonexistent/clip.avi", "no such file or directory")])
def test_replay_bad_path_names_it(path, msg):
    with pytest.raises(CameraError, match=msg):
        open_camera(cam_cfg(replay_path=path))


def test_replay_empty_folder_and_undecodable_image(tmp_path):
    with pytest.raises(CameraError, match="no images"):
        open_camera(cam_cfg(replay_path=str(tmp_path)))
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(CameraError, match=r"cannot decode bad\.png"):
        open_camera(cam_cfg(replay_path=str(tmp_path)))


def test_v4l2_missing_device_names_it():
    with pytest.raises(CameraError, match="camera v4l2 /dev/video97: no such device"):
        open_camera(cam_cfg(backend="v4l2", device="/dev/video97"))
    with pytest.raises(CameraError, match="camera v4l2 /dev/null: cannot open"):
        open_camera(cam_cfg(backend="v4l2", device="/dev/null"))


def test_sim_bridge_frames_ticks_and_tick_done(tmp_path):
    path = f"/dev/shm/ains-test-{os.getpid()}"
    with SimBridge.create(path, 64, 48) as sim:
        loop_side = SimBridge.attach(path, 1.0)
        assert sim.wait_loop_attached(1.0) == os.getpid()
        dst = np.zeros((48, 64, 3), np.uint8)
        assert loop_side.wait_tick(0.01) == 0                   # nothing published yet
        seq = sim.publish(np.full((48, 64, 3), 9, np.uint8), capture_ns=111, now_ns=222)
        assert loop_side.wait_tick(1.0) == seq == 1
        assert loop_side.virtual_ns() == 222
        assert loop_side.read_frame_into(dst) == 111 and dst[5, 5, 1] == 9
        assert loop_side.read_frame_into(dst) == 0              # never the same frame twice
        seq2 = sim.advance(333)                                 # a tick without a frame
        assert loop_side.wait_tick(1.0) == seq2 == 2
        assert loop_side.read_frame_into(dst) == 0
        loop_side.post_tick_done(seq2, 1234)
        assert sim.wait_tick_done(seq2, 1.0) == 1234
        with pytest.raises(SimBridgeError, match="did not finish tick 3"):
            sim.wait_tick_done(3, 0.05)
        loop_side.set_blocked(True, 50)
        assert sim.loop_blocked and sim.tx_bytes_total == 50
        loop_side.set_blocked(False, 60)
        assert not sim.loop_blocked
        loop_side.close()
    assert not os.path.exists(path)
    with pytest.raises(SimBridgeError, match="no such file"):
        SimBridge.attach(path, 0.05)


def test_sim_bridge_wakes_a_sleeping_peer_in_another_process():
    """The loop side sleeps on the tick word (a futex on Linux); a store + wake from another process
    ends the sleep, the done/blocked answer reaches the simulator's sleeping wait the same way."""
    from firmware.hal import shm_wait
    assert shm_wait.available() == (sys.platform == "linux")
    path = f"/dev/shm/ains-test-wake-{os.getpid()}"
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {REPO!r})
        from firmware.hal.sim_shm import SimBridge
        b = SimBridge.attach({path!r}, 2.0)
        seq = b.wait_tick(20.0)                  # asleep until the simulator publishes
        b.set_blocked(True, 7)
        b.set_blocked(False, 7)
        b.post_tick_done(seq, 42)
        print(seq, flush=True)
    """)
    with SimBridge.create(path, 32, 24) as sim:
        loop = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        try:
            sim.wait_loop_attached(20.0)
            seq = sim.advance(1000)
            got = None
            while got is not True:               # False while blocked, True once done
                got = sim.wait_done_or_blocked(seq, 20.0)
                assert got is not None, "no answer from the loop side"
            assert sim.tx_bytes_total == 42
            assert loop.stdout.readline().strip() == str(seq)
            assert sim.wait_done_or_blocked(seq + 1, 0.01) is None      # nothing more: a timeout
        finally:
            loop.kill()
            loop.wait()


def test_sim_bridge_notices_a_dead_peer_and_a_closed_simulator(tmp_path):
    path = f"/dev/shm/ains-test-peer-{os.getpid()}"
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {REPO!r})
        from firmware.hal.sim_shm import SimBridge
        b = SimBridge.create({path!r}, 32, 24)
        print("ready", flush=True)
        sys.stdin.readline()
    """)
    sim = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True)
    try:
        assert sim.stdout.readline().strip() == "ready"
        loop_side = SimBridge.attach(path, 2.0)
        sim.kill()
        sim.wait()
        with pytest.raises(SimBridgeError, match=r"the simulator \(pid \d+\) died"):
            loop_side.wait_tick(5.0)
        loop_side.close()
    finally:
        if sim.poll() is None:
            sim.kill()
        if os.path.exists(path):
            os.unlink(path)
    with SimBridge.create(path, 32, 24) as b:
        loop_side = SimBridge.attach(path, 1.0)
    with pytest.raises(SimBridgeError, match="closed it"):
        loop_side.wait_tick(2.0)
    loop_side.close()


def test_sim_camera_reads_the_bridge_and_checks_the_size():
    path = f"/dev/shm/ains-test-cam-{os.getpid()}"
    with SimBridge.create(path, 64, 48) as sim:
        cam = open_camera(cam_cfg(backend="sim", device=path))
        frame = np.zeros((48, 64, 3), np.uint8)
        assert cam.grab_into(frame) == 0
        sim.publish(np.full((48, 64, 3), 5, np.uint8), 77, 88)
        assert cam.wait_frame(100 * MS)
        assert cam.grab_into(frame) == 77 and frame[0, 0, 2] == 5
        cam.close()
        with pytest.raises(CameraError, match="publishes 64x48 frames, \\[camera\\] asks for 32x24"):
            open_camera(cam_cfg(backend="sim", device=path, width=32, height=24))


def test_a_closed_camera_waits_the_pacing_timeout_instead_of_spinning(monkeypatch):
    """Camera pacing waits in wait_frame; a camera that is down (closed, to be reopened) returned at
    once, so the loop ticked and sent SETPOINTs thousands of times a second (found by the soak)."""
    path = f"/dev/shm/ains-test-cam-closed-{os.getpid()}"
    with SimBridge.create(path, 64, 48):
        cam = open_camera(cam_cfg(backend="sim", device=path))
        cam.close()
        slept: list[float] = []
        monkeypatch.setattr("firmware.hal.camera.time.sleep", slept.append)
        assert cam.wait_frame(50 * MS) is False
        assert slept == [pytest.approx(0.05)]


def test_unknown_camera_backend_is_named():
    cfg = cam_cfg()
    object.__setattr__(cfg, "backend", "usb3")
    with pytest.raises(CameraError, match="unknown camera backend 'usb3'"):
        open_camera(cfg)


def test_controller_registry():
    cfg = load_config()
    with pytest.raises(ControllerError, match="no controller named 'nope'"):
        make_controller(cfg, "nope")
    with pytest.raises(ControllerError, match="not a controller name"):
        make_controller(cfg, "../x")
    assert type(make_controller(cfg, "paper")).__name__ == "PaperController"


def test_paper_controller_sign_and_value():
    from firmware.vision import LineDetector
    cfg = replace(load_config(), "loop", speed_m_s=0.7)
    det = LineDetector(cfg)
    ctl = make_controller(cfg, "paper")
    right = line_frame(offset=120, angle_deg=20).frame          # line to the right of centre
    d = det.detect(right)
    assert d.found and d.angle_deg > 0
    ctl.update(d, right, 0)
    a, b = cfg.steering.input_range_deg
    c, dd = cfg.steering.output_range_deg
    steer = (d.angle_deg - a) * (dd - c) / (b - a) + c
    assert ctl.curvature_1pm == pytest.approx(-math.tan(math.radians(steer)) / cfg.drive.wheel_base_m)
    assert ctl.curvature_1pm < 0                                # steer right = negative (left +)
    assert ctl.speed_m_s == 0.7
    left = line_frame(offset=-120, angle_deg=-20).frame
    ctl.update(det.detect(left), left, 0)
    assert ctl.curvature_1pm > 0
    kept = ctl.curvature_1pm
    blank = line_frame(line=False).frame
    ctl.update(det.detect(blank), blank, 0)                     # no line: outputs held
    assert ctl.curvature_1pm == kept
    ctl.reset()
    assert ctl.curvature_1pm == 0.0 and ctl.speed_m_s == 0.0


def test_realtime_settings_refused_give_one_warning_each_and_run_on():
    code = textwrap.dedent(f"""
        import logging, os, sys
        sys.path.insert(0, {REPO!r})
        from firmware.config import RealtimeConfig
        from firmware.realtime import apply_realtime
        import resource
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        if os.getuid() == 0:
            os.setuid(65534)
        logging.basicConfig(format="%(message)s")
        print(apply_realtime(RealtimeConfig(sched_priority=50, cpu_affinity=(4095,), mlockall=True),
                             logging.getLogger()))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 3
    assert "cpu_affinity [4095]" in lines[0]
    assert "SCHED_FIFO not permitted" in lines[1]
    assert "mlockall refused" in lines[2]


def test_v4l2_capture_thread_triple_buffers_and_reports_a_dead_device(tmp_path):
    """The v4l2 backend's capture thread and hand-over, fed by a real OpenCV capture of a video
    file in place of the device (there is no camera on the build machine): frames arrive in order,
    the newest wins, grabs never block, and a capture that stops is a CameraError naming it."""
    from firmware.hal.camera_v4l2 import V4l2Camera
    video = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(40):
        wr.write(np.full((48, 64, 3), 6 * i, np.uint8))
    wr.release()

    class FileCamera(V4l2Camera):
        def _open_capture(self):
            return PacedCapture(video)

    cam = FileCamera(cam_cfg(backend="v4l2", device="/dev/video0", pixel_format="BGR3"),  # converted
                     time.monotonic_ns)
    cam.open()
    frame = np.zeros((48, 64, 3), np.uint8)
    values, stamps = [], []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            ts = cam.grab_into(frame)
        except CameraError as exc:
            assert "camera v4l2 /dev/video0: stopped delivering frames" in str(exc)
            break
        if ts:
            values.append(int(frame[10, 10, 0]))
            stamps.append(ts)
        time.sleep(0.001)
    else:
        raise AssertionError("the end of the capture was never reported")
    cam.close()
    assert len(values) >= 10, values
    assert values == sorted(values)                      # in order; some skipped is fine
    assert values[-1] >= 200                             # up to the end of the clip
    assert stamps == sorted(set(stamps))                 # each frame handed over once


def test_v4l2_size_the_driver_will_not_give_is_named(tmp_path):
    from firmware.hal.camera_v4l2 import V4l2Camera
    video = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    wr.write(np.zeros((24, 32, 3), np.uint8))
    wr.release()

    class FileCamera(V4l2Camera):
        def _open_capture(self):
            return cv2.VideoCapture(str(video))

    with pytest.raises(CameraError, match="offers 32x24, \\[camera\\] asks for 64x48"):
        FileCamera(cam_cfg(backend="v4l2", device="/dev/video0"), time.monotonic_ns).open()
