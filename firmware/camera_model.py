"""Pinhole camera over a flat floor: image pixels <-> floor points in the vehicle frame.

The vehicle frame has its origin on the floor under the reference point (axle centre), x forward,
y left, z up. The camera sits `mount_forward_m` ahead of it, `mount_height_m` above the floor,
looking forward and pitched down by `mount_pitch_deg`; square pixels, principal point at the image
centre, focal length from the horizontal field of view. The floor is a plane, so image <-> floor is a
homography: the simulator renders with it and the `ains` controller projects detections with it.
"""
from __future__ import annotations

import math

import numpy as np

from firmware.config import CameraConfig

# Pixel (i, j) covers [i, i+1) x [j, j+1) in the model's image coordinates, so a centroid computed
# from pixel indices (as vision reports it) sits PIXEL_CENTRE before the model's coordinate.
PIXEL_CENTRE = 0.5


class CameraModel:
    """The camera's geometry; the `*_into` methods write into caller-owned arrays (no allocation)."""
    __slots__ = ("width", "height", "f", "cx", "cy", "height_m", "forward_m", "pitch",
                 "K", "R", "H_img_from_ground", "H_ground_from_img", "horizon_v",
                 "_h00", "_h01", "_h02", "_h10", "_h11", "_h12", "_h20", "_h21", "_h22")

    def __init__(self, cam: CameraConfig) -> None:
        self.width, self.height = cam.width, cam.height
        self.f = (cam.width / 2.0) / math.tan(math.radians(cam.hfov_deg) / 2.0)
        self.cx, self.cy = cam.width / 2.0, cam.height / 2.0
        self.height_m, self.forward_m = cam.mount_height_m, cam.mount_forward_m
        self.pitch = math.radians(cam.mount_pitch_deg)
        sp, cp = math.sin(self.pitch), math.cos(self.pitch)
        self.K = np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])
        # Rows: the camera's x (image right), y (image down) and z (optical axis) in the vehicle frame.
        self.R = np.array([[0.0, -1.0, 0.0], [-sp, 0.0, -cp], [cp, 0.0, -sp]])
        # Floor point (x, y, 0) -> camera: R @ ((x, y, 0) - C) with C = (forward, 0, height).
        plane = np.array([[1.0, 0.0, -self.forward_m], [0.0, 1.0, 0.0], [0.0, 0.0, -self.height_m]])
        self.H_img_from_ground = self.K @ self.R @ plane
        self.H_ground_from_img = np.linalg.inv(self.H_img_from_ground)
        # Rows above this one see no floor (rays at or above the horizon).
        self.horizon_v = self.cy - self.f * math.tan(self.pitch)
        g = self.H_ground_from_img
        (self._h00, self._h01, self._h02), (self._h10, self._h11, self._h12), \
            (self._h20, self._h21, self._h22) = (tuple(float(v) for v in row) for row in g)

    def pixel_to_ground(self, u: float, v: float) -> tuple[float, float]:
        """Floor point (x forward, y left, metres) seen at pixel (u, v); NaNs above the horizon."""
        w = self._h20 * u + self._h21 * v + self._h22
        if w <= 1e-12:   # the ray never meets the floor in front of the camera
            return math.nan, math.nan
        return (self._h00 * u + self._h01 * v + self._h02) / w, (self._h10 * u + self._h11 * v + self._h12) / w

    def pixels_to_ground_into(self, uv: np.ndarray, out: np.ndarray) -> int:
        """Project each (u, v) row of `uv` (pixel-index coordinates, as vision reports centroids) into
        `out` (same shape); NaN rows stay NaN. Returns the count
        of valid points. A scalar loop: for the handful of band centroids a tick has it allocates nothing."""
        valid = 0
        for i in range(uv.shape[0]):
            u = uv[i, 0]
            v = uv[i, 1]
            if u != u or v != v:
                out[i, 0] = math.nan
                out[i, 1] = math.nan
                continue
            x, y = self.pixel_to_ground(u + PIXEL_CENTRE, v + PIXEL_CENTRE)
            out[i, 0] = x
            out[i, 1] = y
            if x == x:
                valid += 1
        return valid

    def ground_to_pixel(self, x: float, y: float) -> tuple[float, float]:
        """Pixel (u, v) where the floor point (x, y) appears (may lie outside the frame)."""
        h = self.H_img_from_ground
        w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
        return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w

    def depth(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance of floor points along the optical axis (<= 0: behind the camera)."""
        sp, cp = math.sin(self.pitch), math.cos(self.pitch)
        return cp * (x - self.forward_m) + sp * self.height_m + 0.0 * y
