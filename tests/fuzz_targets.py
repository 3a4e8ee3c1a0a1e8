"""Python fuzz targets (hypothesis): what a user or a peer can hand the vehicle program must give a
result or one clear error line, never another exception.

    python -m tests.fuzz_targets [--examples N] [--only NAME,...] [--json F]    (make fuzz runs this)

Targets: `frame_decoder` (firmware.protocol.Decoder: bytes in any split give the same frames, of the
right sizes), `gcs_unsigned` and `gcs_signed` (datagrams to a thread-less GcsLink: no internal error,
every stick value handed over within -1..1), `config` (TOML overlay text -> a Config or one
ConfigError line), `course` (course JSON -> a Course or one CourseError line), `mission` (mission TOML
or JSON -> a Mission or one MissionError line). tests/test_fuzz_python.py runs each with a few
hundred examples in `make test`; a finding becomes a named regression test there.
Not a test module (pytest collects nothing here).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any, Callable

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]
KEY = hashlib.sha256(b"ains fuzz passphrase").digest()


def _one_line(exc: BaseException) -> None:
    text = str(exc)
    assert text and "\n" not in text and "Traceback" not in text, repr(text)


# ---- the MCU frame decoder -------------------------------------------------------------------------

def _frame_chunks():
    from firmware import protocol as P
    valid = st.builds(lambda t, s, p: P.frame_bytes(t, s, p), st.integers(0, 255), st.integers(0, 65535),
                      st.binary(max_size=P.MAX_PAYLOAD))
    # a known type with its payload size, one byte short, one too many, or empty
    sized = st.builds(lambda t, s, d: P.frame_bytes(t, s, bytes(max(0, P.PAYLOAD_SIZE[t] + d) if d < 9 else 0)),
                      st.sampled_from(sorted(P.PAYLOAD_SIZE)), st.integers(0, 65535),
                      st.sampled_from([-1, 0, 0, 1, 9]))
    piece = st.one_of(st.binary(max_size=90), valid, sized, sized,
                      st.builds(lambda f, i, b: f[:i] + bytes([b]) + f[i + 1:], valid, st.integers(0, 80),
                                st.integers(0, 255)))
    return st.tuples(st.lists(piece, max_size=12), st.lists(st.integers(1, 40), max_size=10))


def check_frame_decoder(case) -> None:
    from firmware import protocol as P
    pieces, cuts = case
    data = b"".join(pieces)
    whole = P.Decoder()
    one = [(f.type, f.seq, bytes(f.payload)) for f in whole.feed(data)]
    split = P.Decoder()
    many, pos = [], 0
    for n in cuts + [len(data)]:
        many += [(f.type, f.seq, bytes(f.payload)) for f in split.feed(data[pos:pos + n])]
        pos += n
    many += [(f.type, f.seq, bytes(f.payload)) for f in split.feed(data[pos:])]
    assert one == many, "a different split gave different frames"
    assert whole.counters() == split.counters()
    assert whole.ok == len(one)
    for t, _, payload in one:
        assert len(payload) == P.PAYLOAD_SIZE[t], (t, payload)


# ---- the ground-station link ------------------------------------------------------------------------

class GcsRig:
    """A thread-less GcsLink on loopback UDP (signed or not), a vehicle double and a sender socket."""

    def __init__(self, signed: bool) -> None:
        import socket
        from firmware.gcs import GcsLink
        from firmware.gcs.pymav import mavutil
        from firmware.gcs.signing import signing_now
        from tests.test_gcs_support import VehicleDouble, gcs_config
        self.tmp = tempfile.TemporaryDirectory(prefix="ains-fuzz-gcs-")
        tmp = Path(self.tmp.name)
        extra = {}
        if signed:
            (tmp / "gcs.key").write_text(KEY.hex() + "\n")
            extra["key_file"] = str(tmp / "gcs.key")
        cfg, overlay = gcs_config(tmp, **extra)
        self.vehicle = VehicleDouble()
        self.link = GcsLink(cfg, self.vehicle, overlay=overlay).open()
        self.addr = ("127.0.0.1", self.link.local_address[1])
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if signed:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id, s.timestamp = KEY, True, 7, signing_now()

    def send(self, datagrams: list[bytes]) -> None:
        n = self.link.stats()["rx_datagrams"]
        for d in datagrams:
            self.sock.sendto(d, self.addr)
        deadline = time.monotonic() + 5.0
        while self.link.stats()["rx_datagrams"] < n + len(datagrams) and time.monotonic() < deadline:
            self.link.poll(0.01)

    def close(self) -> None:
        self.sock.close()
        self.link.stop()
        self.tmp.cleanup()


_RIGS: dict[bool, GcsRig] = {}


def gcs_rig(signed: bool) -> GcsRig:
    if signed not in _RIGS:
        _RIGS[signed] = GcsRig(signed)
    return _RIGS[signed]


def close_rigs() -> None:
    """Close the GCS links the gcs targets opened (they stay open across examples)."""
    for rig in _RIGS.values():
        rig.close()
    _RIGS.clear()


def _gcs_messages():
    f32 = st.floats(width=32)
    i16 = st.integers(-32768, 32767)
    return st.one_of(
        st.tuples(st.just("manual"), i16, i16, i16, i16),
        st.tuples(st.just("param"), st.binary(max_size=16), f32),
        st.tuples(st.just("command"), st.integers(0, 65535), st.lists(f32, min_size=7, max_size=7)),
        st.tuples(st.just("mode"), st.integers(0, 255), st.integers(0, 2 ** 32 - 1)),
        st.tuples(st.just("heartbeat"), st.integers(0, 255)),
    )


def _gcs_case():
    mutation = st.lists(st.tuples(st.integers(0, 300), st.integers(0, 255)), max_size=3)
    item = st.one_of(st.binary(max_size=300),
                     st.tuples(_gcs_messages(), mutation, st.integers(0, 300)))
    return st.lists(item, min_size=1, max_size=6)


def _encode(mav, m) -> bytes:
    kind = m[0]
    if kind == "manual":
        msg = mav.manual_control_encode(1, *m[1:], 0)
    elif kind == "param":
        msg = mav.param_set_encode(1, 1, m[1], m[2], 9)
    elif kind == "command":
        msg = mav.command_long_encode(1, 1, m[1], 0, *m[2])
    elif kind == "mode":
        msg = mav.set_mode_encode(1, m[1], m[2])
    else:
        msg = mav.heartbeat_encode(6, 8, 0, 0, m[1])
    return bytes(msg.pack(mav))


def _check_gcs(signed: bool, case) -> None:
    rig = gcs_rig(signed)
    datagrams = []
    for item in case:
        if isinstance(item, bytes):
            datagrams.append(item)
            continue
        m, flips, cut = item
        raw = bytearray(_encode(rig.mav, m))
        for i, b in flips:
            if i < len(raw):
                raw[i] = b
        datagrams.append(bytes(raw[:cut]) if cut < len(raw) else bytes(raw))
    rig.send(datagrams)
    stats = rig.link.stats()
    assert stats["internal_errors"] == 0, stats
    for speed, steer, _ in rig.vehicle.manual:
        assert math.isfinite(speed) and math.isfinite(steer) and -1 <= speed <= 1 and -1 <= steer <= 1
    if signed:          # nothing unsigned or wrongly signed may command the vehicle
        assert rig.vehicle.count("arm") <= stats["commands"]


def check_gcs_unsigned(case) -> None:
    _check_gcs(False, case)


def check_gcs_signed(case) -> None:
    _check_gcs(True, case)


# ---- the loaders: config, course, mission -----------------------------------------------------------

def _default_keys() -> list[tuple[str, ...]]:
    data = tomllib.loads((REPO / "firmware" / "config.toml").read_text())
    out: list[tuple[str, ...]] = []

    def walk(d: dict, path: tuple[str, ...]) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, path + (k,))
            else:
                out.append(path + (k,))
    walk(data, ())
    return out


def _toml(v: Any) -> str:
    if v is None:
        return "null"                # TOML has none: the file is then not valid TOML, as a user's would be
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + "}"


_SCALAR = st.one_of(st.integers(-2 ** 70, 2 ** 70), st.integers(-5, 5000), st.floats(), st.booleans(),
                    st.text(max_size=12), st.sampled_from(["yellow", "fast", "paper", "serial", "can", "",
                                                           "udpin:127.0.0.1:0", "/dev/null", "sim"]))


def _nested(inner):
    return st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3))


_VALUE = st.recursive(_SCALAR, _nested, max_leaves=6)


def _config_text():
    keys = _default_keys()
    known = st.lists(st.tuples(st.sampled_from(keys), _VALUE), max_size=6)

    def render(pairs) -> str:
        tables: dict[tuple[str, ...], list[str]] = {}
        for path, v in pairs:
            tables.setdefault(path[:-1], []).append(f"{json.dumps(path[-1])} = {_toml(v)}")
        return "".join("[" + ".".join(json.dumps(p) for p in t) + "]\n" + "\n".join(lines) + "\n"
                       for t, lines in tables.items() if t) + "\n".join(tables.get((), []))
    return st.one_of(known.map(render), st.text(max_size=200),
                     st.tuples(known.map(render), st.text(max_size=20)).map("".join))


def check_config(text: str) -> None:
    from firmware.config import Config, ConfigError, load_config
    with tempfile.TemporaryDirectory(prefix="ains-fuzz-cfg-") as d:
        p = Path(d) / "overlay.toml"
        p.write_bytes(text.encode("utf-8", "replace"))
        try:
            assert isinstance(load_config(overlay=p), Config)
        except ConfigError as exc:
            _one_line(exc)


_NUM = st.one_of(st.floats(), st.integers(-10 ** 6, 10 ** 6), st.just(0), st.text(max_size=4), st.none(),
                 st.booleans())


def _course_json():
    seg = st.one_of(st.fixed_dictionaries({"straight": _NUM}),
                    st.fixed_dictionaries({"arc": st.fixed_dictionaries({"radius": _NUM, "angle_deg": _NUM})}),
                    _VALUE)
    course = st.fixed_dictionaries(
        {"name": st.one_of(st.text(max_size=8), _NUM), "line_width_m": _NUM,
         "line_color": st.one_of(st.sampled_from(["yellow", "blue", "green", "red"]), _VALUE),
         "segments": st.one_of(st.lists(seg, max_size=6), _VALUE)},
        optional={"start": _VALUE, "floor": _VALUE, "gaps": _VALUE, "branches": _VALUE, "markers": _VALUE,
                  "lighting": _VALUE, "distractors": _VALUE})
    return st.one_of(course.map(lambda c: json.dumps(c, allow_nan=True)), st.text(max_size=120))


def check_course(text: str) -> None:
    from tests.hil_sim.course import Course, CourseError, load_course
    with tempfile.TemporaryDirectory(prefix="ains-fuzz-course-") as d:
        p = Path(d) / "c.json"
        p.write_bytes(text.encode("utf-8", "replace"))
        try:
            assert isinstance(load_course(p), Course)
        except CourseError as exc:
            _one_line(exc)


def _mission_text():
    step = st.one_of(
        st.fixed_dictionaries({"do": st.sampled_from(["follow", "station", "fork", "finish", "marker", "x"])},
                              optional={"color": _VALUE, "take": st.one_of(
                                  st.sampled_from(["left", "right", "straight", "blue", "green"]), _VALUE),
                                  "dwell_s": _NUM, "within_m": _NUM, "speed_m_s": _NUM}),
        _VALUE)
    mission = st.fixed_dictionaries({"steps": st.one_of(st.lists(step, max_size=6), _VALUE)},
                                    optional={"name": _VALUE, "extra": _VALUE})
    return st.tuples(st.booleans(), st.one_of(mission, _VALUE), st.text(max_size=60))


def check_mission(case) -> None:
    from firmware.config import load_config
    from firmware.mission import Mission, MissionError, load_mission
    as_json, data, junk = case
    cfg = _CFG.setdefault("cfg", load_config())
    if as_json:
        text = json.dumps(data, allow_nan=True) if not junk else junk
    else:
        text = (_toml_doc(data) if isinstance(data, dict) else "value = " + _toml(data)) + ("\n" + junk if junk else "")
    with tempfile.TemporaryDirectory(prefix="ains-fuzz-mission-") as d:
        p = Path(d) / ("m.json" if as_json else "m.toml")
        p.write_bytes(text.encode("utf-8", "replace"))
        try:
            assert isinstance(load_mission(p, cfg), Mission)
        except MissionError as exc:
            _one_line(exc)


_CFG: dict[str, Any] = {}


def _toml_doc(d: dict) -> str:
    """A TOML document of a dict (lists of tables as [[key]] where every item is a table)."""
    lines, tails = [], []
    for k, v in d.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                tails.append(f"[[{json.dumps(k)}]]\n" + "\n".join(f"{json.dumps(a)} = {_toml(b)}"
                                                                 for a, b in x.items()))
        else:
            lines.append(f"{json.dumps(k)} = {_toml(v)}")
    return "\n".join(lines + tails)


# ---- running ---------------------------------------------------------------------------------------

TARGETS: dict[str, tuple[Callable[[], Any], Callable[[Any], None]]] = {
    "frame_decoder": (_frame_chunks, check_frame_decoder),
    "gcs_unsigned": (_gcs_case, check_gcs_unsigned),
    "gcs_signed": (_gcs_case, check_gcs_signed),
    "config": (_config_text, check_config),
    "course": (_course_json, check_course),
    "mission": (_mission_text, check_mission),
}


def run(name: str, examples: int) -> tuple[int, str | None]:
    """Run one target for `examples` examples: (examples run, the finding's text or None)."""
    strategy, check = TARGETS[name]
    calls = [0]

    def body(case) -> None:
        calls[0] += 1
        check(case)

    test = settings(max_examples=examples, deadline=None, database=None, derandomize=False,
                    suppress_health_check=list(HealthCheck))(given(strategy())(body))
    try:
        test()
    except Exception as exc:                 # hypothesis re-raises the smallest failing example
        return calls[0], f"{type(exc).__name__}: {exc}"[:2000]
    return calls[0], None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Python fuzz targets (hypothesis)")
    ap.add_argument("--examples", type=int, default=2000)
    ap.add_argument("--only", default="", help="comma-separated target names")
    ap.add_argument("--json", default="", help="write the figures here")
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(TARGETS)
    figures: dict[str, Any] = {}
    for name in names:
        t0 = time.monotonic()
        n, finding = run(name, args.examples)
        figures[f"fuzz_py_{name}_examples"] = n
        figures[f"fuzz_py_{name}_findings"] = int(finding is not None)
        print(f"{name}: {n} examples in {time.monotonic() - t0:.0f} s, "
              + ("FINDING: " + finding if finding else "nothing found"), flush=True)
    close_rigs()
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
    return 1 if any(figures[k] for k in figures if k.endswith("_findings")) else 0


if __name__ == "__main__":
    sys.exit(main())
