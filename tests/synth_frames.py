"""Synthetic camera frames with known ground truth, for vision and calibration tests and benches.

    scene = line_frame(offset=80, curvature=5e-4, noise=6, distractors=[speck((500, 60), 20)])
    scene.frame            # BGR uint8 image
    scene.cx, scene.cy     # ground truth: centroid of the line's pixels (full-frame, origin top-left)
    scene.area             # the line's pixel count
    scene.mask             # the line's pixels (255): as drawn, or with motion blur where the
                           # smeared line still covers at least half a pixel

The line is drawn row by row: its centre at row y is
    x(y) = width/2 + offset + tan(angle_deg)·u + curvature·u²,   u = (height − 1) − y  (rows up from the bottom)
and its width tapers linearly from `line_width` at the bottom row to `top_width` at the top row,
as perspective does. `dashes` draws the line only in the given row spans (dashed or broken tape;
`dash_spans` makes a perspective-shortened pattern). Degradations are applied in the order a camera would: lighting gradient,
motion blur, sensor noise.

    frames = [tape_frame((40, 200, 220), gain=0.8, gradient=0.2, seed=s) for s in range(3)]
    tape_hsv(frames)       # HSV pixels from inside the tape (TAPE_REGION), for calibration figures
    write_frames(tmp, "dim", frames)   # PNG files in tmp/dim, as tools/calibrate.py reads them
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

# BGR colours that sit well inside the config's HSV profiles of the same name.
COLORS: dict[str, tuple[int, int, int]] = {
    "yellow": (0, 210, 230),
    "blue": (200, 80, 20),
    "red": (30, 30, 200),
    "green": (40, 180, 40),
}
FLOOR = (115, 120, 125)   # a neutral grey floor (saturation ≈ 0.08: no profile matches it)


def bgr(color: str | Sequence[int]) -> tuple[int, int, int]:
    """A colour by profile name or as a BGR triple."""
    if isinstance(color, str):
        return COLORS[color]
    b, g, r = color
    return int(b), int(g), int(r)


@dataclass
class Scene:
    """A synthetic frame and the ground truth of the line drawn in it."""
    frame: np.ndarray
    mask: np.ndarray
    centre_x: np.ndarray = field(repr=False)   # x(y) of the line's centre for every row (NaN off-line)

    @property
    def area(self) -> int:
        return int(np.count_nonzero(self.mask))

    @property
    def cx(self) -> float:
        ys, xs = np.nonzero(self.mask)
        return float(xs.mean()) if len(xs) else math.nan

    @property
    def cy(self) -> float:
        ys, xs = np.nonzero(self.mask)
        return float(ys.mean()) if len(ys) else math.nan

    def band_truth(self, roi: tuple[int, int, int, int], n: int) -> np.ndarray:
        """(x, y) centroid of the line's pixels in n bands of the ROI, bottom band first (NaN if none)."""
        x, y, w, h = roi
        edges = (np.arange(n + 1) * h) // n
        out = np.full((n, 2), np.nan)
        sub = self.mask[y:y + h, x:x + w]
        for i in range(n):
            top, bottom = edges[n - 1 - i], edges[n - i]
            rows, cols = np.nonzero(sub[top:bottom])
            if len(rows):
                out[i] = cols.mean() + x, rows.mean() + top + y
        return out


def rect(center: tuple[float, float], size: tuple[float, float],
         color: str | Sequence[int] = "yellow") -> dict:
    """A filled rectangle distractor (centre x, y; width, height in pixels)."""
    return {"kind": "rect", "center": center, "size": size, "color": color}


def speck(center: tuple[float, float], radius: float, color: str | Sequence[int] = "yellow") -> dict:
    """A filled disc distractor: same-coloured clutter, a reflection, a sticker."""
    return {"kind": "circle", "center": center, "radius": radius, "color": color}


def line_frame(width: int = 640, height: int = 480, *, color: str | Sequence[int] = "yellow",
               line: bool = True, line_width: float = 40.0, top_width: float | None = None,
               offset: float = 0.0, angle_deg: float = 0.0, curvature: float = 0.0,
               y_top: int = 0, y_bottom: int | None = None,
               dashes: Sequence[tuple[int, int]] | None = None,
               floor: Sequence[int] = FLOOR, distractors: Sequence[dict] = (),
               gradient: float = 0.0, gradient_axis: str = "x",
               motion_blur: int = 0, motion_angle_deg: float = 90.0,
               noise: float = 0.0, seed: int = 0) -> Scene:
    """Draw a floor with one coloured line (or none, `line=False`) and optional degradations.

    gradient        illumination falls linearly by this fraction across the frame (0.4 = 40 % darker
                    at the far side), along `gradient_axis` "x" (left → right) or "y" (bottom → top)
    motion_blur     length in pixels of a linear motion-blur kernel (0 = none) along
                    `motion_angle_deg` (90 = vertical, the blur of driving forward)
    noise           standard deviation of additive Gaussian sensor noise, in grey levels
    dashes          (top, bottom) row spans, inclusive, where the tape is drawn (None = everywhere
                    between y_top and y_bottom)
    """
    frame = np.empty((height, width, 3), np.uint8)
    frame[:] = np.asarray(floor, np.uint8)
    mask = np.zeros((height, width), np.uint8)
    centre = np.full(height, np.nan)
    if line:
        y_bottom = height - 1 if y_bottom is None else y_bottom
        rows = np.arange(height)
        u = (height - 1) - rows
        centre_all = width / 2 + offset + math.tan(math.radians(angle_deg)) * u + curvature * u * u
        top_w = line_width if top_width is None else top_width
        widths = top_w + (line_width - top_w) * rows / max(1, height - 1)
        on = (rows >= y_top) & (rows <= y_bottom)
        if dashes is not None:
            drawn = np.zeros(height, bool)
            for top, bottom in dashes:
                drawn[max(0, top):bottom + 1] = True
            on &= drawn
        cols = np.arange(width)[None, :] + 0.5         # pixel centres
        left = (centre_all - widths / 2)[:, None]
        right = (centre_all + widths / 2)[:, None]
        mask[(cols >= left) & (cols < right) & on[:, None]] = 255
        centre[on] = centre_all[on]
        frame[mask > 0] = bgr(color)
    for d in distractors:
        c = tuple(int(round(v)) for v in d["center"])
        colour = bgr(d.get("color", "yellow"))
        if d["kind"] == "rect":
            w, h = d["size"]
            p0 = (int(round(c[0] - w / 2)), int(round(c[1] - h / 2)))
            p1 = (p0[0] + int(w) - 1, p0[1] + int(h) - 1)
            cv2.rectangle(frame, p0, p1, colour, cv2.FILLED)
        elif d["kind"] == "circle":
            cv2.circle(frame, c, int(round(d["radius"])), colour, cv2.FILLED)
        else:
            raise ValueError(f"unknown distractor kind {d['kind']!r}")
    if gradient:
        n = width if gradient_axis == "x" else height
        ramp = 1.0 - gradient * np.linspace(0.0, 1.0, n)
        gain = ramp[None, :, None] if gradient_axis == "x" else ramp[::-1][:, None, None]
        frame = np.clip(frame * gain, 0, 255).astype(np.uint8)
    if motion_blur and motion_blur > 1:
        kernel = motion_kernel(motion_blur, motion_angle_deg)
        frame = cv2.filter2D(frame, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        # The truth of a blurred line: where it still covers at least half of a pixel.
        smeared = cv2.filter2D(mask, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        mask = np.where(smeared >= 128, 255, 0).astype(np.uint8)
    if noise:
        rng = np.random.default_rng(seed)
        frame = np.clip(frame + rng.normal(0.0, noise, frame.shape), 0, 255).astype(np.uint8)
    return Scene(frame=np.ascontiguousarray(frame), mask=mask, centre_x=centre)


def dash_spans(dash: float, gap: float, *, height: int = 480, shrink: float = 0.75,
               phase: float = 0.0) -> list[tuple[int, int]]:
    """Row spans (top, bottom) of a dashed tape seen in perspective, bottom dash first.

    The bottom dash is `dash` rows long and starts `phase` rows above the bottom row, followed by
    a `gap`-row gap; each further dash and gap is `shrink` times the one below it, as far tape looks
    shorter.
    """
    spans, bottom, scale = [], int(round((height - 1) - phase)), 1.0
    while bottom >= 0 and scale * dash >= 1:
        top = bottom - int(round(scale * dash)) + 1
        spans.append((max(0, top), int(bottom)))
        bottom = top - 1 - int(round(scale * gap))
        scale *= shrink
    return spans


def motion_kernel(length: int, angle_deg: float) -> np.ndarray:
    """A normalised linear blur kernel `length` pixels long at `angle_deg` (0 = horizontal)."""
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2
    dx, dy = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    p0 = (int(round(c - dx * c)), int(round(c - dy * c)))
    p1 = (int(round(c + dx * c)), int(round(c + dy * c)))
    cv2.line(k, p0, p1, 1.0, 1)
    return k / k.sum()


def floor_to_pixel(points_m: np.ndarray, *, height_m: float, pitch_deg: float, hfov_deg: float,
                   width: int = 640, image_height: int = 480) -> np.ndarray:
    """Project floor points (x right, y forward from below the lens, metres) to pixels (pinhole)."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    p = math.radians(pitch_deg)
    pts = np.asarray(points_m, float).reshape(-1, 2)
    x, y = pts[:, 0], pts[:, 1]
    # camera frame: z along the optical axis (pitched down), v down in the image
    z = y * math.cos(p) + height_m * math.sin(p)
    v = -y * math.sin(p) + height_m * math.cos(p)
    return np.stack([width / 2 + f * x / z, image_height / 2 + f * v / z], axis=1)


def pixel_to_floor_y(row: float, *, height_m: float, pitch_deg: float, hfov_deg: float,
                     width: int = 640, image_height: int = 480) -> float:
    """Forward floor distance (metres) seen at image row `row` on the centre column."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    below = math.radians(pitch_deg) + math.atan((row - image_height / 2) / f)
    return height_m / math.tan(below)


TAPE_REGION = (235, 200, 20, 100)   # x, y, w, h well inside the tape of tape_frame()


def tape_frame(bgr_tape: Sequence[float], gain: float = 1.0, gradient: float = 0.0,
               seed: int = 0) -> np.ndarray:
    """A 640x480 grey, textured floor with a tape band; lighting gain and a left-right gradient."""
    rng = np.random.default_rng(seed)
    img = np.full((480, 640, 3), 120, np.float32) + rng.normal(0, 8, (480, 640, 1))
    pts = np.array([[260, 479], [250, 300], [230, 100], [225, 0]], np.int32)
    cv2.polylines(img, [pts], False, [float(c) for c in bgr_tape], thickness=60)
    img += rng.normal(0, 4, img.shape)
    ramp = 1.0 + gradient * (np.linspace(-1, 1, 640)[None, :, None])
    return np.clip(img * gain * ramp, 0, 255).astype(np.uint8)


def tape_hsv(frames: Sequence[np.ndarray]) -> np.ndarray:
    """The HSV pixels (N x 3) inside TAPE_REGION of every frame, stacked."""
    x, y, w, h = TAPE_REGION
    return np.concatenate([cv2.cvtColor(f, cv2.COLOR_BGR2HSV)[y:y + h, x:x + w].reshape(-1, 3)
                           for f in frames])


def i420_planes(frame: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`frame` (BGR) scaled to size (w, h) as YUV420 planes Y, U, V (uint8) in full-range BT.601,
    JPEG's and the Pi ISP's sYCC: chroma the mean of each 2×2 block."""
    w, h = size
    small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    b, g, r = small[..., 0], small[..., 1], small[..., 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    u = 128 + 0.564 * (b - y)
    v = 128 + 0.713 * (r - y)
    sub = lambda c: c.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))   # noqa: E731
    q = lambda c: np.clip(np.round(c), 0, 255).astype(np.uint8)         # noqa: E731
    return q(y), q(sub(u)), q(sub(v))


def write_frames(tmp: Path, name: str, frames: Sequence[np.ndarray]) -> Path:
    """Write frames as tmp/name/000.png, 001.png, ...; return the new directory."""
    d = tmp / name
    d.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(d / f"{i:03d}.png"), f)
    return d


def make_frames(d: Path, pattern: str, w: int = 640, h: int = 480) -> Path:
    """A replay folder: one image per character, 'L' = a line, '.' = bare floor."""
    d.mkdir(parents=True, exist_ok=True)
    for i, c in enumerate(pattern):
        scene = line_frame(w, h, offset=20.0 * ((i % 7) - 3)) if c == "L" else \
            line_frame(w, h, line=False)
        cv2.imwrite(str(d / f"{i:05d}.png"), scene.frame)
    return d
