"""Numeric settings that bound safety or resources: each must be a finite
number inside its physically meaningful range. NaN slips through a plain
`x < lo` test (every comparison with NaN is false) and inf through `x > 0`,
which is how `--max-speed nan` once sent 1,000,000 m/s setpoints; `within`
is the one test every such setting goes through."""

from __future__ import annotations

import math


def within(name: str, value: float, lo: float, hi: float, lo_open: bool = False) -> float:
    """`value` if it is finite and in [lo, hi] ((lo, hi] with `lo_open`), else ValueError."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and (lo < value if lo_open else lo <= value) and value <= hi
    if not ok:
        raise ValueError(f"{name} must lie in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return value
