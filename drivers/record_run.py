"""The bench commands as functions: ``hil record``, ``scan``, ``init`` and
``emulate serial`` (DESIGN.md §10).

:func:`record_bench` checks the output and the config, warms the kernels before
any port or bus opens, opens the sources, and records them through
:func:`hil.recorder.record` with a progress meter. Online fusion and the live
view belong to ``fusion``, which this package does not import: the caller hands
them in as objects with the methods of :class:`OnlineFusion` and
:class:`LiveSinks` (the CLI composes them, DESIGN.md §1). The ``*_lines``
functions are the text each command prints.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

from hil.errors import BadInput, DeviceError
from hil.metadata import Bench, RunMetadata
from hil.numbacache import announce
from hil.paths import check_output, free_link_path
from hil.progress import BenchMeter
from hil.clock import TICK_NS
from hil.recorder import RealClock, RecordResult, VirtualClock, record

from drivers.bench import build_emulators, build_sources, check_budget, init_config, scan_buses
from drivers.config import BenchConfig, load_bench
import drivers.warm as kernels  # called through the module, so a test may stand in for warm_bench

#: Poll interval of a real-time recording of serial arrays only: 25 ms, not the 10 ms
#: of hil.clock. A serial stream queues what arrives between polls (the reader thread
#: stamps each read), so polling less often loses nothing; each poll has a fixed cost
#: (decode, clock fit, counters) that 40 polls/s instead of 100 spend less often on a
#: busy host. I2C chips and IIO buffers are read at the polls: a bench with any keeps 10 ms.
SERIAL_TICK_NS = 25_000_000


class OnlineFusion(Protocol):
    """What ``record --fuse`` needs of a fusion method (``fusion`` implements it)."""

    def check(self) -> None:
        """Raise BadInput for an unknown method, before the config is read."""

    def kernel_files(self) -> list[str]:
        """The files of the method's numba kernels (to say whether they compile)."""

    def warm(self) -> None:
        """Compile the method's kernels."""

    def sink(self, bench: BenchConfig):
        """The recorder sink that fuses the blocks online."""


class LiveSinks(Protocol):
    """What ``record --live`` needs of the live view."""

    def sink(self, inner): ...

    def watch(self, sources) -> list: ...

    def close(self) -> None: ...


def record_clock(option: str | None, bench: BenchConfig) -> str:
    """The recording clock: serial arrays and hardware I2C buses run in real time."""
    if bench.serial:
        if option == "virtual":
            raise BadInput("--clock virtual: serial arrays run in real time")
        return "real"
    if bench.iio:
        if option == "virtual":
            raise BadInput("--clock virtual: IIO arrays run in real time")
        return "real"
    if not bench.gyros:
        return option or "real"
    if bench.hardware_buses:
        if option == "virtual":
            b = bench.hardware_buses[0]
            raise BadInput(f"--clock virtual: bus {b!r} ({bench.buses[b].describe()}) is hardware; "
                           f"it runs in real time")
        return "real"
    return option or bench.emulation.clock


def record_metadata(sources, kind: str) -> RunMetadata:
    """The log's run metadata: the clock, the sources, the emulation of the last emulated source."""
    emulation = [e for e in (s.emulation() for s in sources) if e is not None]
    return RunMetadata(bench=Bench(kind, tuple(s.name for s in sources)), emulation=(emulation or [None])[-1])


def warm_record(bench: BenchConfig, fusion: OnlineFusion | None = None) -> None:
    """Compile the recording's kernels now, saying so when they are not cached yet."""
    files = kernels.bench_kernel_files(bench)
    if fusion is not None:
        files += fusion.kernel_files()
    announce(files)
    kernels.warm_bench(bench)
    if fusion is not None:
        fusion.warm()


@dataclass
class Recorded:
    """A finished ``hil record``: the recorder's result and each source's counters."""

    result: RecordResult
    clock: str
    budget: list
    serial: dict = field(default_factory=dict)
    i2c: dict = field(default_factory=dict)
    iio: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The ``hil record --json`` summary (docs/cli-json.md)."""
        return {"version": 1, **self.result.summary(), "clock": self.clock, "serial": self.serial, "i2c": self.i2c,
                "iio": self.iio}

    def lines(self) -> Iterator[str]:
        """One line per array (samples and losses), then each I2C bus's load."""
        res = self.result
        for name, n in res.samples.items():
            c = self.serial.get(name, {})
            extra = (f", {c['frames_lost']} frames lost, {c['crc_errors']} CRC errors, "
                     f"{c['resyncs']} resyncs" if c else "")
            base = name.split("@")[0]
            if base in self.i2c:
                st = self.i2c[base]
                extra = f", {st['missing']} chip-samples missing, {st['gaps']} gaps, {st['faulty']} chips faulty"
            if name in self.iio:
                extra = f", {self.iio[name]['lost']} scans lost in {self.iio[name]['gaps']} gaps"
            lost = res.losses.get(base, {})
            if "rows_lost" in lost:
                extra += (f", {lost['rows_lost']} rows lost"
                          + (f" (+{lost['rows_lost_at_end']} at the end)" if lost["rows_lost_at_end"] else ""))
            yield f"{res.path}: {name}: {n} samples × {res.channels[name]} channels{extra}"
        yield from budget_lines(self.budget)

    def interrupted_line(self) -> str | None:
        """The stderr line of a recording stopped by Ctrl-C (None if it ran its duration)."""
        res = self.result
        return f"{res.path}: interrupted after {res.duration_s:.3f} s; the log is finalized" \
            if res.interrupted else None


def record_bench(config: str, duration: float | None, out: str, *, ports=(), reconnect: bool = False,
                 clock_kind: str | None = None, allow_overload: bool = False, fusion: OnlineFusion | None = None,
                 live: Callable[[], LiveSinks | None] | None = None,
                 on_failure: Callable[[dict], None] | None = None) -> Recorded:
    """Record the bench of ``config`` for ``duration`` seconds into ``out`` (``hil record``);
    ``duration`` None records until SIGINT/SIGTERM (real clock only).

    ``live`` makes the live view once the sources are open (None: none);
    ``on_failure`` gets the JSON summary of a device failure, with the failure
    in ``"error"``, before the DeviceError propagates (the log is finalized).
    """
    if Path(out).suffix.lower() != ".mcap":
        raise BadInput(f"{out}: output must end in .mcap")
    check_output(out, [config])
    port = list(ports) or None
    recon = True if reconnect else None
    if fusion is not None:
        fusion.check()
    bench = load_bench(config, port=port, reconnect=recon)
    budget = check_budget(bench, allow_overload=allow_overload)
    kind = record_clock(clock_kind, bench)
    if duration is None and kind == "virtual":
        raise BadInput("--duration: needed with the virtual clock (it runs as fast as the CPU allows); "
                       "give --duration, or --clock real to record until Ctrl-C")
    warm_record(bench, fusion)  # before any port or bus is opened
    bench, sources = build_sources(config, port=port, reconnect=recon, bench=bench, clock=kind,
                                   duration_s=duration)
    sinks: list = [fusion.sink(bench)] if fusion is not None else []  # logged beside the samples
    view = live() if live is not None else None
    if view is not None:
        sinks = [view.sink(sinks[0] if sinks else None)]
    meter = BenchMeter(float("inf") if duration is None else duration, f"record -> {out}")
    watched = meter.wrap(sources) if view is None else view.watch(meter.wrap(sources))
    try:
        res = record(watched, out, duration, clock=VirtualClock() if kind == "virtual" else RealClock(
                         SERIAL_TICK_NS if bench.serial and not (bench.gyros or bench.iio) else TICK_NS),
                     sinks=sinks, config_text=bench.text, config_name=Path(config).name, progress=False,
                     metadata=record_metadata(sources, kind))
    except DeviceError as e:
        if on_failure is not None:  # the documented summary, with the failure in "error" (docs/cli-json.md)
            partial = getattr(e, "result", None)
            base = partial.summary() if partial is not None else {"path": out}
            on_failure({"version": 1, **base, "error": str(e), "clock": kind})
        raise
    finally:
        meter.close()
        if view is not None:
            view.close()
    return Recorded(res, kind, budget,
                    serial={s.name: s.counters for s in sources if hasattr(s, "counters")},
                    i2c={s.name: s.stats() for s in sources if hasattr(s, "stats")},
                    iio={s.name: s.iio_counters() for s in sources if hasattr(s, "iio_counters")})


def budget_lines(loads) -> Iterator[str]:
    """One line per I2C bus: its load (docs/chips.md)."""
    for b in loads:
        yield b.describe()


def scan_bench(bus: int | None = None, emulate: str | None = None, allow_overload: bool = False):
    """``hil scan``: the results of every bus and the loads of an emulated bench's buses."""
    bench = load_bench(emulate) if emulate is not None else None
    budget = check_budget(bench, allow_overload=allow_overload) if bench is not None else []
    return scan_buses(bus=bus, bench=bench), budget


def scan_json(results, budget) -> dict:
    """The ``hil scan --json`` object (docs/config.md, scan JSON)."""
    return {"version": 1, "buses": [r.as_dict() for r in results], "load": {b.bus: round(b.load, 4) for b in budget}}


def scan_lines(results, budget) -> Iterator[str]:
    """The loads, then per bus its muxes and devices, like i2cdetect's listing."""
    yield from budget_lines(budget)
    for r in results:
        gyros = sum(1 for d in r.devices if d.part)
        yield f"bus {r.bus}: {len(r.muxes)} mux(es), {gyros} gyro(s), {len(r.devices) - gyros} unknown device(s)"
        for a, spec in r.muxes:
            yield f"  0x{a:02x}          {spec.part} ({spec.channels} channels)"
        for d in r.devices:
            at = "bus " if d.mux is None else f"0x{d.mux:02x}/{d.channel}"
            what = d.part or "unknown"
            who = f"  who-am-i 0x{d.who_am_i:02x}" if d.who_am_i is not None else ""
            yield f"  0x{d.address:02x} {at:>8}  {what}{who}"


def scan_iio_devices(root: str | None, with_bus: bool = False) -> tuple[str, list]:
    """``hil scan --iio``: (the sysfs root read, the IIO devices found there)."""
    from drivers.iio import SYSFS_ROOT, scan_iio  # numba: only for an IIO scan

    if with_bus:
        raise BadInput("--iio: give it alone, not with --bus or --emulate")
    root = root or SYSFS_ROOT
    return root, scan_iio(root)


def iio_json(root: str, devs: list) -> dict:
    return {"version": 1, "root": root, "iio": [d.as_dict() for d in devs]}


def iio_lines(root: str, devs: list) -> Iterator[str]:
    yield f"{root}: {len(devs)} IIO device(s), {sum(d.is_gyro for d in devs)} gyro(s)"
    for d in devs:
        what = (f"gyro {''.join(d.axes)}, scale {d.scale!r} rad/s" if d.is_gyro else "no gyro channels")
        rate = "" if d.sampling_frequency is None else f", {d.sampling_frequency:g} Hz"
        buf = ", buffered " + " ".join(f"{k}={v}" for k, v in d.scan_types.items()
                                       if k.startswith("in_anglvel") or k == "in_timestamp") \
            if d.buffered else ", no buffer"
        yield f"  {d.id}  {d.name}: {what}{rate}{buf}"


def init_bench(out: str, bus: int | None = None, emulate: str | None = None, force: bool = False,
               allow_overload: bool = False) -> list[str]:
    """``hil init``: write ``out`` from a scan → the lines to print: the loads, then what was written."""
    check_output(out, [emulate])
    _, results, budget = init_config(out, bus=bus, emulate=emulate, force=force, allow_overload=allow_overload)
    gyros = sum(1 for r in results for d in r.devices if d.part)
    muxes = sum(len(r.muxes) for r in results)
    return [*budget_lines(budget), f"{out}: {gyros} gyro(s), {muxes} mux(es)"]


def serve_serial(config: str, link: str | None = None, on_start: Callable[[str], None] = print) -> list:
    """``hil emulate serial``: serve the config's serial arrays until SIGINT/SIGTERM → the devices.

    ``on_start`` gets each device's pty path once it serves; a device that
    fails stops the serving with its error.
    """
    if link is not None:
        free_link_path(link)
    _, devices = build_emulators(config, link=link)
    stop = threading.Event()
    handlers = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for dev in devices:
            on_start(dev.start())
        while not stop.wait(0.2):
            failed = next((d for d in devices if d.error is not None), None)
            if failed is not None:
                raise failed.error
    finally:
        for dev in devices:
            dev.stop()
        for sig, h in handlers.items():
            signal.signal(sig, h)
    return devices


__all__ = ["LiveSinks", "OnlineFusion", "Recorded", "budget_lines", "iio_json", "iio_lines", "init_bench",
           "record_bench", "record_clock", "record_metadata", "scan_bench", "scan_iio_devices", "scan_json",
           "scan_lines", "serve_serial", "warm_record"]
