"""The `--faults SPEC` language: what goes wrong, and when, in virtual time.

SPEC is a comma-separated list (documented in docs/hil.md):
  link_cut@T[+D]     the computer->MCU link carries nothing from T s (for D s; default: for good)
  loss=R             each byte on the computer->MCU link is dropped with probability R
  corrupt=R          each byte on the computer->MCU link has one bit flipped with probability R
  freeze@T[+D]       the camera delivers no new frame from T s (for D s; default: for good)
  black@T[+D]        the camera delivers black frames from T s (for D s)
  light@T[+D]=F      the scene's light is multiplied by F from T s (for D s)
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

KINDS = ("link_cut", "loss", "corrupt", "freeze", "black", "light")
_TIMED = re.compile(r"^(?P<kind>[a-z_]+)@(?P<t>[^+=]+)(\+(?P<d>[^=]+))?(=(?P<v>.+))?$")
_RATE = re.compile(r"^(?P<kind>[a-z_]+)=(?P<v>.+)$")


class FaultSpecError(ValueError):
    """A --faults item is malformed; the message names the item."""


@dataclass(frozen=True)
class Window:
    start_s: float
    duration_s: float = math.inf
    value: float = 1.0

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class Faults:
    link_cut: tuple[Window, ...] = ()
    freeze: tuple[Window, ...] = ()
    black: tuple[Window, ...] = ()
    light: tuple[Window, ...] = ()
    loss: float = 0.0
    corrupt: float = 0.0
    spec: str = field(default="")

    def link_cut_at(self, t_s: float) -> bool:
        return any(w.active(t_s) for w in self.link_cut)

    def frozen_at(self, t_s: float) -> bool:
        return any(w.active(t_s) for w in self.freeze)

    def black_at(self, t_s: float) -> bool:
        return any(w.active(t_s) for w in self.black)

    def light_at(self, t_s: float) -> float:
        f = 1.0
        for w in self.light:
            if w.active(t_s):
                f *= w.value
        return f

    def first_time_s(self) -> float | None:
        """When the first timed fault starts (None: no timed fault)."""
        times = [w.start_s for ws in (self.link_cut, self.freeze, self.black, self.light) for w in ws]
        return min(times) if times else None

    @property
    def any(self) -> bool:
        return bool(self.link_cut or self.freeze or self.black or self.light or self.loss or self.corrupt)


def _number(text: str, item: str, what: str, lo: float, hi: float) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FaultSpecError(f"--faults: {item!r}: {what} {text!r} is not a number") from None
    if not (lo <= v <= hi) or math.isnan(v):
        raise FaultSpecError(f"--faults: {item!r}: {what} {v:g} is out of range {lo:g}..{hi:g}")
    return v


def parse_faults(spec: str | None) -> Faults:
    """Parse a --faults SPEC (empty or None: no faults)."""
    spec = (spec or "").strip()
    lists: dict[str, list[Window]] = {"link_cut": [], "freeze": [], "black": [], "light": []}
    rates = {"loss": 0.0, "corrupt": 0.0}
    for item in (p.strip() for p in spec.split(",") if spec):
        if not item:
            raise FaultSpecError(f"--faults: {spec!r}: empty item")
        m = _TIMED.match(item)
        if m:
            kind = m["kind"]
            if kind not in lists:
                hint = f" ({kind} takes =RATE)" if kind in rates else ""
                raise FaultSpecError(f"--faults: {item!r}: unknown fault {kind!r}{hint} "
                                     f"(expected {', '.join(KINDS)})")
            t = _number(m["t"], item, "time", 0.0, 1e6)
            d = _number(m["d"], item, "duration", 0.0, 1e6) if m["d"] else math.inf
            if kind == "light":
                if not m["v"]:
                    raise FaultSpecError(f"--faults: {item!r}: light needs a factor, e.g. light@4.0=0.5")
                v = _number(m["v"], item, "light factor", 0.0, 4.0)
            else:
                if m["v"]:
                    raise FaultSpecError(f"--faults: {item!r}: {kind} takes no =VALUE")
                v = 1.0
            lists[kind].append(Window(t, d, v))
            continue
        m = _RATE.match(item)
        if m and m["kind"] in rates:
            rates[m["kind"]] = _number(m["v"], item, "rate", 0.0, 1.0)
            continue
        kind = re.split(r"[@=]", item)[0]
        if kind in KINDS:
            raise FaultSpecError(f"--faults: {item!r}: malformed (expected e.g. link_cut@5.0, loss=1e-3, "
                                 f"freeze@3.0+1.0, light@4.0=0.5)")
        raise FaultSpecError(f"--faults: {item!r}: unknown fault {kind!r} (expected {', '.join(KINDS)})")
    return Faults(link_cut=tuple(lists["link_cut"]), freeze=tuple(lists["freeze"]),
                  black=tuple(lists["black"]), light=tuple(lists["light"]),
                  loss=rates["loss"], corrupt=rates["corrupt"], spec=spec)
