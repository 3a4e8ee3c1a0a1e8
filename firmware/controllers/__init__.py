"""Steering laws: a detection (and the frame) in, a speed and a path curvature out.

    ctl = make_controller(cfg)             # by `[loop] controller`, imported on demand
    ctl.update(det, frame_bgr, t_ns)       # every new frame, allocation-free
    ctl.speed_m_s, ctl.curvature_1pm       # the outputs; curvature positive = left turn

Conventions: vision's `angle_deg` / `steering` are positive when the line is to the RIGHT; our
curvature is positive for a LEFT turn (the MCU protocol's convention), so a controller flips the sign.
A controller keeps its last outputs when `det.found` is false: the line-lost policy (reduced speed,
timeout, stop) belongs to the vehicle state machine, not to the steering law.

A controller module `firmware/controllers/<name>.py` defines `CONTROLLER = <its Controller subclass>`
(or exactly one Controller subclass).
"""
from __future__ import annotations

import importlib

import numpy as np

from firmware.config import Config


class ControllerError(ValueError):
    """`[loop] controller` names no controller module, or the module defines none."""


class Controller:
    """Base steering law. Subclasses set `speed_m_s` and `curvature_1pm` in `update()`."""

    __slots__ = ("cfg", "speed_m_s", "curvature_1pm")
    name = "base"
    uses_frame = False      # reads the frame's pixels (a camera sending its own bytes then costs
                            # a full decode per frame in the tick)

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.speed_m_s = 0.0
        self.curvature_1pm = 0.0

    def reset(self) -> None:
        """Forget history (called when the vehicle arms); outputs back to zero."""
        self.speed_m_s = 0.0
        self.curvature_1pm = 0.0

    def update(self, det, frame_bgr: np.ndarray, t_ns: int) -> None:
        """Compute the outputs from one detection; must not allocate."""
        raise NotImplementedError


def controller_class(name: str) -> type[Controller]:
    """The Controller subclass of module firmware.controllers.<name>."""
    if not name.isidentifier():
        raise ControllerError(f"[loop] controller: {name!r} is not a controller name")
    module_name = f"{__name__}.{name}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise ControllerError(f"[loop] controller: no controller named {name!r} "
                                  f"(no firmware/controllers/{name}.py)") from None
        raise
    cls = getattr(module, "CONTROLLER", None)
    if cls is None:
        found = [v for v in vars(module).values() if isinstance(v, type)
                 and issubclass(v, Controller) and v is not Controller and v.__module__ == module_name]
        if len(found) != 1:
            raise ControllerError(f"[loop] controller: firmware/controllers/{name}.py defines "
                                  f"{len(found)} Controller subclasses and no CONTROLLER")
        cls = found[0]
    return cls


def make_controller(cfg: Config, name: str | None = None) -> Controller:
    """Build the controller named by `[loop] controller` (or `name`)."""
    return controller_class(name or cfg.loop.controller)(cfg)
