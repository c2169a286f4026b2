"""Bench configs (TOML): buses, muxes, gyros, emulation, faults — the generic part.

A bench config says what is wired where (docs/config.md):

    [bench]       name of the array in the log
    [buses]       bus name -> Linux bus number (``1`` is /dev/i2c-1) or "emulated"
    [defaults]    part / bus / range_dps / odr_hz / dlpf for every gyro lacking them
    [[muxes]]     name, part (TCA9548A), bus, address
    [[gyros]]     name, part, bus, address, mux + channel, range_dps, odr_hz, dlpf
    [emulation]   what emulated devices measure: scenario and/or inline stimulus,
                  errors, model, spread tables (hil.scenario), seed, clock,
                  nack_errno, transaction_ns
    [[faults]]    fault injection on emulated devices: device, kind, start, ...
    [[serial]]    serial arrays (checked by ``drivers.serial.SerialConfig``)

This module checks the structure: keys, types, names, references between
tables, address clashes on a bus segment. What depends on a part (which
addresses it can have, its ranges and ODRs) is checked by ``drivers.config``,
which knows the chip tables (``hil`` imports no drivers). Every mistake is one
:class:`~hil.errors.BadInput` naming the file, the key and what was expected.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from hil.config import Section, load_toml, tomllib
from hil.errors import BadInput
from hil.scenario import Scenario, builtin_names, load_scenario

__all__ = ["BusConf", "MuxConf", "GyroConf", "FaultConf", "EmulationConf", "BenchConfig",
           "parse_bench", "load_bench", "FAULT_KINDS", "NACK_ERRNOS"]

_TOP = {"bench", "buses", "defaults", "muxes", "gyros", "emulation", "faults", "serial", "fdi"}
_BENCH = {"name"}
_DEFAULTS = {"part", "bus", "range_dps", "odr_hz", "dlpf"}
_MUX = {"name", "part", "bus", "address"}
_GYRO = {"name", "part", "bus", "address", "mux", "channel", "range_dps", "odr_hz", "dlpf"}
_EMULATION = {"scenario", "stimulus", "errors", "model", "spread", "analysis", "seed", "clock",
              "nack_errno", "transaction_ns"}
#: [emulation] keys of the serial emulator (drivers.emulated_serial), checked there
_EMULATION_SERIAL = {"faults", "clock_ppm", "clock_start_us", "seq_start"}
#: fault kinds of ``drivers.emulated.Faults``
FAULT_KINDS = ("nack", "vanish", "stuck", "spikes", "fifo_overflow")
_FAULT_KEYS = {
    "nack": {"start", "duration"},
    "vanish": {"start", "duration"},
    "stuck": {"start", "duration"},
    "spikes": {"start", "values", "every", "count"},
    "fifo_overflow": {"start", "every", "count"},
}
#: errnos an emulated bus may NACK with (ENXIO: most adapters; EREMOTEIO: i2c-bcm2835)
NACK_ERRNOS = ("ENXIO", "EREMOTEIO", "EIO", "ETIMEDOUT")
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")
_ARRAY = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class BusConf:
    """One I2C bus: ``number`` N is /dev/i2c-N; None means emulated."""

    name: str
    number: int | None

    @property
    def emulated(self) -> bool:
        return self.number is None

    def describe(self) -> str:
        return "emulated" if self.number is None else f"/dev/i2c-{self.number}"


@dataclass(frozen=True)
class MuxConf:
    name: str
    part: str
    bus: str
    address: int
    where: str


@dataclass(frozen=True)
class GyroConf:
    """One gyro chip; ``mux``/``channel`` None when it sits on the bus itself."""

    name: str
    part: str
    bus: str
    address: int
    mux: str | None
    channel: int | None
    range_dps: float | None
    odr_hz: float | None
    dlpf: int | None
    where: str

    def replace(self, **changes) -> "GyroConf":
        from dataclasses import replace

        return replace(self, **changes)


@dataclass(frozen=True)
class FaultConf:
    """One ``[[faults]]`` entry; times in seconds of the bus clock (= log time)."""

    device: str
    kind: str
    start: float
    duration: float | None = None  # nack/stuck: required; vanish: None = for good
    values: tuple[float, float, float] = (0.0, 0.0, 0.0)  # spikes, rad/s per axis
    every: float | None = None  # spikes / fifo_overflow: repeat period, s
    count: int = 1
    where: str = ""

    def instants(self) -> list[float]:
        """Start times of every occurrence (spikes, fifo_overflow)."""
        if self.every is None:
            return [self.start]
        return [self.start + i * self.every for i in range(self.count)]


@dataclass(frozen=True)
class EmulationConf:
    """What emulated devices measure: the scenario's stimulus, errors, model, spread."""

    scenario: Scenario
    seed: int = 0
    clock: str = "virtual"
    nack_errno: str = "ENXIO"
    transaction_ns: int = 0


@dataclass(frozen=True)
class BenchConfig:
    path: str
    text: str
    name: str
    buses: dict
    muxes: tuple
    gyros: tuple
    emulation: EmulationConf
    faults: tuple
    serial: tuple = ()
    where_emulation: str = ""

    def mux(self, name: str) -> MuxConf:
        for m in self.muxes:
            if m.name == name:
                return m
        raise KeyError(name)

    def gyros_on(self, bus: str) -> list[GyroConf]:
        return [g for g in self.gyros if g.bus == bus]

    def muxes_on(self, bus: str) -> list[MuxConf]:
        return [m for m in self.muxes if m.bus == bus]

    def faults_of(self, device: str) -> list[FaultConf]:
        return [f for f in self.faults if f.device == device]

    @property
    def emulated_buses(self) -> list[str]:
        return [b.name for b in self.buses.values() if b.emulated]

    @property
    def hardware_buses(self) -> list[str]:
        return [b.name for b in self.buses.values() if not b.emulated]


# --------------------------------------------------------------------------- helpers


def _int(value, where: str, *, lo: int | None = None, hi: int | None = None, what: str = "an integer",
         hex_ok: bool = False) -> int:
    if hex_ok and isinstance(value, str):
        try:
            value = int(value, 0)
        except ValueError:
            raise BadInput(f"{where}: expected {what} (e.g. 0x68), got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise BadInput(f"{where}: expected {what}, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        rng = f"{lo:#04x}..{hi:#04x}" if hex_ok else f"{lo}..{hi}"
        shown = f"{value:#04x}" if hex_ok and value >= 0 else repr(value)
        raise BadInput(f"{where}: {shown} is out of range (expected {what} in {rng})")
    return value


def _name(value, where: str, pattern=_NAME, what="a name") -> str:
    if not isinstance(value, str):
        raise BadInput(f"{where}: expected {what} (a string), got {value!r}")
    if not pattern.match(value):
        allowed = "letters, digits, '_'" + ("" if pattern is _ARRAY else " and '-'")
        raise BadInput(f"{where}: {value!r} is not a valid name (a letter, then {allowed})")
    return value


def _number(value, where: str, *, positive=False, minimum=None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"{where}: expected a number, got {value!r}")
    if positive and value <= 0:
        raise BadInput(f"{where}: must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise BadInput(f"{where}: must be >= {minimum}, got {value!r}")
    return float(value)


def _seconds(value, where: str, *, positive=False) -> float:
    """A time in seconds: a number, or a string like "250ms", "2s", "1m"."""
    if isinstance(value, str):
        from hil.units import parse_duration

        return parse_duration(value, where)
    v = _number(value, where, positive=positive, minimum=0.0)
    return v


def _array_of_tables(top: dict, key: str, where: str) -> list:
    value = top.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise BadInput(f"{where}: expected an array of tables ([[{key}]])")
    return value


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k not in ("x", "y", "z"):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


# --------------------------------------------------------------------------- parsing


def _buses(top: dict, p: str) -> dict:
    raw = top.get("buses")
    if raw is None and not top.get("gyros") and not top.get("muxes"):
        return {}
    if raw is None:
        raise BadInput(f"{p}: [buses]: missing (e.g. [buses] main = 1 for /dev/i2c-1, "
                       f"or main = \"emulated\")")
    if not isinstance(raw, dict) or not raw:
        raise BadInput(f"{p}: [buses]: expected a table of bus name = number or \"emulated\"")
    out = {}
    for name, v in raw.items():
        w = f"{p}: [buses].{name}"
        _name(name, w, what="a bus name")
        if v == "emulated":
            out[name] = BusConf(name, None)
        elif isinstance(v, int) and not isinstance(v, bool):
            out[name] = BusConf(name, _int(v, w, lo=0, hi=1023, what="a Linux I2C bus number"))
        else:
            raise BadInput(f"{w}: expected a Linux I2C bus number (1 for /dev/i2c-1) or "
                           f"\"emulated\", got {v!r}")
    return out


def _bus_of(sec: Section, buses: dict, defaults: dict) -> str:
    if "bus" in sec.data:
        name = sec.data["bus"]
        w = f"{sec.where}.bus"
    elif "bus" in defaults:
        name = defaults["bus"]
        w = f"{sec.where}.bus (from [defaults])"
    elif len(buses) == 1:
        return next(iter(buses))
    else:
        raise BadInput(f"{sec.where}.bus: missing (there are several buses: {', '.join(buses)})")
    if not isinstance(name, str):
        raise BadInput(f"{w}: expected a bus name from [buses], got {name!r}")
    if name not in buses:
        raise BadInput(f"{w}: unknown bus {name!r} (defined in [buses]: {', '.join(buses)})")
    return name


def _emulation(top: dict, p: str, base_dir: Path) -> EmulationConf:
    raw = top.get("emulation", {})
    w = f"{p}: [emulation]"
    sec = Section(raw, w, _EMULATION | _EMULATION_SERIAL)
    data: dict = {}
    if "scenario" in raw:
        sc = raw["scenario"]
        if not isinstance(sc, str):
            raise BadInput(f"{w}.scenario: expected a built-in scenario name or a path, got {sc!r}")
        if sc in builtin_names():
            text = load_scenario(sc).text
        else:
            path = Path(sc)
            if not path.is_absolute():
                path = base_dir / path
            if path.suffix != ".toml" or not path.exists():
                raise BadInput(f"{w}.scenario: unknown scenario {sc!r} (built-in: "
                               f"{', '.join(builtin_names())}; or the path of a scenario .toml)")
            load_scenario(str(path))  # its own mistakes, named in its own file
            text = path.read_text()
        data = tomllib.loads(text)
    for key in ("stimulus", "errors", "model", "spread", "analysis"):
        if key in raw:
            if not isinstance(raw[key], dict):
                raise BadInput(f"{w}.{key}: expected a table")
            data[key] = _merge(data.get(key, {}), raw[key]) if key != "stimulus" else \
                {**data.get(key, {}), **raw[key]}
    # the per-ODR-group array shape is set when the model is built; channel
    # faults of a scenario refer to its own channels and are not used here
    data.pop("faults", None)
    data["array"] = {"name": raw.get("scenario", "inline") if isinstance(raw.get("scenario"), str) else "inline"}
    scenario = Scenario.from_dict(data, w, base_dir, text="")
    seed = _int(sec.data.get("seed", 0), f"{w}.seed", lo=0, hi=2**63 - 1, what="a seed")
    clock = sec.string("clock", "virtual", choices=("virtual", "real"))
    nack = sec.string("nack_errno", "ENXIO", choices=NACK_ERRNOS)
    tx = _int(sec.data.get("transaction_ns", 0), f"{w}.transaction_ns", lo=0, hi=10**9,
              what="a time per bus transaction in ns")
    return EmulationConf(scenario, seed, clock, nack, tx)


def _fault(raw: dict, i: int, p: str, known: dict) -> FaultConf:
    w = f"{p}: [[faults]][{i}]"
    kind = raw.get("kind")
    if kind is None:
        raise BadInput(f"{w}.kind: missing (one of {', '.join(FAULT_KINDS)})")
    if kind not in FAULT_KINDS:
        raise BadInput(f"{w}.kind: expected one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    Section(raw, w, {"device", "kind"} | _FAULT_KEYS[kind])
    if "device" not in raw:
        raise BadInput(f"{w}.device: missing (the name of a gyro or mux)")
    dev = raw["device"]
    if not isinstance(dev, str):
        raise BadInput(f"{w}.device: expected a device name, got {dev!r}")
    if dev not in known:
        raise BadInput(f"{w}.device: no gyro or mux named {dev!r} (known: {', '.join(known)})")
    if not known[dev]:
        raise BadInput(f"{w}.device: {dev!r} is on a hardware bus; faults are injected "
                       f"into emulated devices only")
    if "start" not in raw:
        raise BadInput(f"{w}.start: missing (seconds of log time)")
    start = _seconds(raw["start"], f"{w}.start")
    duration = None
    if "duration" in raw:
        duration = _seconds(raw["duration"], f"{w}.duration")
        if duration <= 0:
            raise BadInput(f"{w}.duration: must be > 0, got {raw['duration']!r}")
    elif kind in ("nack", "stuck"):
        raise BadInput(f"{w}.duration: missing (seconds the {kind} fault lasts)")
    values = (0.0, 0.0, 0.0)
    if kind == "spikes":
        v = raw.get("values")
        if v is None:
            raise BadInput(f"{w}.values: missing ([dx, dy, dz] in rad/s added to one sample)")
        if (not isinstance(v, list) or len(v) != 3
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
            raise BadInput(f"{w}.values: expected [dx, dy, dz] in rad/s, got {v!r}")
        values = tuple(float(x) for x in v)
    every = None
    count = 1
    if "every" in raw:
        every = _seconds(raw["every"], f"{w}.every")
        if every <= 0:
            raise BadInput(f"{w}.every: must be > 0, got {raw['every']!r}")
        count = _int(raw.get("count", 1), f"{w}.count", lo=1, hi=100_000, what="a count")
    elif "count" in raw:
        raise BadInput(f"{w}.count: needs 'every' (the repeat period)")
    return FaultConf(dev, kind, start, duration, values, every, count, w)


def parse_bench(data: dict, path: str = "bench.toml", text: str = "",
                base_dir: Path | None = None) -> BenchConfig:
    """Check the structure of a bench config (a parsed TOML dict)."""
    p = str(path)
    base_dir = base_dir if base_dir is not None else Path(p).parent
    if not isinstance(data, dict):
        raise BadInput(f"{p}: expected a TOML table")
    if "i2c" in data:
        raise BadInput(f"{p}: i2c: I2C devices are described by [buses], [[muxes]] and [[gyros]] "
                       f"(docs/config.md)")
    unknown = sorted(set(data) - _TOP)
    if unknown:
        raise BadInput(f"{p}: {unknown[0]}: unknown top-level key (known: {', '.join(sorted(_TOP))})")
    bench = Section(data.get("bench", {}), f"{p}: [bench]", _BENCH)
    name = _name(bench.data.get("name", "gyros"), f"{p}: [bench].name", _ARRAY, "an array name")
    buses = _buses(data, p)
    dsec = Section(data.get("defaults", {}), f"{p}: [defaults]", _DEFAULTS)
    defaults = dict(dsec.data)
    if "bus" in defaults and defaults["bus"] not in buses:
        raise BadInput(f"{p}: [defaults].bus: unknown bus {defaults['bus']!r} "
                       f"(defined in [buses]: {', '.join(buses)})")

    names: dict[str, str] = {}  # device name -> where

    def claim(n: str, w: str) -> None:
        if n in names:
            raise BadInput(f"{w}.name: {n!r} is already the name of {names[n].split(': ', 1)[-1]}")
        names[n] = w

    muxes = []
    for i, raw in enumerate(_array_of_tables(data, "muxes", f"{p}: [[muxes]]")):
        w = f"{p}: [[muxes]][{i}]"
        sec = Section(raw, w, _MUX)
        if "name" not in raw:
            raise BadInput(f"{w}.name: missing")
        n = _name(raw["name"], f"{w}.name")
        claim(n, w)
        part = sec.string("part", "TCA9548A")
        bus = _bus_of(sec, buses, defaults)
        if "address" not in raw:
            raise BadInput(f"{w}.address: missing (e.g. 0x70)")
        addr = _int(raw["address"], f"{w}.address", lo=0x03, hi=0x77, what="a 7-bit I2C address",
                    hex_ok=True)
        for m in muxes:
            if m.bus == bus and m.address == addr:
                raise BadInput(f"{w}.address: 0x{addr:02x} on bus {bus!r} is already mux {m.name!r}")
        muxes.append(MuxConf(n, part, bus, addr, w))
    mux_by_name = {m.name: m for m in muxes}

    gyros = []
    for i, raw in enumerate(_array_of_tables(data, "gyros", f"{p}: [[gyros]]")):
        w = f"{p}: [[gyros]][{i}]"
        sec = Section(raw, w, _GYRO)
        if "name" not in raw:
            raise BadInput(f"{w}.name: missing")
        n = _name(raw["name"], f"{w}.name")
        claim(n, w)
        get = {k: raw[k] if k in raw else defaults.get(k) for k in ("part", "range_dps", "odr_hz", "dlpf")}
        src = {k: f"{w}.{k}" if k in raw else f"{p}: [defaults].{k}" for k in get}
        if get["part"] is None:
            raise BadInput(f"{w}.part: missing (e.g. \"MPU-6050\")")
        if not isinstance(get["part"], str):
            raise BadInput(f"{src['part']}: expected a part name, got {get['part']!r}")
        bus = _bus_of(sec, buses, defaults)
        if "address" not in raw:
            raise BadInput(f"{w}.address: missing (e.g. 0x68)")
        addr = _int(raw["address"], f"{w}.address", lo=0x03, hi=0x77, what="a 7-bit I2C address",
                    hex_ok=True)
        mux = channel = None
        if "mux" in raw:
            mux = raw["mux"]
            if not isinstance(mux, str):
                raise BadInput(f"{w}.mux: expected the name of a [[muxes]] entry, got {mux!r}")
            if mux not in mux_by_name:
                raise BadInput(f"{w}.mux: unknown mux {mux!r} "
                               f"(defined: {', '.join(mux_by_name) or 'none'})")
            if mux_by_name[mux].bus != bus:
                raise BadInput(f"{w}.mux: mux {mux!r} is on bus {mux_by_name[mux].bus!r}, "
                               f"the gyro on bus {bus!r}")
            if "channel" not in raw:
                raise BadInput(f"{w}.channel: missing (the channel of mux {mux!r})")
            channel = _int(raw["channel"], f"{w}.channel", lo=0, hi=63, what="a mux channel number")
        elif "channel" in raw:
            raise BadInput(f"{w}.channel: a channel needs a mux (set 'mux' or remove 'channel')")
        rng = None if get["range_dps"] is None else _number(get["range_dps"], src["range_dps"], positive=True)
        odr = None if get["odr_hz"] is None else _number(get["odr_hz"], src["odr_hz"], positive=True)
        dlpf = None if get["dlpf"] is None else _int(get["dlpf"], src["dlpf"], lo=0, hi=255,
                                                       what="a low-pass code")
        gyros.append(GyroConf(n, get["part"], bus, addr, mux, channel, rng, odr, dlpf, w))

    _check_addresses(gyros, muxes, mux_by_name)

    emulation = _emulation(data, p, base_dir)
    known = {g.name: buses[g.bus].emulated for g in gyros}
    known.update({m.name: buses[m.bus].emulated for m in muxes})
    faults = tuple(_fault(raw, i, p, known)
                   for i, raw in enumerate(_array_of_tables(data, "faults", f"{p}: [[faults]]")))
    for f in faults:
        if f.device in mux_by_name and f.kind not in ("nack", "vanish"):
            raise BadInput(f"{f.where}.kind: a mux can only nack or vanish, got {f.kind!r}")
    serial = tuple(_array_of_tables(data, "serial", f"{p}: [[serial]]"))
    if not gyros and not serial:
        raise BadInput(f"{p}: no devices: add [[gyros]] (I2C) or [[serial]] tables")
    return BenchConfig(p, text, name, buses, tuple(muxes), tuple(gyros), emulation, faults, serial,
                       f"{p}: [emulation]")


def _check_addresses(gyros: list, muxes: list, mux_by_name: dict) -> None:
    """Two chips answering one address at once: on one segment, or a bus chip vs a mux channel."""
    seg: dict[tuple, GyroConf] = {}
    for g in gyros:
        key = (g.bus, g.mux, g.channel, g.address)
        if key in seg:
            o = seg[key]
            where = f"bus {g.bus!r}" if g.mux is None else f"mux {g.mux!r} channel {g.channel}"
            raise BadInput(f"{g.where}.address: 0x{g.address:02x} on {where} is already used by "
                           f"{o.name!r} ({o.where.split(': ', 1)[-1]})")
        seg[key] = g
    root = {(g.bus, g.address): g for g in gyros if g.mux is None}
    for m in muxes:
        if (m.bus, m.address) in root:
            g = root[(m.bus, m.address)]
            raise BadInput(f"{g.where}.address: 0x{g.address:02x} on bus {g.bus!r} is the address "
                           f"of mux {m.name!r}")
    mux_addr = {(m.bus, m.address): m for m in muxes}
    for g in gyros:
        if g.mux is None:
            continue
        if (g.bus, g.address) in root:
            o = root[(g.bus, g.address)]
            raise BadInput(f"{g.where}.address: 0x{g.address:02x} behind mux {g.mux!r} collides with "
                           f"{o.name!r} on the bus itself whenever channel {g.channel} is open")
        if (g.bus, g.address) in mux_addr:
            raise BadInput(f"{g.where}.address: 0x{g.address:02x} behind mux {g.mux!r} collides with "
                           f"mux {mux_addr[(g.bus, g.address)].name!r} on the same bus")


def load_bench(path: str | Path) -> BenchConfig:
    """Read and check a bench config file (structure only; see ``drivers.config.load``)."""
    path = Path(path)
    data = load_toml(path)
    return parse_bench(data, str(path), path.read_text(encoding="utf-8"), path.parent)


# --------------------------------------------------------------------------- progress


class MeteredSource:
    """A recorder source wrapped to count what it delivers, for a progress line.

    Forwards ``devices``/``poll``/``close``/``take_truth``/``name``; counts
    channel-samples, samples marked MISSING (no data: a device down) and
    GAP_BEFORE flags (samples lost before them) with numpy reductions per
    block, and updates a shared :class:`BenchMeter`.
    """

    def __init__(self, source, meter: "BenchMeter") -> None:
        self.source = source
        self.meter = meter
        self.name = getattr(source, "name", "")

    def devices(self):
        return self.source.devices()

    def poll(self, now_ns: int):
        import numpy as np

        from hil.block import Status

        blocks, events = self.source.poll(now_ns)
        m = self.meter
        for b in blocks:
            m.samples += b.n * len(b.channels)
            if b.n:
                st = b.status
                m.missing += int(np.count_nonzero(st & np.uint8(Status.MISSING)))
                m.gaps += int(np.count_nonzero(st & np.uint8(Status.GAP_BEFORE)))
        m.faults += sum(1 for e in events if e.level in ("error", "fatal"))
        m.tick(self, now_ns)
        return blocks, events

    def take_truth(self):
        take = getattr(self.source, "take_truth", None)
        return take() if take is not None else []

    def close(self) -> None:
        self.source.close()

    def __getattr__(self, name: str):
        # the optional recorder-source methods, when the wrapped source has them
        if name in ("limit", "drain", "loss_counters"):
            return getattr(self.source, name)
        raise AttributeError(name)


class BenchMeter:
    """Progress of a recording: time done, samples/s, missing, gaps and faults."""

    def __init__(self, duration_s: float, label: str, *, enabled: bool | None = None) -> None:
        from hil.progress import Progress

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
        import time

        dt = (now_ns - self._now) / 1e9
        self._now = now_ns
        rate = self.samples / max(time.monotonic() - self.bar.start, 1e-9)
        self.bar.update(dt, f"{rate:,.0f} samples/s, {self.missing} missing, {self.gaps} gaps, "
                            f"{self.faults} faults")

    def close(self) -> None:
        self.bar.close()
