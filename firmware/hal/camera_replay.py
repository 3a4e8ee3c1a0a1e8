"""`replay` camera backend: a video file or a directory of images, played at a fixed rate.

`[camera] replay_path` names the file or folder; `replay_fps` (0 = the video's own rate, or
`[camera] fps` for images) paces it on the loop's clock; `replay_loop` starts again at the end,
otherwise the camera stops delivering (which the loop treats as camera loss). A folder's images
are decoded once at open into one preallocated block (sorted by name, resized to width × height),
so a grab is one copy. A video is decoded into a preallocated frame; a video of another size costs
one resize per frame.
"""
from __future__ import annotations

import os

import cv2
import numpy as np

from firmware.hal.camera import Camera, CameraError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")
MAX_PRELOAD_BYTES = 1 << 30


class ReplayCamera(Camera):
    backend = "replay"

    def __init__(self, cfg, now_ns) -> None:
        super().__init__(cfg, now_ns)
        self.device = cfg.replay_path or "(no replay_path)"
        self._views: list[np.ndarray] = []
        self._cap = None
        self._decoded: np.ndarray | None = None
        self._period_ns = 0
        self._t0 = 0
        self._index = -1            # the index of the last delivered frame (on the replay timeline)
        self._count = 0             # frames in the folder (0 for a video: unknown length)
        self.ended = False

    def _open(self) -> None:
        path = self.cfg.replay_path
        if not path:
            raise CameraError("camera replay: [camera] replay_path is empty")
        if os.path.isdir(path):
            self._open_folder(path)
            fps = self.cfg.replay_fps or float(self.cfg.fps)
        elif os.path.isfile(path):
            cap = cv2.VideoCapture(path)
            if not cap.isOpened():
                raise CameraError(f"{self.label}: cannot decode this video")
            self._cap = cap
            self._decoded = np.zeros((self.height, self.width, 3), np.uint8)
            fps = self.cfg.replay_fps or cap.get(cv2.CAP_PROP_FPS) or float(self.cfg.fps)
        else:
            raise CameraError(f"{self.label}: no such file or directory")
        self._period_ns = int(round(1e9 / fps))
        self._t0 = 0
        self._index = -1
        self.ended = False

    def _open_folder(self, path: str) -> None:
        names = sorted(n for n in os.listdir(path) if n.lower().endswith(IMAGE_EXTS))
        if not names:
            raise CameraError(f"{self.label}: no images ({', '.join(IMAGE_EXTS)}) in this directory")
        size = len(names) * self.width * self.height * 3
        if size > MAX_PRELOAD_BYTES:
            raise CameraError(f"{self.label}: {len(names)} images need {size >> 20} MiB preloaded; "
                              f"use a video file instead")
        block = np.empty((len(names), self.height, self.width, 3), np.uint8)
        for i, name in enumerate(names):
            img = cv2.imread(os.path.join(path, name), cv2.IMREAD_COLOR)
            if img is None:
                raise CameraError(f"{self.label}: cannot decode {name}")
            if img.shape[:2] != (self.height, self.width):
                img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
            block[i] = img
        self._views = [block[i] for i in range(len(names))]   # views made once: no per-grab object
        self._count = len(names)

    def _due(self) -> int:
        """The replay-timeline index of the frame due now (the first grab starts the timeline)."""
        now = self.now_ns()
        if self._t0 == 0:
            self._t0 = now
            return 0
        return (now - self._t0) // self._period_ns

    def _ready(self) -> bool:
        return not self.ended and (self._t0 == 0 or self._due() > self._index)

    def _grab(self, frame: np.ndarray) -> int:
        if self.ended:
            return 0
        due = self._due()
        if due <= self._index:
            return 0
        if self._cap is None:
            count = self._count
            if due >= count and not self.cfg.replay_loop:
                self.ended = True
                return 0
            np.copyto(frame, self._views[due % count])
        elif not self._read_video(frame, due - self._index):
            return 0
        self._index = due
        return self._t0 + due * self._period_ns

    def _read_video(self, frame: np.ndarray, advance: int) -> bool:
        cap = self._cap
        for _ in range(advance - 1):             # frames we are late for: skip without decoding
            cap.grab()
        ok, img = cap.read(self._decoded)
        if not ok:
            if not self.cfg.replay_loop:
                self.ended = True
                return False
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = cap.read(self._decoded)
            if not ok:
                raise CameraError(f"{self.label}: cannot read a frame after rewinding")
        if img.shape == frame.shape:
            np.copyto(frame, img)
        else:
            cv2.resize(img, (self.width, self.height), dst=frame, interpolation=cv2.INTER_AREA)
        return True

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self._views = []
