"""What the recorder asks of a source, a sink and a clock (DESIGN.md §2).

These are :class:`typing.Protocol` classes: the recorder (hil.recorder) and the
log rewrite (replay.rewrite) call exactly these methods and nothing else. A
class that subclasses :class:`Source` or :class:`Sink` inherits the no-op
defaults of the optional methods, so it defines only what it has.

Times are device time in ns since the start of the recording; ``now_ns`` is
the poll instant of the recorder's :class:`Clock`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:  # annotations only: importing these at run time is not needed
    from hil.block import EstimateBlock, SampleBlock
    from hil.events import Event


@runtime_checkable
class Source(Protocol):
    """A device (real or emulated) that hands sample blocks to the recorder."""

    #: the array (or source) name, in events and in the ``losses`` metadata
    name: str = ""

    def devices(self) -> list[dict]:
        """Identities of the devices behind this source, for the log's ``device`` metadata."""
        ...

    def poll(self, now_ns: int) -> tuple[list[SampleBlock], list[Event]]:
        """Every block and event available up to ``now_ns``; raises hil.errors.DeviceError
        when the transport fails (the recorder logs it and finalizes the log)."""
        ...

    def close(self) -> None:
        ...

    # -- optional: the defaults below do nothing

    def take_truth(self) -> list:
        """The true rates (``hil.emulator.Truth``) of an emulated source since the last call."""
        return []

    def limit(self, duration_ns: int) -> None:
        """Before the first poll: the recording holds this much device time (real-time streams)."""
        return None

    def drain(self, end_ns: int) -> tuple[list[SampleBlock], list[Event]]:
        """After the end: rows still in transit that belong to the recording."""
        return [], []

    def emulation(self) -> dict[str, str] | None:
        """The truth model behind an emulated source, for the ``emulation`` metadata (hil.metadata)."""
        return None

    def loss_counters(self) -> dict[str, int] | None:
        """What was lost, by cause, for the ``losses`` metadata; ``None``: nothing is counted."""
        return None


@runtime_checkable
class Sink(Protocol):
    """Online processing of the blocks (fusion): its estimates are logged beside the samples."""

    def process(self, block: SampleBlock) -> list[EstimateBlock]:
        ...

    def flush(self) -> list[EstimateBlock]:
        """At the end (also after a transport failure): what the sink still holds."""
        return []

    def take_events(self) -> list[Event]:
        """Events the sink decided on since the last call (e.g. fault exclusions), for ``/events``."""
        return []


@runtime_checkable
class Clock(Protocol):
    """The recorder's time (hil.clock.VirtualClock, hil.clock.RealClock)."""

    kind: str  # "virtual" or "real", in the ``recording`` metadata
    tick_ns: int  # poll interval

    def now_ns(self) -> int:
        """The clock's time in ns since its start."""
        ...

    def tick(self) -> int:
        """Move on to the next poll instant and return it (the real clock sleeps until then)."""
        ...


__all__ = ["Clock", "Sink", "Source"]
