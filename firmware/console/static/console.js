// The AINS console page: telemetry and commands over /ws, the live view over /ws/video (one frame
// in flight: the next comes after we say we showed this one), the joystick, gamepad and keys, and
// the tuning panel (/api/tune, /api/sample). No framework, no build step.
"use strict";
const $ = (id) => document.getElementById(id);
const wsURL = (p) => (location.protocol === "https:" ? "wss://" : "ws://") + location.host + p;
let ws = null, video = null, last = null, stick = {speed: 0, steer: 0, active: false};
const hist = [];                       // [t, speed, steer] for the 20 s plot

function say(text, el = "msg") { $(el).textContent = text; }

// ---- telemetry and commands ------------------------------------------------------------------
function connect() {
  ws = new WebSocket(wsURL("/ws"));
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "conn ok"; };
  ws.onclose = (ev) => {
    $("conn").textContent = ev.code === 4001 ? "session expired: log in again" : "disconnected";
    $("conn").className = "conn bad";
    if (ev.code === 4001) { location.href = "/login"; return; }
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "telemetry") show(m);
    else if (m.type === "ack") { window.lastAck = m; say(m.ok ? m.cmd + ": ok" : m.why); }
  };
}

function send(obj) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(obj)); }
function cmd(name, extra = {}) { send(Object.assign({type: "cmd", cmd: name}, extra)); }

function show(m) {
  last = m;
  window.lastTelemetry = m;          // for scripts and the browser tests
  $("state").textContent = m.state;
  $("state").className = "badge s-" + m.state.toLowerCase();
  $("why").textContent = m.why.join(", ");
  $("mode").textContent = m.mode + (m.armed ? " · armed" : "");
  $("t-speed").textContent = m.speed_set.toFixed(2) + " / " + m.speed.toFixed(2) + " m/s";
  $("t-steer").textContent = (m.steering_deg === null ? "—" : m.steering_deg.toFixed(1) + "°") +
    "  κ " + m.curvature.toFixed(2) + " /m";
  $("t-line").textContent = m.found ? "found, " + (m.angle_deg === null ? "" : m.angle_deg.toFixed(1) + "°") : "not seen";
  $("t-batt").textContent = m.battery_v.toFixed(2) + " V";
  const l = m.link;
  $("t-link").textContent = (l.connected ? "up" : "DOWN") + (l.booted ? ", MCU v" + l.mcu_version : ", not booted") +
    ", tx " + l.tx_frames + " rx " + l.rx_frames + ", errors " + l.rx_errors + "/" + l.crc_errors +
    ", reconnects " + l.reconnects + (l.telemetry_age_ms === null ? "" : ", last " + l.telemetry_age_ms.toFixed(0) + " ms");
  const p = m.loop;
  $("t-loop").textContent = (p.rate_hz === null ? "—" : p.rate_hz.toFixed(1) + " Hz") +
    ", jitter p99 " + p.jitter_p99_us.toFixed(0) + " µs, tick " + p.tick_cpu_us.toFixed(0) + " µs";
  $("t-mission").textContent = m.mission ? "step " + m.mission.step + "/" + m.mission.steps +
    ", stations " + m.mission.stations + (m.mission.fault ? ", FAULT" : "") : "none";
  for (const b of document.querySelectorAll("[data-mode]")) b.classList.toggle("on", b.dataset.mode === m.mode);
  hist.push([m.t, m.speed, (m.steering_deg || 0) / 30]);
  while (hist.length && hist[0][0] < m.t - 20) hist.shift();
  plot();
}

function plot() {
  const c = $("plot"), g = c.getContext("2d"), W = c.width, H = c.height;
  g.fillStyle = "#fff"; g.fillRect(0, 0, W, H);
  g.strokeStyle = "#ccc"; g.beginPath(); g.moveTo(0, H / 2); g.lineTo(W, H / 2); g.stroke();
  if (!hist.length) return;
  const t1 = hist[hist.length - 1][0];
  for (const [i, colour] of [[1, "#0047ab"], [2, "#d2691e"]]) {
    g.strokeStyle = colour; g.lineWidth = 2; g.beginPath();
    hist.forEach((r, k) => {
      const x = W - (t1 - r[0]) / 20 * W, y = H / 2 - Math.max(-1, Math.min(1, r[i] / (i === 1 ? 2 : 1))) * (H / 2 - 4);
      k ? g.lineTo(x, y) : g.moveTo(x, y);
    });
    g.stroke();
  }
}

// ---- the live view ---------------------------------------------------------------------------
let frames = 0, fpsT = performance.now();
function connectVideo() {
  video = new WebSocket(wsURL("/ws/video?kind=" + ($("mask").checked ? "mask" : "picture")));
  video.binaryType = "arraybuffer";
  video.onmessage = (ev) => {
    const dv = new DataView(ev.data);
    const cap = dv.getBigUint64(0, true);
    const url = URL.createObjectURL(new Blob([ev.data.slice(16)], {type: "image/jpeg"}));
    const img = $("live");
    img.onload = () => {
      URL.revokeObjectURL(url);
      frames++;
      img.dataset.frames = String(frames);
      video.send(JSON.stringify({type: "shown", capture_ns: cap.toString(), kind: $("mask").checked ? "mask" : "picture"}));
    };
    img.src = url;
  };
  video.onclose = () => setTimeout(connectVideo, 1000);
}
let frames0 = 0;
setInterval(() => {                          // the live view's frame rate as shown
  const now = performance.now(), fps = (frames - frames0) * 1000 / (now - fpsT);
  $("fps").textContent = fps.toFixed(1) + " fps";
  frames0 = frames; fpsT = now;
}, 2000);

// ---- controls: buttons, joystick, gamepad, keys ----------------------------------------------
$("stop").onclick = () => cmd("stop");
$("arm").onclick = () => cmd("arm");
$("disarm").onclick = () => cmd("disarm");
$("clear").onclick = () => cmd("clear");
for (const b of document.querySelectorAll("[data-mode]")) b.onclick = () => cmd("mode", {mode: b.dataset.mode});
// space = STOP anywhere but in a text field; also kept from "clicking" a focused button (ARM!)
const typing = (ev) => ev.target.tagName === "TEXTAREA" ||
  (ev.target.tagName === "INPUT" && !["range", "checkbox", "button"].includes(ev.target.type));
document.addEventListener("keydown", (ev) => {
  if (ev.code !== "Space" || typing(ev)) return;
  ev.preventDefault();
  if (!ev.repeat) cmd("stop");
});
document.addEventListener("keyup", (ev) => { if (ev.code === "Space" && !typing(ev)) ev.preventDefault(); });

const joy = $("joystick"), knob = $("knob");
function setStick(ev) {
  const r = joy.getBoundingClientRect(), R = r.width / 2;
  let dx = (ev.clientX - r.left - R) / R, dy = (ev.clientY - r.top - R) / R;
  const n = Math.hypot(dx, dy); if (n > 1) { dx /= n; dy /= n; }
  stick = {speed: -dy, steer: dx, active: true};
  knob.style.transform = `translate(${dx * R * 0.8}px, ${dy * R * 0.8}px)`;
}
joy.addEventListener("pointerdown", (ev) => { joy.setPointerCapture(ev.pointerId); setStick(ev); });
joy.addEventListener("pointermove", (ev) => { if (stick.active) setStick(ev); });
const release = () => { stick = {speed: 0, steer: 0, active: false}; knob.style.transform = ""; send({type: "stick", speed: 0, steer: 0}); };
joy.addEventListener("pointerup", release);
joy.addEventListener("pointercancel", release);

setInterval(() => {                          // 20 Hz while in MANUAL: the loop's timeout needs a stream
  let s = stick;
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const gp of pads) {
    if (!gp) continue;
    if (gp.buttons[1] && gp.buttons[1].pressed) cmd("stop");
    const sp = -gp.axes[1], st = gp.axes[0];
    if (!s.active && (Math.abs(sp) > 0.08 || Math.abs(st) > 0.08)) s = {speed: sp, steer: st, active: true};
  }
  // only a stick in use feeds the loop's manual timeout: an untouched page (or a closed one) lets it stop
  if (last && last.mode === "MANUAL" && s.active) send({type: "stick", speed: s.speed, steer: s.steer});
}, 50);

// ---- tuning ----------------------------------------------------------------------------------
let tune = null;
async function loadTune() {
  const r = await fetch("/api/tune"); if (!r.ok) return;
  tune = await r.json();
  const sel = $("profile");
  if (!sel.options.length) {
    for (const name of Object.keys(tune.colors)) sel.add(new Option(name, name));
    sel.value = tune.track; sel.onchange = drawHsv;
  }
  drawHsv(); drawKeys();
}
function drawHsv() {
  const name = $("profile").value, p = tune.colors[name], box = $("hsv");
  box.innerHTML = "";
  for (const ch of ["h", "s", "v"]) for (const end of [0, 1]) {
    const id = `hsv-${ch}${end}`, max = ch === "h" ? 179 : 255;
    const row = document.createElement("label"); row.className = "slider";
    row.innerHTML = `${ch.toUpperCase()} ${end ? "max" : "min"} <input id="${id}" type="range" min="0" max="${max}" value="${p[ch][end]}"><output>${p[ch][end]}</output>`;
    box.appendChild(row);
    const inp = row.querySelector("input");
    inp.oninput = () => { row.querySelector("output").textContent = inp.value; };
    inp.onchange = () => {
      const pair = [...p[ch]]; pair[end] = Number(inp.value);
      apply({[`vision.colors.${name}.${ch}`]: pair});
    };
  }
}
function drawKeys() {
  const box = $("keys"); box.innerHTML = "";
  for (const [k, v] of Object.entries(tune.keys)) {
    const row = document.createElement("label"); row.className = "key";
    const id = "key-" + k.replace(/\./g, "-");
    row.innerHTML = `<span>${k}</span><input id="${id}" value="${Array.isArray(v) ? v.join(", ") : v}">`;
    const inp = row.querySelector("input");
    inp.onchange = () => {
      const txt = inp.value.trim();
      const val = Array.isArray(v) ? txt.split(",").map(Number) : Number(txt);
      apply({[k]: val});
    };
    box.appendChild(row);
  }
}
async function apply(changes) {
  const r = await fetch("/api/tune", {method: "POST", headers: {"Content-Type": "application/json"},
                                      body: JSON.stringify({changes})});
  const out = await r.json();
  if (out.ok) {
    tune = out.values;
    say("applied: " + Object.keys(changes).join(", ") + (out.saved ? "" : " (live only: no overlay file to save to)"), "tune-msg");
    drawHsv(); drawKeys();
  }
  else say(out.error, "tune-msg");
}

// "sample the tape": drag a box on the live view
let sampling = false, start = null;
$("sample").onclick = () => { sampling = true; say("drag a box over the tape on the live view", "tune-msg"); };
const vb = $("viewbox"), bx = $("box");
vb.addEventListener("pointerdown", (ev) => {
  if (!sampling) return; ev.preventDefault(); vb.setPointerCapture(ev.pointerId);
  const r = vb.getBoundingClientRect(); start = [ev.clientX - r.left, ev.clientY - r.top];
});
vb.addEventListener("pointermove", (ev) => {
  if (!start) return; const r = vb.getBoundingClientRect();
  const x = ev.clientX - r.left, y = ev.clientY - r.top;
  Object.assign(bx.style, {display: "block", left: Math.min(x, start[0]) + "px", top: Math.min(y, start[1]) + "px",
                           width: Math.abs(x - start[0]) + "px", height: Math.abs(y - start[1]) + "px"});
});
vb.addEventListener("pointerup", async (ev) => {
  if (!start) return; const r = vb.getBoundingClientRect();
  const x = ev.clientX - r.left, y = ev.clientY - r.top;
  const box = [Math.min(x, start[0]) / r.width, Math.min(y, start[1]) / r.height,
               Math.abs(x - start[0]) / r.width, Math.abs(y - start[1]) / r.height];
  start = null; sampling = false; bx.style.display = "none";
  const resp = await fetch("/api/sample", {method: "POST", headers: {"Content-Type": "application/json"},
                                           body: JSON.stringify({box})});
  const out = await resp.json();
  if (!out.ok) { say(out.error, "tune-msg"); return; }
  const el = $("sample-out");
  el.innerHTML = `proposed ${out.profile}: H ${out.range.h} S ${out.range.s} V ${out.range.v} ` +
    `(${out.pixels} px, accepts ${(out.accepts_sample * 100).toFixed(0)}% of the sample, rejects ` +
    `${(out.rejects_rest * 100).toFixed(0)}% of the rest) <button id="sample-apply">Apply</button>`;
  $("sample-apply").onclick = () => apply({[`vision.colors.${out.profile}.h`]: out.range.h,
    [`vision.colors.${out.profile}.s`]: out.range.s, [`vision.colors.${out.profile}.v`]: out.range.v});
});

$("mask").onchange = () => { if (video) { video.onclose = null; video.close(); } connectVideo(); };
connect(); connectVideo(); loadTune();
