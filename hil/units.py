"""Parsing of durations and unit conversions shared by the CLI and configs."""

from __future__ import annotations

import math
import re

from hil.errors import BadInput

_DURATION = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(ms|s|m|min|h)?\s*$")
_SECONDS = {None: 1.0, "s": 1.0, "ms": 1e-3, "m": 60.0, "min": 60.0, "h": 3600.0}

DEG = math.pi / 180.0
#: Longest duration, s: a log's times are ROS Time stamps with int32 seconds.
MAX_DURATION = float(2**31 - 1)


def parse_duration(text: str, what: str = "duration") -> float:
    """'10s', '5m', '2h', '250ms' or a plain number of seconds; must be > 0."""
    m = _DURATION.match(str(text))
    if not m:
        raise BadInput(f"{what} {text!r}: expected a number with an optional unit ms, s, m or h (e.g. 10s, 5m, 2h)")
    value = float(m.group(1)) * _SECONDS[m.group(2)]
    if not math.isfinite(value) or value <= 0:
        raise BadInput(f"{what} {text!r}: must be a positive time")
    if value < 1e-9:
        raise BadInput(f"{what} {text!r}: shorter than 1 ns, the resolution of a log's times")
    if value > MAX_DURATION:
        raise BadInput(f"{what} {text!r}: longer than {MAX_DURATION:.0f} s, the longest time a log holds")
    return value
