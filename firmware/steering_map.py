"""Detection angle → steering angle: the AINS paper's transform-range mapping.

The paper maps the line angle seen by the camera, x ∈ [a, b] (`[steering] input_range_deg`), onto the
vehicle's steering range y ∈ [c, d] (`output_range_deg`) with y = (x − a)(d − c)/(b − a) + c, clamped
so an angle outside [a, b] never commands more than the steering limits.
"""
from __future__ import annotations


def transform_range(x: float, a: float, b: float, c: float, d: float) -> float:
    """Map x from [a, b] onto [c, d] linearly, clamped to [min(c, d), max(c, d)]; a == b is an error."""
    if a == b:
        raise ValueError(f"transform_range: empty input range (a == b == {a!r})")
    y = (x - a) * (d - c) / (b - a) + c
    lo, hi = (c, d) if c <= d else (d, c)
    if y < lo:
        return float(lo)
    if y > hi:
        return float(hi)
    return float(y)
