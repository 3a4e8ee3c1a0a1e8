"""`python -m firmware.vision [--config F] [--overlay F] [--color NAME] [--mode fast|paper]
[--annotate DIR] IMAGE...`: run the line detector on image files.

An IMAGE that is a directory stands for the image files in it (by suffix: IMAGE_SUFFIXES, sorted by
name, not recursive); a directory with none is an error line like an unreadable file.

Prints one JSON object per image per line: {"file","found","cx","cy","angle_deg","steering",
"area_px","color"} (full-frame pixels, origin top-left; null where there is no line). A file that
cannot be read as an image gets one error line on stderr and the exit status becomes 1; the other
images are still processed. A configuration error or an unknown colour exits 2 with one line.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from firmware.config import ConfigError, load_config
from firmware.vision.annotate import draw_overlay
from firmware.vision.detector import MODES, LineDetector, VisionError

PROG = "firmware.vision"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m " + PROG, description="Detect the path line in images.")
    p.add_argument("--config", metavar="F", help="configuration file (default: firmware/config.toml)")
    p.add_argument("--overlay", metavar="F", help="a file of keys laid over the configuration")
    p.add_argument("--color", metavar="NAME", help="colour profile to track (default: [vision] track)")
    p.add_argument("--mode", choices=sorted(MODES), help="detector (default: [vision] mode)")
    p.add_argument("--annotate", metavar="DIR", help="write a Fig. 8 style overlay PNG per image here")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="an image file, or a directory of them")
    return p


def read_image(path: str) -> np.ndarray:
    """A BGR image from a file; raises VisionError naming the file when it cannot be read."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise VisionError(f"{path}: cannot read: {exc.strerror or exc}") from None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if image is None:
        raise VisionError(f"{path}: not a readable image")
    return image


def image_files(path: str) -> list[str]:
    """[path], or the image files in a directory; raises VisionError for a directory with none."""
    p = Path(path)
    if not p.is_dir():
        return [path]
    found = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
    if not found:
        raise VisionError(f"{path}: a directory with no image files ({', '.join(IMAGE_SUFFIXES)})")
    return found


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = load_config(args.config, args.overlay)
        detector = LineDetector(cfg, mode=args.mode, color=args.color)
    except (ConfigError, VisionError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(args.annotate) if args.annotate else None
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"{PROG}: {out_dir}: cannot create: {exc.strerror}", file=sys.stderr)
            return 2
    written: set[str] = set()
    failed = 0
    paths: list[str] = []
    for arg in args.images:
        try:
            paths += image_files(arg)
        except VisionError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            failed += 1
    for path in paths:
        try:
            image = read_image(path)
        except VisionError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            failed += 1
            continue
        det = detector.detect(image)
        print(json.dumps({"file": path, **det.as_dict()}), flush=True)
        if out_dir is not None:
            name = _unique(Path(path).stem, written)
            target = out_dir / (name + ".png")
            if not cv2.imwrite(str(target), draw_overlay(image, det, detector.outline(),
                                                          detector.reference)):
                print(f"{PROG}: {target}: cannot write the overlay", file=sys.stderr)
                failed += 1
    return 1 if failed else 0


def _unique(stem: str, taken: set[str]) -> str:
    """`stem`, or `stem-2`, `stem-3`… when an earlier image of this run already used it."""
    name, n = stem, 1
    while name in taken:
        n += 1
        name = f"{stem}-{n}"
    taken.add(name)
    return name


if __name__ == "__main__":
    sys.exit(main())
