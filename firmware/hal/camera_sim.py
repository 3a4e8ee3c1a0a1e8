"""`sim` camera backend: frames published by the HIL simulator in a shared-memory block.

`[camera] device` is the block's path (e.g. /dev/shm/ains-sim-1234). The frame size must match
`[camera] width/height`. In lockstep (`[loop] clock = "sim"`) the loop waits on the simulator's ticks
through `wait_frame`; frames are taken by sequence number, never twice.
"""
from __future__ import annotations

import numpy as np

from firmware.hal.camera import Camera, CameraError
from firmware.hal.sim_shm import SimBridge, SimBridgeError


class SimCamera(Camera):
    backend = "sim"

    def __init__(self, cfg, now_ns, bridge: SimBridge | None = None) -> None:
        super().__init__(cfg, now_ns)
        self.bridge = bridge
        self._own_bridge = bridge is None

    def _open(self) -> None:
        if self.bridge is None:
            try:
                self.bridge = SimBridge.attach(self.device, self.cfg.open_timeout_s)
            except SimBridgeError as exc:
                raise CameraError(f"{self.label}: cannot open: {exc}") from exc
            self._own_bridge = True
        b = self.bridge
        if (b.width, b.height) != (self.width, self.height):
            raise CameraError(f"{self.label}: the simulator publishes {b.width}x{b.height} frames, "
                              f"[camera] asks for {self.width}x{self.height}")

    def _grab(self, frame: np.ndarray) -> int:
        return self.bridge.read_frame_into(frame)

    def _ready(self) -> bool:
        return self.bridge.frame_seq() != self.bridge._last_frame

    def wait_tick(self, timeout_s: float) -> int:
        """Lockstep: the next simulator tick's seq (0 on timeout); SimBridgeError if it died."""
        return self.bridge.wait_tick(timeout_s)

    def _close(self) -> None:
        if self._own_bridge and self.bridge is not None:
            self.bridge.close()
            self.bridge = None
