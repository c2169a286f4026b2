"""The one event type: a fault or bench event, as sources report it and the log stores it.

Sources (drivers, emulators) return :class:`Event` s from ``poll``; the recorder
writes them on ``/events`` (rcl_interfaces/msg/Log, docs/log-format.md) and the
reader gives them back as the same type.
"""

from __future__ import annotations

from dataclasses import dataclass

@dataclass(frozen=True)
class Event:
    """``t_ns``: device time; ``kind``: what happened (``transport``, ``device``,
    ``hangup``, ...); ``text``: for people; ``level``: debug, info, warn, error or fatal
    (hil.log.LEVELS);
    ``source``: the array or device that reported it."""

    t_ns: int
    kind: str
    text: str
    level: str = "warn"
    source: str = ""


__all__ = ["Event"]
