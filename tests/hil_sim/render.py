"""Camera renderer: the 640x480 view of the course from a vehicle pose, through `firmware.camera_model`.

The floor (texture, lighting gradient, shadows, tape wear) is baked once into a 1 cm world texture
and warped per frame with the camera's floor homography. The tape and the distractors are drawn
per frame straight into image space: the tape's edges, sampled every 5 mm along the centreline,
are projected through the same homography and filled as polygons (a homography maps lines to
lines, so the tape's edges are exact at any distance, with no texture resolution limit).
Then sensor exposure and noise. All frame buffers are preallocated.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from firmware.camera_model import PIXEL_CENTRE, CameraModel
from firmware.config import CameraConfig
from tests.hil_sim.course import TAPE_BGR, Course

FLOOR_PX_M = 0.01           # world texture resolution for the floor (its pattern is smooth at this scale)
CHUNK_PTS = 40              # centreline samples per culling chunk (0.2 m)
MIN_DEPTH_M = 0.03          # tape closer than this to the lens plane is not drawn (it is out of view anyway)
SHADE_ONE = 128.0           # texture channel value meaning "x1.0" (pattern and wear)
LIGHT_ONE = 100.0           # light channel value meaning "x1.0" (room for up to x2.55)
WALL_BGR = (90.0, 90.0, 90.0)
# OpenCV puts pixel (i, j)'s centre at (i, j); the camera model at (i + 0.5, j + 0.5).
# Half-resolution image coordinates (OpenCV centres) from full-resolution ones.
_HALF_FROM_FULL = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25], [0.0, 0.0, 1.0]])
_OPENCV_FROM_MODEL = np.array([[1.0, 0.0, -PIXEL_CENTRE], [0.0, 1.0, -PIXEL_CENTRE], [0.0, 0.0, 1.0]])


SHADOW_SIGMAS = 7.0         # a shadow's exp(-r^2 / 2 sigma^2) * depth < 2^-26 beyond this many sigmas


def _clip_(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """np.clip in place (a big float array)."""
    np.maximum(a, lo, out=a)
    np.minimum(a, hi, out=a)
    return a


class Renderer:
    """Renders frames of one course for one camera; `render()` returns its own preallocated buffer."""

    def __init__(self, course: Course, cam: CameraConfig, noise_sigma: float = 2.5, seed: int | None = None):
        self.course = course
        self.model = CameraModel(cam)
        self.w, self.h = cam.width, cam.height
        self.noise_sigma = noise_sigma
        self.rng = np.random.default_rng(course.seed if seed is None else seed)
        self._bake_floor()
        self._prepare_tape()
        h, w = self.h, self.w
        self.floor_half = np.zeros((h // 2, w // 2, 3), np.uint8)
        self.aux_half = np.zeros((h // 2, w // 2, 2), np.uint8)
        self.aux_view = np.zeros((h, w, 2), np.uint8)
        self.light = np.zeros((h, w), np.uint8)
        self.wear = np.zeros((h, w), np.uint8)
        self.light3 = np.zeros((h, w, 3), np.uint8)
        self.mask = np.zeros((h, w), np.uint8)
        self.dmask = np.zeros((h, w), np.uint8)
        self.w_tape = np.zeros((h, w), np.float32)
        self.w_floor = np.zeros((h, w), np.float32)
        self.tape_img = np.zeros((h, w, 3), np.uint8)
        self.frame = np.zeros((h, w, 3), np.uint8)
        self.line_fill = np.empty((h, w, 3), np.uint8)
        self.line_fill[:] = course.line_bgr
        self.color_fill = {}
        for name in sorted(set(self.distractor_colors) | {t[0] for t in self.branch_tapes}):
            img = np.empty((h, w, 3), np.uint8)
            img[:] = TAPE_BGR[name]
            self.color_fill[name] = img
        # Sensor noise: a bank of rows split into its positive and negative parts (saturating adds).
        noise = self.rng.standard_normal((h + 97, w, 3)) * noise_sigma
        self.noise_pos = np.clip(np.round(noise), 0, 255).astype(np.uint8)
        self.noise_neg = np.clip(np.round(-noise), 0, 255).astype(np.uint8)
        self.sky_rows = int(min(h, max(0, math.ceil(self.model.horizon_v + 1.0))))

    # ---- one-time preparation ------------------------------------------------------------------

    def _bake_floor(self) -> None:
        c = self.course
        x0, y0, x1, y1 = c.bounds(margin_m=2.0)
        px = FLOOR_PX_M
        cols, rows = int(math.ceil((x1 - x0) / px)) + 1, int(math.ceil((y1 - y0) / px)) + 1
        self.tex_origin = (x0, y1)
        rng = np.random.default_rng(c.seed + 1)
        xs = x0 + np.arange(cols, dtype=np.float32) * px
        ys = y1 - np.arange(rows, dtype=np.float32) * px
        if c.floor_texture == "plain":
            pattern = np.zeros((rows, cols), np.float32)
        elif c.floor_texture == "noise":
            pattern = rng.standard_normal((rows, cols)).astype(np.float32)
            sigma = max(0.5, c.texture_scale_m / px / 3.0)
            pattern = cv2.GaussianBlur(pattern, (0, 0), sigma)
            pattern /= max(1e-6, float(pattern.std()))
            pattern += 0.4 * rng.standard_normal((rows, cols)).astype(np.float32)
        elif c.floor_texture == "tiles":
            gx = np.abs(((xs / c.texture_scale_m) + 0.5) % 1.0 - 0.5) * c.texture_scale_m < 0.004
            gy = np.abs(((ys / c.texture_scale_m) + 0.5) % 1.0 - 0.5) * c.texture_scale_m < 0.004
            pattern = -3.0 * (gx[None, :] | gy[:, None]).astype(np.float32)
            pattern += 0.3 * rng.standard_normal((rows, cols)).astype(np.float32)
        else:  # wood: stripes along x with grain noise
            stripe = np.sin(ys * (2 * math.pi / c.texture_scale_m))[:, None].astype(np.float32)
            pattern = np.repeat(stripe, cols, axis=1) + 0.5 * cv2.GaussianBlur(
                rng.standard_normal((rows, cols)).astype(np.float32), (0, 0), 1.5)
        # In-place min/max where the arrays are big: the same values as np.clip, a fraction of its time
        # (every run bakes its floor).
        shade = SHADE_ONE * (1.0 + c.texture_contrast * pattern)
        _clip_(shade, 0, 255)
        light = np.full((rows, cols), c.brightness, np.float32)
        light += (xs - x0)[None, :] * c.gradient_per_m[0] + (ys - y0)[:, None] * c.gradient_per_m[1]
        for sh in c.shadows:
            # Beyond SHADOW_SIGMAS the factor rounds to exactly 1.0 in float32: only the window is dimmed.
            sigma = sh.radius_m / 2.0
            cs = slice(*np.searchsorted(xs, (sh.x - SHADOW_SIGMAS * sigma, sh.x + SHADOW_SIGMAS * sigma)))
            rs = slice(*np.searchsorted(-ys, (-sh.y - SHADOW_SIGMAS * sigma, -sh.y + SHADOW_SIGMAS * sigma)))
            d2 = (xs[None, cs] - sh.x) ** 2 + (ys[rs, None] - sh.y) ** 2
            light[rs, cs] *= 1.0 - sh.depth * np.exp(-d2 / (2 * sigma ** 2))
        light *= LIGHT_ONE
        _clip_(light, 1, 255)
        wear = np.full((rows, cols), 255, np.float32)
        if c.wear > 0:
            worn = cv2.GaussianBlur(rng.standard_normal((rows, cols)).astype(np.float32), (0, 0), 0.8)
            cut = np.quantile(worn, 1.0 - c.wear)
            wear[worn > cut] = 40.0
        lit = (shade / SHADE_ONE * light / LIGHT_ONE)[:, :, None] * np.array(c.floor_bgr, np.float32)
        self.floor_tex = _clip_(lit, 0, 255).astype(np.uint8)               # the lit floor, BGR
        self.aux_tex = np.dstack([light, wear]).astype(np.uint8)            # light (for the tape), wear
        self.T_world_from_tex = np.array([[px, 0.0, x0], [0.0, -px, y1], [0.0, 0.0, 1.0]])

    def _prepare_tape(self) -> None:
        c = self.course
        n = np.column_stack([-np.sin(c.heading), np.cos(c.heading)]) * (c.line_width_m / 2.0)
        self.left = c.xy + n
        self.right = c.xy - n
        self.tape_on = c.tape_mask()
        starts = np.arange(0, len(c.s), CHUNK_PTS)
        self.chunk_start = starts
        centres = np.array([c.xy[i:i + CHUNK_PTS + 1].mean(axis=0) for i in starts])
        self.chunk_centre = centres
        # Station markers (tests/hil_sim/branches.py) are drawn like distractors, after the tapes.
        from tests.hil_sim.branches import Lines, marker_rects
        rects = [(d.x, d.y, d.length_m, d.width_m, d.angle_deg, d.color) for d in c.distractors]
        rects += marker_rects(c)
        self.distractor_colors = sorted({r[5] for r in rects})
        self.distractor_polys = []
        for x, y, length, width, angle, color in rects:
            a = math.radians(angle)
            ux, uy = math.cos(a) * length / 2, math.sin(a) * length / 2
            vx, vy = -math.sin(a) * width / 2, math.cos(a) * width / 2
            corners = np.array([[x + ux + vx, y + uy + vy], [x - ux + vx, y - uy + vy],
                                [x - ux - vx, y - uy - vy], [x + ux - vx, y + uy - vy]])
            # Subdivide the edges so the depth clip below keeps a partly visible patch.
            dense = np.vstack([np.linspace(corners[k], corners[(k + 1) % 4], 20, endpoint=False) for k in range(4)])
            self.distractor_polys.append((color, dense))
        # Branch tapes: (colour, left edge, right edge, chunk starts, chunk centres), drawn after the line.
        self.branch_tapes = []
        for b in c.branches:
            line = Lines(c).lines[b.name]
            nb = np.column_stack([-np.sin(line["heading"]), np.cos(line["heading"])]) * (c.line_width_m / 2.0)
            st = np.arange(0, len(line["s"]), CHUNK_PTS)
            cen = np.array([line["xy"][i:i + CHUNK_PTS + 1].mean(axis=0) for i in st])
            self.branch_tapes.append((b.color, line["xy"] + nb, line["xy"] - nb, st, cen))

    # ---- per frame -----------------------------------------------------------------------------

    def img_from_world(self, x: float, y: float, heading: float) -> np.ndarray:
        """Homography: world floor point -> image pixel, for the vehicle at pose (x, y, heading)."""
        c, s = math.cos(heading), math.sin(heading)
        veh_from_world = np.array([[c, s, -(c * x + s * y)], [-s, c, s * x - c * y], [0.0, 0.0, 1.0]])
        return _OPENCV_FROM_MODEL @ self.model.H_img_from_ground @ veh_from_world

    def _project(self, H: np.ndarray, pts: np.ndarray) -> np.ndarray:
        p = pts @ H[:, :2].T + H[:, 2]
        return p[:, :2] / p[:, 2:3]

    def _fill_runs(self, mask: np.ndarray, H: np.ndarray, left: np.ndarray, right: np.ndarray,
                   ok: np.ndarray) -> None:
        """Fill the tape strip between the edge polylines wherever `ok` holds (runs of samples)."""
        if ok.sum() < 2:
            return
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a < 2:
                continue
            pl, pr = self._project(H, left[a:b]), self._project(H, right[a:b])
            poly = np.vstack([pl, pr[::-1]])
            poly = np.clip(poly, -1e5, 1e5)
            cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)

    def _blend(self, fill: np.ndarray, mask: np.ndarray, wear: np.ndarray | None) -> None:
        """frame = tape * w + frame * (1 - w), w = coverage (x wear); the tape lit by the local light.
        Only over the bounding box of the mask (views of the array, no copies)."""
        x, y, w, h = cv2.boundingRect(mask)
        if w == 0 or h == 0:
            return
        rows, cols = slice(y, y + h), slice(x, x + w)
        tape, frame = self.tape_img[rows, cols], self.frame[rows, cols]
        wt, wf = self.w_tape[rows, cols], self.w_floor[rows, cols]
        light3 = self.light3[rows, cols]
        cv2.cvtColor(self.light[rows, cols], cv2.COLOR_GRAY2BGR, dst=light3)
        cv2.multiply(fill[rows, cols], light3, dst=tape, scale=1.0 / LIGHT_ONE)
        if wear is not None:
            cv2.multiply(mask[rows, cols], wear[rows, cols], dst=wt, scale=1.0 / (255.0 * 255.0), dtype=cv2.CV_32F)
        else:
            cv2.multiply(mask[rows, cols], 1.0, dst=wt, scale=1.0 / 255.0, dtype=cv2.CV_32F)
        cv2.subtract(1.0, wt, dst=wf)
        cv2.blendLinear(tape, frame, wt, wf, dst=frame)

    def render(self, x: float, y: float, heading: float, exposure: float = 1.0,
               black: bool = False) -> np.ndarray:
        """The camera frame (BGR uint8) for the vehicle reference point at (x, y) facing `heading`."""
        if black:
            self.frame[:] = 0
            return self.frame
        H = self.img_from_world(x, y, heading)
        # The floor is smooth at its 1 cm texel: warp it at half resolution and scale up (4x fewer
        # texture lookups); the tape's edges are drawn at full resolution below.
        Ht = _HALF_FROM_FULL @ H @ self.T_world_from_tex
        half = (self.w // 2, self.h // 2)
        cv2.warpPerspective(self.floor_tex, Ht, half, dst=self.floor_half,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cv2.warpPerspective(self.aux_tex, Ht, half, dst=self.aux_half,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = self.frame                 # the floor, then the tapes over it
        cv2.resize(self.floor_half, (self.w, self.h), dst=img, interpolation=cv2.INTER_LINEAR)
        cv2.resize(self.aux_half, (self.w, self.h), dst=self.aux_view, interpolation=cv2.INTER_LINEAR)
        cv2.split(self.aux_view, [self.light, self.wear])
        # Cull: only chunks near the camera's field of view can appear.
        m = self.model
        ch, sh = math.cos(heading), math.sin(heading)
        vx, vy = x + ch * (m.forward_m + 0.6), y + sh * (m.forward_m + 0.6)
        d2 = (self.chunk_centre[:, 0] - vx) ** 2 + (self.chunk_centre[:, 1] - vy) ** 2
        self.mask[:] = 0
        c = self.course
        for k in np.flatnonzero(d2 < 1.5 ** 2):
            a = self.chunk_start[k]
            b = min(len(c.s), a + CHUNK_PTS + 1)
            L, R = self.left[a:b], self.right[a:b]
            depth_l = m.depth(ch * (L[:, 0] - x) + sh * (L[:, 1] - y), 0.0)
            depth_r = m.depth(ch * (R[:, 0] - x) + sh * (R[:, 1] - y), 0.0)
            ok = self.tape_on[a:b] & (depth_l > MIN_DEPTH_M) & (depth_r > MIN_DEPTH_M)
            self._fill_runs(self.mask, H, L, R, ok)
        # The tape's colour under the local light; then blend it over the floor by coverage x wear.
        self._blend(self.line_fill, self.mask, self.wear)
        for color, L0, R0, starts, centres in self.branch_tapes:
            d2 = (centres[:, 0] - vx) ** 2 + (centres[:, 1] - vy) ** 2
            near = np.flatnonzero(d2 < 1.5 ** 2)
            if not len(near):
                continue
            self.mask[:] = 0
            for k in near:
                a = starts[k]
                b = min(len(L0), a + CHUNK_PTS + 1)
                L, R = L0[a:b], R0[a:b]
                depth_l = m.depth(ch * (L[:, 0] - x) + sh * (L[:, 1] - y), 0.0)
                depth_r = m.depth(ch * (R[:, 0] - x) + sh * (R[:, 1] - y), 0.0)
                self._fill_runs(self.mask, H, L, R, (depth_l > MIN_DEPTH_M) & (depth_r > MIN_DEPTH_M))
            self._blend(self.color_fill[color], self.mask, self.wear)
        for color in self.distractor_colors:
            dm = self.dmask
            dm[:] = 0
            drawn = False
            for col, poly in self.distractor_polys:
                if col != color:
                    continue
                dx, dy = poly[:, 0] - x, poly[:, 1] - y
                if np.hypot(dx, dy).min() > 2.0:
                    continue
                if (m.depth(ch * dx + sh * dy, 0.0) <= MIN_DEPTH_M).any():
                    continue    # partly behind the lens plane: out of view for any usable pitch
                cv2.fillPoly(dm, [np.round(np.clip(self._project(H, poly), -1e5, 1e5) * 16).astype(np.int32)],
                             255, cv2.LINE_AA, shift=4)
                drawn = True
            if drawn:
                self._blend(self.color_fill[color], dm, None)
        if exposure != 1.0:
            cv2.convertScaleAbs(img, dst=img, alpha=exposure)
        if self.noise_sigma > 0:
            r = int(self.rng.integers(0, self.noise_pos.shape[0] - self.h))
            cv2.add(img, self.noise_pos[r:r + self.h], dst=img)
            cv2.subtract(img, self.noise_neg[r:r + self.h], dst=img)
        if self.sky_rows > 0:
            img[:self.sky_rows] = WALL_BGR
        return self.frame
