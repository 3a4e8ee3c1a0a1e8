"""The console in a real browser (headless Chromium through Playwright) against the simulated vehicle.

One simulator run (`tests.hil_sim run --console PORT`, realtime) and one browser session serve every
check, in order: log in; READY; the live image changes; arm → the vehicle moves; STOP → at rest;
MANUAL with the on-screen joystick → it moves by the stick; a colour slider changes the mask; a bad
value shows the loader's message; closing the page during MANUAL stops it by the manual timeout.
Screenshots of the main screen (desktop and phone) go to build/console/, with the live-view latency
the page measured (build/console/browser.json, read by bench/console.py).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from tests.support import REPO, wait_until

pw = pytest.importorskip("playwright.sync_api", reason="the browser tests need the playwright package")
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
if not os.path.exists(CHROMIUM):
    pytest.skip("the browser tests need Debian's chromium (tools/install_deps.sh installs it as root)",
                allow_module_level=True)

OUT = REPO / "build" / "console"
PASSWORD = "browser-test"
SPEED = 0.6                   # cruise m/s: STOP must bring it to rest within 0.5 s at [drive] decel
WAIT_S = 40.0                 # generous: the machine is shared; nothing here asserts a duration but STOP
CHROME_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run"]
MASK_FRACTION = """() => {
  const img = document.getElementById('live');
  if (!img.naturalWidth) return NaN;                  // between frames: no answer
  const c = document.createElement('canvas');
  c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext('2d'); g.drawImage(img, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i + 1] > 200 && d[i + 2] > 200) n++;
  return n / (d.length / 4);
}"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sim():
    port = _free_port()
    work = Path(tempfile.mkdtemp(prefix="ains-console-"))
    cfg = work / "vehicle.toml"
    cfg.write_text(f'[console]\npassword = "{PASSWORD}"\n')
    log = open(work / "sim.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "tests.hil_sim", "run", "--console", str(port),
                             "--speed", str(SPEED), "--quiet", "--config", str(cfg)],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}/"

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError("the simulator exited: " + (work / "sim.log").read_text()[-2000:])
        try:
            urllib.request.urlopen(url + "login", timeout=1).close()
            return True
        except OSError:
            return False

    try:
        wait_until(up, 90.0, "the console of the simulated vehicle to answer", step=0.2)
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)      # the simulator ends its vehicle program and MCU
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
        shutil.rmtree(work, ignore_errors=True)


@pytest.fixture(scope="module")
def browser(sim):
    with pw.sync_playwright() as p, tempfile.TemporaryDirectory(prefix="ains-chromium-") as profile:
        ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM,
                                                   args=CHROME_ARGS, headless=True,
                                                   viewport={"width": 1280, "height": 900})
        ctx.set_default_timeout(WAIT_S * 1000)
        yield ctx
        ctx.close()


@pytest.fixture(scope="module")
def page(sim, browser):
    url, _ = sim
    pg = browser.pages[0] if browser.pages else browser.new_page()
    pg.goto(url)
    pg.fill("#password", PASSWORD)
    pg.click("#login-button")
    pg.wait_for_url(url)
    return pg


def telemetry(pg, condition: str, what: str) -> dict:
    """Wait until the newest telemetry the page holds satisfies `condition` (JS over `m`)."""
    try:
        got = pg.wait_for_function(
            f"(() => {{ const m = window.lastTelemetry; return m && ({condition}) ? m : null; }})()",
            timeout=WAIT_S * 1000)
    except pw.TimeoutError:
        m = pg.evaluate("window.lastTelemetry") or {}
        raise AssertionError(f"not within {WAIT_S:g} s: {what}; the page shows state "
                             f"{m.get('state')} {m.get('why')}, mode {m.get('mode')}, speed "
                             f"{m.get('speed')}, message {pg.inner_text('#msg')!r}") from None
    return got.json_value()                   # the message that met the condition


def test_login_shows_ready_and_live_view(page):
    m = telemetry(page, "m.state === 'READY'", "READY")
    assert m["state"] == "READY" and not m["armed"]
    assert page.inner_text("#state") == "READY"
    page.wait_for_function("Number(document.getElementById('live').dataset.frames || 0) >= 5")


def test_arm_moves_the_vehicle_and_the_image_changes(page):
    page.click("#arm")
    m = telemetry(page, "m.speed > 0.3", "reported speed > 0.3 m/s")
    assert m["speed"] > 0.3 and m["state"] == "FOLLOWING"
    a = page.locator("#live").screenshot()
    n = page.evaluate("Number(document.getElementById('live').dataset.frames)")
    page.wait_for_function(f"Number(document.getElementById('live').dataset.frames) >= {n + 3}")
    assert page.locator("#live").screenshot() != a          # a moving vehicle's view changes
    OUT.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(OUT / "desktop.png"))
    page.set_viewport_size({"width": 390, "height": 844})
    page.screenshot(path=str(OUT / "phone.png"), full_page=True)
    page.set_viewport_size({"width": 1280, "height": 900})


def test_stop_brings_it_to_rest_within_half_a_second(page):
    """Timed on the vehicle program's clock: the console took the STOP (its ack's time) → the
    first snapshot whose measured wheel speed is zero (the page polls faster than telemetry)."""
    page.evaluate("window.lastAck = null")
    page.focus("#arm")                                        # space must not press a focused ARM
    page.keyboard.press("Space")                              # space = STOP
    page.wait_for_function("window.lastAck && window.lastAck.cmd === 'stop'")
    t_stop = page.evaluate("window.lastAck.t")
    m = telemetry(page, f"m.t_snap > {t_stop} && Math.abs(m.speed) < 0.01", "at rest after STOP")
    took = m["t_snap"] - t_stop
    m = telemetry(page, "m.state === 'READY'", "disarmed after STOP")
    assert not m["armed"] and page.evaluate("window.lastAck.cmd") == "stop"   # and not re-armed
    assert took <= 0.5, f"at rest {took:.3f} s after STOP"


def test_manual_joystick_moves_it(page):
    page.click("#manual")
    telemetry(page, "m.mode === 'MANUAL'", "MANUAL mode")
    page.click("#arm")
    telemetry(page, "m.state === 'MANUAL'", "armed in MANUAL")
    box = page.locator("#joystick").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx, box["y"] + 2, steps=4)               # full stick forward
    m = telemetry(page, "m.speed > 0.3", "moving by the stick")
    assert m["speed_set"] > 0.3 and m["state"] == "MANUAL"
    page.mouse.up()                                           # the stick springs back: zero
    m = telemetry(page, "Math.abs(m.speed) < 0.01", "at rest with the stick released")
    assert m["state"] == "MANUAL"


def test_a_colour_slider_changes_the_mask(page):
    page.check("#mask")
    page.wait_for_function("(" + MASK_FRACTION + ")() > 0.05")
    before = page.evaluate(MASK_FRACTION)
    page.evaluate("""() => { const s = document.getElementById('hsv-h1');
        s.value = '21'; s.dispatchEvent(new Event('change')); }""")   # H max 39 -> 21: no yellow
    page.wait_for_function("document.getElementById('tune-msg').textContent.startsWith('applied')")
    page.wait_for_function("(" + MASK_FRACTION + f")() < {before / 4}")
    after = page.evaluate(MASK_FRACTION)
    assert after < before / 4
    page.evaluate("""() => { const s = document.getElementById('hsv-h1');
        s.value = '39'; s.dispatchEvent(new Event('change')); }""")
    page.wait_for_function("(" + MASK_FRACTION + f")() > {before / 2}")
    page.uncheck("#mask")


def test_a_bad_value_shows_the_loaders_message(page):
    page.fill("#key-loop-speed_m_s", "50")
    page.press("#key-loop-speed_m_s", "Enter")
    page.wait_for_function("document.getElementById('tune-msg').textContent.includes('out of range')")
    assert page.inner_text("#tune-msg") == "[loop] speed_m_s: 50.0 is out of range 0.0..10.0"


def test_closing_the_page_in_manual_stops_by_the_timeout(sim, browser, page):
    url, _ = sim
    driver = browser.new_page()
    driver.goto(url)                                          # the same session cookie
    driver.wait_for_function("window.lastTelemetry && window.lastTelemetry.state === 'MANUAL'")
    box = driver.locator("#joystick").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    driver.mouse.move(cx, cy)
    driver.mouse.down()
    driver.mouse.move(cx, box["y"] + 2, steps=4)
    telemetry(page, "m.speed > 0.3", "moving by the second page's stick")
    driver.close()                                            # the stick is still held
    m = telemetry(page, "Math.abs(m.speed) < 0.01 && m.speed_set === 0", "stopped by the timeout")
    assert m["state"] == "MANUAL" and m["armed"]              # no disarm: the manual timeout did it
    page.click("#stop")
    telemetry(page, "m.state === 'READY'", "disarmed")
    stats = json.loads(page.evaluate("fetch('/api/stats').then(r => r.text())"))
    assert stats["latency_samples"] > 0
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "browser.json").write_text(json.dumps(
        {"live_view_latency_ms_p50": stats["latency_ms_p50"],
         "live_view_latency_ms_p99": stats["latency_ms_p99"],
         "latency_samples": stats["latency_samples"], "written": time.strftime("%Y-%m-%dT%H:%M:%S")},
        indent=2) + "\n")
