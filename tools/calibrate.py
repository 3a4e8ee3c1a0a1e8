"""HSV calibration from sample frames: the paper's statistical colour range instead of hand-tuned numbers.

    python tools/calibrate.py --images DIR|VIDEO (--region x,y,w,h | --mask FILE | --auto)
                              [--k 2.5] [--v-margin 0.3] [--name yellow] [--write OVERLAY]
                              [--figures DIR]

Collects the HSV values of the path pixels in every frame, fits mean ± k·σ per channel (circular
statistics for hue; V widened by --v-margin so the range holds under other lighting), saves the
per-channel histograms (Fig. 4), the normal PDFs with their bounds (Fig. 5) and the pixels it took
over the frames (NAME_pick.png), reports how many sample pixels the range accepts and how many
other pixels it rejects, and with --write lays the range into an overlay config as
`[vision.colors.NAME]`. A sample of several colours or one spread over much of the hue wheel is
refused; frames the range (or a range from any one frame) does not hold are named. docs/calibrate.md
says which frames to give and how to read the figures.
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

from firmware.vision.hsv_stats import (HsvRange, SampleError, check_coloured,  # noqa: E402
                                        circular_hue, fit_range, in_range)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm"}
MAX_FRAMES = 500
REST_PER_FRAME = 20_000   # non-sample pixels kept per frame: enough for the reject rate, bounded memory
MIN_ACCEPT = 0.9          # a range that accepts less of its own sample is not written
PEAK_SHARE = 0.10         # a hue peak holding at least this share of the sample is a colour of its own
PEAK_APART = 15           # hue units (30°) between two peaks for them to be two colours
MAX_HUE_WIDTH = 40        # hue units (80° of the 360° wheel): a wider range is not one tape colour
FRAME_HOLD = 0.8          # a frame whose tape the range holds less of is named
PICK_TILES = 8            # frames shown in NAME_pick.png


class CalibrationError(Exception):
    """A user-facing problem: the message is printed as one line (SampleError is one too)."""


def read_frames(source: Path) -> tuple[list[np.ndarray], list[str]]:
    """Frames and their names from a directory of images or a video file (at most MAX_FRAMES)."""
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
        return frames, [p.name for p in files[:MAX_FRAMES]]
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
    return frames, [f"frame {i}" for i in range(len(frames))]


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
    """(sample HSV pixels per frame, other HSV pixels, the mask used per frame)."""
    inside, outside, masks = [], [], []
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
        masks.append(m)
        rest = hsv[~sel]
        outside.append(rest[:: max(1, rest.shape[0] // REST_PER_FRAME)])
    rest = np.concatenate(outside)
    if sum(p.shape[0] for p in inside) == 0:
        raise CalibrationError("the region holds no pixels" if mode != "auto"
                               else "--auto found no saturated blob in the frames")
    return inside, rest, masks


def hue_peaks(hue: np.ndarray) -> list[tuple[int, float]]:
    """(hue, share of the sample) of each separate colour in the sample, largest first.

    Peaks are local maxima of the circularly smoothed hue histogram, at least PEAK_APART apart and
    with a valley between them (the histogram falls below half the lower peak); a peak's share is
    the sample's mass closer to it than to any other. Peaks under PEAK_SHARE are dropped.
    """
    hist = np.bincount(hue.astype(np.int64) % 180, minlength=180).astype(float)
    smooth = sum(np.roll(hist, d) for d in range(-3, 4)) / 7.0
    peaks: list[int] = []
    for h in (int(h) for h in np.argsort(smooth)[::-1]):
        if smooth[h] <= 0 or smooth[h] < smooth[(h - 1) % 180] or smooth[h] < smooth[(h + 1) % 180]:
            continue
        if all(hue_distance(h, p) >= PEAK_APART and _valley(smooth, h, p) for p in peaks):
            peaks.append(h)
    if not peaks:
        return []
    owner = np.array([min(peaks, key=lambda p: hue_distance(b, p)) for b in range(180)])
    shares = [(p, float(hist[owner == p].sum() / hist.sum())) for p in peaks]
    return sorted(((p, sh) for p, sh in shares if sh >= PEAK_SHARE), key=lambda x: -x[1])


def _valley(smooth: np.ndarray, a: int, b: int) -> bool:
    """Whether the histogram dips below half the lower of two peaks on the short way between them."""
    d = (b - a) % 180
    step = 1 if d <= 90 else -1
    between = [smooth[(a + step * i) % 180] for i in range(1, (d if step == 1 else 180 - d))]
    return bool(between) and min(between) < 0.5 * min(smooth[a], smooth[b])


def hue_distance(a: float, b: float) -> float:
    d = abs(a - b) % 180
    return min(d, 180 - d)


def check_one_colour(samples: list[np.ndarray], names: list[str], mode: str, pick: Path) -> None:
    """Refuse a sample of several colours, or one whose hue spreads over much of the wheel."""
    sample = np.concatenate(samples)
    hue = sample[(sample[:, 1] >= 60) & (sample[:, 2] >= 40), 0]
    peaks = hue_peaks(hue)
    how = ("--auto took the most saturated blob of each frame" if mode == "auto"
           else "the region does not hold one colour")
    advice = (f"give only frames of the tape under the lighting you drive in, or mark the tape with "
              f"--region or --mask (docs/calibrate.md); see {pick}")
    if len(peaks) > 1:
        listed = ", ".join(f"{h} ({100 * share:.0f}%)" for h, share in peaks)
        frames = []
        for i, px in enumerate(samples):
            if px.shape[0]:
                fh = circular_hue_mean(px[:, 0])
                near = min(peaks, key=lambda p: hue_distance(p[0], fh))[0]
                if near != peaks[0][0]:
                    frames.append(f"{names[i]} (hue {round(fh) % 180})")
        which = (f"; these frames differ from the rest (hue {peaks[0][0]}): " + ", ".join(frames[:6])
                 + (f" and {len(frames) - 6} more" if len(frames) > 6 else "")) if frames else ""
        raise CalibrationError(
            f"the sample holds several colours, not one tape: hue peaks at {listed} (OpenCV hue "
            f"0-179, degrees/2); {how}{which}. A range round them all would accept most of the "
            f"floor: {advice}")
    st = circular_hue(hue if hue.size else sample[:, 0], 2.5)
    width = (st.hi - st.lo) % 180 + 1
    if width > MAX_HUE_WIDTH:
        raise CalibrationError(
            f"the sample's hue spreads over {width} of 180 units ({2 * width}° of the 360° wheel, "
            f"[{st.lo}, {st.hi}] at k=2.5): that is not one tape colour; {advice}")


def circular_hue_mean(h: np.ndarray) -> float:
    return circular_hue(h, 1.0).mean


def frames_not_held(samples: list[np.ndarray], names: list[str], profile: dict[str, list[int]],
                    k: float, v_margin: float) -> list[str]:
    """Notes on frames the range does not hold, and on any one frame whose own range would not."""
    notes = []
    held = [(names[i], float(in_range(px, profile).mean())) for i, px in enumerate(samples)
            if px.shape[0]]
    weak = [f"{n} ({100 * a:.0f}%)" for n, a in held if a < FRAME_HOLD]
    if weak:
        notes.append(f"warning: the range holds less than {100 * FRAME_HOLD:.0f}% of the tape in "
                     + ", ".join(weak[:6]) + (f" and {len(weak) - 6} more" if len(weak) > 6 else "")
                     + ": look at those frames in the pick image; if the tape is there, add more "
                     "frames like them, raise --k or --v-margin")
    have = [i for i, px in enumerate(samples) if px.shape[0]]
    if len(have) < 2:
        notes.append("note: the range comes from one frame, so from one lighting and one place; "
                     "give several frames (docs/calibrate.md) or check it on others with "
                     "python -m firmware.vision --overlay OVERLAY --annotate DIR IMAGE...")
        return notes
    worst = None
    for i in have:
        one = fit_range(samples[i], k, v_margin).as_profile()
        others = np.concatenate([samples[j] for j in have if j != i])
        a = float(in_range(others, one).mean())
        if worst is None or a < worst[1]:
            worst = (names[i], a)
    if worst[1] < FRAME_HOLD:
        notes.append(f"note: a range from {worst[0]} alone would hold only {100 * worst[1]:.0f}% of "
                     f"the tape in the other {len(have) - 1} frames (they differ: lighting, "
                     "exposure); one frame is too narrow a sample, so keep calibrating from frames "
                     "like all of these, as here")
    return notes


def save_pick(frames: list[np.ndarray], masks: list[np.ndarray], names: list[str], path: Path) -> Path:
    """The frames (up to PICK_TILES) with the pixels taken as the sample outlined, others dimmed."""
    tiles = []
    for img, m, name in list(zip(frames, masks, names))[:PICK_TILES]:
        t = (img * 0.45).astype(np.uint8)
        t[m > 0] = img[m > 0]
        contours, _ = cv2.findContours((m > 0).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(t, contours, -1, (0, 0, 0), 8)
        cv2.drawContours(t, contours, -1, (255, 0, 255), 4)
        t = cv2.resize(t, (320, round(320 * img.shape[0] / img.shape[1])), interpolation=cv2.INTER_AREA)
        if (m > 0).any():
            hue = round(circular_hue_mean(cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[m > 0][:, 0])) % 180
            text = f"{name}: {int((m > 0).sum())} px, hue {hue}"
        else:
            text = f"{name}: nothing taken"
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(t, (0, 0), (tw + 8, th + base + 8), (20, 20, 20), cv2.FILLED)
        cv2.putText(t, text, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(t)
    cols = min(4, len(tiles))
    blank = np.zeros_like(tiles[0])
    rows = [np.hstack(tiles[r:r + cols] + [blank] * (cols - len(tiles[r:r + cols])))
            for r in range(0, len(tiles), cols)]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack(rows))
    return path


AXES = (("H", 180, "hue (OpenCV scale 0-179 = degrees / 2)"), ("S", 256, "saturation (0-255)"),
        ("V", 256, "value, brightness (0-255)"))


def bound_steps(label: str, st, k: float, margin: float = 0.0) -> list[str]:
    """The arithmetic from mean and σ to the written bounds, every step shown so it adds up."""
    a, b = st.mean - k * st.std, st.mean + k * st.std
    steps = [f"{label}: {st.mean:.1f} ± {k:g}·{st.std:.1f} = [{a:.1f}, {b:.1f}]"]
    if margin:
        pad = margin * st.mean
        a, b = a - pad, b + pad
        steps.append(f"± margin {margin:g}·{st.mean:.1f} = {pad:.1f} → [{a:.1f}, {b:.1f}]")
    if label == "H":
        steps.append(f"→ [{st.lo}, {st.hi}]" + (" (wraps round 0)" if st.lo > st.hi else ""))
    else:
        steps.append(f"→ [{st.lo}, {st.hi}]" + (" (clipped to 0-255)" if a < 0 or b > 255 else ""))
    return steps


def bound_text(label: str, st, k: float, margin: float = 0.0) -> str:
    return " ".join(bound_steps(label, st, k, margin))


def save_figures(sample: np.ndarray, rng: HsvRange, outdir: Path, name: str,
                 v_margin: float) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    stats = (rng.h, rng.s, rng.v)
    hist_path = outdir / f"{name}_histograms.png"
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for i, (label, top, xlabel) in enumerate(AXES):
        counts, edges = np.histogram(sample[:, i], bins=top // 2, range=(0, top))
        axes[i].stairs(counts, edges, fill=True, color="C%d" % i)   # bars draw ~10x slower
        for j, bnd in enumerate((stats[i].lo, stats[i].hi)):
            axes[i].axvline(bnd, color="r", ls="--", lw=1, label="written bounds" if j == 0 else None)
        axes[i].legend(fontsize=7, loc="upper left")
        axes[i].set_title(f"{label} histogram ({rng.pixels} px)", fontsize=10)
        axes[i].set_xlabel(xlabel)
        axes[i].set_ylabel("pixels per bin (2 units)")
        axes[i].set_xlim(0, top)
    fig.tight_layout()
    fig.savefig(hist_path, dpi=80)
    plt.close(fig)

    pdf_path = outdir / f"{name}_pdf.png"
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    for i, (label, top, xlabel) in enumerate(AXES):
        st = stats[i]
        x = np.linspace(0, top, 400)
        sd = max(st.std, 1e-6)
        d = (x - st.mean + 90) % 180 - 90 if label == "H" else x - st.mean   # hue: round the circle
        ax = axes[i]
        ax.plot(x, np.exp(-0.5 * (d / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), label="normal fit")
        ax.axvline(st.mean, color="0.4", lw=0.8)
        margin = v_margin if label == "V" else 0.0
        if margin:
            ks = (st.mean - rng.k * st.std, st.mean + rng.k * st.std)
            for lo, hi in ((st.lo, ks[0]), (ks[1], st.hi)):
                if hi > lo:
                    ax.axvspan(lo, hi, color="orange", alpha=0.25)
            for bnd in ks:
                ax.axvline(bnd, color="orange", ls=":", label=None)
            ax.axvspan(0, 0, color="orange", alpha=0.25, label=f"margin {margin:g}·mean")
        for j, bnd in enumerate((st.lo, st.hi)):
            ax.axvline(bnd, color="r", ls="--", label="written bounds" if j == 0 else None)
        ax.set_xlim(0, top)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("probability density (per unit)")
        ax.legend(fontsize=7, loc="upper left")
        ax.set_title("\n".join(bound_steps(label, st, rng.k, margin)), fontsize=9)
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
        frames, names = read_frames(args.images)
        mode = "region" if args.region else "mask" if args.mask else "auto"
        region = parse_region(args.region) if args.region else None
        if not (0.0 <= args.v_margin <= 1.0):
            raise CalibrationError(f"--v-margin {args.v_margin}: expected 0..1")
        if args.figures.exists() and not args.figures.is_dir():
            raise CalibrationError(f"--figures {args.figures}: not a directory")
        samples, rest, masks = collect(frames, mode, region, args.mask)
        pick = save_pick(frames, masks, names, args.figures / f"{args.name}_pick.png")
        sample = np.concatenate(samples)
        check_coloured(sample)
        check_one_colour(samples, names, mode, pick)
        rng = fit_range(sample, args.k, args.v_margin)
        profile = rng.as_profile()
        accepted = float(in_range(sample, profile).mean())
        rejected = float(1.0 - in_range(rest, profile).mean()) if rest.shape[0] else 1.0
        figures = save_figures(sample, rng, args.figures, args.name, args.v_margin) + [pick]
        notes = frames_not_held(samples, names, profile, args.k, args.v_margin)
        if args.write:
            if args.write.is_dir():
                raise CalibrationError(f"--write {args.write}: is a directory, expected a .toml file")
            if accepted < MIN_ACCEPT:
                raise CalibrationError(
                    f"the fitted range accepts only {100 * accepted:.0f}% of the sample (the sample "
                    f"is not one colour?): not written to {args.write}")
            write_overlay(args.write, args.name, profile)
    except (CalibrationError, SampleError) as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 2
    wrap = " (hue wraps round 0)" if profile["h"][0] > profile["h"][1] else ""
    print(f"{args.name}: h={profile['h']} s={profile['s']} v={profile['v']}{wrap} "
          f"from {rng.pixels} px in {len(frames)} frames (k={args.k})")
    for label, st in zip("HSV", (rng.h, rng.s, rng.v)):
        print("  " + bound_text(label, st, rng.k, args.v_margin if label == "V" else 0.0))
    print(f"accepts {100 * accepted:.1f}% of the sample, rejects {100 * rejected:.1f}% of the rest")
    for note in notes:
        print(note)
    print("figures: " + ", ".join(str(p) for p in figures))
    if args.write:
        print(f"wrote [vision.colors.{args.name}] into {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
