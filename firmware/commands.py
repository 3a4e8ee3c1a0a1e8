"""The one command interface: how anything that is not the control tick acts on the vehicle.

The ground-station link, the console, a push button and the signal handlers call these from their
own threads. Each call is a single store (or an append to a one-slot deque) that the loop's next
tick or link task consumes, so a caller never waits for the tick and the tick never waits for it.
What a caller needs to decide (is the vehicle READY?) it reads from the published snapshot.

    commands.arm() / disarm() / clear() / mode("follow" | "hold" | "manual")
    commands.manual(speed, steer, t_ns)      # MANUAL mode stick, −1..1, when it was received
    commands.retune(cfg)                     # a validated new configuration, live between ticks
    commands.stop()                          # end the run: zero speed and DISARM follow
"""
from __future__ import annotations

from collections import deque
from typing import Any, Callable

from firmware import vehicle_state as VS

# The modes as a person or a ground station names them (the MAVLink custom-mode names, docs/gcs.md)
# -> the state machine's; the console and the GCS link both use these.
OPERATOR_MODES = {"FOLLOW_LINE": "follow", "HOLD": "hold", "MANUAL": "manual"}
MODE_LABELS = {VS.MODES[mode]: name for name, mode in OPERATOR_MODES.items()}   # state machine mode -> name


class Commands:
    """Requests to the vehicle program; thread-safe, never blocking."""

    __slots__ = ("_sm", "_build", "_on_stop", "manual_input", "retunes")

    def __init__(self, sm, build_retune: Callable[[Any], tuple], on_stop: Callable[[], None]) -> None:
        self._sm = sm                       # firmware.vehicle_state.VehicleStateMachine
        self._build = build_retune          # cfg -> (cfg, detector, controller), warmed up
        self._on_stop = on_stop
        # MANUAL mode's stick: (speed, steer in −1..1, monotonic ns received), stored whole and
        # read whole by the tick
        self.manual_input = (0.0, 0.0, 0)
        self.retunes: deque = deque(maxlen=1)   # the newest retune wins; append/popleft are atomic

    def arm(self) -> None:
        self._sm.request_arm()

    def disarm(self) -> None:
        self._sm.request_disarm()

    def clear(self) -> None:
        """Clear latched MCU faults (CLEAR_FAULTS) once their cause is gone."""
        self._sm.request_clear()

    def mode(self, mode: str) -> None:
        """`follow`, `hold` or `manual`; ValueError naming the modes for anything else."""
        self._sm.request_mode(mode)

    def manual(self, speed: float, steer: float, t_ns: int) -> None:
        """The stick, used in MANUAL mode (one attribute store)."""
        self.manual_input = (speed, steer, t_ns)

    def retune(self, cfg) -> None:
        """Adopt a validated configuration: the new detector and controller are built and warmed
        up here, in the caller's thread; the loop's link task swaps them in and sends the MCU the
        [drive] values that changed."""
        self.retunes.append(self._build(cfg))

    def stop(self) -> None:
        self._on_stop()
