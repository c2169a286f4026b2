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


#: One term of a compound duration such as ``1h30m``, ``1m30s``, ``2m15.5s``, ``1s250ms``.
_TERM = re.compile(r"(\d+\.?\d*|\.\d+)(ms|min|h|m|s)")
_COMPOUND = re.compile(r"^\s*(?:(?:\d+\.?\d*|\.\d+)(?:ms|min|h|m|s)){2,}\s*$")


def parse_duration(text: str, what: str = "duration") -> float:
    """'10s', '5m', '2h', '250ms', a compound '1m30s' / '1h30m' (units in
    decreasing order, each once) or a plain number of seconds; must be > 0."""
    text = str(text)
    if _COMPOUND.match(text):
        return _compound(text, what)
    m = _DURATION.match(text)
    if not m:
        raise BadInput(f"{what} {text!r}: expected a number with an optional unit ms, s, m or h "
                       f"(e.g. 10s, 5m, 2h, 1m30s)")
    value = float(m.group(1)) * _SECONDS[m.group(2)]
    if not math.isfinite(value) or value <= 0:
        raise BadInput(f"{what} {text!r}: must be a positive time")
    if value < 1e-9:
        raise BadInput(f"{what} {text!r}: shorter than 1 ns, the resolution of a log's times")
    if value > MAX_DURATION:
        raise BadInput(f"{what} {text!r}: longer than {MAX_DURATION:.0f} s, the longest time a log holds")
    return value


def _compound(text: str, what: str) -> float:
    order = {"h": 0, "m": 1, "min": 1, "s": 2, "ms": 3}
    last = -1
    total = 0.0
    for num, unit in _TERM.findall(text):
        rank = order[unit]
        if rank <= last:
            raise BadInput(f"{what} {text!r}: units of a compound duration go h, m, s, ms, each once")
        last = rank
        total += float(num) * _SECONDS[unit]
    if not math.isfinite(total) or total <= 0:
        raise BadInput(f"{what} {text!r}: must be a positive time")
    return total
