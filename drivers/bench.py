"""What is built from a bench config: emulated buses, drivers, recorder sources, emulators.

:func:`drivers.config.load_bench` reads and checks a config once; the
functions here take that :class:`~drivers.config.BenchConfig`:

- :func:`emulated_buses` — an :class:`~drivers.emulated.EmulatedBus` per
  emulated bus, chips fed by a :class:`~drivers.model_source.ModelHub`,
  faults from ``[[faults]]``;
- :func:`open_bus` — ``smbus2.SMBus(N)`` for a Linux bus (a missing
  ``/dev/i2c-N`` is a :class:`~hil.errors.DeviceError`, exit 3);
- :func:`i2c_sources` — one :class:`~drivers.i2c.I2CSource` per bus, brought
  up and ready for :func:`hil.recorder.record`;
- :func:`build_sources` — every array of the bench (I2C buses, ``[[serial]]``
  ports, ``[[iio]]`` devices) as recorder sources;
- :func:`build_emulators` — the emulated serial devices ``hil emulate serial``
  serves;
- :func:`scan_buses`, :func:`init_config` — ``hil scan`` and ``hil init``.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

from drivers import chips as _chips
from drivers.config import BenchConfig, GyroConf, default_odr, default_range, load_bench, loads
from drivers.emulated import BRINGUP_NS, bench_clock, clock_kind, emulated_buses, model_hub
from hil.errors import BadInput, DeviceError

__all__ = ["emulated_buses", "model_hub", "open_bus", "make_drivers", "identity", "i2c_sources",
           "build_sources", "build_emulators", "scan_buses", "config_from_scan", "init_config",
           "BRINGUP_NS"]

# the emulated buses, their clocks and the model hub are built by drivers.emulated

def _fmt(x: float) -> str:
    return f"{x:g}"


def open_bus(number: int):
    """``smbus2.SMBus(number)``; a missing or inaccessible adapter is a DeviceError (exit 3)."""
    dev = f"/dev/i2c-{number}"
    try:
        import smbus2
    except ImportError:  # pragma: no cover - a dependency of the package
        raise DeviceError("smbus2 is not installed (pip install smbus2)") from None
    try:
        return smbus2.SMBus(number)
    except FileNotFoundError:
        raise DeviceError(f"{dev}: no such I2C bus (on a Raspberry Pi: enable I2C with "
                          f"raspi-config; list buses with ls /dev/i2c-*)") from None
    except PermissionError:
        raise DeviceError(f"{dev}: permission denied (add your user to the i2c group: "
                          f"sudo adduser $USER i2c, then log in again)") from None
    except OSError as e:
        raise DeviceError(f"{dev}: cannot open ({e.strerror})") from None


def make_drivers(cfg: BenchConfig, bus_name: str, bus, clock) -> list:
    """A :class:`~drivers.i2c.GyroDriver` per gyro of one bus, sharing one mux selector."""
    from drivers.i2c import GyroDriver, MuxSelector

    sel = MuxSelector(bus)
    addr = {m.name: m.address for m in cfg.muxes_on(bus_name)}
    return [GyroDriver(bus, g.part, g.address, name=g.name,
                       mux=None if g.mux is None else (addr[g.mux], g.channel),
                       range_dps=g.range_dps, odr_hz=g.odr_hz, lpf=g.dlpf, selector=sel, clock=clock)
            for g in cfg.gyros_on(bus_name)]


def identity(cfg: BenchConfig, g: GyroConf, drv=None, state: str | None = None) -> dict:
    """Device identity for the log metadata (docs/config.md)."""
    bus = cfg.buses[g.bus]
    d = {"name": g.name, "part": g.part, "bus": f"{g.bus} ({bus.describe()})", "address": g.address}
    if g.mux is not None:
        m = cfg.mux(g.mux)
        d.update({"mux": m.name, "mux_part": m.part, "mux_address": f"0x{m.address:02x}",
                  "mux_channel": g.channel})
    spec = _chips.part(g.part)
    who = getattr(drv, "who_am_i", None)
    d.update({"who_am_i": who if who is not None else "unread",
              "who_am_i_expected": f"0x{spec.whoami:02x}",
              "range_dps": _fmt(g.range_dps), "odr_hz": _fmt(g.odr_hz),
              "dlpf": "default" if g.dlpf is None else g.dlpf,
              "lsb_rad_s": repr(spec.range_for(g.range_dps).rad_per_lsb),
              "channels": [f"{g.name}.x", f"{g.name}.y", f"{g.name}.z"]})
    if state is not None:
        d["state"] = state
    return d


def i2c_sources(cfg: BenchConfig, *, clock: str | None = None, duration_s: float | None = None,
                tick_ns: int = 10_000_000, record: bool = False) -> list:
    """Open every I2C bus of the config, bring its chips up, and return recorder sources.

    Hardware buses run on the real clock (``clock="virtual"`` with one is a
    BadInput); emulated buses on ``clock`` (default ``[emulation].clock``).
    ``duration_s`` lets each source read everything left at the end.
    """
    from drivers.i2c import I2CArray, I2CSource, start_sources

    if not cfg.gyros:
        return []
    kind = clock_kind(cfg, clock)
    hw = [b for b in cfg.hardware_buses if cfg.gyros_on(b)]
    if hw and kind == "virtual" and clock == "virtual":
        raise BadInput(f"--clock virtual: bus {hw[0]!r} is hardware "
                       f"({cfg.buses[hw[0]].describe()}); it runs in real time")
    if hw:
        kind = "real"
    emulated, hub = emulated_buses(cfg, clock=kind, record=record) if cfg.emulated_buses else ({}, None)
    names = [b for b in cfg.buses if cfg.gyros_on(b)]
    sources = []
    truth_given = False
    try:
        for bname in names:
            if bname in emulated:
                bus = emulated[bname]
                clk = bus.clock
            else:
                bus = open_bus(cfg.buses[bname].number)
                clk = bench_clock("real")
            drivers = make_drivers(cfg, bname, bus, clk)
            arr_name = cfg.name if len(names) == 1 else f"{cfg.name}_{bname}"
            arr = I2CArray(drivers, name=arr_name, clock=clk)
            truth = None
            if bname in emulated and hub is not None and not truth_given:
                truth, truth_given = hub, True
            byname = {g.name: g for g in cfg.gyros}
            src = I2CSource(arr, bus=bus, identities=lambda d, st, c=cfg, b=byname: identity(
                c, b[d.name], d, st), truth=truth,
                until_ns=None if duration_s is None else int(round(duration_s * 1e9)),
                lookahead_ns=0 if kind == "virtual" else max(0, tick_ns - 1_000_000))
            sources.append(src)
        start_sources(sources, stream_at_ns=0)
    except BaseException:
        for src in sources:
            src.close()
        raise
    return sources


# =========================================================================== scan / init


def scan_buses(*, bus: int | None = None, emulate: str | None = None,
               bench: BenchConfig | None = None) -> list:
    """``hil scan``: :func:`drivers.i2c.scan` of ``/dev/i2c-<bus>`` or of every
    emulated bus of a bench config (``emulate``: its path, or ``bench`` already
    loaded; chips fed zero rates; nothing is recorded)."""
    from drivers.i2c import scan

    if (bus is None) == (emulate is None and bench is None):
        raise BadInput("give one of --bus N or --emulate CONFIG")
    if bus is not None:
        if bus < 0:
            raise BadInput(f"--bus: expected a bus number >= 0, got {bus}")
        smb = open_bus(bus)
        try:
            return [scan(smb, str(bus))]
        finally:
            smb.close()
    cfg = bench if bench is not None else load_bench(emulate)
    buses, _ = emulated_buses(cfg, model=False)
    if not buses:
        raise BadInput(f"{cfg.path}: [buses]: no emulated bus to scan")
    return [scan(b, name) for name, b in buses.items()]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def config_from_scan(results: list, *, emulated: bool, bus_number: int | None = None,
                     emulation: dict | None = None, name: str = "gyros", source: str = "",
                     odr_cap: dict | None = None) -> str:
    """A bench config (TOML text) describing what a scan found.

    Every identified gyro gets its part's widest range and the ODR nearest
    1 kHz; unknown devices are listed as comments.  ``emulation`` (the
    ``[emulation]`` table of the scanned config) is copied for emulated buses.
    """
    lines = [f"# Bench config written by `hil init` from a scan{' of ' + source if source else ''}.",
             "# Check the parts, set range_dps/odr_hz/dlpf as needed (docs/config.md).", "",
             "[bench]", f"name = {_toml_value(name)}", "", "[buses]"]
    for r in results:
        bname = r.bus if emulated else "main"
        lines.append(f"{bname} = {_toml_value('emulated') if emulated else bus_number}"
                     + ("" if emulated else f"  # /dev/i2c-{bus_number}"))
    n = 0
    for r in results:
        bname = r.bus if emulated else "main"
        mux_names = {}
        for a, spec in r.muxes:
            mname = f"mux{len(mux_names)}" if len(results) == 1 else f"{bname}_mux{len(mux_names)}"
            mux_names[a] = mname
            lines += ["", "[[muxes]]", f"name = {_toml_value(mname)}", f"part = {_toml_value(spec.part)}",
                      f"bus = {_toml_value(bname)}", f"address = 0x{a:02x}"]
        for d in r.devices:
            where = "" if d.mux is None else f" behind 0x{d.mux:02x} channel {d.channel}"
            if d.part is None:
                lines += ["", f"# 0x{d.address:02x}{where}: answers, not a supported gyro"]
                continue
            spec = _chips.part(d.part)
            lines += ["", "[[gyros]]", f"name = \"g{n:02d}\"", f"part = {_toml_value(spec.part)}",
                      f"bus = {_toml_value(bname)}", f"address = 0x{d.address:02x}"]
            if d.mux is not None:
                lines += [f"mux = {_toml_value(mux_names[d.mux])}", f"channel = {d.channel}"]
            lines += [f"range_dps = {_toml_value(default_range(spec))}",
                      f"odr_hz = {_toml_value(default_odr(spec, (odr_cap or {}).get(bname)))}"]
            n += 1
    if n == 0:
        raise DeviceError("no supported gyro found; nothing to write")
    if emulated:
        emu = dict(emulation or {})
        lines += ["", "[emulation]"]
        tables = {k: v for k, v in emu.items() if isinstance(v, dict)}
        for k, v in emu.items():
            if not isinstance(v, dict) and k != "faults":
                lines.append(f"{k} = {_toml_value(v)}")
        for k, v in tables.items():
            lines += ["", f"[emulation.{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def init_config(out: str | Path, *, bus: int | None = None, emulate: str | None = None,
                force: bool = False, allow_overload: bool = False) -> tuple[str, list, list]:
    """``hil init``: scan, write a bench config to ``out``, check it loads and fits
    its buses' budget; ``(text, results, bus loads)``."""
    out = Path(out)
    if out.exists() and not force:
        raise BadInput(f"{out}: exists (use --force to overwrite)")
    bench = load_bench(emulate) if emulate is not None else None
    if bench is not None:
        check_budget(bench, allow_overload=allow_overload)
    results = scan_buses(bus=bus, bench=bench)
    emulation, name = None, "gyros"
    if bench is not None:
        emulation = dict(bench.emulation.raw)
        name = bench.name
        sc = emulation.get("scenario")
        if isinstance(sc, str) and sc.endswith(".toml") and not Path(sc).is_absolute():
            src = (Path(emulate).parent / sc).resolve()
            emulation["scenario"] = os.path.relpath(src, out.resolve().parent)
    def write(cap):
        text = config_from_scan(results, emulated=emulate is not None, bus_number=bus, emulation=emulation,
                                name=name, source=emulate or f"/dev/i2c-{bus}", odr_cap=cap)
        return text, loads(text, str(out), out.resolve().parent)  # what we write must load

    text, written = write(None)
    cap = _fitting_odrs(written, write)
    if cap:
        text, written = write(cap)
    budget = check_budget(written, allow_overload=allow_overload)
    out.write_text(text, encoding="utf-8")
    return text, results, budget


#: the bus load ``hil init`` leaves at most when it picks ODRs (room for retries,
#: recoveries and a slower adapter than the count assumes)
INIT_LOAD = 0.8


def _fitting_odrs(cfg: BenchConfig, write) -> dict:
    """``{bus: ODR cap}`` for the buses whose chips at their default ODRs would load
    them past :data:`INIT_LOAD`: the fastest cap among the parts' ODRs that fits."""
    from drivers.budget import bus_loads

    caps: dict = {}
    for b in bus_loads(cfg):
        if b.load <= INIT_LOAD:
            continue
        odrs = sorted({o for g in cfg.gyros_on(b.bus) for o in _chips.part(g.part).supported_odrs()
                       if o < max(x.odr_hz for x in cfg.gyros_on(b.bus))}, reverse=True)
        for cap in odrs:
            _, trial = write({**caps, b.bus: cap})
            if next(x for x in bus_loads(trial) if x.bus == b.bus).load <= INIT_LOAD:
                caps[b.bus] = cap
                break
    return caps


# =========================================================================== bus budget


def check_budget(cfg: BenchConfig, *, allow_overload: bool = False) -> list:
    """The load of every I2C bus (:func:`drivers.budget.bus_loads`); a bus over 100 %
    is one BadInput line naming it, its load and what would fit, unless
    ``allow_overload`` (then the emulated FIFOs overflow as the real ones would)."""
    from drivers.budget import bus_loads, over_budget

    loads = bus_loads(cfg)
    msg = over_budget(cfg, loads)
    if msg is not None and not allow_overload:
        raise BadInput(msg)
    return loads


# =========================================================================== all arrays


def build_sources(config_path, port=None, reconnect: bool | None = None, *,
                  bench: BenchConfig | None = None, clock: str | None = None,
                  duration_s: float | None = None, tick_ns: int = 10_000_000) -> tuple[BenchConfig, list]:
    """Check the config, then open every array: ``(bench, sources)``.

    A bad config raises BadInput before any port is opened; a port that cannot
    be opened raises DeviceError (sources opened before it are closed).
    """
    from drivers.serial import SerialSource

    bench = bench or load_bench(config_path, port=port, reconnect=reconnect)
    i2c = i2c_sources(bench, clock=clock, duration_s=duration_s, tick_ns=tick_ns)
    sources: list = []
    try:
        for cfg in bench.serial:
            sources.append(SerialSource(cfg))
        if bench.iio:
            from drivers.iio import IIOSource

            until = None if duration_s is None else int(round(duration_s * 1e9))
            for cfg in bench.iio:
                sources.append(IIOSource(cfg, until_ns=until))
    except BaseException:
        for s in sources + i2c:
            s.close()
        raise
    return bench, sources + i2c


def build_emulators(config_path, *, link: str | None = None, keep_samples: bool = False):
    """The emulated devices of every ``[[serial]]`` table: ``(bench, devices)``.

    With ``link`` (one serial array) the device keeps a symlink there; a config
    with a hangup fault gets one in a temporary folder, so the path a host
    opens survives the reopen.
    """
    from drivers.emulated_serial import EmulatedSerialDevice, temporary_link

    bench = load_bench(config_path)
    if not bench.serial:
        raise BadInput(f"{bench.path}: no [[serial]] tables to emulate")
    if link is not None and len(bench.serial) != 1:
        raise BadInput(f"--link: {bench.path} has {len(bench.serial)} serial arrays; "
                       "links are made automatically for each")
    emu = bench.emulation
    devices = []
    for i, cfg in enumerate(bench.serial):
        faults = emu.faults_for(cfg.name)
        lk = link
        if lk is None and any(f.kind == "hangup" for f in faults):
            lk = temporary_link(cfg.name)
        devices.append(EmulatedSerialDevice(cfg, emu, link=lk, seed=emu.seed + i,
                                            keep_samples=keep_samples))
    return bench, devices
