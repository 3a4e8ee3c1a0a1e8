"""The soak's faults: the five kinds in rotation, the switches the world and the link proxy read,
and each injected fault's record (when it began and ended, when the MCU's outputs reached zero,
when the vehicle drove again). Not a bench module (no measure()); bench/soak.py runs it.
"""
from __future__ import annotations

from dataclasses import dataclass

# What each kind does and for how long (s). gcs_loss outlasts `[gcs] timeout_s` (1.5 s) so the
# vehicle's GCS failsafe fires; mcu_restart keeps the MCU dead longer than `link_timeout_ms`.
KINDS = ("link_cut", "corrupt", "freeze", "gcs_loss", "mcu_restart")
DURATION_S = {"link_cut": 1.0, "corrupt": 2.0, "freeze": 0.5, "gcs_loss": 3.0, "mcu_restart": 1.0}
CORRUPT_RATE = 1e-2          # per byte, computer -> MCU, during the burst
RECOVER_TIMEOUT_S = 20.0     # a fault not followed by driving again within this is not recovered


class LiveFaults:
    """The interface of tests.hil_sim.faults.Faults that World and LinkProxy read, switched by the
    soak at wall-clock moments: the world's virtual time keeps running lap after lap, and a fault's
    window is decided while the soak runs (after the previous recovery), not up front."""

    loss = 0.0
    spec = "soak"

    def __init__(self) -> None:
        self.cut = False
        self.frozen = False
        self.corrupt = 0.0

    def link_cut_at(self, t_s: float) -> bool:
        return self.cut

    def frozen_at(self, t_s: float) -> bool:
        return self.frozen

    def black_at(self, t_s: float) -> bool:
        return False

    def light_at(self, t_s: float) -> float:
        return 1.0

    def first_time_s(self) -> None:
        return None           # no run-level "first fault": each fault has its own record

    @property
    def any(self) -> bool:
        return True


@dataclass
class FaultRecord:
    """One injected fault; times are monotonic seconds."""
    kind: str
    start_s: float
    end_s: float | None = None
    zero_s: float | None = None          # the MCU's outputs first both zero after start_s
    recovered_s: float | None = None     # driving again (loop FOLLOWING, MCU ARMED, moving)

    @property
    def to_zero_s(self) -> float | None:
        return None if self.zero_s is None else self.zero_s - self.start_s

    @property
    def recovery_s(self) -> float | None:
        return None if self.recovered_s is None or self.end_s is None else self.recovered_s - self.end_s

    def as_dict(self) -> dict:
        r = lambda v: None if v is None else round(v, 3)        # noqa: E731
        return {"kind": self.kind, "start_s": round(self.start_s, 3), "to_zero_s": r(self.to_zero_s),
                "recovery_s": r(self.recovery_s), "recovered": self.recovered_s is not None}
