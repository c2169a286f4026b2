"""Emulated I2C gyros, TCA9548A muxes and the bus that hosts them.

:class:`EmulatedBus` has the smbus2 ``SMBus`` methods the drivers use
(``read_byte_data``, ``write_byte_data``, ``read_i2c_block_data``,
``write_i2c_block_data``, ``read_byte``, ``write_byte``, ``i2c_rdwr``,
``close``, context manager), so the same driver code runs against
``smbus2.SMBus(1)`` and against this — in a user's own CI too.

Registers behave as the tables in :mod:`drivers.chips` say: reset values,
who-am-i, configuration writes that change range/ODR/filter, data registers
and FIFOs that fill at the ODR, FIFO overflow with the part's on-full
behaviour, counts that saturate at the range.  An address nobody answers
raises ``OSError(ENXIO)`` as Linux i2c adapters report a NACKed address
(Documentation/i2c/fault-codes.rst); ``nack_errno=errno.EREMOTEIO`` gives
what the Raspberry Pi's i2c-bcm2835 returns instead.

Samples are made in numpy batches ahead of the clock (a chunk per chip, not a
Python call per sample); FIFO reads slice a pre-packed byte buffer.  The
sample values come from a *source* with ``rates(t0_ns, n, odr_hz)`` returning
float64 ``[n, 3]`` rad/s for the instants ``t0_ns + i·1e9/odr_hz`` — the truth
model + error model plug in there; :class:`FunctionSource` is a simple
deterministic one.
"""

from __future__ import annotations

import errno
import math
from ctypes import memmove
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

from drivers import chips as _chips
from drivers.chips import ChipSpec, MuxSpec
from drivers.budget import combined_bits, read_bits, receive_bits, write_bits
from drivers.config import BenchConfig, load_bench
from hil.clock import RealClock, VirtualClock  # the bus's clock (re-exported: drivers.emulated API)
from hil.errors import BadInput

I2C_SMBUS_BLOCK_MAX = 32  # smbus2 / Linux i2c-dev limit for block reads
I2C_M_RD = 0x0001

__all__ = [
    "VirtualClock", "RealClock", "FunctionSource", "Faults", "EmulatedGyro", "EmulatedMux",
    "EmulatedBus", "BRINGUP_NS", "bench_clock", "clock_kind", "emulated_buses", "model_hub",
]


# =========================================================================== sources


def _splitmix(x: np.ndarray) -> np.ndarray:
    """Counter-based 64-bit hash (splitmix64 finaliser), vectorised."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _set_flag(regs: bytearray, where: tuple[int, int], on: bool) -> None:
    """Set or clear the status bits ``mask`` of register ``reg`` (``where`` = (reg, mask))."""
    reg, mask = where
    if on:
        regs[reg] |= mask
    else:
        regs[reg] &= ~mask & 0xFF

class FunctionSource:
    """Rates from a function of time plus seeded white noise.

    ``fn(t_s) -> [n, 3] or [n]`` in rad/s (``t_s`` float64 seconds).  The
    noise of a sample is a hash of ``(seed, axis, t_ns)``: the same instant
    always gets the same value, however the samples are batched.
    """

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray] | None = None,
                 noise_rad_s: float = 0.0, seed: int = 0):
        self.fn = fn
        self.noise = float(noise_rad_s)
        self.seed = int(seed)

    def rates(self, t0_ns: int, n: int, odr_hz: float) -> np.ndarray:
        t_ns = t0_ns + np.floor(np.arange(n) * (1e9 / odr_hz)).astype(np.int64)
        out = np.zeros((n, 3))
        if self.fn is not None:
            v = np.asarray(self.fn(t_ns * 1e-9), dtype=np.float64)
            out += v.reshape(n, -1) if v.ndim > 1 else v[:, None]
        if self.noise:
            key = t_ns.astype(np.uint64)[:, None] * np.uint64(4) + np.arange(1, 4, dtype=np.uint64)
            key = key ^ np.uint64((self.seed * 0x632BE59BD9B4E019) & 0xFFFFFFFFFFFFFFFF)
            h1 = _splitmix(key)
            h2 = _splitmix(h1)
            u1 = ((h1 >> np.uint64(11)).astype(np.float64) + 0.5) / 2.0 ** 53
            u2 = (h2 >> np.uint64(11)).astype(np.float64) / 2.0 ** 53
            out += self.noise * np.sqrt(-2.0 * np.log(u1)) * np.cos(2 * np.pi * u2)
        return out


# =========================================================================== faults


def _windows(ws) -> tuple[tuple[int, int], ...]:
    out = []
    for w in ws or ():
        a, b = w
        out.append((int(a), int(b) if b is not None else 2 ** 62))
    return tuple(sorted(out))


@dataclass
class Faults:
    """Fault injection for one emulated device; times in ns of the bus clock.

    nack:          windows ``(t0, t1)`` during which every transaction NACKs
                   (the chip keeps running: its FIFO fills and may overflow).
    vanish:        windows during which the device is gone; when it comes
                   back it has been power-cycled (registers at reset values).
                   ``t1 = None``: gone for good.
    stuck:         windows during which the output repeats the last value
                   before the window.
    spikes:        ``(t, [dx, dy, dz])`` rad/s added to the first sample at
                   or after ``t``.
    fifo_overflow: instants at which the FIFO loses its content as on an
                   overflow (overflow flag set).
    """

    nack: Sequence = ()
    vanish: Sequence = ()
    stuck: Sequence = ()
    spikes: Sequence = ()
    fifo_overflow: Sequence = ()

    def __post_init__(self):
        self.nack = _windows(self.nack)
        self.vanish = _windows(self.vanish)
        self.stuck = _windows(self.stuck)
        self.spikes = tuple(sorted((int(t), tuple(float(x) for x in v)) for t, v in self.spikes))
        self.fifo_overflow = tuple(sorted(int(t) for t in self.fifo_overflow))


# =========================================================================== devices


def _in_windows(windows, t: int) -> tuple[bool, int]:
    """Whether ``t`` is inside one of the ``(start, end)`` windows, and the next
    time that answer can change."""
    inside, nxt = False, 2 ** 62
    for a, b in windows:
        if a <= t < b:
            inside = True
            nxt = min(nxt, b)
        elif t < a:
            nxt = min(nxt, a)
    return inside, nxt


class _Device:
    """Common part of emulated devices: address, mux position, faults."""

    def __init__(self, address: int, mux: tuple[int, int] | None, faults: Faults | None, name: str):
        self.address = int(address)
        self.mux = None if mux is None else (int(mux[0]), int(mux[1]))
        self.faults = faults or Faults()
        self.name = name
        self._nack_errno = errno.ENXIO
        # fast path: faults are re-evaluated only when the clock passes _fault_next
        self._fault_next = -1
        self._unreachable = False
        self._gone = False
        self._last_eval = -1

    def _eval_faults(self, t: int) -> None:
        gone, nxt_v = _in_windows(self.faults.vanish, t)
        unreachable, nxt_n = _in_windows(self.faults.nack, t)
        nxt = min(nxt_v, nxt_n)
        came_back = any(self._last_eval < b <= t for a, b in self.faults.vanish)
        self._last_eval = t
        if came_back and not gone:
            self.power_cycle(t)
        self._gone = gone
        self._unreachable = unreachable or gone
        self._fault_next = nxt

    def check(self, t: int) -> None:
        if t >= self._fault_next:
            self._eval_faults(t)
        if self._unreachable:
            raise OSError(self._nack_errno, f"{self.name} at 0x{self.address:02x}: no ACK "
                          f"({'vanished' if self._gone else 'NACK burst'})")

    def power_cycle(self, t: int) -> None:  # pragma: no cover - overridden
        pass


class EmulatedMux(_Device):
    """A TCA9548A (or another :class:`~drivers.chips.MuxSpec` part)."""

    def __init__(self, address: int = 0x70, part: str | MuxSpec = "TCA9548A",
                 faults: Faults | None = None, name: str | None = None):
        self.spec = part if isinstance(part, MuxSpec) else _chips.MUXES[part]
        if address not in self.spec.addresses:
            raise ValueError(f"{self.spec.part} cannot be at 0x{address:02x}")
        super().__init__(address, None, faults, name or f"{self.spec.part}@0x{address:02x}")
        self.control = self.spec.reset_value
        self.bus: EmulatedBus | None = None

    def power_cycle(self, t: int) -> None:
        self.control = self.spec.reset_value
        if self.bus is not None:
            self.bus._rebuild(self)

    def write_control(self, value: int) -> None:
        value &= (1 << self.spec.channels) - 1
        if value == self.control:
            return
        self.control = value
        if self.bus is not None:
            self.bus._rebuild(self)

    # a mux has no sub-address: every byte written is the control value (the
    # last one is kept, SCPS207F §8.5.4) and every byte read is the control value
    def read(self, reg: int, n: int, t: int) -> list:
        self.check(t)
        return [self.control] * n

    def write(self, reg: int, data, t: int) -> None:
        self.check(t)
        self.write_control(list(data)[-1] if len(data) else reg)


class EmulatedGyro(_Device):
    """One emulated gyro chip whose registers follow its :class:`ChipSpec`.

    Parameters
    ----------
    part:      part name (``"MPU-6050"``) or a spec from :mod:`drivers.chips`.
    address:   7-bit address (must be one the part can have).
    mux:       ``(mux_address, channel)`` or None for the bus itself.
    source:    object with ``rates(t0_ns, n, odr_hz)`` (default: zero rate).
    faults:    :class:`Faults`.
    phase_ns:  instant of the chip's sample 0 (its internal clock phase).
    record:    keep every sample that entered the FIFO (or the data
               registers) in :attr:`log` for tests: chip sample indices,
               times, true rates and counts.
    chunk:     samples generated per batch.
    shaping:   shape the output as the part does (:meth:`ChipSpec.output_shaping`
               at the configured ODR and low-pass code): the source is sampled at
               the rate the part's filter runs at, filtered by the modelled
               low-pass, decimated to the ODR, then quantised to the range's LSB.
               Off: the source is sampled at the ODR and only quantised.
    """

    def __init__(self, part: str | ChipSpec, address: int | None = None, *,
                 mux: tuple[int, int] | None = None, source=None, faults: Faults | None = None,
                 phase_ns: int = 0, record: bool = False, chunk: int = 1024,
                 name: str | None = None, shaping: bool = False):
        self.spec = part if isinstance(part, ChipSpec) else _chips.part(part)
        address = self.spec.addresses[0] if address is None else address
        if address not in self.spec.addresses:
            raise ValueError(f"{self.spec.part} cannot be at 0x{address:02x} "
                             f"(its addresses: {', '.join(f'0x{a:02x}' for a in self.spec.addresses)})")
        super().__init__(address, mux, faults, name or f"{self.spec.part}@0x{address:02x}")
        self.source = source if source is not None else FunctionSource()
        self.phase_ns = int(phase_ns)
        self.record = record
        self.chunk = int(chunk)
        self.shaping = bool(shaping)
        self.log: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (index, rates, counts)
        f = self.spec.fifo
        self._fifo = f
        self._frame = f.frame if f is not None else 6
        self._fifo_data_reg = f.data_reg if f is not None else -1
        self._autoinc = self.spec.autoinc_bit
        self.power_cycle(0)

    # ------------------------------------------------------------------ state

    def power_cycle(self, t: int) -> None:
        """Registers to reset values, FIFO off, sample clock re-phased to ``t``."""
        self.regs = bytearray(256)
        for r, v in self.spec.reset_values.items():
            self.regs[r] = v
        self._ptr = 0
        self._t_adv = -1
        self._odr = None
        self._lsb = None
        self._code = None
        self._shaper = None
        self._t0 = t + self.phase_ns  # sample n at _t0 + floor(n·1e9/odr)
        self._n_seen = 0  # chip samples processed so far
        self._g0 = 0  # first chip sample held in the buffers
        self._counts = np.zeros((0, 3), np.int16)
        self._rates = np.zeros((0, 3))
        self._frames = np.zeros((0, self._fifo.frame if self._fifo else 6), np.uint8)
        self._flat = self._frames.reshape(-1)
        self._segs: list[list[int]] = []  # FIFO content: [start, end) chip-sample ranges
        self._head = 0  # bytes already read/dropped from the first frame of the first segment
        self._fifo_on = False
        self._fifo_policy = "bypass"
        self._halted = False
        self._ovf_flag = False
        self._lost = 0
        self._last_byte = 0
        self._last_read_n = 0  # data registers: chip samples seen at the last data read
        self._drdy = False
        self._overrun = False
        self._next_force = 0
        self._stuck_value: dict[int, np.ndarray] = {}
        self._reconfigure(t)

    def _reconfigure(self, t: int) -> None:
        spec = self.spec
        rng, odr, _ = spec.decode(lambda r: self.regs[r])
        powered = self._powered()
        new_odr = odr if powered else None
        new_lsb = rng.lsb_per_dps if rng is not None else None
        new_code = spec.filter_code(lambda r: self.regs[r]) if self.shaping else None
        if new_odr != self._odr or new_lsb != self._lsb or new_code != self._code:
            self._advance(t)
            self._t_adv = -1
            # restart the sample clock at the change; drop buffered future samples
            if new_odr != self._odr:
                if new_odr is not None:  # first sample one period (+ phase) after the change
                    per = int(1e9 / new_odr)
                    self._t0 = t + per + self.phase_ns % per
                self._n_seen = 0
                self._g0 = 0
                self._segs = []
                self._head = 0
                self._last_read_n = 0
            else:
                self._g0 = self._n_seen
            self._counts = np.zeros((0, 3), np.int16)
            self._rates = np.zeros((0, 3))
            self._frames = np.zeros((0, self._frames.shape[1]), np.uint8)
            self._flat = self._frames.reshape(-1)
            self._odr = new_odr
            self._lsb = new_lsb
            self._code = new_code
            self._shaper = self._output_chain()
            if self._segs:  # keep FIFO content consistent with the dropped buffers
                self._segs = []
                self._head = 0
        self._update_fifo_state(t)

    def _output_chain(self):
        """A fresh :class:`hil.shaping.Shaper` of three axes at the configured setting
        (None when shaping is off, the gyro is off, or the setting has neither a
        filter nor a decimation)."""
        if not self.shaping or self._odr is None:
            return None
        from hil.shaping import Shaper

        sh = self.spec.output_shaping(self._odr, self._code)
        if sh.bandwidth_hz is None and sh.decimation == 1:
            return None
        return Shaper(sh, 3)

    def _source_rates(self, t0: int, m: int) -> np.ndarray:
        """``m`` output samples from the source, through the output chain if there is one.

        Output sample n is the filter's output at its input sample n·d (d the
        decimation): the source is asked for m·d samples at the filter's rate from
        the instant of the first output sample. The filter state carries over
        from one batch to the next."""
        sh = self._shaper
        if sh is None:
            return np.asarray(self.source.rates(t0, m, self._odr), dtype=np.float64).reshape(m, 3)
        d = sh.shaping.decimation
        fine = np.asarray(self.source.rates(t0, m * d, sh.shaping.rate_hz), dtype=np.float64)
        return sh.process(fine.reshape(m * d, 3))

    def _powered(self) -> bool:
        """Gyro sampling: the spec's ``run_when`` fields hold."""
        return all(b.get(self.regs[b.reg]) == v for b, v in self.spec.run_when)

    def _update_fifo_state(self, t: int) -> None:
        f = self._fifo
        if f is None:
            return
        on = all((b.get(self.regs[b.reg]) == v) for b, v in f.active_when)
        policy = f.on_full
        if f.mode_bits is not None:
            policy = f.modes.get(f.mode_bits.get(self.regs[f.mode_bits.reg]), "bypass")
            on = on and policy != "bypass"
        if f.batch_bits is not None:
            on = on and f.batch_bits.get(self.regs[f.batch_bits.reg]) != 0
        on = on and self._odr is not None
        if on and not self._fifo_on:
            self._advance(t)
            self._segs = [[self._n_seen, self._n_seen]]
            self._head = 0
            self._halted = False
        elif not on and self._fifo_on:
            self._segs = []
            self._head = 0
        self._fifo_on = on
        self._fifo_policy = policy

    # ------------------------------------------------------------------ samples

    def _n_at(self, t: int) -> int:
        """Number of chip samples taken at or before ``t``."""
        if self._odr is None or t < self._t0:
            return self._n_seen
        return int((t - self._t0) * self._odr // 1e9) + 1

    def _time_of(self, n: np.ndarray) -> np.ndarray:
        return self._t0 + np.floor(n * (1e9 / self._odr)).astype(np.int64)

    def _ensure(self, n_end: int) -> None:
        """Generate samples up to chip index ``n_end`` (exclusive), a chunk at a time."""
        g_end = self._g0 + self._counts.shape[0]
        if n_end <= g_end:
            return
        keep_from = self._n_seen - 1
        if self._segs:
            keep_from = min(keep_from, self._segs[0][0])
        keep_from = max(keep_from, self._g0)
        if keep_from >= g_end:  # nothing worth keeping: restart the buffer
            self._g0 = g_end = max(keep_from, g_end)
            kept_c = self._counts[:0]
            kept_r = self._rates[:0]
            kept_f = self._frames[:0]
        else:
            k = keep_from - self._g0
            kept_c, kept_r, kept_f = self._counts[k:], self._rates[k:], self._frames[k:]
            self._g0 = keep_from
        m = max(n_end - g_end, self.chunk)
        idx = np.arange(g_end, g_end + m, dtype=np.int64)
        t = self._time_of(idx)
        rates = self._apply_faults(t, self._source_rates(int(t[0]), m))
        counts = np.clip(np.rint(rates * (self._lsb / _chips.DEG)), -32768, 32767).astype(np.int16)
        self._counts = np.concatenate([kept_c, counts])
        self._rates = np.concatenate([kept_r, rates])
        if self._fifo is not None:
            self._frames = np.concatenate([kept_f, self._pack(counts)])
            self._flat = self._frames.reshape(-1)

    def _apply_faults(self, t: np.ndarray, rates: np.ndarray) -> np.ndarray:
        fl = self.faults
        if not fl.stuck and not fl.spikes:
            return rates
        rates = rates.copy()
        for a, b in fl.stuck:
            sel = (t >= a) & (t < b)
            if sel.any():
                if a not in self._stuck_value:
                    n_before = max(0, math.ceil((a - self._t0) * self._odr / 1e9) - 1)
                    t_b = int(self._time_of(np.array([n_before]))[0])
                    self._stuck_value[a] = self.source.rates(t_b, 1, self._odr)[0]
                rates[sel] = self._stuck_value[a]
        for ts, v in fl.spikes:
            i = np.searchsorted(t, ts)
            if i < t.shape[0] and (i > 0 or t[0] - ts < 1e9 / self._odr):
                rates[i] += v
        return rates

    def _pack(self, counts: np.ndarray) -> np.ndarray:
        f = self._fifo
        m = counts.shape[0]
        frames = np.zeros((m, f.frame), np.uint8)
        for off, val in f.frame_fill:
            frames[:, off] = val
        dt = ">i2" if self.spec.byteorder == ">" else "<i2"
        frames[:, f.gyro_at:f.gyro_at + 6] = counts.astype(dt).view(np.uint8).reshape(m, 6)
        return frames

    def _advance(self, t: int) -> None:
        """Bring the chip to time ``t``: new samples enter the FIFO / data registers."""
        if t == self._t_adv or self._odr is None:
            return
        self._t_adv = t
        n = self._n_at(t)
        if self._next_force < len(self.faults.fifo_overflow):
            self._forced_overflows(t)
        a = self._n_seen
        if n <= a:
            return
        self._n_seen = n
        if self._fifo_on and not self._halted:
            self._fifo_push(a, n)
        elif self.record and self._fifo is None:
            pass  # data-register reads are logged at read time
        new = n - self._last_read_n
        self._drdy = new > 0
        self._overrun = self._overrun or new > 1

    def _forced_overflows(self, t: int) -> None:
        fo = self.faults.fifo_overflow
        while self._next_force < len(fo) and fo[self._next_force] <= t:
            tf = fo[self._next_force]
            self._next_force += 1
            n = self._n_at(tf)
            if self._fifo_on and n > self._n_seen:
                self._fifo_push(self._n_seen, n)
                self._n_seen = n
            if self._fifo_on and self._segs:
                self._lost += self._content_frames()
                end = self._segs[-1][1]
                self._segs = [[end, end]]
                self._head = 0
                self._ovf_flag = True

    def _content_bytes(self) -> int:
        fr = self._fifo.frame
        return sum(b - a for a, b in self._segs) * fr - self._head

    def _content_frames(self) -> int:
        return sum(b - a for a, b in self._segs)

    def _fifo_push(self, a: int, b: int) -> None:
        f = self._fifo
        cap = f.capacity_bytes
        fr = f.frame
        policy = self._fifo_policy
        if policy == "drop_oldest":
            seg = self._segs[-1]
            if seg[1] == a:
                seg[1] = b
            else:
                self._segs.append([a, b])
            if self.record:
                self._log(a, b)
            excess = self._content_bytes() - cap
            if excess > 0:
                self._ovf_flag = True
                if not f.byte_granular:
                    excess = -(-excess // fr) * fr
                self._drop_bytes(excess)
        else:  # drop_new / halt
            room = (cap - self._content_bytes()) // fr
            take = min(b - a, max(room, 0))
            if take > 0:
                seg = self._segs[-1]
                if seg[1] == a:
                    seg[1] = a + take
                else:
                    self._segs.append([a, a + take])
                if self.record:
                    self._log(a, a + take)
            if take < b - a:
                self._ovf_flag = True
                self._lost += b - a - take
                if policy == "halt":
                    self._halted = True

    def _drop_bytes(self, nbytes: int) -> None:
        fr = self._fifo.frame
        self._lost += nbytes // fr
        while nbytes > 0 and self._segs:
            a, b = self._segs[0]
            avail = (b - a) * fr - self._head
            if nbytes >= avail:
                nbytes -= avail
                self._head = 0
                if len(self._segs) > 1:
                    self._segs.pop(0)
                else:
                    self._segs[0] = [b, b]
                    break
            else:
                pos = self._head + nbytes
                self._segs[0][0] = a + pos // fr
                self._head = pos % fr
                nbytes = 0

    def _log(self, a: int, b: int) -> None:
        self._ensure(b)
        i, j = a - self._g0, b - self._g0
        self.log.append((np.arange(a, b), self._rates[i:j].copy(), self._counts[i:j].copy()))

    def fifo_read(self, n: int) -> list:
        """``n`` bytes out of the FIFO (already advanced to now)."""
        out = bytearray()
        fr = self._fifo.frame
        while n > 0 and self._segs:
            a, b = self._segs[0]
            avail = (b - a) * fr - self._head
            if avail <= 0:
                if len(self._segs) > 1:
                    self._segs.pop(0)
                    self._head = 0
                    continue
                break
            k = min(n, avail)
            self._ensure(b)
            start = (a - self._g0) * fr + self._head
            out += self._flat[start:start + k].tobytes()
            n -= k
            pos = self._head + k
            self._segs[0][0] = a + pos // fr
            self._head = pos % fr
        if out:
            self._last_byte = out[-1]
        if n > 0:
            e = self._fifo.empty_byte
            out += bytes([self._last_byte if e is None else e]) * n
        if self._halted and self._content_bytes() == 0:
            pass  # halt mode stays halted until the FIFO is reset
        return list(out)

    # ------------------------------------------------------------------ registers

    def _dynamic(self) -> None:
        """Write the live values (data, status, FIFO count) into ``regs``."""
        spec = self.spec
        regs = self.regs
        f = self._fifo
        if f is not None:
            cnt = self._content_bytes() if self._fifo_on or self._segs else 0
            if f.count_unit == "frames":
                cnt //= f.frame
            cnt &= f.count_mask
            # count bits only (flags sharing these registers are set below)
            regs[f.count_reg:f.count_reg + f.count_len] = cnt.to_bytes(
                f.count_len, "big" if f.count_order == ">" else "little")
            _set_flag(regs, f.overflow, self._ovf_flag)
            if f.lost_count_reg is not None:
                lost = min(self._lost, 0xFFFF)
                regs[f.lost_count_reg] = lost & 0xFF
                regs[f.lost_count_reg + 1] = lost >> 8
        _set_flag(regs, spec.drdy, self._drdy)
        if spec.overrun is not None:
            _set_flag(regs, spec.overrun, self._overrun)
        if self._odr is not None and self._n_seen > 0:
            self._ensure(self._n_seen)
            c = self._counts[self._n_seen - 1 - self._g0]
            dt = ">i2" if spec.byteorder == ">" else "<i2"
            regs[spec.gyro_reg:spec.gyro_reg + 6] = c.astype(dt).tobytes()

    def read(self, reg: int, n: int, t: int) -> list:
        """A register read of ``n`` bytes from ``reg`` at time ``t`` (one transaction)."""
        if t >= self._fault_next or self._unreachable:
            self.check(t)
        if t != self._t_adv:
            self._advance(t)
        if reg == self._fifo_data_reg:
            self._ptr = reg
            segs = self._segs
            if len(segs) == 1:  # fast path: one contiguous run of samples
                seg = segs[0]
                a, b = seg
                fr = self._frame
                head = self._head
                if n <= (b - a) * fr - head and b <= self._g0 + self._counts.shape[0]:
                    start = (a - self._g0) * fr + head
                    out = self._flat[start:start + n].tolist()
                    pos = head + n
                    seg[0] = a + pos // fr
                    self._head = pos % fr
                    self._last_byte = out[-1]
                    return out
            return self.fifo_read(n)
        inc = True
        if self._autoinc:
            inc = bool(reg & self._autoinc)
            reg &= ~self._autoinc & 0xFF
        self._dynamic()
        spec = self.spec
        if inc:
            out = self.regs[reg:reg + n]
            if len(out) < n:
                out += bytes(n - len(out))
            touched = range(reg, reg + n)
        else:
            out = bytes([self.regs[reg]]) * n
            touched = (reg,)
        self._ptr = reg + (n if inc else 0)
        # side effects of reading
        g = spec.gyro_reg
        if reg < g + 6 and reg + (n if inc else 1) > g:
            if self.record and self._fifo is None and self._drdy and self._n_seen > 0:
                self._log(self._n_seen - 1, self._n_seen)
            self._last_read_n = self._n_seen
            self._drdy = False
            self._overrun = False
        if spec.drdy_clear_on_read and spec.drdy[0] in touched:
            self._drdy = False
            self._last_read_n = self._n_seen
        f = self._fifo
        if f is not None and f.overflow_clear_on_read and f.overflow[0] in touched:
            self._ovf_flag = False
        return list(out)

    def write(self, reg: int, data: bytes | list, t: int) -> None:
        """A register write (auto-incrementing for several bytes)."""
        self.check(t)
        self._advance(t)
        if self._autoinc:
            reg &= ~self._autoinc & 0xFF
        spec = self.spec
        f = self._fifo
        for i, v in enumerate(data):
            r = reg + i
            v &= 0xFF
            if r == spec.whoami_reg:
                continue
            if any(w.reg == r and ((v & w.value) if w.value & (w.value - 1) == 0 else v == w.value)
                   for w in spec.reset):
                self.power_cycle(t)
                return
            v |= spec.readonly_bits.get(r, 0)
            self.regs[r] = v
            if f is not None:
                flushed = False
                if f.flush_bits is not None and r == f.flush_bits.reg and f.flush_bits.get(v):
                    self.regs[r] = f.flush_bits.put(v, 0)
                    flushed = True
                if f.flush_on_write is not None and r == f.flush_on_write:
                    flushed = True
                if flushed:
                    self._fifo_flush()
            self._reconfigure(t)

    def _fifo_flush(self) -> None:
        end = self._n_seen
        self._segs = [[end, end]] if self._fifo_on else []
        self._head = 0
        self._halted = False
        self._ovf_flag = False
        self._lost = 0


# =========================================================================== bus


class EmulatedBus:
    """An I2C bus with emulated chips and muxes, used through smbus2's methods.

    ``EmulatedBus(devices=[EmulatedGyro(...), ...], muxes=[EmulatedMux(0x70)],
    clock=VirtualClock())``.  A chip with ``mux=(0x70, 3)`` answers only while
    channel 3 of the mux at 0x70 is open; a chip with ``mux=None`` always.
    Two chips answering one address at the same time (two open channels, or a
    bus chip and a chip behind an open channel) both drive the bus: reads
    return the wired-AND of their bytes, writes reach both — as on real
    open-drain wiring.  A static clash (two chips at one address on one
    segment, or a bus chip at an address also used behind a mux) is rejected
    unless ``allow_collisions=True``.
    """

    def __init__(self, devices: Iterable[EmulatedGyro] = (), muxes: Iterable[EmulatedMux] = (),
                 clock: VirtualClock | RealClock | None = None, *, nack_errno: int = errno.ENXIO,
                 allow_collisions: bool = False, bus: int | str = "emulated",
                 clock_hz: int | None = None):
        self.clock = clock if clock is not None else VirtualClock()
        # SCL clock: on a virtual clock each transaction takes its SCL periods
        # (drivers.budget) of virtual time; None: an ideal bus
        self.clock_hz = clock_hz
        self._timed = clock_hz is not None and getattr(self.clock, "virtual", False)
        self.bus_bits = 0  # SCL periods the bus has been busy
        self.devices = list(devices)
        self.muxes = {m.address: m for m in muxes}
        self.nack_errno = nack_errno
        self.bus = bus
        self.transactions = 0
        for m in self.muxes.values():
            m.bus = self
            m._nack_errno = nack_errno
        seen: dict[tuple, EmulatedGyro] = {}
        root = {d.address for d in self.devices if d.mux is None} | set(self.muxes)
        for d in self.devices:
            d._nack_errno = nack_errno
            if d.mux is not None:
                if d.mux[0] not in self.muxes:
                    raise ValueError(f"{d.name}: no mux at 0x{d.mux[0]:02x}")
                if not 0 <= d.mux[1] < self.muxes[d.mux[0]].spec.channels:
                    raise ValueError(f"{d.name}: mux channel {d.mux[1]} out of range")
            key = (d.mux, d.address)
            if key in seen and not allow_collisions:
                raise ValueError(f"{d.name} and {seen[key].name} share address 0x{d.address:02x} "
                                 f"on the same segment")
            seen[key] = d
            if d.mux is not None and d.address in root and not allow_collisions:
                raise ValueError(f"{d.name}: address 0x{d.address:02x} behind mux 0x{d.mux[0]:02x} "
                                 f"collides with a device on the bus itself whenever the channel is open")
        if len({d.address for d in self.devices if d.mux is None} & set(self.muxes)):
            raise ValueError("a chip and a mux share an address")
        self._vis: dict[int, object] = {}
        self._ptr: dict[int, int] = {}
        self._closed = False
        self._rebuild()

    # ---------------------------------------------------------------- topology

    def _rebuild(self, mux: "EmulatedMux | None" = None) -> None:
        """Recompute who answers which address (only ``mux``'s channels when given)."""
        if mux is None or not hasattr(self, "_answer"):
            self._behind = {}
            self._answer: dict[int, list] = {}
            self._open = {a: 0 for a in self.muxes}
            for m in self.muxes.values():
                self._answer.setdefault(m.address, []).append(m)
            for d in self.devices:
                if d.mux is None:
                    self._answer.setdefault(d.address, []).append(d)
                else:
                    self._behind.setdefault(d.mux, []).append(d)
            self._vis = {}
            touched = set(self._answer)
            muxes = list(self.muxes.values())
        else:
            touched = set()
            muxes = [mux]
        for m in muxes:
            old, new = self._open.get(m.address, 0), m.control
            for ch in range(m.spec.channels):
                bit = 1 << ch
                if (old ^ new) & bit:
                    for d in self._behind.get((m.address, ch), ()):
                        lst = self._answer.setdefault(d.address, [])
                        if new & bit:
                            lst.append(d)
                        else:
                            lst.remove(d)
                        touched.add(d.address)
            self._open[m.address] = new
        for a in touched:
            ds = self._answer.get(a, [])
            if not ds:
                self._vis.pop(a, None)
            else:
                self._vis[a] = ds[0] if len(ds) == 1 else _Collision(list(ds))

    def _dev(self, addr: int):
        dev = self._vis.get(addr)
        if dev is None:
            raise OSError(self.nack_errno, f"no device answers at 0x{addr:02x} on bus {self.bus}")
        return dev

    def _t(self, bits: int) -> int:
        """Time of a transaction of ``bits`` SCL periods (the bus busy for them)."""
        self.transactions += 1
        t = self.clock.transaction()
        if self._timed:
            before = self.bus_bits * 1_000_000_000 // self.clock_hz
            self.bus_bits += bits
            self.clock.advance(self.bus_bits * 1_000_000_000 // self.clock_hz - before)
        return t

    # ---------------------------------------------------------------- SMBus API

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force=None) -> list:
        if length > I2C_SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {I2C_SMBUS_BLOCK_MAX} bytes")
        dev = self._vis.get(i2c_addr)
        if dev is None:
            dev = self._dev(i2c_addr)
        return dev.read(register, length, self._t(read_bits(length)))

    def read_byte_data(self, i2c_addr: int, register: int, force=None) -> int:
        return self._dev(i2c_addr).read(register, 1, self._t(read_bits(1)))[0]

    def read_word_data(self, i2c_addr: int, register: int, force=None) -> int:
        b = self._dev(i2c_addr).read(register, 2, self._t(read_bits(2)))
        return b[0] | (b[1] << 8)

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self._dev(i2c_addr).write(register, [value], self._t(write_bits(2)))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data, force=None) -> None:
        if len(data) > I2C_SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {I2C_SMBUS_BLOCK_MAX} bytes")
        self._dev(i2c_addr).write(register, list(data), self._t(write_bits(1 + len(data))))

    def write_byte(self, i2c_addr: int, value: int, force=None) -> None:
        dev = self._dev(i2c_addr)
        t = self._t(write_bits(1))
        if isinstance(dev, EmulatedMux):
            dev.check(t)
            dev.write_control(value)
        else:
            dev.check(t)
            self._ptr[i2c_addr] = value  # sets the register pointer
            dev._ptr = value

    def read_byte(self, i2c_addr: int, force=None) -> int:
        dev = self._dev(i2c_addr)
        t = self._t(receive_bits(1))
        if isinstance(dev, EmulatedMux):
            dev.check(t)
            return dev.control
        ptr = dev._ptr
        v = dev.read(ptr, 1, t)[0]
        return v

    def i2c_rdwr(self, *i2c_msgs) -> None:
        """Combined transactions (smbus2 ``i2c_msg``): write sets the pointer
        (and writes data), read fills the message buffer (any length)."""
        bits = combined_bits([m.len for m in i2c_msgs])
        for i, msg in enumerate(i2c_msgs):
            dev = self._dev(msg.addr)
            t = self._t(bits if i == 0 else 0)
            if msg.flags & I2C_M_RD:
                if isinstance(dev, EmulatedMux):
                    dev.check(t)
                    data = bytes([dev.control]) * msg.len
                else:
                    data = bytes(self._read_any(dev, dev._ptr, msg.len, t))
                memmove(msg.buf, data, msg.len)
            else:
                buf = bytes(msg)
                if isinstance(dev, EmulatedMux):
                    dev.check(t)
                    if buf:
                        dev.write_control(buf[-1])
                elif buf:
                    dev.check(t)
                    dev._ptr = buf[0]
                    if len(buf) > 1:
                        dev.write(buf[0], list(buf[1:]), t)

    def _read_any(self, dev, reg: int, n: int, t: int) -> list:
        out = []
        first = True
        while n > 0:
            k = min(n, 32)
            out += dev.read(reg, k, t)
            if not (reg == getattr(dev, "_fifo_data_reg", -1)):
                reg += k
            n -= k
            first = False
        return out

    def close(self) -> None:
        self._closed = True

    def open(self, bus) -> None:
        self._closed = False

    def __enter__(self) -> "EmulatedBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- helpers

    @classmethod
    def from_toml(cls, path, *, bus: str | None = None, clock: str | None = None,
                  model: bool = True, record: bool = False) -> "EmulatedBus":
        """The emulated bus of a bench config (docs/config.md), chips fed by the
        truth model + error model of its ``[emulation]`` table and faults from
        its ``[[faults]]``.

        ``bus`` names the bus when the config has several emulated ones;
        ``clock`` ("virtual" or "real") overrides ``[emulation].clock``;
        ``model=False`` feeds zero rates (fast, e.g. for a scan).  The bus
        clock starts at ``-BRINGUP_NS`` so that chips brought
        up in that second stream from t = 0; the model hub is ``bus.model``.
        A bad config raises :class:`hil.errors.BadInput` naming the key.
        """
        buses, _ = emulated_buses(load_bench(path), clock=clock, model=model, record=record)
        if not buses:
            raise BadInput(f"{path}: [buses]: no emulated bus (set a bus to \"emulated\")")
        if bus is None:
            if len(buses) > 1:
                raise BadInput(f"{path}: several emulated buses ({', '.join(buses)}); "
                               f"say which with bus=")
            bus = next(iter(buses))
        if bus not in buses:
            raise BadInput(f"{path}: [buses].{bus}: no such emulated bus (emulated: {', '.join(buses)})")
        return buses[bus]

    def device(self, name: str) -> EmulatedGyro:
        for d in self.devices:
            if d.name == name:
                return d
        raise KeyError(name)


class _Collision:
    """Several devices answering one address: wired-AND reads, writes to all."""

    def __init__(self, devs):
        self.devs = devs
        self.name = "+".join(d.name for d in devs)
        self._ptr = 0

    def check(self, t):
        for d in self.devs:
            d.check(t)

    def read(self, reg, n, t):
        res = None
        for d in self.devs:
            b = d.read(reg, n, t)
            res = b if res is None else [x & y for x, y in zip(res, b)]
        return res

    def write(self, reg, data, t):
        for d in self.devs:
            d.write(reg, data, t)

    def write_control(self, value):
        for d in self.devs:
            if isinstance(d, EmulatedMux):
                d.write_control(value)


# =========================================================================== benches

#: Bus clocks start this long before t = 0: chips are brought up in that time
#: and start their FIFOs at t = 0, the start of the recording.
BRINGUP_NS = 1_000_000_000


def _faults_for(cfg: BenchConfig, name: str):
    fs = cfg.faults_of(name)
    if not fs:
        return None
    S = 1_000_000_000
    kw: dict = {"nack": [], "vanish": [], "stuck": [], "spikes": [], "fifo_overflow": []}
    for f in fs:
        a = int(round(f.start * S))
        if f.kind in ("nack", "vanish", "stuck"):
            kw[f.kind].append((a, None if f.duration is None else a + int(round(f.duration * S))))
        elif f.kind == "spikes":
            kw["spikes"] += [(int(round(t * S)), list(f.values)) for t in f.instants()]
        else:
            kw["fifo_overflow"] += [int(round(t * S)) for t in f.instants()]
    return Faults(**kw)


def clock_kind(cfg: BenchConfig, clock: str | None) -> str:
    """The emulated buses' clock: ``clock`` ("virtual"/"real") or ``[emulation].clock``."""
    kind = clock or cfg.emulation.clock
    if kind not in ("virtual", "real"):
        raise BadInput(f"--clock: expected virtual or real, got {kind!r}")
    return kind


def bench_clock(kind: str, transaction_ns: int = 0):
    """A bus clock of a bench: virtual or real, starting :data:`BRINGUP_NS` before t = 0."""
    if kind == "virtual":
        return VirtualClock(start_ns=-BRINGUP_NS, per_transaction_ns=transaction_ns)
    return RealClock(start_ns=-BRINGUP_NS)


def model_hub(cfg: BenchConfig, *, origin_ns: int = -BRINGUP_NS):
    """The model hub feeding every emulated gyro of the config."""
    from drivers.model_source import ModelHub

    chips = [(g.name, g.odr_hz) for g in cfg.gyros if cfg.buses[g.bus].emulated]
    if not chips:
        return None
    return ModelHub(cfg.emulation.scenario, chips, seed=cfg.emulation.seed, origin_ns=origin_ns)


def emulated_buses(cfg: BenchConfig, *, clock: str | None = None, model: bool = True,
                   record: bool = False) -> tuple[dict, object]:
    """``({bus name: EmulatedBus}, hub)`` for the config's emulated buses.

    Each bus has its own clock (buses run side by side); every chip's source
    is the shared :class:`~drivers.model_source.ModelHub` (None with
    ``model=False``: zero rates).
    """
    kind = clock_kind(cfg, clock)
    hub = model_hub(cfg) if model else None
    nack = getattr(errno, cfg.emulation.nack_errno)
    out = {}
    for name in cfg.emulated_buses:
        muxes = [EmulatedMux(m.address, m.part, faults=_faults_for(cfg, m.name), name=m.name)
                 for m in cfg.muxes_on(name)]
        addr = {m.name: m.address for m in cfg.muxes_on(name)}
        devs = []
        for g in cfg.gyros_on(name):
            devs.append(EmulatedGyro(g.part, g.address,
                                     mux=None if g.mux is None else (addr[g.mux], g.channel),
                                     source=hub.feed(g.name) if hub is not None else None,
                                     faults=_faults_for(cfg, g.name), record=record, name=g.name))
        try:
            bus = EmulatedBus(devs, muxes, clock=bench_clock(kind, cfg.emulation.transaction_ns),
                              nack_errno=nack, bus=name, clock_hz=cfg.buses[name].clock_hz)
        except ValueError as e:  # clashes are caught by the config check; this is a backstop
            raise BadInput(f"{cfg.path}: [buses].{name}: {e}") from None
        bus.model = hub
        bus.config = cfg
        out[name] = bus
    return out, hub
