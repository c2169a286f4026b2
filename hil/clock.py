"""The clock pair: :class:`VirtualClock` (deterministic) and :class:`RealClock` (host time).

One semantics for both (the :class:`hil.protocols.Clock` protocol): ``now_ns()``
is the clock's time in ns, counted from ``start_ns`` at construction. The
recorder calls ``tick()`` once per poll (the virtual clock jumps one
``tick_ns``; the real clock sleeps until the next poll instant); emulated buses
call ``transaction()`` once per bus access (the virtual clock adds
``per_transaction_ns``) and the drivers ``sleep_until``/``sleep``/``advance``.
"""

from __future__ import annotations

import time

#: Default poll interval of the recorder: 10 ms.
TICK_NS = 10_000_000


class VirtualClock:
    """Deterministic time, as fast as the CPU allows: it moves only when told to."""

    kind = "virtual"
    virtual = True

    def __init__(self, tick_ns: int = TICK_NS, *, start_ns: int = 0, per_transaction_ns: int = 0) -> None:
        self.tick_ns = int(tick_ns)
        self.t = int(start_ns)
        self.per_transaction_ns = int(per_transaction_ns)

    def now_ns(self) -> int:
        return self.t

    def tick(self) -> int:
        """The next poll instant: one ``tick_ns`` later."""
        self.t += self.tick_ns
        return self.t

    def transaction(self) -> int:
        """One bus transaction: ``per_transaction_ns`` later (0: an infinitely fast bus)."""
        self.t += self.per_transaction_ns
        return self.t

    def advance(self, dt_ns: int) -> int:
        self.t += int(dt_ns)
        return self.t

    def sleep_until(self, t_ns: int) -> None:
        if t_ns > self.t:
            self.t = int(t_ns)

    def sleep(self, dt_ns: int) -> None:
        self.t += max(0, int(dt_ns))


class RealClock:
    """Host time (``time.monotonic_ns``) since construction, plus ``start_ns``.

    ``origin_ns`` fixes the monotonic instant that reads as 0 instead
    (``origin_ns=0``: raw ``time.monotonic_ns``, for real buses)."""

    kind = "real"
    virtual = False

    def __init__(self, tick_ns: int = TICK_NS, *, start_ns: int = 0, origin_ns: int | None = None) -> None:
        self.tick_ns = int(tick_ns)
        self._t0 = time.monotonic_ns() - int(start_ns) if origin_ns is None else int(origin_ns)
        self._next = self.now_ns() + self.tick_ns if origin_ns is not None else int(start_ns) + self.tick_ns

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._t0

    def tick(self) -> int:
        """Sleeps until the next poll instant (none is skipped up, none run twice); returns now."""
        now = self.now_ns()
        if now < self._next:
            time.sleep((self._next - now) / 1e9)
            now = self.now_ns()
        self._next = max(self._next + self.tick_ns, now)
        return now

    def transaction(self) -> int:
        return self.now_ns()

    def advance(self, dt_ns: int) -> int:  # real time cannot be pushed: wait
        self.sleep(dt_ns)
        return self.now_ns()

    def sleep_until(self, t_ns: int) -> None:
        dt = t_ns - self.now_ns()
        if dt > 0:
            time.sleep(dt / 1e9)

    def sleep(self, dt_ns: int) -> None:
        if dt_ns > 0:
            time.sleep(dt_ns / 1e9)


__all__ = ["TICK_NS", "RealClock", "VirtualClock"]
