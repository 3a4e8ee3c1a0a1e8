"""HSV statistics of sample path pixels → a colour range (the paper's Figs. 4 and 5).

Used by tools/calibrate.py (ranges from sample frames) and the browser console's "sample the tape"
tool (firmware/console/tune.py), so both compute a range the same way.

Hue is an angle (OpenCV: 0–179 for 0–360°), so its mean and spread are circular statistics: a red
sample straddling 0 has a mean near 0, not near 90, and its range wraps (h[0] > h[1]).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HUE_PERIOD = 180  # OpenCV hue units per turn
EPS = 1e-6        # keeps float noise from widening a bound by one unit


@dataclass(frozen=True)
class ChannelStats:
    mean: float
    std: float
    lo: int
    hi: int


@dataclass(frozen=True)
class HsvRange:
    h: ChannelStats
    s: ChannelStats
    v: ChannelStats
    k: float
    pixels: int

    def as_profile(self) -> dict[str, list[int]]:
        return {"h": [self.h.lo, self.h.hi], "s": [self.s.lo, self.s.hi], "v": [self.v.lo, self.v.hi]}


def circular_hue(h: np.ndarray, k: float) -> ChannelStats:
    """Circular mean and standard deviation of hue values; bounds mean ± k·σ, wrapped into 0..179."""
    theta = h.astype(np.float64) * (2 * math.pi / HUE_PERIOD)
    c, s = float(np.cos(theta).mean()), float(np.sin(theta).mean())
    r = min(max(math.hypot(c, s), 1e-12), 1.0)
    mean = (math.atan2(s, c) * HUE_PERIOD / (2 * math.pi)) % HUE_PERIOD
    std = math.sqrt(max(-2.0 * math.log(r), 0.0)) * HUE_PERIOD / (2 * math.pi)
    half = k * std
    if 2 * half >= HUE_PERIOD - 1:  # the bounds would meet round the circle: every hue
        return ChannelStats(mean, std, 0, HUE_PERIOD - 1)
    lo = int(math.floor(mean - half + EPS)) % HUE_PERIOD
    hi = int(math.ceil(mean + half - EPS)) % HUE_PERIOD
    return ChannelStats(mean, std, lo, hi)


def linear(x: np.ndarray, k: float, top: int = 255) -> ChannelStats:
    mean, std = float(x.mean()), float(x.std())
    lo = int(max(0, math.floor(mean - k * std)))
    hi = int(min(top, math.ceil(mean + k * std)))
    return ChannelStats(mean, std, lo, hi)


def fit_range(hsv_pixels: np.ndarray, k: float = 2.5, v_margin: float = 0.0) -> HsvRange:
    """Fit a range to an (N, 3) array of HSV pixels on OpenCV's scales.

    `v_margin` widens the V (brightness) bounds by that fraction of the mean V: lighting moves V far
    more than H or S, so a range fitted under one lamp needs the slack to hold under another.
    """
    if hsv_pixels.shape[0] == 0:
        raise ValueError("no sample pixels")
    v = linear(hsv_pixels[:, 2], k)
    if v_margin:   # rounded once, after the margin, so mean ± k·σ ± margin·mean is the bound
        pad = v_margin * v.mean
        v = ChannelStats(v.mean, v.std, int(max(0, math.floor(v.mean - k * v.std - pad))),
                         int(min(255, math.ceil(v.mean + k * v.std + pad))))
    return HsvRange(circular_hue(hsv_pixels[:, 0], k), linear(hsv_pixels[:, 1], k),
                    v, k, int(hsv_pixels.shape[0]))


def in_range(hsv_pixels: np.ndarray, rng: dict[str, list[int]]) -> np.ndarray:
    """Boolean membership of (N, 3) HSV pixels in a profile (hue wraps when h[0] > h[1])."""
    h, s, v = hsv_pixels[:, 0], hsv_pixels[:, 1], hsv_pixels[:, 2]
    h0, h1 = rng["h"]
    hue_ok = (h >= h0) & (h <= h1) if h0 <= h1 else (h >= h0) | (h <= h1)
    return hue_ok & (s >= rng["s"][0]) & (s <= rng["s"][1]) & (v >= rng["v"][0]) & (v <= rng["v"][1])


class SampleError(ValueError):
    """A sample that cannot give a colour range; the message is one line for the user."""


def check_coloured(sample: np.ndarray) -> None:
    """A sample of grey floor pixels gives a meaningless hue: refuse it clearly (SampleError)."""
    coloured = (sample[:, 1] >= 60) & (sample[:, 2] >= 40)
    if coloured.mean() < 0.5:
        raise SampleError(
            f"the region holds no coloured pixels ({100 * coloured.mean():.0f}% have saturation "
            ">= 60): put it on the tape, or use --auto")
