"""I2C gyro drivers and the array reader, over the smbus2 ``SMBus`` interface only.

Every bus access is one of ``read_byte_data``, ``write_byte_data``,
``read_i2c_block_data``, ``write_byte``, ``read_byte`` (``i2c_rdwr`` is not
needed): the ``bus`` may be a real ``smbus2.SMBus(1)`` or an
:class:`drivers.emulated.EmulatedBus`.  The chip facts come from
:mod:`drivers.chips`; nothing here branches on a part name.

- :class:`GyroDriver` — one chip: identify, reset, configure range/ODR/filter,
  start its FIFO (or poll its data registers when the part has no FIFO in
  use), read bursts (FIFO count, then FIFO bytes in ≤ 32-byte block reads),
  convert counts to rad/s, reconstruct sample times from the ODR and FIFO
  counts, detect FIFO overflow.
- :class:`MuxSelector` — opens a TCA9548A channel before talking to a chip
  behind it, caching what is open (and closing other muxes' channels so two
  chips at one address never answer together).
- :class:`I2CArray` — polls a set of drivers, marks a device faulty on a NACK
  or bus fault and retries it with exponential back-off while the others keep
  recording, and yields :class:`hil.block.SampleBlock` s with the channels
  ``<name>.x/.y/.z``, rows aligned by sample index per ODR; faults,
  recoveries and overflows are :class:`Event` s.
"""

from __future__ import annotations

import errno
import math
from dataclasses import dataclass, field, replace
from typing import Iterator, Sequence

import numpy as np

from drivers import chips as _chips
from drivers.chips import ChipSpec
from hil.block import SampleBlock, Status
from hil.clock import RealClock
from hil.events import Event
from hil.protocols import Source

SMBUS_BLOCK_MAX = 32
#: errnos that mean "this device (or the bus to it) failed" (fault-codes.rst)
BUS_FAULT_ERRNOS = frozenset({errno.ENXIO, errno.EREMOTEIO, errno.EIO, errno.ETIMEDOUT})


class WrongChip(OSError):
    """The who-am-i register did not hold the expected value."""


# =========================================================================== mux


class MuxSelector:
    """Opens one channel of one TCA9548A at a time, with a cache.

    The control byte is written with ``write_byte`` (the mux has no
    sub-address, TI SCPS207F §8.5.4).  Before opening a channel of mux A,
    every other mux with an open channel is closed: chips behind different
    muxes may share addresses.  The cache is dropped on any error.
    """

    def __init__(self, bus):
        self.bus = bus
        self.state: dict[int, int | None] = {}  # mux address -> control byte (None: unknown)
        self.writes = 0

    def add(self, mux_addr: int) -> None:
        self.state.setdefault(mux_addr, None)

    def select(self, mux: tuple[int, int] | None) -> None:
        if mux is None:
            return
        addr, ch = mux
        want = 1 << ch
        st = self.state
        if st.get(addr) == want and all(v == 0 for a, v in st.items() if a != addr):
            return
        for a, v in st.items():
            if a != addr and v != 0:
                try:
                    self.bus.write_byte(a, 0)
                    self.writes += 1
                    st[a] = 0
                except OSError:
                    st[a] = None
                    raise
        try:
            self.bus.write_byte(addr, want)
            self.writes += 1
            st[addr] = want
        except OSError:
            st[addr] = None
            raise

    def invalidate(self, mux_addr: int | None = None) -> None:
        for a in self.state:
            if mux_addr is None or a == mux_addr:
                self.state[a] = None


# =========================================================================== polling plan
# What a poll of one chip reads, and how often: the driver and the bus budget
# (drivers.budget) both use these.


def fifo_chunk(fifo) -> int:
    """Bytes per FIFO burst read: whole frames within one SMBus block (32 bytes)."""
    return (SMBUS_BLOCK_MAX // fifo.frame) * fifo.frame


def status_reads(fifo) -> list[tuple[int, int]]:
    """The ``(register, length)`` reads of a FIFO poll before the data: the fill
    count and the overflow flag, in one block read when they are adjacent."""
    lo = min(fifo.count_reg, fifo.overflow[0])
    hi = max(fifo.count_reg + fifo.count_len, fifo.overflow[0] + 1)
    if hi - lo <= 4:
        return [(lo, hi - lo)]
    return [(fifo.overflow[0], 1), (fifo.count_reg, fifo.count_len)]


def fifo_frames(fifo) -> int:
    """Gyro frames a full FIFO holds."""
    return fifo.capacity if fifo.count_unit == "frames" else fifo.capacity // fifo.frame


def array_poll_interval_ns(chips) -> int:
    """The poll interval of an array of ``(spec, odr_hz)`` chips: 40 % of the
    fastest-filling FIFO's time to full, within 1..100 ms (10 ms with no FIFO)."""
    t_full = [fifo_frames(s.fifo) / odr * 1e9 for s, odr in chips if s.fifo is not None]
    return int(max(1e6, min(100e6, min(t_full) / 2.5))) if t_full else 10_000_000


def chip_poll_interval_ns(spec, odr_hz: float, array_interval_ns: int) -> int:
    """How often one chip is read: the array's interval; a chip without FIFO
    faster than its ODR (every 0.4 sample periods)."""
    if spec.fifo is not None:
        return int(array_interval_ns)
    return int(min(array_interval_ns, 1e9 / odr_hz / 2.5))


def register_reads(spec) -> list[tuple[int, int]]:
    """The ``(register, length)`` reads of a poll of a chip without FIFO: status
    and data in one block read when they are adjacent."""
    sreg = spec.drdy[0]
    if sreg + 1 == spec.gyro_reg:
        return [(sreg | spec.autoinc_bit, 7)]
    return [(sreg, 1), (spec.gyro_reg | spec.autoinc_bit, 6)]


# =========================================================================== driver


@dataclass
class Burst:
    """Samples read from one chip in one poll."""

    counts: np.ndarray  # int16 [m, 3]
    index0: int  # chip sample index of counts[0] (since start; jumps across gaps)
    gap_before: bool  # samples were lost just before counts[0]
    note: str = ""  # why there is a gap


_EMPTY = np.zeros((0, 3), np.int16)
_GAP = np.uint8(Status.GAP_BEFORE)
_SAT = np.uint8(Status.SATURATED)


class GyroDriver:
    """One gyro chip on an SMBus-like ``bus``.

    Parameters: ``part`` (name or :class:`~drivers.chips.ChipSpec`),
    ``address``, ``name`` (channel prefix), ``mux`` = ``(mux_address,
    channel)`` or None, ``range_dps``, ``odr_hz``, ``lpf`` (low-pass code of
    the part's table or None for the default), ``selector`` (a shared
    :class:`MuxSelector`), ``clock`` (``now_ns``/``sleep_until``).

    Use :meth:`start` (blocking) or the non-blocking stages
    (:meth:`stage_reset`, :meth:`stage_config`, :meth:`stage_stream`, each
    returning how long to wait before the next), then :meth:`poll`.
    """

    def __init__(self, bus, part: str | ChipSpec, address: int, *, name: str,
                 mux: tuple[int, int] | None = None, range_dps: float | None = None,
                 odr_hz: float | None = None, lpf: int | None = None,
                 selector: MuxSelector | None = None, clock=None):
        self.bus = bus
        self.spec = part if isinstance(part, ChipSpec) else _chips.part(part)
        spec = self.spec
        if address not in spec.addresses:
            raise ValueError(f"{name}: {spec.part} cannot be at 0x{address:02x}")
        self.address = address
        self.name = name
        self.mux = mux
        self.selector = selector or MuxSelector(bus)
        if mux is not None:
            self.selector.add(mux[0])
        self.clock = clock or RealClock(origin_ns=0)  # raw time.monotonic_ns on real buses
        self.range = spec.range_for(range_dps if range_dps is not None else spec.ranges[-1].dps)
        odr_hz = odr_hz if odr_hz is not None else spec.supported_odrs()[len(spec.supported_odrs()) // 2]
        self.config = spec.encode(self.range.dps, odr_hz, lpf)  # validates range/ODR/lpf
        self.odr_hz = float(odr_hz)
        self.lpf = lpf
        self.period_ns = 1e9 / self.odr_hz
        self.scale = self.range.rad_per_lsb  # rad/s per count
        f = spec.fifo
        self._fifo = f
        if f is not None:
            self._chunk = fifo_chunk(f)
            self._status_reads = status_reads(f)
            self._dtype = np.dtype(">i2" if spec.byteorder == ">" else "<i2")
        self.n_read = 0
        self._lo = self._hi = 0.0
        self._last_k = -1
        self.overflows = 0
        self.who_am_i: int | None = None  # as read by the last identify()

    # ------------------------------------------------------------------ low level

    def _sel(self) -> None:
        self.selector.select(self.mux)

    def _w(self, reg: int, val: int) -> None:
        self.bus.write_byte_data(self.address, reg, val)

    def _writes(self, writes) -> int:
        delay = 0
        for w in writes:
            self._w(w.reg, w.value)
            delay += w.delay_ns
        return delay

    @property
    def channels(self) -> tuple[str, str, str]:
        return (f"{self.name}.x", f"{self.name}.y", f"{self.name}.z")

    @property
    def t_first_ns(self) -> float:
        """Estimated time of sample index 0 (mid of the bounds from FIFO counts)."""
        return 0.5 * (self._lo + self._hi)

    # ------------------------------------------------------------------ bring-up

    def identify(self) -> int:
        """Read the who-am-i register; raise :class:`WrongChip` on a mismatch."""
        self._sel()
        v = self.bus.read_byte_data(self.address, self.spec.whoami_reg)
        self.who_am_i = v
        if v != self.spec.whoami:
            raise WrongChip(errno.ENODEV, f"{self.name}: who-am-i 0x{v:02x} at register "
                            f"0x{self.spec.whoami_reg:02x}, expected 0x{self.spec.whoami:02x} "
                            f"({self.spec.part})")
        return v

    def stage_reset(self) -> int:
        self.identify()
        return self._writes(self.spec.reset)

    def stage_config(self) -> int:
        self._sel()
        delay = self._writes(self.spec.power_on)
        for reg, val in self.config.items():
            self._w(reg, val)
        # read back the range field: a chip that ignored the writes is caught here
        rb = self.bus.read_byte_data(self.address, self.spec.range_bits.reg)
        if self.spec.range_bits.get(rb) != self.range.code:
            raise OSError(errno.EIO, f"{self.name}: configuration did not stick "
                          f"(register 0x{self.spec.range_bits.reg:02x} = 0x{rb:02x})")
        return delay + self.spec.start_delay_ns

    def stage_stream(self) -> int:
        """Start the FIFO (or the polled stream); sample 0 is the next one taken."""
        self._sel()
        f = self._fifo
        if f is not None:
            if f.batch_bits is not None:
                odr_code = self.config[self.spec.odr_bits.reg]
                code = self.spec.odr_bits.get(odr_code)
                self._w(f.batch_bits.reg, f.batch_bits.put(
                    self.spec.reset_values.get(f.batch_bits.reg, 0), code))
            self._writes(f.enable)
            # clear a stale overflow flag
            for reg, n in self._status_reads:
                self.bus.read_i2c_block_data(self.address, reg, n)
        t = self.clock.now_ns()
        self._lo, self._hi = float(t), float(t) + self.period_ns
        self.n_read = 0
        self._last_k = -1
        return 0

    def start(self) -> None:
        """Blocking bring-up: reset, configure, start streaming."""
        for stage in (self.stage_reset, self.stage_config, self.stage_stream):
            d = stage()
            if d:
                self.clock.sleep_until(self.clock.now_ns() + d)

    # ------------------------------------------------------------------ polling

    def poll(self) -> Burst:
        """Read what the chip has; raises OSError on a bus fault."""
        if self._fifo is not None:
            return self._poll_fifo()
        return self._poll_registers()

    def _poll_fifo(self) -> Burst:
        f = self._fifo
        bus, addr = self.bus, self.address
        self._sel()
        if len(self._status_reads) == 1:
            reg, n = self._status_reads[0]
            st = bus.read_i2c_block_data(addr, reg, n)
            cb = st[f.count_reg - reg:f.count_reg - reg + f.count_len]
            ov = st[f.overflow[0] - reg]
        else:
            ov = bus.read_i2c_block_data(addr, f.overflow[0], 1)[0]
            cb = bus.read_i2c_block_data(addr, f.count_reg, f.count_len)
        t_p = self.clock.now_ns()
        count = int.from_bytes(bytes(cb), "big" if f.count_order == ">" else "little") & f.count_mask
        if ov & f.overflow[1]:
            return self._recover_overflow("FIFO overflow")
        nframes = count // f.frame if f.count_unit == "bytes" else count
        total = self.n_read + nframes
        lo = t_p - total * self.period_ns
        hi = t_p - (total - 1) * self.period_ns
        if lo > self._lo:
            self._lo = lo
        if hi < self._hi:
            self._hi = hi
        if self._lo > self._hi:  # ODR differs from nominal: restart the estimate
            self._lo, self._hi = lo, hi
        if nframes == 0:
            return Burst(_EMPTY, self.n_read, False)
        nbytes = nframes * f.frame
        buf = bytearray()
        chunk = self._chunk
        data_reg = f.data_reg
        while nbytes > 0:
            k = chunk if nbytes > chunk else nbytes
            buf.extend(bus.read_i2c_block_data(addr, data_reg, k))
            nbytes -= k
        frames = np.frombuffer(bytes(buf), np.uint8).reshape(nframes, f.frame)
        if f.tag_at is not None:
            bad = (frames[:, f.tag_at] & f.tag_mask) != f.tag_value
            if bad.any():
                return self._recover_overflow(f"unexpected FIFO header/tag "
                                              f"0x{int(frames[bad.argmax(), f.tag_at]):02x}")
        counts = np.ascontiguousarray(frames[:, f.gyro_at:f.gyro_at + 6]).view(self._dtype)
        counts = counts.reshape(nframes, 3).astype(np.int16)
        i0 = self.n_read
        self.n_read += nframes
        return Burst(counts, i0, False)

    def _recover_overflow(self, why: str) -> Burst:
        """Flush the FIFO and re-anchor the sample index on the chip's grid."""
        self.overflows += 1
        self._writes(self._fifo.flush)
        for reg, n in self._status_reads:  # clear flags raised before the flush
            self.bus.read_i2c_block_data(self.address, reg, n)
        t_f = self.clock.now_ns()
        k = math.floor((t_f - self.t_first_ns) / self.period_ns) + 1
        k = max(k, self.n_read)
        lost = k - self.n_read
        self.n_read = k
        return Burst(_EMPTY, k, True, f"{why}: FIFO flushed, ~{lost} samples lost")

    def _poll_registers(self) -> Burst:
        spec = self.spec
        bus, addr = self.bus, self.address
        self._sel()
        sreg, smask = spec.drdy
        inc = spec.autoinc_bit
        if sreg + 1 == spec.gyro_reg:
            b = bus.read_i2c_block_data(addr, sreg | inc, 7)
            status, data = b[0], b[1:]
        else:
            status = bus.read_byte_data(addr, sreg)
            data = None
        if not status & smask:
            return Burst(_EMPTY, self._last_k + 1, False)
        if data is None:
            data = bus.read_i2c_block_data(addr, spec.gyro_reg | inc, 6)
        t_p = self.clock.now_ns()
        over = spec.overrun is not None and bool(status & spec.overrun[1])
        c = np.frombuffer(bytes(data), np.dtype(">i2" if spec.byteorder == ">" else "<i2"))
        k = self._last_k + 1
        if k == 0:  # the first sample read was taken within one period before now
            self._lo, self._hi = t_p - self.period_ns, float(t_p)
            over = False
        elif over:
            k_est = math.floor((t_p - self.t_first_ns) / self.period_ns)
            k = max(k + 1, k_est)
        self._last_k = k
        self.n_read = k + 1
        return Burst(c.reshape(1, 3).astype(np.int16), k, over,
                     "data overwritten before it was read (polling slower than ODR)" if over else "")


# =========================================================================== array


@dataclass
class _Member:
    drv: GyroDriver
    col: int  # first column in its group
    state: str = "init"  # init -> config -> stream -> ok | faulty
    ready_at: int = -(1 << 62)  # clock times may be negative (bring-up before t = 0)
    backoff: int = 0
    offset: int = 0  # chip sample index -> row
    next_row: int = 0  # next row this chip will fill
    gap: bool = False
    failures: int = 0
    last: np.ndarray | None = None
    run: int = 0
    interval: int = 0
    next_poll: int = 0
    pend_rows: list = field(default_factory=list)
    pend_counts: list = field(default_factory=list)
    pend_status: list = field(default_factory=list)


class _Group:
    """Chips of one ODR: rows on a common grid ``T0 + r / odr``."""

    def __init__(self, name: str, odr: float, members: list[_Member]):
        self.name = name
        self.odr = odr
        self.period = 1e9 / odr
        self.members = members
        self.channels = tuple(ch for m in members for ch in m.drv.channels)
        self.t0: float | None = None
        self.emitted = 0  # rows [0, emitted) are out


class I2CArray:
    """Polls gyro drivers and yields :class:`~hil.block.SampleBlock` s.

    Chips of the same ODR share rows: row ``r`` holds each chip's sample
    taken nearest ``T0 + r/odr`` (``T0`` = first sample of the first chip of
    that ODR to start); the block's ``seq`` is the row index and ``t_ns`` the
    row time.  Several ODRs give one block per ODR, the array name suffixed
    ``_<odr>Hz`` (``.`` written ``p``: ``_12p5Hz``).  A device that raises ``OSError`` is marked faulty (its
    channels MISSING, NaN) and retried with exponential back-off from
    ``backoff_ns[0]`` to ``backoff_ns[1]``; the others keep recording.

    ``poll_interval_ns`` defaults to 40 % of the fastest-filling FIFO's
    time to full (at most 100 ms); chips without FIFO are read every 0.4/ODR.  ``block_ns`` is
    how often blocks are emitted.  ``stale_run`` identical consecutive
    samples mark STALE (None: never).
    """

    def __init__(self, drivers: Sequence[GyroDriver], *, name: str = "gyros", clock=None,
                 poll_interval_ns: int | None = None, block_ns: int = 100_000_000,
                 backoff_ns: tuple[int, int] = (10_000_000, 1_000_000_000),
                 stale_run: int | None = 50):
        if not drivers:
            raise ValueError("I2CArray needs at least one driver")
        names = [d.name for d in drivers]
        if len(set(names)) != len(names):
            raise ValueError("driver names must be unique")
        self.name = name
        self.clock = clock or drivers[0].clock
        self.backoff_ns = backoff_ns
        self.block_ns = int(block_ns)
        self.stale_run = stale_run
        self.events: list[Event] = []
        odrs = sorted({d.odr_hz for d in drivers})
        self.groups: list[_Group] = []
        self.members: list[_Member] = []
        for odr in odrs:
            ms = []
            col = 0
            for d in drivers:
                if d.odr_hz == odr:
                    ms.append(_Member(d, col))
                    col += 3
            # a log topic name: letters, digits, '_' (12.5 Hz -> name_12p5Hz)
            gname = name if len(odrs) == 1 else f"{name}_{odr:g}Hz".replace(".", "p")
            self.groups.append(_Group(gname, odr, ms))
            self.members += ms
        self._group_of = {id(m): g for g in self.groups for m in g.members}
        # poll chips grouped by mux channel to save mux writes
        self._order = sorted(self.members, key=lambda m: (m.drv.mux is not None, m.drv.mux or (0, 0),
                                                          m.drv.address))
        if poll_interval_ns is None:
            poll_interval_ns = array_poll_interval_ns([(d.spec, d.odr_hz) for d in drivers])
        self.poll_interval_ns = int(poll_interval_ns)
        for m in self.members:
            m.interval = chip_poll_interval_ns(m.drv.spec, m.drv.odr_hz, self.poll_interval_ns)
        self._next_emit = None
        self.polls = 0

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(ch for g in self.groups for ch in g.channels)

    def _event(self, level: str, source: str, text: str) -> None:
        """``level``: info, warning or error (the log's info, warn, error)."""
        self.events.append(Event(int(self.clock.now_ns()), "device", text, _LOG_LEVEL[level], source))

    def drain_events(self) -> list[Event]:
        ev, self.events = self.events, []
        return ev

    # ------------------------------------------------------------------ bring-up / faults

    def _step_bringup(self, m: _Member, now: int) -> None:
        d = m.drv
        if m.state in ("init", "faulty"):
            delay = d.stage_reset()
            m.state = "config"
        elif m.state == "config":
            delay = d.stage_config()
            m.state = "stream"
        else:
            d.stage_stream()
            g = self._group_of[id(m)]
            if g.t0 is None:
                g.t0 = d.t_first_ns
            # the chip's first sample lands on the nearest row not yet emitted
            row = round((d.t_first_ns - g.t0) / g.period)
            m.offset = max(row, g.emitted, m.next_row)
            m.next_row = m.offset
            if m.failures:
                m.gap = True
                self._event("info", d.name, f"recovered after {m.failures} failed attempt(s); "
                                            f"recording from row {m.offset}")
            m.state = "ok"
            m.failures = 0
            m.backoff = 0
            delay = 0
        m.ready_at = now + delay

    def _fault(self, m: _Member, exc: OSError, now: int) -> None:
        d = m.drv
        lo, hi = self.backoff_ns
        m.backoff = lo if m.backoff == 0 else min(hi, m.backoff * 2)
        first = m.state == "ok" or m.failures == 0
        m.failures += 1
        was = m.state
        m.state = "faulty"
        m.ready_at = now + m.backoff
        d.selector.invalidate(d.mux[0] if d.mux else None)
        code = errno.errorcode.get(exc.errno, str(exc.errno)) if exc.errno else "?"
        if first:
            self._event("error", d.name, f"{code}: {exc.strerror or exc} — marked faulty "
                                         f"(was {was}); retrying with back-off")
        if was == "ok":
            # keep the row pointer so the channels stay MISSING until it is back
            pass

    def start(self, stream_at_ns: int | None = None, *, hold_streams: bool = False) -> None:
        """Bring every chip up (stages interleaved, waits shared).

        ``stream_at_ns``: FIFOs/streams are not started before this clock time
        (a recording that begins at a known instant). ``hold_streams``: stop
        once every reachable chip is configured and past its start-up delay,
        with no FIFO running yet; a later ``start()`` starts the streams (so
        several buses brought up one after the other start streaming together,
        and no FIFO fills while another bus is being configured)."""
        t_end = None
        while True:
            now = self.clock.now_ns()
            pending = [m for m in self.members if m.state not in ("ok",)]
            if not pending:
                break
            if t_end is None:
                t_end = now + 10 * 1_000_000_000
            if now > t_end:  # give up on the rest for now; they are retried while recording
                break
            progressed = False
            # streams start together once every reachable chip is configured
            configured = all(m.state in ("stream", "faulty", "ok") and
                             (m.state != "stream" or now >= m.ready_at) for m in self.members)
            if hold_streams and configured:
                return
            together = configured and not hold_streams and (stream_at_ns is None or now >= stream_at_ns)
            for m in self._order:
                if m.state != "ok" and now >= m.ready_at and (m.state != "stream" or together):
                    try:
                        self._step_bringup(m, now)
                    except OSError as exc:
                        self._fault(m, exc, now)
                    progressed = True
            if all(m.state == "faulty" for m in pending):
                break
            if not progressed:
                waits = [m.ready_at for m in pending if m.state != "faulty" and m.ready_at > now]
                if stream_at_ns is not None and now < stream_at_ns:
                    waits.append(stream_at_ns)
                self.clock.sleep_until(min(waits) if waits else now + 1_000_000)
        # streams started together are started one after the other on a real bus
        # (each start takes bus time): rows begin when the last of them runs, so
        # no row is MISSING a chip that was not streaming yet; the samples the
        # first ones took before that precede the recording
        for g in self.groups:
            started = [m for m in g.members if m.state == "ok"]
            if g.emitted == 0 and started and all(m.next_row == m.offset for m in started):
                g.t0 = max(m.drv.t_first_ns for m in started)
                for m in started:
                    m.offset = round((m.drv.t_first_ns - g.t0) / g.period)
                    m.next_row = 0
        self._next_emit = self.clock.now_ns() + self.block_ns

    # ------------------------------------------------------------------ polling

    def poll(self) -> None:
        """One round: read every healthy chip, step recovering ones."""
        self.polls += 1
        now = self.clock.now_ns()
        for m in self._order:
            if now < m.next_poll:
                continue
            m.next_poll = max(m.next_poll + m.interval, now + 1) if m.next_poll else now + m.interval
            if m.state != "ok":
                if now >= m.ready_at:
                    try:
                        self._step_bringup(m, now)
                    except OSError as exc:
                        self._fault(m, exc, now)
                continue
            try:
                b = m.drv.poll()
            except OSError as exc:
                self._fault(m, exc, now)
                continue
            if b.gap_before:
                m.gap = True
                self._event("warning", m.drv.name, b.note)
            n = b.counts.shape[0]
            if n == 0:
                if b.gap_before:  # rows up to the re-anchored index are lost
                    m.next_row = max(m.next_row, b.index0 + m.offset)
                continue
            rows = np.arange(b.index0, b.index0 + n, dtype=np.int64) + m.offset
            st = np.zeros(n, np.uint8)
            if m.gap or rows[0] > m.next_row:
                st[0] |= _GAP
                m.gap = False
            c = b.counts
            st[(c == 32767).any(1) | (c == -32768).any(1)] |= _SAT
            if self.stale_run:
                st |= self._stale(m, c)
            keep = rows >= m.next_row  # never emit a row twice
            if not keep.all():
                rows, c, st = rows[keep], c[keep], st[keep]
                if rows.size == 0:
                    continue
            m.pend_rows.append(rows)
            m.pend_counts.append(c)
            m.pend_status.append(st)
            m.next_row = int(rows[-1]) + 1

    def _stale(self, m: _Member, c: np.ndarray) -> np.ndarray:
        inner = (c[1:] == c[:-1]).all(1)
        first = m.last is not None and bool((c[0] == m.last).all())
        m.last = c[-1].copy()
        if not first and not inner.any():  # the usual case: nothing repeats
            m.run = 0
            return np.zeros(c.shape[0], np.uint8)
        eq = np.concatenate([[first], inner])
        idx = np.arange(c.shape[0])
        brk = np.maximum.accumulate(np.where(~eq, idx, -1))
        run = np.where(brk < 0, idx + 1 + m.run, idx - brk)
        m.run = int(run[-1])
        return np.where(run >= self.stale_run, np.uint8(Status.STALE), np.uint8(0))

    def emit(self, final: bool = False, until_ns: int | None = None) -> list[SampleBlock]:
        """Blocks of every row all healthy chips have delivered (all rows if ``final``;
        with ``until_ns`` at least the rows of that much time from the first row,
        MISSING where no chip delivered them)."""
        out = []
        now = self.clock.now_ns()
        for g in self.groups:
            if g.t0 is None:
                continue
            healthy = [m for m in g.members if m.state == "ok"]
            if final:
                R = max(m.next_row for m in g.members)
                if until_ns is not None:
                    R = max(R, int(round(until_ns / g.period)))
            elif healthy:
                R = min(m.next_row for m in healthy)
            else:
                R = int((now - g.t0) / g.period) - int(2 * self.poll_interval_ns / g.period)
            a = g.emitted
            if R <= a:
                continue
            n = R - a
            c = len(g.channels)
            raw = np.zeros((n, c), np.int32)
            status = np.full((n, c), np.uint8(Status.MISSING), np.uint8)
            values = np.full((n, c), np.nan)
            for m in g.members:
                if not m.pend_rows:
                    continue
                rows = np.concatenate(m.pend_rows)
                cnt = np.concatenate(m.pend_counts)
                st = np.concatenate(m.pend_status)
                sel = rows < R
                r = rows[sel] - a
                cols = slice(m.col, m.col + 3)
                raw[r, cols] = cnt[sel]
                status[r, cols] = st[sel][:, None]
                values[r, cols] = cnt[sel] * m.drv.scale
                if sel.all():
                    m.pend_rows, m.pend_counts, m.pend_status = [], [], []
                else:
                    m.pend_rows, m.pend_counts, m.pend_status = [rows[~sel]], [cnt[~sel]], [st[~sel]]
                if m.next_row < R:
                    m.next_row = R
            seq = np.arange(a, R, dtype=np.int64)
            t_ns = (g.t0 + seq * g.period).astype(np.int64)
            g.emitted = R
            out.append(SampleBlock(g.name, g.channels, t_ns, values, raw, status, seq, int(now)))
        return out

    def blocks(self, duration_ns: int | None = None) -> Iterator[SampleBlock]:
        """Start (if needed), poll until ``duration_ns`` of clock time has passed
        (forever when None), yielding blocks; the last rows come out at the end."""
        if self._next_emit is None:
            self.start()
        t_end = None if duration_ns is None else self.clock.now_ns() + int(duration_ns)
        while t_end is None or self.clock.now_ns() < t_end:
            self.poll()
            now = self.clock.now_ns()
            if now >= self._next_emit:
                self._next_emit = now + self.block_ns
                yield from self.emit()
            nxt = min(min(m.next_poll for m in self.members), self._next_emit)
            if t_end is not None:
                nxt = min(nxt, t_end)
            self.clock.sleep_until(nxt)
        for m in self.members:  # a last read of everything, then every row out
            m.next_poll = 0
        self.poll()
        yield from self.emit(final=True)


def probe(bus, address: int, selector: MuxSelector | None = None,
          mux: tuple[int, int] | None = None) -> ChipSpec | None:
    """Identify the part at ``address`` by its who-am-i (read-only), or None."""
    if selector is not None:
        selector.select(mux)
    for spec in _chips.candidates(address):
        try:
            if bus.read_byte_data(address, spec.whoami_reg) == spec.whoami:
                return spec
        except OSError:
            return None
    return None


# =========================================================================== recorder source

#: I2CArray event levels -> hil.log levels
_LOG_LEVEL = {"info": "info", "warning": "warn", "error": "error"}


class I2CSource(Source):
    """An :class:`I2CArray` as a :func:`hil.recorder.record` source.

    Time: the recording starts at clock time ``offset`` (set by :meth:`start`,
    normally 0: chips are brought up before and their FIFOs started at t = 0);
    ``poll(now_ns)`` runs the array's polling schedule until clock time
    ``offset + now_ns`` (on a virtual clock the clock jumps from poll to poll;
    on a real one ``lookahead_ns`` more is polled, sleeping between chip
    reads, so parts without a FIFO are read often enough between recorder
    ticks) and returns the rows every healthy chip has delivered plus the
    array's events as :class:`hil.events.Event` (kind ``"device"``).  Sample and
    event times are clock times.  When ``now_ns`` reaches ``until_ns`` every
    chip is read a last time and every row is returned.

    ``identities(driver, state) -> dict`` gives the log metadata of a chip;
    ``truth`` (an object with ``take_truth(until_ns)``) the true rate of an
    emulated bench; ``bus`` is closed by :meth:`close`.
    """

    def __init__(self, array: I2CArray, *, bus=None, identities=None, truth=None,
                 until_ns: int | None = None, lookahead_ns: int = 0):
        self.array = array
        self.name = array.name
        self.clock = array.clock
        self.bus = bus
        self._identities = identities
        self._truth = truth
        self.until_ns = until_ns
        self.lookahead_ns = int(lookahead_ns)
        self.offset: int | None = None
        self.finished = False
        self.rows = 0
        self.missing = 0  # chip-samples (rows x chips) with no data
        self.gaps = 0  # GAP_BEFORE flags (samples lost before them)
        self.rows_after_end = 0  # rows sampled after until_ns (not logged, not lost)
        self._t_first: dict[str, int] = {}  # array -> time of its first row

    def prepare(self) -> None:
        """Reset and configure every chip, their FIFOs not started yet (:func:`start_sources`)."""
        self.array.start(hold_streams=True)

    def start(self, stream_at_ns: int | None = 0) -> None:
        """Bring every chip up; the recording starts now (or at ``stream_at_ns``)."""
        self.array.start(stream_at_ns=stream_at_ns)
        now = self.clock.now_ns()
        if stream_at_ns is not None and now < stream_at_ns:
            self.clock.sleep_until(stream_at_ns)
            now = self.clock.now_ns()
        self.offset = now

    def devices(self) -> list[dict]:
        out = []
        for m in self.array.members:
            d = m.drv
            if self._identities is not None:
                out.append(self._identities(d, m.state))
            else:
                out.append({"name": d.name, "part": d.spec.part, "address": d.address,
                            "mux_address": "" if d.mux is None else f"0x{d.mux[0]:02x}",
                            "mux_channel": "" if d.mux is None else d.mux[1],
                            "who_am_i": d.who_am_i if d.who_am_i is not None else "unread",
                            "range_dps": f"{d.range.dps:g}", "odr_hz": f"{d.odr_hz:g}",
                            "state": m.state, "channels": list(d.channels)})
        return out

    def poll(self, now_ns: int):
        if self.offset is None:
            self.start()
        if self.finished:
            return [], []
        arr, clock = self.array, self.clock
        final = self.until_ns is not None and now_ns >= self.until_ns
        target = self.offset + int(now_ns)
        horizon = target if final else target + self.lookahead_ns
        members = arr.members
        # a virtual clock a busy bus has pushed past the horizon polls nothing now:
        # the bus time already spent covers it (an overloaded bus falls behind, not ahead)
        ahead = getattr(clock, "virtual", False) and clock.now_ns() >= horizon and not final
        while not ahead:
            arr.poll()
            t = clock.now_ns()
            if t >= horizon:
                break
            nxt = min(m.next_poll for m in members)
            clock.sleep_until(min(max(nxt, t + 1), horizon))
        if final:
            for m in members:
                m.next_poll = -(1 << 62)
            arr.poll()
            self.finished = True
        blocks = arr.emit(final=final, until_ns=self.until_ns)
        if self.until_ns is not None:
            # rows follow device time: the recording holds until_ns of it, no more
            # (a late last poll finds samples past the end in the FIFOs)
            kept = []
            for b in blocks:
                if b.n and b.array not in self._t_first:
                    self._t_first[b.array] = int(b.t_ns[0])
                cut = self._t_first.get(b.array, 0) + int(self.until_ns)
                k = int(np.searchsorted(b.t_ns, cut))
                self.rows_after_end += b.n - k
                if k:
                    kept.append(b if k == b.n else b.slice(0, k))
            blocks = kept
        for b in blocks:
            self.rows += b.n
            st = b.status[:, ::3]
            self.missing += int(np.count_nonzero(st & np.uint8(Status.MISSING)))
            self.gaps += int(np.count_nonzero(st & _GAP))
        # bring-up happens before t = 0; its events are logged at the start
        events = [replace(e, t_ns=max(e.t_ns, 0)) for e in arr.drain_events()]
        return blocks, events

    def emulation(self) -> dict | None:
        describe = getattr(self._truth, "describe", None)  # a model hub (drivers.model_source) describes itself
        return describe() if describe is not None else None

    def take_truth(self) -> list:
        if self._truth is None:
            return []
        out = []
        for tr in self._truth.take_truth(self.clock.now_ns()):
            keep = tr.t_ns >= self.offset  # rows before the recording started are not logged
            if self.until_ns is not None:  # nor after its end (a busy bus reads past it)
                keep &= tr.t_ns < self.offset + self.until_ns
            if keep.all():
                out.append(tr)
            elif keep.any():
                out.append(type(tr)(tr.t_ns[keep], tr.omega[keep]))
        return out

    def stats(self) -> dict:
        """Rows, missing chip-samples, gaps, faulty chips so far."""
        faulty = sum(1 for m in self.array.members if m.state != "ok")
        return {"rows": self.rows, "missing": self.missing, "gaps": self.gaps, "faulty": faulty}

    def loss_counters(self) -> dict[str, int]:
        """What the recording lost, for the log's ``losses`` record: rows handed
        out, chip-samples with no data (rows × chips, logged as MISSING), gaps
        (GAP_BEFORE flags) and chips faulty at the end."""
        return {"rows_out": self.rows, **{k: v for k, v in self.stats().items() if k != "rows"},
                "rows_after_end": self.rows_after_end}

    def close(self) -> None:
        close = getattr(self.bus, "close", None)
        if close is not None:
            try:
                close()
            except OSError:
                pass
        self.bus = None


def start_sources(sources: Sequence[I2CSource], stream_at_ns: int | None = 0) -> None:
    """Start several buses' recordings together: every bus's chips are reset and
    configured first (bus by bus: the waits of one bus are not shared with another),
    then every FIFO is started. Started bus by bus instead, the FIFOs of the first
    bus fill while the next is configured (an MPU-6050's 1024 bytes hold 170 ms at
    1 kHz, less than its 100 ms reset + 30 ms start-up on a busy host)."""
    for src in sources:
        src.prepare()
    for src in sources:
        src.start(stream_at_ns=stream_at_ns)


# =========================================================================== scan

#: addresses probed, as ``i2cdetect`` does by default (0x00-0x02, 0x78-0x7f reserved)
SCAN_FIRST, SCAN_LAST = 0x03, 0x77


@dataclass(frozen=True)
class Found:
    """A device that answered: its address, where it sits, and what it is (None: unknown)."""

    address: int
    part: str | None
    who_am_i: int | None
    mux: int | None = None  # address of the mux it sits behind
    channel: int | None = None

    def as_dict(self) -> dict:
        return {"address": f"0x{self.address:02x}", "part": self.part,
                "who_am_i": None if self.who_am_i is None else f"0x{self.who_am_i:02x}",
                "mux": None if self.mux is None else f"0x{self.mux:02x}", "channel": self.channel}


@dataclass
class ScanResult:
    bus: str
    muxes: list = field(default_factory=list)  # [(address, MuxSpec)]
    devices: list = field(default_factory=list)  # [Found]

    def as_dict(self) -> dict:
        return {"bus": self.bus,
                "muxes": [{"address": f"0x{a:02x}", "part": s.part, "channels": s.channels}
                          for a, s in self.muxes],
                "devices": [d.as_dict() for d in self.devices]}


def _answers(bus, address: int) -> bool:
    try:
        bus.read_byte(address)
        return True
    except OSError:
        return False


def _is_mux(bus, address: int, spec) -> bool:
    """A control byte with no sub-address that reads back what was written (channels left closed)."""
    try:
        bus.write_byte(address, 0x00)
        a = bus.read_byte(address)
        bus.write_byte(address, 0x01)
        b = bus.read_byte(address)
        bus.write_byte(address, 0x00)
        return a == 0x00 and b == 0x01
    except OSError:
        return False


def _identify(bus, address: int, mux=None, channel=None) -> Found:
    spec = probe(bus, address)
    who = None
    if spec is not None:
        try:
            who = bus.read_byte_data(address, spec.whoami_reg)
        except OSError:
            who = None
    return Found(address, spec.part if spec is not None else None, who, mux, channel)


def scan(bus, name: str = "") -> ScanResult:
    """Find and identify chips on ``bus``, behind TCA9548A channels too.

    Every address 0x03..0x77 is probed with a read byte (like ``i2cdetect -r``),
    who answers is identified by who-am-i register reads (:func:`probe`).  A
    device at a mux address whose control byte reads back what was written
    is taken for a mux: its channels are opened one at a time (all other muxes
    closed) and scanned the same way; every channel is closed at the end.
    Nothing but mux control bytes is written.
    """
    spec = _chips.TCA9548A
    res = ScanResult(name)
    muxes = [a for a in spec.addresses if _answers(bus, a) and probe(bus, a) is None
             and _is_mux(bus, a, spec)]
    res.muxes = [(a, spec) for a in muxes]
    taken = set(muxes)
    try:
        root = [a for a in range(SCAN_FIRST, SCAN_LAST + 1) if a not in taken and _answers(bus, a)]
        res.devices += [_identify(bus, a) for a in root]
        taken |= set(root)
        for m in muxes:
            for ch in range(spec.channels):
                bus.write_byte(m, 1 << ch)
                found = [a for a in range(SCAN_FIRST, SCAN_LAST + 1) if a not in taken and _answers(bus, a)]
                res.devices += [_identify(bus, a, m, ch) for a in found]
            bus.write_byte(m, 0x00)
    finally:
        for m in muxes:
            try:
                bus.write_byte(m, 0x00)
            except OSError:
                pass
    res.devices.sort(key=lambda d: (d.mux is not None, d.mux or 0, d.channel or 0, d.address))
    return res
