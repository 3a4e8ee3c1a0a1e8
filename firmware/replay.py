"""`python -m firmware.replay LOG.mcap [--config F] [--overlay F] [--mode fast|paper] [--plot F.png]
[--annotate DIR]`: re-run the detector and the controller on a recording's frames (docs/recording.md).

The configuration is the one the vehicle ran with (the files recorded in the file's metadata, laid
over firmware/config.toml), or `--config F` instead of them; `--overlay F` is laid over either, so
`--overlay new_range.toml` tries a new colour range against a real drive. Every recorded frame goes
through the detector and the controller at its tick, the controller reset where the vehicle armed;
each frame whose result differs from the recorded one (found, centroid, angle, and, when every frame
since the controller's last reset is in the file, its curvature and speed) prints one JSON line
`{"tick","t_s","diff":[...],"recorded":{...},"replayed":{...}}`, and the last line is
`{"summary": {...}}`. Exit 0: no differences, 1: differences, 2: a bad file or configuration (one line).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from firmware import vehicle_state as VS
from firmware.config import ConfigError, load_config, replace
from firmware.record.files import RecordError
from firmware.record.read import Recording, decode_frame

PROG = "firmware.replay"
DET_KEYS = ("found", "cx", "cy", "angle_deg", "area_px")
CTL_KEYS = ("ctl_curvature_1pm", "ctl_speed_m_s")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m " + PROG,
                                description="Re-run detector and controller on a recording.")
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--config", metavar="F", help="configuration instead of the recorded one")
    p.add_argument("--overlay", metavar="F", help="keys laid over the (recorded) configuration")
    p.add_argument("--mode", choices=("fast", "paper"), help="detector (default: [vision] mode)")
    p.add_argument("--plot", metavar="F.png", help="write the one-page summary plot of the drive")
    p.add_argument("--annotate", metavar="DIR", help="an overlay PNG for every frame that differs")
    p.add_argument("--tolerance-px", type=float, default=0.01,
                   help="centroid difference that counts (pixels; default 0.01)")
    return p


def replay_config(rec: Recording, config: str | None, overlay: str | None, tmp: Path):
    """The recorded configuration files (or `config`), then `overlay`, over the defaults."""
    if config:
        layers = [config]
    else:
        layers = []
        for i, (name, text) in enumerate(rec.config_files()):
            p = tmp / f"recorded-{i}-{Path(name).name}"
            p.write_text(text)
            layers.append(str(p))
    if overlay:
        layers.append(overlay)
    return load_config(*layers)


class Replay:
    """The detector and controller of one configuration, stepped through a recording's ticks."""

    def __init__(self, cfg, rec: Recording, tol_px: float) -> None:
        from firmware.__main__ import warm_up
        from firmware.controllers import make_controller
        from firmware.vision import LineDetector
        self.cfg, self.rec, self.tol = cfg, rec, tol_px
        self.det, self.ctl = LineDetector(cfg), make_controller(cfg)
        warm_up(self.det, self.ctl, np.zeros((cfg.camera.height, cfg.camera.width, 3), np.uint8))
        self.frames = {t: m for t, m in rec.frames()}
        self.sums = {"frames": len(self.frames), "compared": 0, "differ": 0, "found_differs": 0,
                     "max_abs_dcx_px": 0.0, "max_abs_dcy_px": 0.0, "max_abs_dangle_deg": 0.0,
                     "controller_compared": 0, "controller_differs": 0,
                     "max_abs_dcurvature_1pm": 0.0, "ticks": len(rec.snapshots),
                     "ticks_without_frame": 0}

    def run(self, out, annotate: Path | None):
        snaps = self.rec.snapshots
        ctl_ok = bool(snaps) and snaps[0]["seq"] == 1     # the run's start: the warm-up's state
        prev = -1
        t0 = snaps[0]["t_ns"] if snaps else 0
        for s in snaps:
            det = img = None
            if s["new_frame"]:
                msg = self.frames.get(s["frame_ns"])
                if msg is None:
                    ctl_ok = False                 # the controller saw a frame we do not have
                    self.sums["ticks_without_frame"] += 1
                else:
                    img = decode_frame(msg)[0]
                    det = self.det.detect(img)
                    self.ctl.update(det, img, s["frame_ns"])
            if s["state"] == VS.ARMING and prev != VS.ARMING:
                self.ctl.reset()                   # the loop resets it in the tick that arms
                ctl_ok = True
            prev = s["state"]
            if det is not None:
                self._compare(s, det, ctl_ok, (s["t_ns"] - t0) / 1e9, out, img, annotate)

    def _compare(self, s: dict, det, ctl_ok: bool, t_s: float, out, img, annotate) -> None:
        new = {"found": bool(det.found), "cx": _num(det.cx), "cy": _num(det.cy),
               "angle_deg": _num(det.angle_deg), "area_px": _num(det.area_px)}
        old = {k: s[k] for k in DET_KEYS}
        old["found"] = bool(old["found"])
        sm = self.sums
        sm["compared"] += 1
        diff = []
        if new["found"] != old["found"]:
            diff.append("found")
            sm["found_differs"] += 1
        elif new["found"]:
            for key, lim, agg in (("cx", self.tol, "max_abs_dcx_px"), ("cy", self.tol, "max_abs_dcy_px"),
                                  ("angle_deg", 0.01, "max_abs_dangle_deg")):
                d = abs(new[key] - old[key])
                sm[agg] = max(sm[agg], d)
                if d > lim:
                    diff.append(key)
        if ctl_ok:
            sm["controller_compared"] += 1
            new["ctl_curvature_1pm"], new["ctl_speed_m_s"] = self.ctl.curvature_1pm, self.ctl.speed_m_s
            for key in CTL_KEYS:
                old[key] = s[key]
            d = abs(new["ctl_curvature_1pm"] - (old["ctl_curvature_1pm"] or 0.0))
            sm["max_abs_dcurvature_1pm"] = max(sm["max_abs_dcurvature_1pm"], d)
            if d > 1e-6 or abs(new["ctl_speed_m_s"] - (old["ctl_speed_m_s"] or 0.0)) > 1e-6:
                diff.append("controller")
                sm["controller_differs"] += 1
        if not diff:
            return
        sm["differ"] += 1
        print(json.dumps({"tick": s["seq"], "t_s": round(t_s, 4), "diff": diff, "recorded": old,
                          "replayed": new}), file=out)
        if annotate is not None:
            _annotate(annotate, s["seq"], img, det, self.det, old)


def _num(v: float):
    return None if v != v else float(v)


def _annotate(directory: Path, seq: int, img, det, detector, old: dict) -> None:
    import cv2
    from firmware.vision.annotate import draw_overlay
    pic = draw_overlay(img, det, detector.outline(), detector.reference)
    if old["found"] and old["cx"] is not None:
        cv2.drawMarker(pic, (int(round(old["cx"])), int(round(old["cy"]))), (255, 0, 255),
                       cv2.MARKER_CROSS, 24, 2)            # the recorded centroid: a magenta cross
    cv2.imwrite(str(directory / f"tick-{seq:07d}.png"), pic)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        rec = Recording.open(args.log)
        with tempfile.TemporaryDirectory(prefix="ains-replay-") as tmp:
            cfg = replay_config(rec, args.config, args.overlay, Path(tmp))
        if args.mode:
            cfg = replace(cfg, "vision", mode=args.mode)
        annotate = Path(args.annotate) if args.annotate else None
        if annotate is not None:
            annotate.mkdir(parents=True, exist_ok=True)
        rp = Replay(cfg, rec, args.tolerance_px)
        rp.run(sys.stdout, annotate)
        if args.plot:
            from firmware.record.plot import write_plot
            write_plot(args.plot, rec)
    except (RecordError, ConfigError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return 2
    print(json.dumps({"summary": {**rp.sums, "log": str(rec.path),
                                  "config": list(cfg.sources[1:]) if args.config or args.overlay
                                  else "recorded"}}))
    return 1 if rp.sums["differ"] else 0


if __name__ == "__main__":
    sys.exit(main())
