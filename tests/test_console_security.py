"""The console's security rules and its tuning path, over HTTP against the real server (in this
process, on a fake clock, with a recording command interface instead of a loop).

No command without login; a wrong Origin refused; bad passwords rate-limited; an expired session
refused (also an open WebSocket); tuning validated by the loader and shared with the GCS's store.
"""
from __future__ import annotations

import asyncio
import json

import aiohttp
import pytest

from firmware import vehicle_state as VS
from firmware.config import load_config, replace
from firmware.console import ConsoleServer
from firmware.console.auth import COOKIE, LoginLimiter, Sessions
from firmware.gcs import ParamStore
from firmware.snapshot import SnapshotBuffer
from firmware.taps import FrameTap
from firmware.tuning import Tuner

PASSWORD = "correct horse"


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Recorder:
    """The command interface's shape; records what the console asked for."""

    def __init__(self) -> None:
        self.calls: list = []

    def __getattr__(self, name):
        if name in ("arm", "disarm", "clear", "mode", "manual", "retune", "stop"):
            return lambda *a: self.calls.append((name,) + a)
        raise AttributeError(name)

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


@pytest.fixture
def console(tmp_path):
    overlay = tmp_path / "overlay.toml"
    overlay.write_text(f'[console]\nenabled = true\nbind = "127.0.0.1"\npassword = "{PASSWORD}"\n'
                       'session_s = 60.0\nbad_logins = 3\nlockout_s = 30.0\n')
    cfg = replace(load_config(None, overlay), "console", port=0)      # any free port
    snaps = SnapshotBuffer(cfg.vision.bands)
    snaps.back().state = VS.READY
    snaps.publish()
    clock, cmds = Clock(), Recorder()
    server = ConsoleServer(cfg, snaps, cmds, FrameTap(2, cfg.camera.height, cfg.camera.width),
                           Tuner(cfg, overlay), clock=clock)
    server.start()
    yield server, clock, cmds, overlay
    server.stop()


def run(coro):
    return asyncio.run(coro)


async def _login(http: aiohttp.ClientSession, base: str, password: str = PASSWORD) -> int:
    r = await http.post(base + "login", data={"password": password}, allow_redirects=False,
                        headers={"Origin": base.rstrip("/")})
    return r.status


def _session():
    return aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True))


def test_no_command_without_login(console):
    server, clock, cmds, _ = console
    base, origin = server.url, server.url.rstrip("/")

    async def go():
        async with _session() as http:
            r = await http.get(base, allow_redirects=False)
            assert r.status == 303 and r.headers["Location"] == "/login"
            r = await http.post(base + "api/tune", json={"changes": {"loop.speed_m_s": 0.3}},
                                headers={"Origin": origin})
            assert r.status == 401
            with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                await http.ws_connect(base + "ws", origin=origin)
            assert e.value.status == 401
            # the positive control: after login the same request is a command
            assert await _login(http, base) == 303
            ws = await http.ws_connect(base + "ws", origin=origin)
            await ws.send_str(json.dumps({"type": "cmd", "cmd": "arm"}))
            while (m := json.loads((await ws.receive()).data))["type"] != "ack":
                pass
            assert m["ok"], m
            await ws.close()

    run(go())
    assert cmds.names() == ["arm"]


def test_login_cookie_is_httponly_and_samesite_strict(console):
    server = console[0]

    async def go():
        async with _session() as http:
            r = await http.post(server.url + "login", data={"password": PASSWORD},
                                allow_redirects=False, headers={"Origin": server.url.rstrip("/")})
            return r.status, r.headers.getall("Set-Cookie")

    status, cookies = run(go())
    assert status == 303
    (c,) = [c for c in cookies if c.startswith(COOKIE + "=")]
    assert "HttpOnly" in c and "SameSite=Strict" in c


def test_wrong_origin_is_refused(console):
    server, clock, cmds, _ = console
    base = server.url

    async def go():
        async with _session() as http:
            assert await _login(http, base) == 303
            for bad in ("http://evil.example", None):
                with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                    await http.ws_connect(base + "ws", origin=bad)
                assert e.value.status == 403
            r = await http.post(base + "api/tune", json={"changes": {"loop.speed_m_s": 0.3}},
                                headers={"Origin": "http://evil.example"})
            assert r.status == 403
            r = await http.post(base + "login", data={"password": PASSWORD},
                                headers={"Origin": "http://evil.example"}, allow_redirects=False)
            assert r.status == 403

    run(go())
    assert cmds.calls == []


def test_bad_passwords_are_rate_limited(console):
    server, clock, cmds, _ = console
    base = server.url

    async def go():
        async with _session() as http:
            assert [await _login(http, base, "wrong") for _ in range(3)] == [401, 401, 401]
            r = await http.post(base + "login", data={"password": PASSWORD}, allow_redirects=False,
                                headers={"Origin": base.rstrip("/")})
            assert r.status == 429 and "too many wrong passwords" in await r.text()
            clock.t += 31.0                          # the lockout is over
            assert await _login(http, base) == 303

    run(go())


def test_expired_session_is_refused(console):
    server, clock, cmds, _ = console
    base, origin = server.url, server.url.rstrip("/")

    async def go():
        async with _session() as http:
            assert await _login(http, base) == 303
            ws = await http.ws_connect(base + "ws", origin=origin)
            clock.t += 61.0                          # session_s = 60
            msg = await ws.receive()
            while msg.type == aiohttp.WSMsgType.TEXT:   # telemetry sent before it noticed
                msg = await ws.receive()
            assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
            assert ws.close_code == 4001
            r = await http.post(base + "api/tune", json={"changes": {"loop.speed_m_s": 0.3}},
                                headers={"Origin": origin})
            assert r.status == 401
            r = await http.get(base, allow_redirects=False)
            assert r.status == 303

    run(go())
    assert cmds.calls == []


def test_sessions_and_limiter_rules():
    clock = Clock()
    s = Sessions(10.0, clock)
    a = s.create()
    assert s.valid(a) and not s.valid("forged") and not s.valid(None)
    clock.t += 10.0
    assert not s.valid(a)
    lim = LoginLimiter(2, 5.0, clock)
    lim.failed("x")
    lim.succeeded("x")                               # a right password resets the count
    lim.failed("x")
    assert lim.locked_for("x") == 0
    lim.failed("x")
    assert lim.locked_for("x") == 5.0 and lim.locked_for("y") == 0


def test_tuning_is_validated_saved_and_shared_with_the_gcs(console):
    server, clock, cmds, overlay = console
    base, origin = server.url, server.url.rstrip("/")
    store = ParamStore(load_config(None, overlay), overlay)     # the GCS's, made before the change

    async def go():
        async with _session() as http:
            assert await _login(http, base) == 303
            r = await http.post(base + "api/tune", json={"changes": {"loop.speed_m_s": 50}},
                                headers={"Origin": origin})
            bad = await r.json()
            r = await http.post(base + "api/tune", headers={"Origin": origin},
                                json={"changes": {"vision.colors.yellow.h": [22, 36]}})
            good = await r.json()
            r = await http.post(base + "api/tune", json={"changes": {"link.port": "/dev/x"}},
                                headers={"Origin": origin})
            return bad, good, r.status

    bad, good, other = run(go())
    assert not bad["ok"] and bad["error"] == "[loop] speed_m_s: 50.0 is out of range 0.0..10.0"
    assert good["ok"] and good["values"]["colors"]["yellow"]["h"] == [22, 36]
    assert other == 400                              # not a key the page may change
    (retune,) = [c for c in cmds.calls if c[0] == "retune"]
    assert retune[1].vision.colors["yellow"].h == (22, 36)
    assert store.value(store.index_of("VIS_H_MAX")) == 36.0       # the GCS reports the console's change
    # the GCS's store writes the same overlay: neither change undoes the other
    ok, why, _ = store.set(store.index_of("LOOP_SPEED"), 0.7)
    assert ok, why
    again = load_config(None, overlay)
    assert again.loop.speed_m_s == 0.7 and again.vision.colors["yellow"].h == (22, 36)
    assert server.tuner.cfg.loop.speed_m_s == 0.7                # and the console the GCS's
    ok, why, cfg = server.tuner.set({"drive.decel_m_s2": 4.0})
    assert ok and cfg.loop.speed_m_s == 0.7


def test_a_taken_port_is_one_line(console):
    from firmware.console import ConsoleError
    server = console[0]
    cfg = replace(server.cfg, "console", port=server.port)
    other = ConsoleServer(cfg, SnapshotBuffer(cfg.vision.bands), Recorder(),
                          FrameTap(2, cfg.camera.height, cfg.camera.width), server.tuner)
    with pytest.raises(ConsoleError) as e:
        other.start()
    assert str(e.value).startswith(f"[console] cannot listen on 127.0.0.1:{server.port}: ")
    assert "\n" not in str(e.value)
