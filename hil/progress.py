"""A small progress line on stderr for long work (simulations, recordings, reports).

Draws only when stderr is a terminal; elsewhere (CI logs, pipes) it stays
silent until :meth:`Progress.close`, which prints one summary line if asked.
"""

from __future__ import annotations

import sys
import time

from hil.protocols import Source


class Progress:
    def __init__(self, total: float, label: str, unit: str = "", *, stream=None, enabled: bool | None = None):
        self.total = float(total)
        self.label = label
        self.unit = unit
        self.done = 0.0
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.monotonic()
        self._last = 0.0
        self.extra = ""

    def update(self, n: float, extra: str = "") -> None:
        self.done += n
        if extra:
            self.extra = extra
        now = time.monotonic()
        if self.enabled and (now - self._last > 0.1 or self.done >= self.total):
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = min(1.0, self.done / self.total) if self.total > 0 else 1.0
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        rate = self.done / max(now - self.start, 1e-9)
        self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%  {_si(rate)}{self.unit}/s {self.extra}  ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _si(x: float) -> str:
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.1f}{suffix}"
    return f"{x:.0f}"


# --------------------------------------------------------------------------- recording meter


class WatchedSource(Source):
    """A recorder source forwarded unchanged, with :meth:`observe` called on what
    each ``poll`` returns (a progress meter, a live view).

    Forwards ``name`` and every :class:`hil.protocols.Source` method. A wrapped
    object that has only ``devices``/``poll``/``close`` (any poll-able source)
    gets the protocol's defaults for the optional ones.
    """

    def __init__(self, source) -> None:
        self.source = source
        self.name = getattr(source, "name", "")

    def observe(self, blocks, events, now_ns: int) -> None:  # pragma: no cover - overridden
        """Called with each poll's blocks and events before they go on."""

    def _optional(self, method: str):
        return getattr(self.source, method, None) or getattr(Source, method).__get__(self)

    def devices(self):
        return self.source.devices()

    def poll(self, now_ns: int):
        blocks, events = self.source.poll(now_ns)
        self.observe(blocks, events, now_ns)
        return blocks, events

    def take_truth(self):
        return self._optional("take_truth")()

    def limit(self, duration_ns: int) -> None:
        self._optional("limit")(duration_ns)

    def drain(self, end_ns: int):
        return self._optional("drain")(end_ns)

    def emulation(self):
        return self._optional("emulation")()

    def loss_counters(self):
        return self._optional("loss_counters")()

    def close(self) -> None:
        self.source.close()


class MeteredSource(WatchedSource):
    """A recorder source counting what it delivers for a :class:`BenchMeter`:
    channel-samples, samples marked MISSING (no data: a device down), GAP_BEFORE
    flags (samples lost before them) and error events, with numpy reductions per
    block."""

    def __init__(self, source, meter: "BenchMeter") -> None:
        super().__init__(source)
        self.meter = meter

    def observe(self, blocks, events, now_ns: int) -> None:
        import numpy as np

        from hil.block import Status

        m = self.meter
        for b in blocks:
            m.samples += b.n * len(b.channels)
            if b.n:
                st = b.status
                m.missing += int(np.count_nonzero(st & np.uint8(Status.MISSING)))
                m.gaps += int(np.count_nonzero(st & np.uint8(Status.GAP_BEFORE)))
        m.faults += sum(1 for e in events if e.level in ("error", "fatal"))
        m.tick(self, now_ns)


class BenchMeter:
    """Progress of a recording: time done, samples/s, missing, gaps and faults."""

    def __init__(self, duration_s: float, label: str, *, enabled: bool | None = None) -> None:
        self.bar = Progress(duration_s, label, " s", enabled=enabled)
        self.samples = self.missing = self.gaps = self.faults = 0
        self._now = 0
        self._first = None

    def wrap(self, sources) -> list:
        out = [MeteredSource(s, self) for s in sources]
        self._first = out[0] if out else None
        return out

    def tick(self, src, now_ns: int) -> None:
        if src is not self._first:
            return
        dt = (now_ns - self._now) / 1e9
        self._now = now_ns
        rate = self.samples / max(time.monotonic() - self.bar.start, 1e-9)
        self.bar.update(dt, f"{rate:,.0f} samples/s, {self.missing} missing, {self.gaps} gaps, "
                            f"{self.faults} faults")

    def close(self) -> None:
        self.bar.close()
