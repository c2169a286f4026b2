"""Bench configs (TOML): one :class:`BenchConfig`, read once by :func:`load_bench`.

A bench config says what is wired where and what emulated devices measure
(docs/config.md):

    [bench]       name of the I2C array in the log
    [buses]       bus name -> Linux bus number (``1`` is /dev/i2c-1) or "emulated",
                  or an inline table ``{ device = 1 | "emulated", clock_khz = 100 | 400 | 1000 }``
    [defaults]    part / bus / range_dps / odr_hz / dlpf for every gyro lacking them
    [[muxes]]     name, part (TCA9548A), bus, address
    [[gyros]]     name, part, bus, address, mux + channel, range_dps, odr_hz, dlpf
    [[faults]]    fault injection on emulated I2C devices: device, kind, start, ...
    [[serial]]    serial arrays (:class:`drivers.serial.SerialConfig`)
    [[iio]]       gyros bound to Linux kernel IIO drivers (:class:`drivers.iio.IIOConfig`)
    [emulation]   what emulated devices measure (:class:`EmulationConf`): scenario and
                  inline stimulus/errors/model/spread/analysis tables merged by
                  :func:`hil.bench.merge_tables`, seed, I2C clock, nack_errno,
                  transaction_ns, the serial emulator's clock_ppm, clock_start_us,
                  seq_start and [[emulation.faults]]

Everything is checked here, in one pass, before any bus or port is opened:
the structure, names and references between tables, address clashes on a bus
segment, and what only the chip tables of :mod:`drivers.chips` know (the part
exists, the address is one it can have, its range/ODR/low-pass setting, the
mux channel, the bus clock it supports). Every mistake is one
:class:`~hil.errors.BadInput` naming the file, the key and what was expected.
What is built from a config (buses, drivers, recorder sources, emulators) is
in :mod:`drivers.bench`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from drivers import chips as _chips
from hil.bench import scenario_tables
from hil.config import (ARRAY_NAME, Section, array_of_tables, int_value, load_toml, name_value,
                        number_value, seconds_value, tomllib)
from hil.errors import BadInput
from hil.scenario import Scenario

__all__ = ["BusConf", "MuxConf", "GyroConf", "FaultConf", "SerialFault", "EmulationConf", "BenchConfig",
           "load_bench", "loads", "parse_bench", "default_odr", "default_range",
           "FAULT_KINDS", "NACK_ERRNOS", "BUS_CLOCKS_KHZ", "SERIAL_FAULT_KINDS", "CHANNEL_FAULT_KINDS"]

#: Top-level tables of a bench config; ``[fdi]`` belongs to online fusion and is
#: checked there (fusion.fdi), when ``record --fuse`` or ``hil fuse`` reads it
TABLES = ("bench", "buses", "defaults", "muxes", "gyros", "faults", "serial", "iio", "emulation", "fdi")
_BENCH = {"name"}
_BUS = {"device", "clock_khz"}
_DEFAULTS = {"part", "bus", "range_dps", "odr_hz", "dlpf"}
_MUX = {"name", "part", "bus", "address"}
_GYRO = {"name", "part", "bus", "address", "mux", "channel", "range_dps", "odr_hz", "dlpf"}
_EMULATION = {"scenario", "stimulus", "errors", "model", "spread", "analysis", "shaping", "seed", "clock",
              "nack_errno", "transaction_ns", "faults", "clock_ppm", "clock_start_us", "seq_start"}
#: I2C bus clocks, kHz: Standard-mode, Fast-mode, Fast-mode Plus (NXP UM10204 Rev. 7, §3.1, table 10)
BUS_CLOCKS_KHZ = (100, 400, 1000)
DEFAULT_BUS_KHZ = 400
#: fault kinds of ``drivers.emulated.Faults`` ([[faults]], emulated I2C devices)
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
#: [[emulation.faults]] kinds: the serial link's, and the emulated gyros' channel faults
SERIAL_FAULT_KINDS = ("bitflip", "drop", "garbage", "truncate", "hangup")
CHANNEL_FAULT_KINDS = ("stuck", "spikes")
_U32 = 0xFFFFFFFF


# =========================================================================== sections


@dataclass(frozen=True)
class BusConf:
    """One I2C bus: ``number`` N is /dev/i2c-N; None means emulated. ``clock_hz``
    is its SCL clock (the emulated bus runs at it; the bus budget assumes it)."""

    name: str
    number: int | None
    clock_hz: int = DEFAULT_BUS_KHZ * 1000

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
class SerialFault:
    """One ``[[emulation.faults]]`` table of a serial kind."""

    kind: str
    start: float = 0.0
    duration: float = math.inf  # hangup: time the pty stays closed (default 1 s)
    rate: float = 10.0  # frames hit per second
    count: int | None = None  # at most this many hits
    bits: int = 1  # bitflip: bits flipped per hit
    nbytes: int = 1  # drop: bytes removed per hit; garbage: burst length (default 32)
    array: str | None = None  # only this serial array (default: all)

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "SerialFault":
        sec = Section(d, where, {"kind", "start", "duration", "rate", "count", "bits", "bytes",
                                 "array"})
        kind = sec.string("kind", choices=SERIAL_FAULT_KINDS + CHANNEL_FAULT_KINDS)
        count = sec.number("count", integer=True, minimum=1) if "count" in d else None
        default_duration = 1.0 if kind == "hangup" else math.inf
        duration = sec.number("duration", positive=True) if "duration" in d else default_duration
        return cls(kind=kind, start=sec.number("start", 0.0, minimum=0.0), duration=duration,
                   rate=sec.number("rate", 10.0, positive=True), count=count,
                   bits=sec.number("bits", 1, integer=True, minimum=1),
                   nbytes=sec.number("bytes", 32 if kind == "garbage" else 1, integer=True,
                                     minimum=1),
                   array=sec.string("array") if "array" in d else None)

    def hit_times(self, t0: float, t1: float) -> np.ndarray:
        """Times (s since the device started) of this fault's hits in [t0, t1)."""
        if self.kind == "hangup":
            return np.array([self.start]) if t0 <= self.start < t1 else np.empty(0)
        end = self.start + self.duration
        lo = max(t0, self.start)
        hi = min(t1, end)
        if hi <= lo:
            return np.empty(0)
        i0 = math.ceil((lo - self.start) * self.rate - 1e-9)
        i1 = math.ceil((hi - self.start) * self.rate - 1e-9)
        if self.count is not None:
            i1 = min(i1, self.count)
        if i1 <= i0:
            return np.empty(0)
        return self.start + np.arange(i0, i1) / self.rate


@dataclass(frozen=True)
class EmulationConf:
    """The ``[emulation]`` table: what every emulated device (I2C chip, serial
    array) measures and how its emulator behaves.

    ``tables`` are the scenario tables after the one merge rule
    (:func:`hil.bench.merge_tables`: inline keys replace the scenario's key by
    key); ``scenario`` is the emulated I2C chips' scenario (rate output, its
    ``[array]`` and channel faults unused); :meth:`scenario_for` the emulated
    array behind one serial array.
    """

    scenario: Scenario
    seed: int = 0
    clock: str = "virtual"
    nack_errno: str = "ENXIO"
    transaction_ns: int = 0
    tables: dict = field(default_factory=dict)
    base_dir: Path | None = None
    faults: tuple[SerialFault, ...] = ()
    channel_faults: tuple[dict, ...] = ()
    clock_ppm: float = 0.0
    clock_start_us: int = 0
    seq_start: int = 0
    raw: dict = field(default_factory=dict)  # the table as written (``hil init`` copies it)
    where: str = "[emulation]"

    @classmethod
    def from_dict(cls, table: dict, where: str = "[emulation]",
                  base_dir: Path | None = None) -> "EmulationConf":
        """Check an ``[emulation]`` table on its own (``where`` names it in messages)."""
        return _emulation(table, where, base_dir)

    def scenario_for(self, cfg) -> Scenario:
        """The emulated array behind one serial array (its channels, rate and units)."""
        tables = {k: v for k, v in self.tables.items() if k not in ("array", "faults")}
        array = dict(self.tables.get("array", {}))
        keep = {k: array[k] for k in ("internal_rate",) if k in array}
        tables["array"] = {"name": cfg.name, "gyros": cfg.channels, "axes": ["z"],
                           "sample_rate": float(cfg.rate),
                           "output": "z" if cfg.units == "z" else "rate", **keep}
        faults = []
        for f in self.channel_faults:
            f = dict(f)
            if f.pop("array", cfg.name) == cfg.name:
                faults.append(f)
        if faults:
            tables["faults"] = faults
        return Scenario.from_dict(tables, self.where, self.base_dir)

    def faults_for(self, array: str) -> tuple[SerialFault, ...]:
        return tuple(f for f in self.faults if f.array in (None, array))


@dataclass(frozen=True)
class BenchConfig:
    """A whole bench config, checked: I2C buses/muxes/gyros/faults, serial and IIO
    arrays, and the emulation table."""

    path: str
    text: str
    name: str
    buses: dict
    muxes: tuple
    gyros: tuple
    emulation: EmulationConf
    faults: tuple = ()
    serial: tuple = ()  # drivers.serial.SerialConfig, one per [[serial]]
    iio: tuple = ()  # drivers.iio.IIOConfig, one per [[iio]]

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


# =========================================================================== chip facts


def default_range(spec) -> float:
    """The widest full-scale range of a part."""
    return max(r.dps for r in spec.ranges)


def default_odr(spec, cap: float | None = None) -> float:
    """The part's supported ODR nearest 1 kHz (with ``cap``: nearest it, at most it;
    the slowest one when none is that slow)."""
    odrs = spec.supported_odrs()
    if cap is None:
        return min(odrs, key=lambda o: (abs(o - 1000.0), o))
    below = [o for o in odrs if o <= cap]
    return max(below) if below else min(odrs)


def _hexes(xs) -> str:
    return ", ".join(f"0x{a:02x}" for a in xs)


def _fmt(x: float) -> str:
    return f"{x:g}"


# =========================================================================== I2C tables


def _bus(name: str, v, w: str) -> BusConf:
    clock_khz = DEFAULT_BUS_KHZ
    if isinstance(v, dict):
        sec = Section(v, w, _BUS)
        if "device" not in v:
            raise BadInput(f"{w}.device: missing (a Linux I2C bus number, or \"emulated\")")
        if "clock_khz" in v:
            clock_khz = v["clock_khz"]
            if isinstance(clock_khz, bool) or clock_khz not in BUS_CLOCKS_KHZ:
                raise BadInput(f"{w}.clock_khz: expected one of {', '.join(map(str, BUS_CLOCKS_KHZ))} "
                               f"(I2C Standard-mode, Fast-mode, Fast-mode Plus), got {clock_khz!r}")
        v, w = sec.data["device"], f"{w}.device"
    if v == "emulated":
        return BusConf(name, None, int(clock_khz) * 1000)
    if isinstance(v, int) and not isinstance(v, bool):
        return BusConf(name, int_value(v, w, lo=0, hi=1023, what="a Linux I2C bus number"),
                       int(clock_khz) * 1000)
    raise BadInput(f"{w}: expected a Linux I2C bus number (1 for /dev/i2c-1) or "
                   f"\"emulated\", got {v!r}")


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
        name_value(name, w, what="a bus name")
        out[name] = _bus(name, v, w)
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


def _named(raw: dict, w: str, keys: set) -> tuple[Section, str]:
    """A ``[[muxes]]``/``[[gyros]]`` table with its keys checked, and its name."""
    sec = Section(raw, w, keys)
    if "name" not in raw:
        raise BadInput(f"{w}.name: missing")
    return sec, name_value(raw["name"], f"{w}.name")


def _address(raw: dict, w: str, example: str) -> int:
    if "address" not in raw:
        raise BadInput(f"{w}.address: missing (e.g. {example})")
    return int_value(raw["address"], f"{w}.address", lo=0x03, hi=0x77, what="a 7-bit I2C address",
                     hex_ok=True)


def _mux(raw: dict, w: str, buses: dict, defaults: dict, muxes: list) -> MuxConf:
    sec, n = _named(raw, w, _MUX)
    part = sec.string("part", "TCA9548A")
    spec = _chips.MUXES.get(part)
    if spec is None:
        raise BadInput(f"{w}.part: unknown mux part {part!r} (known: {', '.join(_chips.MUXES)})")
    bus = _bus_of(sec, buses, defaults)
    addr = _address(raw, w, "0x70")
    for m in muxes:
        if m.bus == bus and m.address == addr:
            raise BadInput(f"{w}.address: 0x{addr:02x} on bus {bus!r} is already mux {m.name!r}")
    if addr not in spec.addresses:
        raise BadInput(f"{w}.address: 0x{addr:02x} is not an address of the {spec.part} "
                       f"(expected 0x{spec.addresses[0]:02x}..0x{spec.addresses[-1]:02x})")
    return MuxConf(n, part, bus, addr, w)


def _gyro(raw: dict, w: str, p: str, buses: dict, defaults: dict, mux_by_name: dict) -> GyroConf:
    sec, n = _named(raw, w, _GYRO)
    get = {k: raw[k] if k in raw else defaults.get(k) for k in ("part", "range_dps", "odr_hz", "dlpf")}
    src = {k: f"{w}.{k}" if k in raw else f"{p}: [defaults].{k}" for k in get}
    if get["part"] is None:
        raise BadInput(f"{w}.part: missing (e.g. \"MPU-6050\")")
    if not isinstance(get["part"], str):
        raise BadInput(f"{src['part']}: expected a part name, got {get['part']!r}")
    bus = _bus_of(sec, buses, defaults)
    addr = _address(raw, w, "0x68")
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
        channel = int_value(raw["channel"], f"{w}.channel", lo=0, hi=63, what="a mux channel number")
    elif "channel" in raw:
        raise BadInput(f"{w}.channel: a channel needs a mux (set 'mux' or remove 'channel')")
    rng = None if get["range_dps"] is None else number_value(get["range_dps"], src["range_dps"],
                                                             positive=True)
    odr = None if get["odr_hz"] is None else number_value(get["odr_hz"], src["odr_hz"], positive=True)
    dlpf = None if get["dlpf"] is None else int_value(get["dlpf"], src["dlpf"], lo=0, hi=255,
                                                      what="a low-pass code")
    return GyroConf(n, get["part"], bus, addr, mux, channel, rng, odr, dlpf, w)


def _check_gyro(g: GyroConf, mux_by_name: dict) -> GyroConf:
    """What the chip tables say: part, address, mux channel, range, ODR, low-pass code;
    returns the gyro with its part canonical and its default range and ODR filled."""
    w = g.where
    try:
        spec = _chips.part(g.part)
    except KeyError:
        raise BadInput(f"{w}.part: unknown part {g.part!r} (known: {', '.join(_chips.PARTS)})") from None
    if g.address not in spec.addresses:
        raise BadInput(f"{w}.address: 0x{g.address:02x} is not an address of the {spec.part} "
                       f"(expected {_hexes(spec.addresses)})")
    if g.mux is not None:
        mspec = _chips.MUXES[mux_by_name[g.mux].part]
        if not 0 <= g.channel < mspec.channels:
            raise BadInput(f"{w}.channel: {g.channel} is not a channel of the {mspec.part} "
                           f"(expected 0..{mspec.channels - 1})")
    rng = default_range(spec) if g.range_dps is None else g.range_dps
    if not any(abs(r.dps - rng) < 1e-9 for r in spec.ranges):
        raise BadInput(f"{w}.range_dps: ±{_fmt(rng)} °/s is not a range of the {spec.part} "
                       f"(expected one of {', '.join(_fmt(r.dps) for r in spec.ranges)})")
    odr = default_odr(spec) if g.odr_hz is None else g.odr_hz
    supported = spec.supported_odrs()
    if not any(abs(o - odr) < 1e-6 for o in supported):
        raise BadInput(f"{w}.odr_hz: {_fmt(odr)} Hz is not an ODR of the {spec.part} "
                       f"(expected one of {', '.join(_fmt(o) for o in supported)})")
    if g.dlpf is not None:
        if spec.lpf_bits is not None:
            codes = [f.code for f in spec.lpfs]
        else:  # the ODR code also fixes the filter (BMI088): dlpf picks among them
            codes = [o.code for o in spec.odrs if abs(o.hz - odr) < 1e-6]
        if not codes or g.dlpf not in codes:
            raise BadInput(f"{w}.dlpf: {g.dlpf} is not a low-pass code of the {spec.part} at "
                           f"{_fmt(odr)} Hz (expected one of {', '.join(map(str, codes)) or 'none'})")
    try:
        spec.encode(rng, odr, g.dlpf)
    except ValueError as e:
        raise BadInput(f"{w}.odr_hz: {e}") from None
    return replace(g, part=spec.part, range_dps=float(rng), odr_hz=float(odr))


def _check_bus_clocks(buses: dict, gyros: list, muxes: list, p: str) -> None:
    """Every chip on a bus must support its SCL clock (``max_i2c_hz`` of the chip tables)."""
    for b in buses.values():
        on = [(g.name, _chips.part(g.part)) for g in gyros if g.bus == b.name]
        on += [(m.name, _chips.MUXES[m.part]) for m in muxes if m.bus == b.name]
        for name, spec in on:
            if b.clock_hz > spec.max_i2c_hz:
                raise BadInput(f"{p}: [buses].{b.name}.clock_khz: {b.clock_hz // 1000} kHz is faster "
                               f"than {name!r} ({spec.part}) supports ({spec.max_i2c_hz // 1000} kHz)")


def _check_addresses(gyros: list, muxes: list) -> None:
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
    start = seconds_value(raw["start"], f"{w}.start")
    duration = None
    if "duration" in raw:
        duration = seconds_value(raw["duration"], f"{w}.duration")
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
        every = seconds_value(raw["every"], f"{w}.every")
        if every <= 0:
            raise BadInput(f"{w}.every: must be > 0, got {raw['every']!r}")
        count = int_value(raw.get("count", 1), f"{w}.count", lo=1, hi=100_000, what="a count")
    elif "count" in raw:
        raise BadInput(f"{w}.count: needs 'every' (the repeat period)")
    return FaultConf(dev, kind, start, duration, values, every, count, w)


# =========================================================================== emulation


def _emulation(raw: dict, w: str, base_dir: Path | None) -> EmulationConf:
    sec = Section(raw, w, _EMULATION)
    tables, tables_dir = scenario_tables(raw, w, base_dir)
    # the I2C chips' array shape is set when the model is built (one group per ODR);
    # channel faults of a scenario refer to its own channels and are not used there;
    # [shaping] is a serial array's (an I2C part shapes by its own filter tables)
    i2c = {k: v for k, v in tables.items() if k not in ("faults", "array", "shaping")}
    sc = raw.get("scenario")
    i2c["array"] = {"name": sc if isinstance(sc, str) else "inline"}
    scenario = Scenario.from_dict(i2c, w, tables_dir, text="")
    seed = int_value(raw.get("seed", 0), f"{w}.seed", lo=0, hi=2**63 - 1, what="a seed")
    clock = sec.string("clock", "virtual", choices=("virtual", "real"))
    nack = sec.string("nack_errno", "ENXIO", choices=NACK_ERRNOS)
    tx = int_value(raw.get("transaction_ns", 0), f"{w}.transaction_ns", lo=0, hi=10**9,
                   what="a time per bus transaction in ns")
    faults_raw = raw.get("faults", [])
    if not isinstance(faults_raw, list):
        raise BadInput(f"{w}.faults: expected an array of tables ([[emulation.faults]])")
    serial_faults, channel_faults = [], list(tables.get("faults", []))
    for i, f in enumerate(faults_raw):
        fw = f"{w}.faults[{i}]"
        if not isinstance(f, dict):
            raise BadInput(f"{fw}: expected a table")
        if f.get("kind") in CHANNEL_FAULT_KINDS:
            channel_faults.append(f)
        else:
            serial_faults.append(SerialFault.from_dict(f, fw))
    ppm = sec.number("clock_ppm", 0.0)
    if abs(ppm) > 1000:
        raise BadInput(f"{w}.clock_ppm: at most 1000 ppm either way, got {ppm!r}")
    start_us = sec.number("clock_start_us", 0, integer=True, minimum=0)
    seq_start = sec.number("seq_start", 0, integer=True, minimum=0)
    for key, v in (("clock_start_us", start_us), ("seq_start", seq_start)):
        if v > _U32:
            raise BadInput(f"{w}.{key}: must fit in 32 bits, got {v}")
    return EmulationConf(scenario, seed, clock, nack, tx, tables=tables, base_dir=tables_dir,
                         faults=tuple(serial_faults), channel_faults=tuple(channel_faults),
                         clock_ppm=ppm, clock_start_us=start_us, seq_start=seq_start,
                         raw=dict(raw), where=w)


# =========================================================================== serial / IIO


def _port_overrides(port, names: list[str], path: str) -> dict[str, str]:
    """``--port PATH`` (one serial array) or ``--port NAME=PATH`` (repeatable)."""
    if port is None or port == () or port == []:
        return {}
    items = [port] if isinstance(port, str) else list(port)
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if sep and name in names:
            out[name] = value
        elif len(names) == 1 and len(items) == 1:
            out[names[0]] = item
        elif not names:
            raise BadInput(f"--port {item}: {path} has no [[serial]] array")
        else:
            raise BadInput(f"--port {item}: {path} has {len(names)} serial arrays; "
                           f"use --port NAME=PATH with NAME one of {', '.join(names)}")
    return out


def _serial(data: dict, p: str, port, reconnect) -> tuple:
    tables = data.get("serial", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise BadInput(f"{p}: serial: expected [[serial]] tables")
    names = [t.get("name") for t in tables]
    overrides = _port_overrides(port, [n for n in names if isinstance(n, str)], p)
    if not tables:
        return ()
    from drivers.serial import SerialConfig

    out = []
    for i, t in enumerate(tables):
        cfg = SerialConfig.from_dict(t, f"{p}: [[serial]][{i}]",
                                     port=overrides.get(t.get("name")), reconnect=reconnect)
        if any(c.name == cfg.name for c in out):
            raise BadInput(f"{p}: [[serial]][{i}].name: {cfg.name!r} is used by another array")
        out.append(cfg)
    return tuple(out)


def _iio(data: dict, p: str, base_dir: Path, taken: list[str]) -> tuple:
    """The ``[[iio]]`` tables, checked; array names unique across the bench."""
    tables = data.get("iio", [])
    if not tables:
        return ()
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise BadInput(f"{p}: iio: expected [[iio]] tables")
    from drivers.iio import IIOConfig

    out = []
    for i, t in enumerate(tables):
        cfg = IIOConfig.from_dict(t, f"{p}: [[iio]][{i}]", base_dir)
        if cfg.name in taken or any(c.name == cfg.name for c in out):
            raise BadInput(f"{p}: [[iio]][{i}].name: {cfg.name!r} is used by another array")
        out.append(cfg)
    return tuple(out)


# =========================================================================== whole file


def parse_bench(data: dict, path: str = "bench.toml", text: str = "", base_dir: Path | None = None, *,
                port=None, reconnect: bool | None = None) -> BenchConfig:
    """Check a whole bench config (a parsed TOML dict); ``port``/``reconnect``
    override the ``[[serial]]`` tables (``hil record --port``, ``--reconnect``)."""
    p = str(path)
    base_dir = base_dir if base_dir is not None else Path(p).parent
    if not isinstance(data, dict):
        raise BadInput(f"{p}: expected a TOML table")
    if "i2c" in data:
        raise BadInput(f"{p}: i2c: I2C devices are described by [buses], [[muxes]] and [[gyros]] "
                       f"(docs/config.md)")
    unknown = sorted(set(data) - set(TABLES))
    if unknown:
        raise BadInput(f"{p}: {unknown[0]}: unknown table (known: {', '.join(TABLES)})")
    bench = Section(data.get("bench", {}), f"{p}: [bench]", _BENCH)
    name = name_value(bench.data.get("name", "gyros"), f"{p}: [bench].name", ARRAY_NAME, "an array name")
    buses = _buses(data, p)
    defaults = dict(Section(data.get("defaults", {}), f"{p}: [defaults]", _DEFAULTS).data)
    if "bus" in defaults and defaults["bus"] not in buses:
        raise BadInput(f"{p}: [defaults].bus: unknown bus {defaults['bus']!r} "
                       f"(defined in [buses]: {', '.join(buses)})")

    names: dict[str, str] = {}  # device name -> where

    def claim(n: str, w: str) -> None:
        if n in names:
            raise BadInput(f"{w}.name: {n!r} is already the name of {names[n].split(': ', 1)[-1]}")
        names[n] = w

    muxes: list[MuxConf] = []
    for i, raw in enumerate(array_of_tables(data, "muxes", f"{p}: [[muxes]]")):
        m = _mux(raw, f"{p}: [[muxes]][{i}]", buses, defaults, muxes)
        claim(m.name, m.where)
        muxes.append(m)
    mux_by_name = {m.name: m for m in muxes}
    gyros = []
    for i, raw in enumerate(array_of_tables(data, "gyros", f"{p}: [[gyros]]")):
        g = _gyro(raw, f"{p}: [[gyros]][{i}]", p, buses, defaults, mux_by_name)
        claim(g.name, g.where)
        gyros.append(g)
    _check_addresses(gyros, muxes)
    gyros = [_check_gyro(g, mux_by_name) for g in gyros]
    _check_bus_clocks(buses, gyros, muxes, p)

    emulation = data.get("emulation", {})
    if not isinstance(emulation, dict):
        raise BadInput(f"{p}: emulation: expected an [emulation] table")
    emulation = _emulation(emulation, f"{p}: [emulation]", base_dir)
    known = {g.name: buses[g.bus].emulated for g in gyros}
    known.update({m.name: buses[m.bus].emulated for m in muxes})
    faults = tuple(_fault(raw, i, p, known)
                   for i, raw in enumerate(array_of_tables(data, "faults", f"{p}: [[faults]]")))
    for f in faults:
        if f.device in mux_by_name and f.kind not in ("nack", "vanish"):
            raise BadInput(f"{f.where}.kind: a mux can only nack or vanish, got {f.kind!r}")
    serial = _serial(data, p, port, reconnect)
    iio = _iio(data, p, base_dir, [c.name for c in serial])
    if not gyros and not serial and not iio:
        raise BadInput(f"{p}: no devices: add [[gyros]] (I2C), [[serial]] or [[iio]] tables")
    return BenchConfig(p, text, name, buses, tuple(muxes), tuple(gyros), emulation, faults, serial, iio)


def load_bench(path: str | Path, *, port=None, reconnect: bool | None = None) -> BenchConfig:
    """Read and check a bench config file, all of it, before anything is opened."""
    path = Path(path)
    data = load_toml(path)
    return parse_bench(data, str(path), path.read_text(encoding="utf-8"), path.parent,
                       port=port, reconnect=reconnect)


def loads(text: str, path: str = "bench.toml", base_dir: Path | None = None) -> BenchConfig:
    """Check a bench config given as TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"{path}: TOML syntax error: {e}") from None
    return parse_bench(data, path, text, base_dir)
