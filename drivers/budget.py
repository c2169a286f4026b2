"""I2C bus budgets: how much of a bus's time the configured chips need.

A transaction is counted in SCL clock periods (NXP UM10204 Rev. 7, "I2C-bus
specification and user manual"):

- every byte on the bus is 8 data bits and one acknowledge bit: 9 periods
  (§3.1.5, §3.1.6) — the address byte with its R/W bit (§3.1.10), a
  register pointer, a data byte;
- a START, a repeated START and a STOP condition (§3.1.4, §3.1.11) are one
  period each: at Fast-mode their set-up and hold times (t_SU;STA, t_HD;STA,
  t_SU;STO = 0.6 µs, table 10) are a quarter of the 2.5 µs bit period, and
  the bus free time t_BUF = 1.3 µs before the next START half of one; this
  counts one period for each condition, a small overestimate of none.

So an SMBus register read of n bytes (write the pointer, repeated START,
read) is ``S + 9 (address W) + 9 (pointer) + Sr + 9 (address R) + 9 n + P``
= 30 + 9 n periods, a register write of n bytes after the pointer
``S + 9 + 9 + 9 n + P`` = 20 + 9 n, and a TCA9548A control byte (no
register pointer, SCPS207F §8.5.4) 20 periods.

What a recording reads is the driver's plan (:mod:`drivers.i2c`): every
chip polled at the array's interval; each poll of a FIFO chip reads its fill
count and overflow flag, then the frames in bursts of whole frames up to 32
bytes; mux channels switched by :class:`drivers.i2c.MuxSelector` in the
driver's order. A FIFO chip read at ``odr`` samples/s thus costs per second
``polls × (status reads) + ceil(frames per poll × frame / chunk) × 30 × polls
+ 9 × odr × frame``. The load of a bus is those periods per second over its
clock; over 100 % the chips produce more than the bus can carry, and their
FIFOs overflow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from drivers import chips as _chips
from drivers.i2c import (MuxSelector, array_poll_interval_ns, chip_poll_interval_ns, fifo_chunk,
                         fifo_frames, register_reads, status_reads)

__all__ = ["BYTE_BITS", "CONDITION_BITS", "read_bits", "write_bits", "receive_bits", "combined_bits",
           "ChipLoad", "BusLoad", "bus_loads", "over_budget"]

#: SCL periods of one byte and its acknowledge bit (UM10204 §3.1.5-3.1.6)
BYTE_BITS = 9
#: SCL periods counted for a START, repeated START or STOP condition (see above)
CONDITION_BITS = 1


def read_bits(n: int) -> int:
    """A register read of ``n`` bytes: S, address+W, pointer, Sr, address+R, n bytes, P."""
    return 3 * CONDITION_BITS + BYTE_BITS * (3 + n)


def write_bits(n: int) -> int:
    """A write of ``n`` bytes after the address (pointer and data, or a mux control byte)."""
    return 2 * CONDITION_BITS + BYTE_BITS * (1 + n)


def receive_bits(n: int) -> int:
    """A read of ``n`` bytes with no pointer write: S, address+R, n bytes, P."""
    return 2 * CONDITION_BITS + BYTE_BITS * (1 + n)


def combined_bits(lengths) -> int:
    """An ``i2c_rdwr`` of messages of these lengths: one START, a repeated START
    between messages, one STOP; each message its address byte and data."""
    lengths = list(lengths)
    if not lengths:
        return 0
    return (len(lengths) + 1) * CONDITION_BITS + sum(BYTE_BITS * (1 + n) for n in lengths)


@dataclass(frozen=True)
class ChipLoad:
    """One chip's share of its bus, in SCL periods per second."""

    name: str
    part: str
    odr_hz: float
    polls_per_s: float
    status_bits_per_s: float  # fill count / overflow flag, or the polled status
    data_bits_per_s: float  # the samples, with the burst reads' overhead
    fifo_frames: int | None  # capacity, frames (None: no FIFO)

    @property
    def bits_per_s(self) -> float:
        return self.status_bits_per_s + self.data_bits_per_s


@dataclass(frozen=True)
class BusLoad:
    """What one bus must carry per second against what its clock allows."""

    bus: str
    clock_hz: int
    chips: tuple[ChipLoad, ...]
    mux_bits_per_s: float
    poll_interval_ns: int

    @property
    def bits_per_s(self) -> float:
        return sum(c.bits_per_s for c in self.chips) + self.mux_bits_per_s

    @property
    def load(self) -> float:
        """Fraction of the bus time needed (1.0 = 100 %)."""
        return self.bits_per_s / self.clock_hz

    def fifo_overflows_per_s(self, chip: ChipLoad) -> float:
        """FIFO overflows a second one chip suffers on an overloaded bus.

        The bus carries 1/load of what the chips produce, so a chip loses
        ``odr × (1 − 1/load)`` samples a second; each overflow loses a full FIFO
        (the driver flushes it), so overflows come at that rate over the FIFO's
        capacity in frames.
        """
        if self.load <= 1.0 or chip.fifo_frames is None:
            return 0.0
        return chip.odr_hz * (1.0 - 1.0 / self.load) / chip.fifo_frames

    def describe(self) -> str:
        return (f"bus {self.bus}: load {100 * self.load:.1f} % of {self.clock_hz // 1000} kHz "
                f"({self.bits_per_s / 1000:.1f} kbit/s for {len(self.chips)} gyro(s))")


def _chip(g, interval_ns: int) -> ChipLoad:
    spec = _chips.part(g.part)
    every = chip_poll_interval_ns(spec, g.odr_hz, interval_ns)
    polls = 1e9 / every
    f = spec.fifo
    if f is None:
        reads = register_reads(spec)
        if len(reads) == 1:  # status and data in one read, every poll
            status, data = 0.0, polls * read_bits(reads[0][1])
        else:
            status, data = polls * read_bits(reads[0][1]), g.odr_hz * read_bits(reads[1][1])
        return ChipLoad(g.name, spec.part, g.odr_hz, polls, status, data, None)
    status = polls * sum(read_bits(n) for _, n in status_reads(f))
    per_poll = g.odr_hz * every / 1e9 * f.frame  # FIFO bytes a poll finds
    bursts = math.ceil(per_poll / fifo_chunk(f) - 1e-9)
    data = polls * bursts * read_bits(0) + BYTE_BITS * g.odr_hz * f.frame
    return ChipLoad(g.name, spec.part, g.odr_hz, polls, status, data, fifo_frames(f))


class _CountingBus:
    """Counts the mux control writes a :class:`MuxSelector` makes."""

    def __init__(self) -> None:
        self.writes = 0

    def write_byte(self, address: int, value: int) -> None:
        self.writes += 1


def _mux_writes_per_round(cfg, bus: str) -> int:
    """Mux writes of one steady-state polling round, in the driver's chip order."""
    addr = {m.name: m.address for m in cfg.muxes_on(bus)}
    # the driver's order (drivers.i2c.I2CArray): bus chips first, then by mux and channel
    order = sorted(((None if g.mux is None else (addr[g.mux], g.channel), g.address)
                    for g in cfg.gyros_on(bus)), key=lambda k: (k[0] is not None, k[0] or (0, 0), k[1]))
    fake = _CountingBus()
    sel = MuxSelector(fake)
    for a in addr.values():
        sel.add(a)
    for mux, _ in order:  # the first round opens from an unknown state
        sel.select(mux)
    fake.writes = 0
    for mux, _ in order:
        sel.select(mux)
    return fake.writes


def bus_loads(cfg) -> list[BusLoad]:
    """The load of every I2C bus of a :class:`drivers.config.BenchConfig` with gyros."""
    out = []
    for name, b in cfg.buses.items():
        gyros = cfg.gyros_on(name)
        if not gyros:
            continue
        interval = array_poll_interval_ns([(_chips.part(g.part), g.odr_hz) for g in gyros])
        chips = tuple(_chip(g, interval) for g in gyros)
        mux = _mux_writes_per_round(cfg, name) * write_bits(1) * 1e9 / interval
        out.append(BusLoad(name, b.clock_hz, chips, mux, interval))
    return out


def _what_fits(cfg, load: BusLoad) -> str:
    """How the bus would fit: fewer of its gyros as configured, or slower ODRs."""
    gyros = cfg.gyros_on(load.bus)
    keep = len(gyros)
    while keep > 1:
        keep -= 1
        trimmed = replace(cfg, gyros=tuple(g for g in cfg.gyros if g.bus != load.bus) + tuple(gyros[:keep]))
        if next(b for b in bus_loads(trimmed) if b.bus == load.bus).load <= 1.0:
            break
    lo, hi = 0.0, 1.0  # the largest common ODR scale that fits (ODRs the parts support may be lower)
    for _ in range(30):
        mid = (lo + hi) / 2
        scaled = replace(cfg, gyros=tuple(replace(g, odr_hz=g.odr_hz * mid) if g.bus == load.bus else g
                                          for g in cfg.gyros))
        if next(b for b in bus_loads(scaled) if b.bus == load.bus).load <= 1.0:
            lo = mid
        else:
            hi = mid
    fastest = max(g.odr_hz for g in gyros)
    return (f"{keep} of its {len(gyros)} gyros as configured, or ODRs at most {100 * lo:.0f} % of "
            f"today's ({fastest * lo:.0f} Hz for {fastest:g} Hz), or more buses")


def over_budget(cfg, loads: list[BusLoad]) -> str | None:
    """One line for the first bus over 100 % (None when all fit): the bus, its
    load and what would fit."""
    for b in loads:
        if b.load > 1.0:
            return (f"{cfg.path}: [buses].{b.bus}: bus load {100 * b.load:.1f} % of its "
                    f"{b.clock_hz // 1000} kHz clock ({b.bits_per_s / 1000:.1f} kbit/s needed); "
                    f"would fit: {_what_fits(cfg, b)} (--allow-overload records it anyway, "
                    f"FIFO overflows and all)")
    return None
