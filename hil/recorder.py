"""The recorder: sources → MCAP log (+ online sinks), on a virtual or real clock.

DESIGN.md §2: a device (real or emulated) hands SampleBlocks to the recorder,
which logs them and passes them to online fusion sinks, whose estimates are
logged too. The recorder knows nothing of buses or chips: it calls the methods
of hil.protocols — a :class:`~hil.protocols.Source` (``devices``, ``poll``,
``close``; ``take_truth``, ``limit``, ``drain``, ``loss_counters`` with no-op
defaults), a :class:`~hil.protocols.Sink` (``process``, ``flush``) and a
:class:`~hil.protocols.Clock` (hil.clock: ``VirtualClock`` advances by a fixed
tick per poll, as fast as the CPU allows, deterministic; ``RealClock`` follows
``time.monotonic_ns`` and sleeps between polls).

Ctrl-C (SIGINT) and SIGTERM stop the recording with the log finalized. A
transport failure (``DeviceError`` from a source) is logged as an event, the
log is finalized, and the error is raised again (exit 3).

Real-time streams use ``limit``/``drain`` so a recording of D seconds holds
D × rate rows of device time (rows sampled before the start and after the end
left out; every lost row counted), and their ``loss_counters`` are written to
the log as a ``losses`` metadata record per source (docs/log-format.md), which
``hil info`` reports beside its own count.

:class:`Pipeline` is the one block → log → sinks → flush loop; replay.rewrite
(``hil fuse``) runs a log through it too.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from dataclasses import dataclass, field, replace

from hil.clock import RealClock, VirtualClock
from hil.errors import DeviceError
from hil.events import Event
from hil.log import LogWriter, finalize_on_signals, metadata_name
from hil.metadata import Recording, RunMetadata
from hil.progress import Progress
from hil.protocols import Clock, Sink, Source


class Pipeline:
    """Blocks and events → the log, each block → every sink → its estimates → the log.

    Counts what went through: ``samples``/``channels`` per array, ``blocks``,
    ``events`` and the sinks' ``estimates`` (rows)."""

    def __init__(self, log: LogWriter, sinks: "tuple[Sink, ...] | list[Sink]" = ()) -> None:
        self.log = log
        self.sinks = list(sinks)
        self.samples: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.blocks = 0
        self.events = 0
        self.estimates = 0

    def write(self, blocks=(), events=()) -> None:
        log = self.log
        for ev in events:
            log.write_event(ev.t_ns, ev.kind, ev.text, level=ev.level, source=ev.source)
            self.events += 1
        for block in blocks:
            log.write_block(block)
            self.blocks += 1
            self.samples[block.array] = self.samples.get(block.array, 0) + block.n
            self.channels[block.array] = len(block.channels)
            for sink in self.sinks:
                self._estimates(sink.process(block))
                self.write((), sink.take_events())

    def flush(self) -> None:
        """Log what the sinks still hold (also after a transport failure: nothing is lost)."""
        for sink in self.sinks:
            self._estimates(sink.flush())
            self.write((), sink.take_events())

    def _estimates(self, ests) -> None:
        for est in ests:
            self.log.write_estimate_block(est)
            self.estimates += est.n


@dataclass
class RecordResult:
    path: str
    duration_s: float
    samples: dict = field(default_factory=dict)  # array -> samples per channel
    channels: dict = field(default_factory=dict)  # array -> channel count
    events: int = 0
    estimates: int = 0
    interrupted: bool = False
    error: str | None = None
    losses: dict = field(default_factory=dict)  # source name -> loss counters

    def summary(self) -> dict:
        return {"path": self.path, "duration_s": self.duration_s, "samples": self.samples,
                "channels": self.channels, "events": self.events, "estimates": self.estimates,
                "interrupted": self.interrupted, "error": self.error, "losses": self.losses}


def record(sources: "list[Source]", out, duration_s: float | None, *, clock: Clock | None = None,
           sinks: "tuple[Sink, ...] | list[Sink]" = (), config_text: str | None = None,
           config_name: str = "bench.toml", metadata: RunMetadata | None = None, devices: list | None = None,
           progress: bool | None = None, log_kwargs: dict | None = None) -> RecordResult:
    """Record every source for ``duration_s`` seconds of clock time into ``out``
    (None: until SIGINT/SIGTERM, which end it as a normal, finalized recording).

    ``metadata``: the run's records (hil.metadata); the recorder fills in
    ``recording``. ``devices``: the device records, if not the sources' own."""
    clock = clock or VirtualClock()
    if devices is None:
        devices = [d for s in sources for d in s.devices()]
    until_stopped = duration_s is None
    meta = replace(metadata or RunMetadata(),
                   recording=Recording(clock.kind, math.inf if until_stopped else float(duration_s)))
    result = RecordResult(str(out), 0.0)
    end_ns = _UNTIL_STOPPED_NS if until_stopped else int(round(duration_s * 1e9))
    # a virtual clock runs faster than real time: the log follows log time only
    log = LogWriter(out, config_toml=config_text, config_name=config_name, devices=devices,
                    metadata=meta.records(), **{"wall_clock": clock.kind == "real", **(log_kwargs or {})})
    loop = Pipeline(log, sinks)
    bar = Progress(math.inf if until_stopped else duration_s, f"record -> {out}", " s", enabled=progress)
    stop: list[int] = []
    for src in sources:
        if not until_stopped:
            src.limit(end_ns)
    try:
        with _stop_on_signals(stop, log):
            now = 0
            while now < end_ns and result.error is None and not stop:
                now = min(clock.tick(), end_ns)
                for src in sources:
                    try:
                        blocks, events = src.poll(now)
                    except DeviceError as e:
                        # Logged, then the file is finalized below and the error raised again.
                        loop.write((), [Event(now, "transport", str(e), "error", src.name)])
                        result.error = str(e)
                        break
                    loop.write(blocks, events)
                    for truth in src.take_truth():
                        log.write_truth(truth.t_ns, truth.omega, axes=("x", "y", "z"))
                bar.update(clock.tick_ns / 1e9, _drops(loop))
            if result.error is None and not stop and now >= end_ns and not until_stopped:
                for src in sources:
                    loop.write(*src.drain(end_ns))
            loop.flush()
            result.duration_s = now / 1e9
            result.interrupted = bool(stop)
    except KeyboardInterrupt:
        # A second signal: the log was finalized by the handler as it stood.
        result.interrupted = True
        result.duration_s = clock.now_ns() / 1e9
    finally:
        bar.close()
        for src in sources:
            src.close()
        if not log.closed:
            _log_losses(log, result, sources)
            log.close()
        result.samples, result.channels = loop.samples, loop.channels
        result.events, result.estimates = loop.events, loop.estimates
    if result.error is not None:
        err = DeviceError(f"{result.error} (log finalized: {out})")
        err.result = result  # the summary so far, for `record --json`
        raise err
    return result


#: The end of a recording with no duration: later than any clock reaches (292 years).
_UNTIL_STOPPED_NS = 2**63 - 1


@contextlib.contextmanager
def _stop_on_signals(stop: list, log: LogWriter):
    """A first SIGINT/SIGTERM ends the recording after the current poll (sinks
    flushed, log finalized, normal return); a second one finalizes the log at once
    and raises (hil.log.finalize_on_signals). Main thread only, like signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = (signal.SIGINT, signal.SIGTERM)
    with finalize_on_signals(log, signals):
        finalizing = {s: signal.getsignal(s) for s in signals}

        def first(sig, frame):
            stop.append(sig)
            for s, h in finalizing.items():
                signal.signal(s, h)

        for s in signals:
            signal.signal(s, first)
        yield


def _log_losses(log: LogWriter, result: RecordResult, sources) -> None:
    """The sources' loss counters, in the summary and as ``losses`` metadata."""
    for src in sources:
        counters = src.loss_counters()
        if counters is None:
            continue
        c = {k: int(v) for k, v in counters.items()}
        name = src.name
        result.losses[name] = c
        log.add_metadata(metadata_name("losses", name), {"array": name, **{k: str(v) for k, v in c.items()}})


def _drops(loop: Pipeline) -> str:
    total = sum(loop.samples.values())
    return f"{total} samples/ch, {loop.events} events"


__all__ = ["Pipeline", "RealClock", "RecordResult", "VirtualClock", "record"]
