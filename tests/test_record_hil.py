"""A HIL run's recording (`tests.hil_sim run --record`): the real vehicle program records, the file opens
with the `mcap` reader and holds the channels, one snapshot per tick, frames at the set rate and
monotonic timestamps; `python -m firmware.replay` reproduces the recorded detections exactly and
reports a changed colour range; a damaged file gets one line; `--camera-replay` drives on it."""
from __future__ import annotations

import base64
import collections
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message as MessageRecord
from mcap.stream_reader import StreamReader

from firmware.config import load_config
from firmware.record import schemas
from firmware.record.read import Recording, decode_frame
from tests.hil_sim.rig import run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults
from tests.hil_sim.record import TOPIC_POSE, TOPIC_TRUTH
from tests.support import REPO, wait_until

SPEED = 1.0


def _drive(path, tmp, overlay: str = "", camera_replay=None):
    """The straight course once in process mode, recorded into `path`."""
    cfg_file = tmp / "user.toml"
    cfg_file.write_text(overlay)
    rep, world = run_once(load_course("straight.json"), load_config(cfg_file), "ains", SPEED,
                          parse_faults(""), vehicle="process", record=str(path),
                          camera_replay=camera_replay)
    return rep


@pytest.fixture(scope="module")
def jpeg_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("jpeg")
    path = tmp / "run.mcap"
    return path, _drive(path, tmp)                     # the defaults: JPEG at 10 fps


@pytest.fixture(scope="module")
def png_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("png")
    path = tmp / "run.mcap"
    # every frame, lossless; a 320x240 camera so that PNG encoding keeps up with the lockstep
    # simulator (faster than real time) on a busy machine (a dropped frame is counted, not hidden)
    rep = _drive(path, tmp, '[camera]\nwidth = 320\nheight = 240\n[vision]\nroi = [0, 0, 320, 240]\n'
                            'min_area_px = 150\n[record]\nframe_format = "png"\nframe_fps = 1000.0\n')
    return path, rep


def _messages(path):
    with open(path, "rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        msgs = [(ch.topic, m.log_time, m.data) for _, ch, m in r.iter_messages(log_time_order=False)]
    return summary, meta, msgs


def test_hil_recording_holds_the_channels_every_tick_and_frames_at_the_set_rate(jpeg_run):
    path, rep = jpeg_run
    assert rep["completed"], rep
    summary, meta, msgs = _messages(path)
    topics = collections.Counter(t for t, _, _ in msgs)
    assert set(topics) == {schemas.TOPIC_SNAPSHOT, schemas.TOPIC_CAMERA, schemas.TOPIC_LOG,
                           TOPIC_POSE, TOPIC_TRUTH}, topics
    snaps = [json.loads(d) for t, _, d in msgs if t == schemas.TOPIC_SNAPSHOT]
    # one snapshot per tick, from the first: seq 1..N without a gap, N = the loop's ticks
    assert [s["seq"] for s in snaps] == list(range(1, len(snaps) + 1))
    assert abs(len(snaps) - rep["loop_ticks"]) <= 2, (len(snaps), rep["loop_ticks"])
    stats = {k: int(v) for k, v in meta["ains.statistics"].items()}
    assert stats["snapshots_dropped_tap"] == stats["snapshots_dropped_queue"] == 0, stats
    assert stats["frames_dropped_tap"] == stats["frames_dropped_queue"] == 0, stats
    # every channel's log times increase in file order; an image's own stamp is its log time
    for topic in topics:
        times = [lt for t, lt, _ in msgs if t == topic]
        assert times == sorted(times), topic
    frames = [json.loads(d) | {"log_time": lt} for t, lt, d in msgs if t == schemas.TOPIC_CAMERA]
    for f in frames:
        assert f["format"] == "jpeg" and f["frame_id"] == "camera"
        assert f["timestamp"]["sec"] * 10**9 + f["timestamp"]["nsec"] == f["log_time"]
    img = cv2.imdecode(np.frombuffer(base64.b64decode(frames[0]["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    # 10 fps of a 30 fps camera: every third frame, 100 ms apart (until the event's window)
    rate = [f["log_time"] for f in frames if f["why"] == "rate"]
    gaps = np.diff(rate) / 1e6
    assert len(rate) >= 15 and np.all((gaps > 60) & (gaps < 140)), gaps
    span = (rate[-1] - rate[0]) / 1e9
    assert abs(len(rate) - 1 - span * 10) <= 1.5, (len(rate), span)
    # the line-lost at the course's end: every frame of the 2 s before it is in the file
    lost = [s for s in snaps if s["state_name"] == "LINE_LOST"]
    assert lost and stats["events"] >= 1
    t_lost = lost[0]["t_ns"]
    off = int(meta["ains.recording"]["clock_offset_ns"])
    kept = {f["log_time"] - off for f in frames}
    before = [s["frame_ns"] for s in snaps if s["new_frame"] and t_lost - 2e9 <= s["frame_ns"] <= t_lost]
    assert len(before) >= 50 and all(t in kept for t in before)
    truth = [json.loads(d) for t, _, d in msgs if t == TOPIC_TRUTH]
    assert len(truth) == int(meta["ains.sim"]["samples"]) and max(abs(x["cte_m"]) for x in truth) < 0.02
    assert meta["ains.recording"]["build"]


def _replay(*args):
    return subprocess.run([sys.executable, "-m", "firmware.replay", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_replay_with_the_recorded_config_reproduces_every_detection(png_run, tmp_path):
    path, rep = png_run
    assert rep["completed"], rep
    r = _replay(path, "--plot", tmp_path / "run.png")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr
    summ = json.loads(r.stdout.strip().splitlines()[-1])["summary"]
    assert summ["differ"] == 0 and summ["frames"] >= 100, summ
    assert summ["compared"] == summ["frames"] == summ["controller_compared"], summ
    assert summ["ticks_without_frame"] == 0, summ
    assert (tmp_path / "run.png").stat().st_size > 20_000


def test_replay_reports_a_changed_colour_range(png_run, tmp_path):
    path, _ = png_run
    overlay = tmp_path / "narrow.toml"
    overlay.write_text("[vision.colors.yellow]\nh = [20, 39]\ns = [160, 255]\nv = [102, 255]\n")
    r = _replay(path, "--overlay", overlay)
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr
    lines = [json.loads(x) for x in r.stdout.strip().splitlines()]
    summ = lines[-1]["summary"]
    assert summ["differ"] > 0 and len(lines) - 1 == summ["differ"], summ
    first = lines[0]
    assert first["diff"] and first["recorded"] != first["replayed"]


@pytest.mark.parametrize("damage", ["truncated", "garbage", "not_mcap"])
def test_a_damaged_recording_gets_one_line(png_run, tmp_path, damage):
    path, _ = png_run
    data = path.read_bytes()
    bad = tmp_path / f"{damage}.mcap"
    if damage == "truncated":
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        rng = np.random.default_rng(3)
        bad.write_bytes(data[:8] + rng.integers(0, 256, 50_000, np.uint8).tobytes())
    else:
        bad.write_bytes(b"hello, not a recording\n")
    r = _replay(bad)
    assert r.returncode == 2, r.stdout[-500:] + r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(f"firmware.replay: {bad}: "), r.stderr
    assert "Traceback" not in r.stderr
    assert {"truncated": "truncated", "garbage": "damaged", "not_mcap": "not an MCAP file"}[damage] \
        in r.stderr


def test_camera_replay_drives_the_loop_on_the_recorded_frames(jpeg_run, tmp_path):
    path, _ = jpeg_run
    again = tmp_path / "again.mcap"
    _drive(again, tmp_path, camera_replay=path)
    _, _, first = _messages(path)
    _, _, second = _messages(again)
    snaps = [json.loads(d) for t, _, d in second if t == schemas.TOPIC_SNAPSHOT]
    following = [s for s in snaps if s["state_name"] == "FOLLOWING"]
    assert following and sum(s["found"] for s in following) >= 0.9 * len(following)

    # the loop saw the recording, not the renderer: each of its frames is the recorded frame of
    # that moment (the world's time 0 = the recording's first frame), JPEG-encoded once more
    rec1, rec2 = Recording.open(path), Recording.open(again)
    old = list(rec1.frames())
    t0 = old[0][0]
    checked = 0
    for t2, msg in list(rec2.frames())[3:40:6]:
        src = [m for t, m in old if t - t0 <= t2][-1]
        diff = np.abs(decode_frame(msg)[0].astype(int) - decode_frame(src)[0].astype(int)).mean()
        assert diff < 4.0, (t2, diff)
        checked += 1
    assert checked >= 5


def _vehicle_pid() -> int | None:
    """The vehicle program this test process started (LoopProcess's child), from /proc."""
    me = os.getpid()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(fields[1]) == me and b"firmware" in cmd and b"-m" in cmd:
            return int(stat.parent.name)
    return None


def test_sigkill_of_the_vehicle_program_leaves_a_readable_file_that_the_next_run_recovers(tmp_path):
    path = tmp_path / "killed.mcap"
    part = path.with_name(path.name + ".part")
    failed: list[BaseException] = []

    def slow_drive():
        (tmp_path / "a").mkdir()
        try:
            cfg_file = tmp_path / "a" / "user.toml"
            cfg_file.write_text("")
            run_once(load_course("straight.json"), load_config(cfg_file), "ains", 0.3,
                     parse_faults(""), vehicle="process", record=str(path))
        except BaseException as exc:     # noqa: BLE001 (the run fails: its vehicle was killed)
            failed.append(exc)

    th = threading.Thread(target=slow_drive)
    th.start()
    try:
        wait_until(lambda: part.exists() and part.stat().st_size > 300_000 or not th.is_alive(),
                   60.0, "the recording to pass its first chunk")
        pid = _vehicle_pid()
        assert pid is not None and th.is_alive() and part.exists()
        os.kill(pid, signal.SIGKILL)
    finally:
        th.join(60)
    assert failed and "exited" in str(failed[0]), failed
    seqs, err = [], None
    try:
        for r in StreamReader(open(part, "rb"), emit_chunks=False).records:
            if isinstance(r, MessageRecord) and r.channel_id == 1:
                seqs.append(json.loads(r.data)["seq"])
    except Exception as exc:             # noqa: BLE001 (the torn end)
        err = exc
    assert err is not None and len(seqs) >= 10 and seqs == list(range(1, len(seqs) + 1))
    (tmp_path / "b").mkdir()
    _drive(path, tmp_path / "b")          # the next start in that directory
    recovered = Recording.open(tmp_path / "killed-recovered.mcap")
    assert [s["seq"] for s in recovered.snapshots] == seqs
    assert recovered.meta["ains.recovered"]["from"] == part.name
    assert not part.exists() and Recording.open(path).snapshots[0]["seq"] == 1   # the new run's
