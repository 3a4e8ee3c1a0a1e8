"""HSV calibration from sample frames: the paper's statistical colour range instead of hand-tuned numbers.

    python tools/calibrate.py --images DIR|VIDEO (--region x,y,w,h | --mask FILE | --auto)
                              [--k 2.5] [--v-margin 0.3] [--name yellow] [--write OVERLAY]
                              [--figures DIR]

Collects the HSV values of the path pixels in every frame, fits mean ± k·σ per channel (circular
statistics for hue; V widened by --v-margin so the range holds under other lighting), saves the per-channel histograms (Fig. 4) and the normal PDFs with their bounds
(Fig. 5), reports how many sample pixels the range accepts and how many other pixels it rejects,
and with --write lays the range into an overlay config as `[vision.colors.NAME]`.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from tools.hsv_stats import HsvRange, fit_range, in_range  # noqa: E402

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm"}
MAX_FRAMES = 500
REST_PER_FRAME = 20_000   # non-sample pixels kept per frame: enough for the reject rate, bounded memory
MIN_ACCEPT = 0.9          # a range that accepts less of its own sample is not written


class CalibrationError(Exception):
    """A user-facing problem: the message is printed as one line."""


def read_frames(source: Path) -> list[np.ndarray]:
    """Frames from a directory of images or a video file (at most MAX_FRAMES)."""
    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        frames = []
        for p in files[:MAX_FRAMES]:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise CalibrationError(f"{p}: not a readable image")
            frames.append(img)
        if not frames:
            raise CalibrationError(f"{source}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        return frames
    if not source.exists():
        raise CalibrationError(f"{source}: no such file or directory")
    cap = cv2.VideoCapture(str(source))
    frames = []
    while len(frames) < MAX_FRAMES:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    if not frames:
        raise CalibrationError(f"{source}: not a readable video or image directory")
    return frames


def parse_region(text: str) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise CalibrationError(f"--region {text!r}: expected x,y,w,h in pixels") from None
    if w <= 0 or h <= 0 or x < 0 or y < 0:
        raise CalibrationError(f"--region {text!r}: width and height must be positive, x and y >= 0")
    return x, y, w, h


def region_mask(shape: tuple[int, ...], region: tuple[int, int, int, int]) -> np.ndarray:
    x, y, w, h = region
    if x + w > shape[1] or y + h > shape[0]:
        raise CalibrationError(f"--region {x},{y},{w},{h}: outside the {shape[1]}x{shape[0]} frame")
    mask = np.zeros(shape[:2], np.uint8)
    mask[y:y + h, x:x + w] = 255
    return mask


def file_mask(path: Path, shape: tuple[int, ...]) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise CalibrationError(f"{path}: not a readable mask image")
    if mask.shape != shape[:2]:
        raise CalibrationError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, frames are "
                               f"{shape[1]}x{shape[0]}")
    return np.where(mask > 0, 255, 0).astype(np.uint8)


def auto_mask(hsv: np.ndarray) -> np.ndarray:
    """The dominant saturated blob: the largest connected region of clearly coloured pixels."""
    sat = ((hsv[:, :, 1] >= 90) & (hsv[:, :, 2] >= 50)).astype(np.uint8)
    sat = cv2.morphologyEx(sat, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(sat, connectivity=8)
    if n <= 1:
        return np.zeros(hsv.shape[:2], np.uint8)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    blob = (labels == best).astype(np.uint8) * 255
    return cv2.erode(blob, np.ones((3, 3), np.uint8))  # edge pixels mix tape and floor


def collect(frames: list[np.ndarray], mode: str, region=None, mask_path: Path | None = None):
    """(sample HSV pixels, other HSV pixels) over all frames."""
    inside, outside = [], []
    fixed = None
    if mode == "region":
        fixed = region_mask(frames[0].shape, region)
    elif mode == "mask":
        fixed = file_mask(mask_path, frames[0].shape)
    for img in frames:
        if img.shape != frames[0].shape:
            raise CalibrationError("frames differ in size")
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        m = auto_mask(hsv) if fixed is None else fixed
        sel = m > 0
        inside.append(hsv[sel])
        rest = hsv[~sel]
        outside.append(rest[:: max(1, rest.shape[0] // REST_PER_FRAME)])
    sample = np.concatenate(inside)
    rest = np.concatenate(outside)
    if sample.shape[0] == 0:
        raise CalibrationError("the region holds no pixels" if mode != "auto"
                               else "--auto found no saturated blob in the frames")
    return sample, rest


def check_coloured(sample: np.ndarray) -> None:
    """A sample of grey floor pixels gives a meaningless hue: refuse it clearly."""
    coloured = (sample[:, 1] >= 60) & (sample[:, 2] >= 40)
    if coloured.mean() < 0.5:
        raise CalibrationError(
            f"the region holds no coloured pixels ({100 * coloured.mean():.0f}% have saturation "
            ">= 60): put it on the tape, or use --auto")


def save_figures(sample: np.ndarray, rng: HsvRange, outdir: Path, name: str) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    labels = (("H", 180, rng.h), ("S", 256, rng.s), ("V", 256, rng.v))
    hist_path = outdir / f"{name}_histograms.png"
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for i, (label, top, _) in enumerate(labels):
        axes[i].hist(sample[:, i], bins=top // 2, range=(0, top), color="C%d" % i)
        axes[i].set_title(f"{label} histogram ({rng.pixels} px)")
    fig.tight_layout()
    fig.savefig(hist_path, dpi=80)
    plt.close(fig)

    pdf_path = outdir / f"{name}_pdf.png"
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for i, (label, top, st) in enumerate(labels):
        x = np.linspace(0, top, 400)
        sd = max(st.std, 1e-6)
        if label == "H":  # distance round the hue circle
            d = (x - st.mean + 90) % 180 - 90
        else:
            d = x - st.mean
        axes[i].plot(x, np.exp(-0.5 * (d / sd) ** 2) / (sd * np.sqrt(2 * np.pi)))
        for b in (st.lo, st.hi):
            axes[i].axvline(b, color="r", ls="--")
        axes[i].set_title(f"{label}: {st.mean:.1f} ± {rng.k}·{st.std:.1f} → [{st.lo}, {st.hi}]")
    fig.tight_layout()
    fig.savefig(pdf_path, dpi=80)
    plt.close(fig)
    return [hist_path, pdf_path]


def write_overlay(path: Path, name: str, profile: dict[str, list[int]]) -> None:
    """Lay `[vision.colors.NAME]` into an overlay file, keeping its other tables; validated first."""
    from firmware.config import ConfigError, load_config

    old = path.read_text() if path.exists() else ""
    header = f"[vision.colors.{name}]"
    # drop an existing table of that name (header up to the next table header)
    pattern = re.compile(r"^\[vision\.colors\." + re.escape(name) + r"\][^\n]*\n(?:(?!\[).*\n?)*",
                         re.MULTILINE)
    text = pattern.sub("", old).rstrip()
    block = (f"{header}   # written by tools/calibrate.py\n"
             f"h = [{profile['h'][0]}, {profile['h'][1]}]\n"
             f"s = [{profile['s'][0]}, {profile['s'][1]}]\n"
             f"v = [{profile['v'][0]}, {profile['v'][1]}]\n")
    text = (text + "\n\n" if text else "") + block
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".calibrate-", suffix=".toml")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    try:
        load_config(overlay=tmp)
    except ConfigError as exc:
        os.unlink(tmp)
        raise CalibrationError(f"{path}: the new range would not load: {exc}") from None
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="calibrate.py", description=__doc__.split("\n")[0])
    ap.add_argument("--images", required=True, type=Path, help="directory of images or a video file")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--region", help="x,y,w,h of the tape in every frame")
    where.add_argument("--mask", type=Path, help="image whose non-zero pixels mark the tape")
    where.add_argument("--auto", action="store_true", help="take the dominant saturated blob")
    ap.add_argument("--k", type=float, default=2.5, help="bounds at mean ± k·sigma (default 2.5)")
    ap.add_argument("--v-margin", type=float, default=0.3,
                    help="widen V by this fraction of its mean, for other lighting (default 0.3)")
    ap.add_argument("--name", default="yellow", help="colour profile name (default yellow)")
    ap.add_argument("--write", type=Path, metavar="OVERLAY", help="write the range into this overlay")
    ap.add_argument("--figures", type=Path, default=Path("build/calibrate"), help="where PNGs go")
    args = ap.parse_args(argv)
    try:
        if not (0.1 <= args.k <= 10):
            raise CalibrationError(f"--k {args.k}: expected 0.1..10")
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", args.name):
            raise CalibrationError(f"--name {args.name!r}: letters, digits and _ only")
        frames = read_frames(args.images)
        mode = "region" if args.region else "mask" if args.mask else "auto"
        region = parse_region(args.region) if args.region else None
        sample, rest = collect(frames, mode, region, args.mask)
        check_coloured(sample)
        if not (0.0 <= args.v_margin <= 1.0):
            raise CalibrationError(f"--v-margin {args.v_margin}: expected 0..1")
        rng = fit_range(sample, args.k, args.v_margin)
        profile = rng.as_profile()
        accepted = float(in_range(sample, profile).mean())
        rejected = float(1.0 - in_range(rest, profile).mean()) if rest.shape[0] else 1.0
        if args.figures.exists() and not args.figures.is_dir():
            raise CalibrationError(f"--figures {args.figures}: not a directory")
        figures = save_figures(sample, rng, args.figures, args.name)
        if args.write:
            if args.write.is_dir():
                raise CalibrationError(f"--write {args.write}: is a directory, expected a .toml file")
            if accepted < MIN_ACCEPT:
                raise CalibrationError(
                    f"the fitted range accepts only {100 * accepted:.0f}% of the sample (the sample "
                    f"is not one colour?): not written to {args.write}")
            write_overlay(args.write, args.name, profile)
    except CalibrationError as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 2
    wrap = " (hue wraps round 0)" if profile["h"][0] > profile["h"][1] else ""
    print(f"{args.name}: h={profile['h']} s={profile['s']} v={profile['v']}{wrap} "
          f"from {rng.pixels} px in {len(frames)} frames (k={args.k})")
    print(f"accepts {100 * accepted:.1f}% of the sample, rejects {100 * rejected:.1f}% of the rest")
    print("figures: " + ", ".join(str(p) for p in figures))
    if args.write:
        print(f"wrote [vision.colors.{args.name}] into {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
