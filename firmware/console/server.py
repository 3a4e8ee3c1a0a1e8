"""The console's web server: aiohttp on an asyncio loop in a thread of its own.

Routes (docs/console.md): `/login` (form), `/logout`, `/` (the page), `/static/*` (files in the
repo), `/ws` (telemetry out at `[console] telemetry_hz`, commands in), `/ws/video` (live-view JPEGs,
one in flight per client: the next is sent when the page says it showed the last), `/api/tune`
(GET the tunable values, POST changes), `/api/sample` (POST a box on the live view: a proposed
colour range), `/api/stats` (the console's own CPU and the live-view latency the page measured).
Commands and tuning need a session cookie (HttpOnly, SameSite=Strict) and a same-origin request.
"""
from __future__ import annotations

import asyncio
import json
import sys
import threading
import time
from collections import deque
from pathlib import Path

from aiohttp import WSMsgType, web

from firmware import vehicle_state as VS
from firmware.commands import OPERATOR_MODES
from firmware.console import auth
from firmware.console.errors import ConsoleError
from firmware.console.telemetry import TelemetryView
from firmware.console.tune import TUNABLE, sample_range, tune_values
from firmware.console.view import MASK, PICTURE, LiveView, lower_priority
from firmware.snapshot import VehicleSnapshot

STATIC = Path(__file__).resolve().parent / "static"
LATENCY_KEEP = 2000
# The loop's thread, woken by its timer, waits for the GIL until the interpreter's switch interval
# makes a running console thread let go: 5 ms by default, a tick's jitter. 1 ms bounds that wait.
SWITCH_INTERVAL_S = 0.001


class ConsoleServer:
    """Serves the console for one vehicle: its snapshots, commands, frame tap and tuner."""

    def __init__(self, cfg, snapshots, commands, frame_tap, tuner, clock=time.monotonic) -> None:
        self.cfg = cfg
        self.c = cfg.console
        self._snapshots = snapshots
        self._commands = commands
        self.tuner = tuner
        self._clock = clock
        self.sessions = auth.Sessions(self.c.session_s, clock)
        self.limiter = auth.LoginLimiter(self.c.bad_logins, self.c.lockout_s, clock)
        self.view = LiveView(lambda: self.tuner.cfg, snapshots, frame_tap, cfg.camera.height,
                             cfg.camera.width)
        self.latency_ms: deque = deque(maxlen=LATENCY_KEEP)
        self.commands_done = 0
        self._n_bands = len(snapshots.back().bands)
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: str | None = None
        self._runner: web.AppRunner | None = None
        self._frame_event: asyncio.Event | None = None
        self.port = self.c.port
        self.cpu_ns = 0

    # ---- lifecycle ------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.c.bind in ("0.0.0.0", "") else self.c.bind
        return f"http://{host}:{self.port}/"

    def start(self) -> None:
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._serve, name="console", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise ConsoleError(self._error)
        self.view.on_frame = self._frame_ready
        self.view.start()

    def stop(self) -> None:
        self.view.stop()
        if self._aloop is not None and self._aloop.is_running():
            self._aloop.call_soon_threadsafe(self._aloop.stop)
        if self._thread is not None:
            self._thread.join(5.0)

    def _serve(self) -> None:
        lower_priority()
        self._aloop = aloop = asyncio.new_event_loop()
        asyncio.set_event_loop(aloop)
        self._frame_event = asyncio.Event()
        try:
            self._runner = web.AppRunner(self.app(), access_log=None, handle_signals=False)
            aloop.run_until_complete(self._runner.setup())
            site = web.TCPSite(self._runner, self.c.bind, self.c.port)
            aloop.run_until_complete(site.start())
            if self._runner.addresses:
                self.port = self._runner.addresses[0][1]    # port 0 in tests: the one we got
        except OSError as exc:
            self._error = (f"[console] cannot listen on {self.c.bind}:{self.c.port}: "
                           f"{exc.strerror or exc}")
            self._ready.set()
            return
        self._ready.set()
        meter = aloop.create_task(self._cpu_meter())
        try:
            aloop.run_forever()
        finally:
            meter.cancel()
            aloop.run_until_complete(self._runner.cleanup())
            aloop.run_until_complete(asyncio.gather(meter, return_exceptions=True))
            aloop.close()

    async def _cpu_meter(self) -> None:
        while True:
            self.cpu_ns = time.thread_time_ns()
            await asyncio.sleep(0.2)

    def _frame_ready(self) -> None:
        """The view thread made a JPEG: wake the video handlers (in the server's thread)."""
        aloop = self._aloop
        if aloop is not None and not aloop.is_closed():
            aloop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        ev = self._frame_event
        self._frame_event = asyncio.Event()
        ev.set()

    # ---- the app --------------------------------------------------------------------------------

    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard])
        app.add_routes([
            web.get("/", self.page), web.get("/login", self.login_page), web.post("/login", self.login),
            web.post("/logout", self.logout), web.get("/ws", self.ws_main),
            web.get("/ws/video", self.ws_video), web.get("/api/tune", self.get_tune),
            web.post("/api/tune", self.post_tune), web.post("/api/sample", self.post_sample),
            web.get("/api/stats", self.get_stats), web.static("/static", STATIC),
        ])
        return app

    def logged_in(self, request: web.Request) -> bool:
        return self.sessions.valid(request.cookies.get(auth.COOKIE))

    def same_origin(self, request: web.Request) -> bool:
        return auth.origin_ok(request.headers.get("Origin"), request.scheme, request.host)

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        """Who may do what: static files and the login are open; reading needs a session (or
        view_without_login); commands and tuning need a session and our own Origin."""
        path = request.path
        if path.startswith("/static/") or path == "/login":
            if request.method == "POST" and not self.same_origin(request):
                raise web.HTTPForbidden(text="console: refused: the request's Origin is not this console")
            return await handler(request)
        writes = request.method == "POST" or path == "/ws"
        if (writes or path.startswith("/ws")) and not self.same_origin(request):
            raise web.HTTPForbidden(text="console: refused: the request's Origin is not this console")
        if not self.logged_in(request):
            viewing = path in ("/", "/ws", "/ws/video") and request.method == "GET"
            if not (viewing and self.c.view_without_login):
                if path == "/":
                    raise web.HTTPSeeOther("/login")
                raise web.HTTPUnauthorized(text="console: log in first")
        return await handler(request)

    # ---- pages and login ------------------------------------------------------------------------

    async def page(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def login_page(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "login.html", headers={"Cache-Control": "no-store"})

    async def login(self, request: web.Request) -> web.StreamResponse:
        addr = request.remote or "?"
        wait = self.limiter.locked_for(addr)
        if wait > 0:
            return web.Response(status=429, text=f"console: too many wrong passwords from {addr}: "
                                                 f"try again in {wait:.0f} s")
        form = await request.post()
        if not auth.password_ok(str(form.get("password", "")), self.c.password):
            self.limiter.failed(addr)
            return web.Response(status=401, text="console: wrong password")
        self.limiter.succeeded(addr)
        resp = web.Response(status=303, headers={"Location": "/"})
        resp.set_cookie(auth.COOKIE, self.sessions.create(), max_age=int(self.c.session_s),
                        httponly=True, samesite="Strict", path="/")
        return resp

    async def logout(self, request: web.Request) -> web.StreamResponse:
        self.sessions.end(request.cookies.get(auth.COOKIE))
        resp = web.Response(status=303, headers={"Location": "/login"})
        resp.del_cookie(auth.COOKIE, path="/")
        return resp

    # ---- telemetry and commands -----------------------------------------------------------------

    async def ws_main(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=5.0)
        await ws.prepare(request)
        token = request.cookies.get(auth.COOKIE)
        sender = asyncio.get_running_loop().create_task(self._telemetry(ws, token))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                reply = self.handle(msg.data, token)
                if reply is not None:
                    await ws.send_str(json.dumps(reply))
        finally:
            sender.cancel()
        return ws

    async def _telemetry(self, ws: web.WebSocketResponse, token: str | None) -> None:
        snap = VehicleSnapshot(self._n_bands)
        tv = TelemetryView()
        while not ws.closed:
            if token and not self.sessions.valid(token) and not self.c.view_without_login:
                await ws.close(code=4001, message=b"session expired")
                return
            self._snapshots.read_into(snap)
            msg = tv.message(snap, time.monotonic_ns())
            msg["logged_in"] = self.sessions.valid(token)
            await ws.send_str(json.dumps(msg))
            await asyncio.sleep(1.0 / self.tuner.cfg.console.telemetry_hz)

    def handle(self, text: str, token: str | None) -> dict | None:
        """One message from the page: a command (ack with ok/why) or a stick update (no reply)."""
        try:
            m = json.loads(text)
            kind = m["type"]
        except (ValueError, KeyError, TypeError):
            return {"type": "ack", "ok": False, "why": "console: not a JSON message with a type"}
        if kind == "shown":                   # the page showed a frame: its age, for the figures
            cap = int(m.get("capture_ns", 0))
            if cap:
                self.latency_ms.append((time.monotonic_ns() - cap) / 1e6)
            return None
        if not self.sessions.valid(token):
            return {"type": "ack", "cmd": m.get("cmd", kind), "ok": False, "why": "console: log in first"}
        if kind == "stick":
            speed = max(-1.0, min(1.0, float(m.get("speed", 0.0))))
            steer = max(-1.0, min(1.0, float(m.get("steer", 0.0))))
            self._commands.manual(speed, steer, time.monotonic_ns())
            return None
        if kind != "cmd":
            return {"type": "ack", "ok": False, "why": f"console: unknown message type {kind!r}"}
        ok, why = self.command(str(m.get("cmd")), m)
        self.commands_done += ok
        return {"type": "ack", "cmd": m.get("cmd"), "ok": ok, "why": why,
                "t": round(time.monotonic_ns() / 1e9, 4)}

    def command(self, cmd: str, m: dict) -> tuple[bool, str]:
        c = self._commands
        snap = self._snapshots.read_into(VehicleSnapshot(self._n_bands))
        if cmd == "stop":                     # from any state: zero the stick, disarm (MCU decel)
            c.manual(0.0, 0.0, time.monotonic_ns())
            c.disarm()
            return True, ""
        if cmd == "arm":
            if snap.state in VS.ARM_ACCEPTED:
                c.arm()
                return True, ""
            why = ", ".join(VS.cause_names(snap.causes))
            return False, f"cannot arm in {VS.STATE_NAMES[snap.state]}" + (f" ({why})" if why else "")
        if cmd == "disarm":
            c.disarm()
            return True, ""
        if cmd == "clear":
            c.clear()
            return True, ""
        if cmd == "mode":
            name = OPERATOR_MODES.get(str(m.get("mode")))
            if name is None:
                return False, f"console: no mode {m.get('mode')!r} (have {', '.join(OPERATOR_MODES)})"
            if name == "manual":
                c.manual(0.0, 0.0, time.monotonic_ns())
            c.mode(name)
            return True, ""
        return False, f"console: unknown command {cmd!r}"

    # ---- live view ------------------------------------------------------------------------------

    async def ws_video(self, request: web.Request) -> web.StreamResponse:
        """One frame in flight: send the newest, wait for the page's `shown`, send the newest again."""
        ws = web.WebSocketResponse(heartbeat=5.0)
        await ws.prepare(request)
        kind = MASK if request.query.get("kind") == "mask" else PICTURE
        self.view.want(kind, +1)
        last = 0
        try:
            while not ws.closed:
                got = self.view.latest(kind)
                if got is None or got[0] == last:
                    await self._frame_event.wait()
                    continue
                seq, cap, jpeg = got
                last = seq
                await ws.send_bytes(cap.to_bytes(8, "little") + seq.to_bytes(8, "little") + jpeg)
                msg = await ws.receive()
                if msg.type != WSMsgType.TEXT:
                    break
                self.handle(msg.data, None)                # {"type": "shown", "capture_ns": ...}
                want = MASK if '"mask"' in msg.data else PICTURE
                if want != kind:                           # the page's mask switch
                    self.view.want(kind, -1)
                    self.view.want(want, +1)
                    kind, last = want, 0
        finally:
            self.view.want(kind, -1)
        return ws

    # ---- tuning ---------------------------------------------------------------------------------

    async def get_tune(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(tune_values(self.tuner.cfg))

    async def post_tune(self, request: web.Request) -> web.StreamResponse:
        try:
            changes = (await request.json())["changes"]
            if not isinstance(changes, dict) or not changes:
                raise TypeError
        except (ValueError, KeyError, TypeError):
            return web.json_response({"ok": False, "error": "console: expected {\"changes\": {key: value}}"},
                                     status=400)
        for key in changes:
            if not TUNABLE.match(key):
                return web.json_response({"ok": False, "error": f"console: {key} is not tunable here"},
                                         status=400)
        aloop = asyncio.get_running_loop()
        ok, reason, cfg = await aloop.run_in_executor(None, self._apply, changes)
        if not ok:
            return web.json_response({"ok": False, "error": reason}, status=422)
        return web.json_response({"ok": True, "saved": self.tuner.persistent,
                                  "values": tune_values(cfg)})

    def _apply(self, changes: dict):
        ok, reason, cfg = self.tuner.set(changes)
        if ok:
            self._commands.retune(cfg)          # the retune path MAVLink PARAM_SET uses
        return ok, reason, cfg

    async def post_sample(self, request: web.Request) -> web.StreamResponse:
        try:
            box = (await request.json())["box"]
            fx, fy, fw, fh = (float(v) for v in box)
        except (ValueError, KeyError, TypeError):
            return web.json_response({"ok": False, "error": "console: expected {\"box\": [x, y, w, h]} "
                                                            "as fractions of the view"}, status=400)
        aloop = asyncio.get_running_loop()
        out = await aloop.run_in_executor(None, sample_range, self.view, self.tuner.cfg,
                                          (fx, fy, fw, fh))
        return web.json_response(out, status=200 if out["ok"] else 422)

    async def get_stats(self, request: web.Request) -> web.StreamResponse:
        lat = sorted(self.latency_ms)

        def pct(q: float):
            return round(lat[min(len(lat) - 1, int(q / 100 * len(lat)))], 2) if lat else None

        return web.json_response({
            "server_cpu_s": self.cpu_ns / 1e9, "view_cpu_s": self.view.cpu_ns / 1e9,
            "frames_encoded": self.view.frames_encoded, "latency_ms_p50": pct(50),
            "latency_ms_p99": pct(99), "latency_samples": len(lat), "commands": self.commands_done})
