"""Browser-console figures: what a console client costs the loop, and what the console costs.

One vehicle program (firmware/__main__.py `build_vehicle` + `build_console`, replay camera of
synthetic 640×480 frames at 30 fps, the host MCU build on a pty, timer pacing at 30 Hz) runs in
this process with the console on. Segments of SEGMENT_S alternate: no client / a client streaming
at the console's defaults (`python -m bench.console --client URL PASSWORD` in its own process:
logs in, telemetry WebSocket, live view acking each frame as shown, like the page). Per kind of
segment: loop jitter p99 and tick CPU p50 (the scheduler's histograms, reset per segment), and
for streaming segments the console threads' CPU per second. Then allocation per tick with a
client connected (bench/alloc_probe.py's check; the console's own threads left out of the
account). `console_view_latency_ms_*` is capture → shown as this client measured it;
`console_browser_latency_ms_*` is the same from the real-browser test (tests/test_console_browser.py
writes build/console/browser.json), when it has run.
"""
from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HZ = 100                # bench/loop.py's headline rate
SEGMENT_S = 3.0
ALLOC_S = 30            # ticks of the allocation check = HZ × this
PAIRS = 4
PASSWORD = "bench"
CONSOLE_FILES = ("*/firmware/console/*", "*/aiohttp/*", "*/asyncio/*", "*/json/*",
                 "*/multidict/*", "*/yarl/*", "*/selectors.py", "*/socket.py", "*/threading.py",
                 "*/concurrent/*", "*/logging/*", "*/http/cookies.py", "*/email/*")


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else 0.0


class Client:
    """A console client in its own process: streams while on, disconnected while off."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "bench.console", "--client", url,
                                      PASSWORD], cwd=REPO, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        self.on = False

    def switch(self, on: bool) -> None:
        """Tell it to connect or disconnect (does not wait: the loop keeps running meanwhile)."""
        self.proc.stdin.write("on\n" if on else "off\n")
        self.proc.stdin.flush()
        self.on = on

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def _segment(loop, console, client: Client, on: bool) -> dict:
    """SEGMENT_S of ticks with the client on or off; the loop never pauses between segments."""
    sched = loop.scheduler
    client.switch(on)
    sched.reset_stats()
    cpu0 = console.cpu_ns + console.view.cpu_ns
    t0 = time.monotonic()
    loop.run(int(HZ * SEGMENT_S))
    dt = time.monotonic() - t0
    cpu = console.cpu_ns + console.view.cpu_ns - cpu0
    return {"jitter_p99_us": sched.jitter.percentile_ns(99) / 1000.0,
            "tick_cpu_us": sched.tick_cpu.percentile_ns(50) / 1000.0,
            "console_cpu_ms_per_s": cpu / 1e6 / dt}


def _config(tmp: Path, link_path: str):
    """The bench vehicle's configuration, the console on loopback at a free port."""
    from firmware.config import load_config, replace
    from tests.support import write_config
    from tests.synth_frames import make_frames
    frames = make_frames(tmp / "f", "L" * 12)
    path = write_config(tmp / "c.toml", frames, link_path, camera={"replay_fps": float(HZ)},
                        link={"baud": 1000000, "link_timeout_ms": 2000},
                        loop={"rate_hz": float(HZ), "status_period_s": 1.0})
    # tracemalloc's snapshots pause the tick for a while: the MCU watchdog must not trip meanwhile
    path.write_text(path.read_text() + '[drive]\ncommand_timeout_ms = 1000\n' + f'[console]\nenabled = true\nbind = "127.0.0.1"\n'
                                       f'password = "{PASSWORD}"\n')
    return replace(load_config(path), "console", port=0)


def measure() -> dict[str, float | int | str]:
    sys.path.insert(0, str(REPO))
    from bench.alloc_probe import alloc_check
    from firmware.__main__ import build_console, build_vehicle, release
    from tests.hil_sim.mcu_runner import HostMcu, build
    build("host")
    out: dict[str, float | int | str] = {}
    with tempfile.TemporaryDirectory(prefix="bench-console-") as tmp, \
            HostMcu(Path(tmp) / "mcu", plant=False) as mcu:
        cfg = _config(Path(tmp), mcu.link_path)
        loop = build_vehicle(cfg)
        console = build_console(cfg, loop, None)
        console.start()
        client = Client(console.url)
        try:
            loop.run(HZ * 3)                          # boot, arm, steady state
            none, streaming = [], []
            for _ in range(PAIRS):                    # interleaved: drift hits both alike
                none.append(_segment(loop, console, client, False))
                streaming.append(_segment(loop, console, client, True))
            for name, segs in (("none", none), ("client", streaming)):
                out[f"console_loop_jitter_p99_us_{name}"] = round(_median([s["jitter_p99_us"] for s in segs]), 1)
                out[f"console_loop_tick_cpu_us_{name}"] = round(_median([s["tick_cpu_us"] for s in segs]), 1)
            out["console_cpu_ms_per_s"] = round(_median([s["console_cpu_ms_per_s"] for s in streaming]), 1)
            out["console_idle_cpu_ms_per_s"] = round(_median([s["console_cpu_ms_per_s"] for s in none]), 1)
            lat = sorted(console.latency_ms)
            if lat:
                out["console_view_latency_ms_p50"] = round(lat[len(lat) // 2], 1)
                out["console_view_latency_ms_p99"] = round(lat[min(len(lat) - 1, int(0.99 * len(lat)))], 1)
            client.switch(True)
            rep = alloc_check(loop, HZ, HZ * ALLOC_S, other_threads=CONSOLE_FILES)
            out["console_alloc_bytes_per_tick"] = round(rep["bytes_per_tick"], 3)
            out["console_alloc_net_bytes"] = rep["net_bytes"] - rep["pool_bytes"]
            out["console_alloc_ticks"] = rep["ticks"]
        finally:
            client.close()
            console.stop()
            release(loop, "bench")
    browser = REPO / "build" / "console" / "browser.json"
    if browser.exists():
        b = json.loads(browser.read_text())
        out["console_browser_latency_ms_p50"] = b["live_view_latency_ms_p50"]
        out["console_browser_latency_ms_p99"] = b["live_view_latency_ms_p99"]
    return out


# ---- the client (its own process) -------------------------------------------------------------

async def _stream(http, url: str) -> None:
    """Telemetry drained, the live view acked frame by frame (as the page does), until cancelled."""
    import aiohttp
    origin = url.rstrip("/")
    tele = await http.ws_connect(url + "ws", origin=origin)
    video = await http.ws_connect(url + "ws/video?kind=picture", origin=origin)

    async def drain() -> None:
        async for _ in tele:
            pass

    task = asyncio.get_running_loop().create_task(drain())
    try:
        async for msg in video:
            cap = int.from_bytes(msg.data[:8], "little")
            await video.send_str(json.dumps({"type": "shown", "capture_ns": str(cap),
                                             "kind": "picture"}))
    except aiohttp.ClientConnectionResetError:
        pass                                  # switched off while a frame was on its way
    finally:
        task.cancel()
        await tele.close()
        await video.close()


async def _client(url: str, password: str) -> None:
    """`on` / `off` lines on stdin connect and disconnect; end of input ends it."""
    import aiohttp
    aloop = asyncio.get_running_loop()
    async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
        r = await http.post(url + "login", data={"password": password}, allow_redirects=False,
                            headers={"Origin": url.rstrip("/")})
        if r.status != 303:
            raise SystemExit(f"console client: login refused ({r.status})")
        streaming = None
        while line := await aloop.run_in_executor(None, sys.stdin.readline):
            if line.strip() == "on" and streaming is None:
                streaming = aloop.create_task(_stream(http, url))
            elif line.strip() == "off" and streaming is not None:
                streaming.cancel()
                await asyncio.gather(streaming, return_exceptions=True)
                streaming = None


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--client":
        asyncio.run(_client(sys.argv[2], sys.argv[3]))
    else:
        print(json.dumps(measure(), indent=2))
