"""The recorder: sources → MCAP log (+ online sinks), on a virtual or real clock.

DESIGN.md §2: a device (real or emulated) hands SampleBlocks to the recorder,
which logs them and passes them to online fusion sinks, whose estimates are
logged too. The recorder knows nothing of buses or chips: a *source* is any
object with

    devices() -> list[dict]                     identities for the log metadata
    poll(now_ns) -> (list[SampleBlock], list[Event])   everything available up to now_ns
    close() -> None
    take_truth() -> list[Truth]                 optional: true rates of emulated sources

and a *sink* any object with ``process(block) -> list[EstimateBlock]`` (and
optionally ``flush() -> list[EstimateBlock]`` at the end).

Clocks: :class:`VirtualClock` advances by a fixed tick per poll, as fast as the
CPU allows (deterministic); :class:`RealClock` follows ``time.monotonic_ns`` and
sleeps between polls. Ctrl-C (SIGINT) and SIGTERM stop the recording with the
log finalized. A transport failure (``DeviceError`` from a source) is logged as
an event, the log is finalized, and the error is raised again (exit 3).

Real-time streams may also have

    limit(duration_ns) -> None                  the recording holds this much device time
    drain(end_ns) -> (list[SampleBlock], list[Event])   after the end: rows still in transit
    loss_counters() -> dict[str, int]           what was lost, by cause

so a recording of D seconds holds D × rate rows of device time (rows sampled
before the start and after the end left out; every lost row counted), and the
counters are written to the log as a ``losses`` metadata record per source
(docs/log-format.md), which ``hil info`` reports beside its own count.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from dataclasses import dataclass, field

from hil.errors import DeviceError
from hil.log import Event, LogWriter, finalize_on_signals
from hil.progress import Progress


class VirtualClock:
    """Deterministic time: each :meth:`tick` advances by ``tick_ns``."""

    kind = "virtual"

    def __init__(self, tick_ns: int = 10_000_000) -> None:
        self.tick_ns = int(tick_ns)
        self.now_ns = 0

    def tick(self) -> int:
        self.now_ns += self.tick_ns
        return self.now_ns

    def wall_ns(self) -> int:
        return time.time_ns()


class RealClock:
    """Wall time since the start; :meth:`tick` sleeps until the next poll instant."""

    kind = "real"

    def __init__(self, tick_ns: int = 10_000_000) -> None:
        self.tick_ns = int(tick_ns)
        self._t0 = time.monotonic_ns()
        self._next = self.tick_ns
        self.now_ns = 0

    def tick(self) -> int:
        now = time.monotonic_ns() - self._t0
        if now < self._next:
            time.sleep((self._next - now) / 1e9)
            now = time.monotonic_ns() - self._t0
        self._next = max(self._next + self.tick_ns, now)
        self.now_ns = now
        return now

    def wall_ns(self) -> int:
        return time.time_ns()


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


def record(sources, out, duration_s: float, *, clock=None, sinks=(), config_text: str | None = None,
           config_name: str = "bench.toml", metadata: dict | None = None, progress: bool | None = None,
           log_kwargs: dict | None = None) -> RecordResult:
    """Record every source for ``duration_s`` seconds of clock time into ``out``."""
    clock = clock or VirtualClock()
    devices = [d for s in sources for d in s.devices()]
    meta = {"recording": {"clock": clock.kind, "duration_s": repr(float(duration_s))}, **(metadata or {})}
    result = RecordResult(str(out), 0.0)
    end_ns = int(round(duration_s * 1e9))
    log = LogWriter(out, config_toml=config_text, config_name=config_name, devices=devices,
                    metadata=meta, **(log_kwargs or {}))
    bar = Progress(duration_s, f"record -> {out}", " s", enabled=progress)
    stop: list[int] = []
    for src in sources:
        if hasattr(src, "limit"):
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
                        log.write_event(now, "transport", str(e), level="error", source=getattr(src, "name", ""))
                        result.events += 1
                        result.error = str(e)
                        break
                    _write(log, result, blocks, events, sinks)
                    for truth in getattr(src, "take_truth", lambda: [])():
                        log.write_truth(truth.t_ns, truth.omega, axes=("x", "y", "z"))
                bar.update(clock.tick_ns / 1e9, _drops(result))
            if result.error is None and not stop and now >= end_ns:
                for src in sources:
                    if hasattr(src, "drain"):
                        _write(log, result, *src.drain(end_ns), sinks)
            _flush_sinks(log, result, sinks)
            result.duration_s = now / 1e9
            result.interrupted = bool(stop)
    except KeyboardInterrupt:
        # A second signal: the log was finalized by the handler as it stood.
        result.interrupted = True
        result.duration_s = clock.now_ns / 1e9
    finally:
        bar.close()
        for src in sources:
            src.close()
        if not log.closed:
            _log_losses(log, result, sources)
            log.close()
    if result.error is not None:
        err = DeviceError(f"{result.error} (log finalized: {out})")
        err.result = result  # the summary so far, for `record --json`
        raise err
    return result


def _write(log: LogWriter, result: RecordResult, blocks, events, sinks) -> None:
    for ev in events:
        log.write_event(ev.t_ns, ev.kind, ev.text, level=ev.level, source=ev.source)
        result.events += 1
    for block in blocks:
        log.write_block(block)
        result.samples[block.array] = result.samples.get(block.array, 0) + block.n
        result.channels[block.array] = len(block.channels)
        for sink in sinks:
            for est in sink.process(block):
                log.write_estimate_block(est)
                result.estimates += est.n
            _write_sink_events(log, result, sink)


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


def _flush_sinks(log: LogWriter, result: RecordResult, sinks) -> None:
    """Log what the sinks still hold (also after a transport failure: nothing is lost)."""
    for sink in sinks:
        for est in getattr(sink, "flush", lambda: [])():
            log.write_estimate_block(est)
            result.estimates += est.n
        _write_sink_events(log, result, sink)


def _write_sink_events(log: LogWriter, result: RecordResult, sink) -> None:
    """Events a sink decided on (e.g. fault exclusions of online fusion) go to /events."""
    for ev in getattr(sink, "take_events", lambda: [])():
        log.write_event(ev.t_ns, ev.kind, ev.text, level=ev.level, source=ev.source)
        result.events += 1


def _log_losses(log: LogWriter, result: RecordResult, sources) -> None:
    """The sources' loss counters, in the summary and as ``losses`` metadata."""
    for src in sources:
        counters = getattr(src, "loss_counters", None)
        if counters is None:
            continue
        c = {k: int(v) for k, v in counters().items()}
        name = getattr(src, "name", "")
        result.losses[name] = c
        log.add_metadata("losses", {"array": name, **{k: str(v) for k, v in c.items()}})


def _drops(result: RecordResult) -> str:
    total = sum(result.samples.values())
    return f"{total} samples/ch, {result.events} events"


__all__ = ["Event", "RealClock", "RecordResult", "VirtualClock", "record"]
