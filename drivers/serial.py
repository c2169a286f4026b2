"""Serial gyro arrays: the pyserial driver, its bench-config entry and clock mapping.

A microcontroller samples the gyros (often analog vibratory gyros through an
ADC at tens of kHz) and streams them over a serial link in the protocol of
``docs/serial-protocol.md`` (binary COBS+CRC-32 frames, or CSV lines). This
module turns that byte stream into :class:`hil.block.SampleBlock` s:

* :class:`SerialConfig` — one ``[[serial]]`` table of a bench config, checked
  key by key (:meth:`SerialConfig.from_dict`; every mistake is one
  :class:`~hil.errors.BadInput` naming ``file: [[serial]][i].key``).
* :class:`ClockMapper` — device clock (u32 µs, wraps, drifts) → host time: a
  line fitted to the lower envelope of (device time, host receive time).
* :class:`SerialStream` — bytes (with the host time they arrived) → blocks:
  decoding, sequence bookkeeping (lost frames, lost rows, device restarts),
  counts → units, status bits, sample index. Pure: no I/O, no threads.
* :class:`SerialSource` — a recorder source (``devices``/``poll``/``close``)
  that reads a port (path or pyserial URL) in a background thread, reports
  damage, gaps and hang-ups as rate-limited events, and either fails the
  recording after a hang-up (exit 3) or reopens the port with back-off.

Time base: sample times are host times in the recorder's clock (ns since the
recording started, the ``now_ns`` the recorder polls with). Rows sampled
before the recording started are dropped, so ``seq`` 0 is the first row
recorded.
"""

from __future__ import annotations

import collections
import math
import re
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from drivers.serial_protocol import CsvLineDecoder, FrameDecoder, SampleFormat, max_frame_size
from hil.block import SampleBlock, Status
from hil.config import Section
from hil.errors import BadInput, DeviceError
from hil.events import Event
from hil.protocols import Source

__all__ = [
    "SerialConfig",
    "ClockMapper",
    "SerialStream",
    "SerialSource",
    "MAX_PAYLOAD",
    "open_port",
]

_U32 = 0xFFFFFFFF
_HALF = 1 << 31
#: Longest frame payload the protocol allows (docs/serial-protocol.md §3).
MAX_PAYLOAD = 11_450
_ARRAY_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_CHANNEL_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
_KEYS = {"name", "port", "baud", "mode", "channels", "format", "rate", "rows", "max_rows",
         "scale", "units", "channel_names", "reconnect"}
_INT_RANGE = {SampleFormat.INT16: (-(1 << 15), (1 << 15) - 1),
              SampleFormat.INT24: (-(1 << 23), (1 << 23) - 1),
              SampleFormat.INT32: (-(1 << 31), (1 << 31) - 1)}


# =========================================================================== config

@dataclass(frozen=True)
class SerialConfig:
    """One serial array of a bench config (a ``[[serial]]`` table).

    ``rate`` is samples per second per channel (the device's nominal rate, in
    device time); ``rows`` the rows per frame the device sends (the emulator
    sends exactly that many; a real device may vary up to ``max_rows``);
    ``scale`` converts counts (or float32 samples) to ``units``.
    """

    name: str
    port: str
    channels: int
    rate: float
    scale: float = 1.0
    baud: int = 921_600
    mode: str = "binary"
    fmt: SampleFormat = SampleFormat.INT16
    rows: int = 1
    max_rows: int = 1
    units: str = "z"
    channel_names: tuple[str, ...] = ()
    reconnect: bool = False
    where: str = "[[serial]]"

    @property
    def period_us(self) -> float:
        """Sample period in device microseconds."""
        return 1e6 / self.rate

    @property
    def names(self) -> tuple[str, ...]:
        """Channel names (configured, or ``g00.z`` ... for analog z-axis gyros)."""
        if self.channel_names:
            return self.channel_names
        width = max(2, len(str(self.channels - 1)))
        return tuple(f"g{i:0{width}d}.z" for i in range(self.channels))

    def replace(self, **changes) -> "SerialConfig":
        from dataclasses import replace

        return replace(self, **changes)

    @classmethod
    def from_dict(cls, table: dict, where: str, *, port: str | None = None,
                  reconnect: bool | None = None) -> "SerialConfig":
        """Check one ``[[serial]]`` table; ``port``/``reconnect`` override the file.

        ``where`` names the table in messages, e.g. ``"bench.toml: [[serial]][0]"``.
        """
        sec = Section(table, where, _KEYS)
        name = sec.string("name")
        if not _ARRAY_NAME.match(name):
            raise BadInput(f"{where}.name: {name!r} is not a valid array name "
                           "(a letter, then letters, digits or _)")
        if port is None:
            port = sec.string("port")
            if not port.strip():
                raise BadInput(f"{where}.port: empty (a device path such as /dev/ttyACM0, "
                               "or a pyserial URL)")
        elif "port" in table:
            sec.string("port")  # still checked, though overridden
        baud = sec.number("baud", 921_600, integer=True, positive=True)
        mode = sec.string("mode", "binary", choices=("binary", "csv"))
        channels = sec.number("channels", integer=True, minimum=1)
        if channels > 0xFFFF:
            raise BadInput(f"{where}.channels: at most 65535, got {channels}")
        fmt_name = sec.string("format", "int16",
                              choices=tuple(m.name.lower() for m in SampleFormat))
        fmt = SampleFormat.parse(fmt_name)
        if mode == "csv" and fmt is SampleFormat.FLOAT32:
            raise BadInput(f"{where}.format: CSV lines carry integer counts; "
                           "float32 needs mode = \"binary\"")
        rate = sec.number("rate", positive=True)
        default_rows = 1 if mode == "csv" else max(1, int(round(rate / 1000.0)))
        rows = sec.number("rows", default_rows, integer=True, minimum=1)
        if mode == "csv" and rows != 1:
            raise BadInput(f"{where}.rows: CSV lines carry one row each; rows must be 1, got {rows}")
        max_rows = sec.number("max_rows", rows, integer=True, minimum=1)
        if max_rows < rows:
            raise BadInput(f"{where}.max_rows: must be >= rows ({rows}), got {max_rows}")
        if max_rows > 0xFFFF:
            raise BadInput(f"{where}.max_rows: at most 65535, got {max_rows}")
        payload = 20 + max_rows * channels * fmt.size
        if mode == "binary" and payload > MAX_PAYLOAD:
            key = "max_rows" if "max_rows" in table else "rows"
            raise BadInput(f"{where}.{key}: a frame of {max_rows} rows x {channels} channels of "
                           f"{fmt.name.lower()} is {payload} bytes, over the protocol's "
                           f"{MAX_PAYLOAD}-byte limit (docs/serial-protocol.md §3)")
        if fmt is SampleFormat.FLOAT32:
            scale = sec.number("scale", 1.0, positive=True)
        else:
            if "scale" not in table:
                raise BadInput(f"{where}.scale: missing (output units per count, "
                               f"e.g. 7.62939453125e-06 for z full scale +-0.25 in int16)")
            scale = sec.number("scale", positive=True)
        units = sec.string("units", "z", choices=("z", "rad/s"))
        names: tuple[str, ...] = ()
        if "channel_names" in table:
            raw = table["channel_names"]
            if not isinstance(raw, list) or not all(isinstance(n, str) for n in raw):
                raise BadInput(f"{where}.channel_names: expected a list of strings, got {raw!r}")
            if len(raw) != channels:
                raise BadInput(f"{where}.channel_names: {len(raw)} names for {channels} channels")
            bad = [n for n in raw if not _CHANNEL_NAME.match(n)]
            if bad:
                raise BadInput(f"{where}.channel_names: {bad[0]!r} is not a valid channel name "
                               "(letters, digits, _ . -)")
            dup = sorted({n for n in raw if raw.count(n) > 1})
            if dup:
                raise BadInput(f"{where}.channel_names: {dup[0]!r} appears twice")
            names = tuple(raw)
        if reconnect is None:
            reconnect = table.get("reconnect", False)
            if not isinstance(reconnect, bool):
                raise BadInput(f"{where}.reconnect: expected true or false, got {reconnect!r}")
        return cls(name=name, port=port, channels=channels, rate=rate, scale=scale, baud=baud,
                   mode=mode, fmt=fmt, rows=rows, max_rows=max_rows, units=units,
                   channel_names=names, reconnect=bool(reconnect), where=where)

    def make_decoder(self, *, synced: bool = False):
        """A fresh protocol decoder for this stream (unsynchronised by default)."""
        if self.mode == "csv":
            return CsvLineDecoder(self.channels, synced=synced, period_us=self.period_us)
        return FrameDecoder(self.channels, self.fmt, self.max_rows, synced=synced)

    def warm_up(self) -> None:
        """Compile the decoder's kernels now (one frame through a throwaway decoder),
        so the first bytes of a real-time stream are not held up by compilation."""
        from drivers.serial_protocol import encode_csv_line, encode_frame

        rows = np.zeros((self.rows, self.channels), np.float32 if self.fmt is SampleFormat.FLOAT32 else np.int32)
        if self.mode == "csv":
            data = encode_csv_line(0, 0, rows[0].astype(np.int64))
        else:
            data = encode_frame(0, 0, rows, self.fmt)
        self.make_decoder(synced=True).feed(data + data)


# =========================================================================== clock mapping

class ClockMapper:
    """Map a device clock (µs, unwrapped) to host time (ns), robust to latency.

    Each received frame gives a point (device time of its last row ``x``,
    host receive time ``h``): ``h = offset + (1 + skew)·x + latency`` with
    latency ≥ 0 and mostly small. The offset ``o = h − x`` (ns) is kept per
    bin of ``bin_s`` device seconds as its minimum (the lower envelope, which
    late frames do not move), over the last ``window_s``. The line through
    those minima is the linear-programming fit of Moon, Skelly and Towsley
    ("Estimation and removal of clock skew from network delay measurements",
    IEEE INFOCOM 1999): of the lines below every point, the one closest to
    them on average — the edge of their lower convex hull above the mean
    device time (the maximum-likelihood line for exponential latencies). Its
    slope is the skew (drift) of the device clock, clamped to ±``max_skew``;
    what it cannot see is the smallest transport latency, which stays in the
    timestamps as a constant offset.

    Output times (:meth:`to_host`) only move forward: each call continues
    where the previous one ended and steers towards the fit with a slope at
    most ``max_slew`` off the fitted one (2 %: a start-up error of 5 ms is
    gone in 0.25 s). An output *ahead* of the fit (the fit moved back: a
    lower envelope found under load, an old bin leaving the window) is always
    slewed, never stepped back; an output *behind* the fit by more than
    ``step_ns`` jumps forward to it, and the jump is recorded in :attr:`jumps`
    (device µs of the jump, size in ns) for the caller to log. Across a
    :meth:`reset` (a device restart) the output still never goes back: times
    are at least one ns after the last one handed out.
    """

    def __init__(self, *, bin_s: float = 0.25, window_s: float = 30.0, max_skew: float = 1e-3,
                 max_slew: float = 0.02, step_ns: int = 50_000_000) -> None:
        self.bin_us = float(bin_s) * 1e6
        self.window_bins = max(2, int(round(window_s / bin_s)))
        self.max_skew = float(max_skew)
        self.max_slew = float(max_slew)
        self.step_ns = float(step_ns)
        self.jumps: list[tuple[float, int]] = []  # forward jumps: (device µs, size ns)
        self.last_ns: int | None = None  # the last time handed out (survives reset)
        self.reset()

    def reset(self) -> None:
        """Forget everything (the device restarted: its clock is a new epoch)."""
        self._x0: float | None = None  # device µs of the first point
        self._h0 = 0  # host ns of the first point
        self._bins: dict[int, tuple[float, float]] = {}  # bin -> (x, min offset)
        self._line: tuple[float, float] | None = None  # offset(x) = a + b·x (ns, ns/µs)
        self._anchor: tuple[float, float] | None = None  # (x, host ns) where output continues

    @property
    def ready(self) -> bool:
        return self._x0 is not None

    def observe(self, dev_us: np.ndarray, host_ns: np.ndarray) -> None:
        """Add points: device µs (float64, unwrapped) and host receive ns (int64)."""
        if dev_us.shape[0] == 0:
            return
        if self._x0 is None:
            self._x0 = float(dev_us[0])
            self._h0 = int(host_ns[0])
        x = dev_us - self._x0
        o = (host_ns - self._h0).astype(np.float64) - x * 1000.0
        k = np.floor(x / self.bin_us).astype(np.int64)
        # per bin: the point of smallest offset
        order = np.lexsort((o, k))
        ks = k[order]
        first = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        for i in first.tolist():
            j = order[i]
            kb = int(ks[i])
            old = self._bins.get(kb)
            if old is None or o[j] < old[1]:
                self._bins[kb] = (float(x[j]), float(o[j]))
        if len(self._bins) > self.window_bins:
            newest = max(self._bins)
            for kb in [kb for kb in self._bins if kb <= newest - self.window_bins]:
                del self._bins[kb]
        self._line = None

    def line(self) -> tuple[float, float]:
        """The current fit ``offset(x) = a + b·x`` (x device µs since the first point)."""
        if self._line is None:
            self._line = self._fit()
        return self._line

    def _fit(self) -> tuple[float, float]:
        pts = sorted(self._bins.values())
        if len(pts) == 1 or pts[0][0] == pts[-1][0]:
            return min(p[1] for p in pts), 0.0
        # lower convex hull (Andrew's monotone chain), left to right
        hull: list[tuple[float, float]] = []
        for p in pts:
            while len(hull) >= 2:
                (x1, y1), (x2, y2) = hull[-2], hull[-1]
                if (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) <= 0:
                    hull.pop()
                else:
                    break
            hull.append(p)
        # the LP solution: the hull edge above the mean device time
        xbar = sum(p[0] for p in pts) / len(pts)
        x1, y1 = hull[0]
        x2, y2 = hull[1]
        for (x1, y1), (x2, y2) in zip(hull[:-1], hull[1:]):
            if x2 >= xbar:
                break
        b = (y2 - y1) / (x2 - x1)
        lim = self.max_skew * 1000.0
        b = min(max(b, -lim), lim)
        return y1 - b * x1, b

    def skew(self) -> float:
        """Fitted host/device rate − 1 (e.g. −1e-4: the device clock runs 100 ppm fast)."""
        return self.line()[1] / 1000.0 if self.ready else 0.0

    def fit_ns(self, dev_us: np.ndarray) -> np.ndarray:
        """The fitted host time (float ns) of device times, without continuity."""
        a, b = self.line()
        x = np.asarray(dev_us, np.float64) - self._x0
        return self._h0 + a + x * (1000.0 + b)

    def to_host(self, dev_us: np.ndarray, dev_next_us: float) -> np.ndarray:
        """Host ns (int64, strictly increasing, after every earlier output) of rows at
        ``dev_us`` (increasing); the next call continues at ``dev_next_us``."""
        if not self.ready:
            raise RuntimeError("ClockMapper.to_host before any observation")
        a, b = self.line()
        x = np.asarray(dev_us, np.float64) - self._x0
        xe = float(dev_next_us) - self._x0
        slope = 1000.0 + b
        fit_e = self._h0 + a + xe * slope
        if self._anchor is None and self.last_ns is not None and x.shape[0] \
                and self._h0 + a + x[0] * slope <= self.last_ns:
            # a new epoch whose fit starts before what was handed out: continue from there
            self._anchor = (float(x[0]) - 1e-3, float(self.last_ns))
        if self._anchor is None:
            t = self._h0 + a + x * slope
            te = fit_e
        else:
            xa, ta = self._anchor
            lag = (self._h0 + a + xa * slope) - ta  # > 0: the output is behind the fit
            if lag > self.step_ns:
                self.jumps.append((xa + self._x0, int(round(lag))))
                ta += lag
            span = max(xe - xa, 1e-9)
            s = (fit_e - ta) / span
            s = min(max(s, slope * (1.0 - self.max_slew)), slope * (1.0 + self.max_slew))
            t = ta + (x - xa) * s
            te = ta + span * s
        self._anchor = (xe, te)
        out = np.round(t).astype(np.int64)
        return self._forward(out)

    def _forward(self, t: np.ndarray) -> np.ndarray:
        """``t`` made strictly increasing and after :attr:`last_ns` (a no-op on
        well-formed input: rows of increasing device time map to increasing times)."""
        if t.shape[0] == 0:
            return t
        k = np.arange(t.shape[0], dtype=np.int64)
        u = t - k
        floor = -(1 << 62) if self.last_ns is None else self.last_ns + 1
        u[0] = max(int(u[0]), floor)
        np.maximum.accumulate(u, out=u)
        out = u + k
        self.last_ns = int(out[-1])
        return out


# =========================================================================== stream

@dataclass
class StreamCounters:
    """Sequence and row bookkeeping of a :class:`SerialStream` (running totals)."""

    frames: int = 0  # frames accepted
    rows: int = 0  # rows accepted (including rows before the recording started)
    rows_out: int = 0  # rows handed out in blocks
    rows_early: int = 0  # rows sampled before the recording started (dropped, or lost before its first row)
    seq_gaps: int = 0  # gaps (a jump of the frame sequence number by more than one)
    frames_lost: int = 0  # frames missing by sequence number
    rows_lost: int = 0  # rows missing (from device time; nominal rows per frame if inconsistent)
    seq_resets: int = 0  # the device restarted (sequence repeated or went back)
    rows_after_end: int = 0  # rows sampled after the recording's end (not logged, not lost)
    rows_lost_at_end: int = 0  # rows due before the end that had not arrived when it stopped waiting
    clock_jumps: int = 0  # forward jumps of the output clock (ClockMapper.jumps)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class SerialStream:
    """Bytes of one serial array (with host arrival times) → SampleBlocks.

    :meth:`feed` decodes a chunk and remembers when it arrived; :meth:`block`
    turns everything decoded since the last call into one block (or None).
    Sequence numbers are tracked here (not only in the decoder) so a gap
    across a reopen of the port (:meth:`resync`) is still counted.

    Start-up (``settle_ns`` > 0): a device may hold frames it sampled while the
    host was not reading yet (its transmit buffer, the USB and tty buffers);
    they arrive in a burst, faster than real time, and their arrival times say
    nothing of when they were sampled. :meth:`block` therefore hands out
    nothing until the arrivals have caught up with the device clock
    (:meth:`_caught_up`, at most ``max_settle_ns``); the clock line is
    then fitted to the frames of the last ``window_ns`` only, and the burst's
    rows map to the device-clock times before the start where they belong
    (``rows_early``, dropped) instead of to the moment they were read.
    """

    def __init__(self, config: SerialConfig, *, clock: ClockMapper | None = None,
                 settle_ns: int = 0, max_settle_ns: int = 3_000_000_000,
                 window_ns: int = 100_000_000, tolerance_ns: int = 2_000_000) -> None:
        self.config = config
        self.tolerance_ns = int(tolerance_ns)
        self.settle_ns = int(settle_ns)
        self.max_settle_ns = int(max_settle_ns)
        self.window_ns = int(window_ns)
        self._settled = self.settle_ns <= 0
        self._observe_from: int | None = None  # while settling: observe frames received from here
        self.decoder = config.make_decoder(synced=False)
        self.clock = clock or ClockMapper()
        self.counters = StreamCounters()
        self.T = config.period_us
        self._pending: list[tuple[object, int]] = []
        self._have = False
        self._last_seq = 0
        self._last_tw = 0  # u32 device time of the last frame's row 0
        self._last_dev = 0.0  # the same, unwrapped (µs)
        self._last_rows = 0
        self._last_recv = 0
        self._next_index = 0  # sample index of the row after the last one
        self._index0: int | None = None  # index of the first row handed out
        self.first_frame: tuple[int, int] | None = None  # (seq, t_us) of the first accepted frame
        #: rows the recording holds (device time: duration × rate); None: no end
        self.end_rows: int | None = None
        self.last_gap: tuple[int, int] | None = None  # (frames, rows) of the latest gap
        if config.fmt in _INT_RANGE:
            self._lo, self._hi = _INT_RANGE[config.fmt]
        else:
            self._lo = self._hi = None

    def resync(self) -> None:
        """The port was reopened: drop a partial frame, keep sequence and clock state."""
        self.decoder.reset(synced=False)

    @property
    def rows_due(self) -> int | None:
        """Rows of the recording not yet handed out or counted lost (None: no end set,
        or nothing received yet)."""
        if self.end_rows is None or self._index0 is None:
            return None
        return max(0, self.end_rows - (self._next_index - self._index0))

    def finish(self) -> int:
        """Stop waiting: rows still due are counted lost (``rows_lost_at_end``)."""
        due = self.rows_due
        if due is None:
            due = self.end_rows or 0
        self.counters.rows_lost_at_end += due
        self.end_rows = None if self.end_rows is None else self.end_rows - due
        return due

    def decoder_counters(self) -> dict[str, int]:
        return self.decoder.counters.as_dict()

    def feed(self, data, recv_ns: int) -> None:
        """Decode ``data`` that arrived at host time ``recv_ns``."""
        if len(data):
            batch = self.decoder.feed(data)
            if batch.n_frames:
                self._pending.append((batch, int(recv_ns)))

    def _caught_up(self, now_ns: int) -> bool:
        """Start-up: has the link caught up with the device?

        Each read gives an offset ``o = arrival − device time`` (of its newest row).
        While a backlog drains, the offsets fall (the host reads faster than the
        device samples); once it has caught up they stay at the transport latency.
        Caught up: the first frame is ``settle_ns`` old and the least offset of the
        last ``window_ns`` is not below the least one before by more than
        ``tolerance_ns`` (windows by arrival time, so a reader that was held up
        does not look caught up). After ``max_settle_ns`` the stream goes on regardless
        (a host that never catches up loses frames, and counts them)."""
        first = self._pending[0][1]
        age = now_ns - first
        if age >= self.max_settle_ns:
            return True
        if age < self.settle_ns:
            return False
        t_us = np.concatenate([b.t_us for b, _ in self._pending]).astype(np.int64)
        rows = np.concatenate([b.rows for b, _ in self._pending]).astype(np.int64)
        dt = np.diff(t_us, prepend=t_us[0]) & _U32
        dt = np.where(dt >= _HALF, dt - (1 << 32), dt)  # u32 µs wraps
        newest = (np.cumsum(dt) + rows * self.T) * 1000.0  # device ns after each frame
        last = np.cumsum([b.n_frames for b, _ in self._pending]) - 1
        recv = np.array([r for _, r in self._pending], np.float64)
        o = recv - newest[last]
        recent = recv > recv[-1] - self.window_ns  # the reads of the last window (by arrival)
        if recent.all():
            return False
        return o[recent].min() >= o[~recent].min() - self.tolerance_ns

    def block(self, recv_ns: int = 0, *, now_ns: int | None = None) -> SampleBlock | None:
        """Everything decoded since the last call, as one SampleBlock (None if nothing,
        or still settling at start-up: ``now_ns`` is the current time on the arrival
        times' base, by default ``recv_ns``)."""
        if not self._pending:
            return None
        if not self._settled:
            now = int(now_ns if now_ns is not None else recv_ns) or self._pending[-1][1]
            if not self._caught_up(now):
                return None
            self._settled = True
            self._observe_from = self._pending[-1][1] - self.window_ns
        pend, self._pending = self._pending, []
        seq = np.concatenate([b.seq for b, _ in pend]).astype(np.int64)
        tw = np.concatenate([b.t_us for b, _ in pend]).astype(np.int64)
        rows = np.concatenate([b.rows for b, _ in pend]).astype(np.int64)
        recv = np.concatenate([np.full(b.n_frames, r, np.int64) for b, r in pend])
        samples = np.concatenate([b.samples for b, _ in pend])
        offs = np.cumsum([0] + [b.n_frames for b, _ in pend[:-1]])
        fidx = np.concatenate([b.frame_index + o for (b, _), o in zip(pend, offs)])
        rif = np.concatenate([b.row_in_frame for b, _ in pend]).astype(np.int64)
        n = seq.shape[0]
        prev = np.empty(n, np.int64)
        prev[0] = self._last_seq
        prev[1:] = seq[:-1]
        d = (seq - prev) & _U32
        reset = (d == 0) | (d >= _HALF)
        if not self._have:
            reset[0] = True  # the first frame ever starts an epoch
        starts = np.flatnonzero(reset)
        if starts.size == 0 or starts[0] != 0:
            starts = np.r_[0, starts]
        bounds = np.r_[starts, n]
        index = np.empty(n, np.int64)  # sample index of each frame's row 0
        dev = np.empty(n, np.float64)  # unwrapped device µs of each frame's row 0
        gap_rows = np.zeros(n, np.int64)
        row_index = np.empty(fidx.shape[0], np.int64)
        t_ns = np.empty(fidx.shape[0], np.int64)
        rstart = np.searchsorted(fidx, bounds)
        for (s, e), (rs, re_) in zip(zip(bounds[:-1].tolist(), bounds[1:].tolist()),
                                     zip(rstart[:-1].tolist(), rstart[1:].tolist())):
            self._segment(seq[s:e], tw[s:e], rows[s:e], recv[s:e], d[s:e], bool(reset[s]),
                          index[s:e], dev[s:e], gap_rows[s:e])
            # rows of this epoch: index, device time -> host time
            fi, ri = fidx[rs:re_], rif[rs:re_]
            row_index[rs:re_] = index[fi] + ri
            t_ns[rs:re_] = self.clock.to_host(dev[fi] + ri * self.T,
                                              dev[e - 1] + rows[e - 1] * self.T)
        self.counters.frames += n
        self.counters.rows += int(rows.sum())
        self._observe_from = None
        keep = t_ns >= 0
        lost = np.where(reset, 0, np.where(d > 1, d - 1, 0))  # frames missing before each frame
        if not keep.all():
            self.counters.rows_early += int((~keep).sum())
            if not keep.any():
                if self._index0 is None:
                    self._gaps_before_start(gap_rows > 0, gap_rows, lost)
                return None
            sel = np.flatnonzero(keep)
            samples, t_ns, row_index, rif, fidx = (samples[sel], t_ns[sel], row_index[sel],
                                                    rif[sel], fidx[sel])
        if self._index0 is None:
            self._index0 = int(row_index[0])
            self._gaps_before_start((gap_rows > 0) & (index <= self._index0), gap_rows, lost)
        if self.end_rows is not None:
            # a gap whose next row is past the end: none of it lies between logged
            # rows; the part before the end is lost at the end, the rest after it
            E = self._index0 + self.end_rows
            tail = (gap_rows > 0) & (index >= E)
            if tail.any():
                g = gap_rows[tail]
                self.counters.rows_lost -= int(g.sum())
                self.counters.rows_lost_at_end += int(np.clip(E - (index[tail] - g), 0, g).sum())
            late = row_index - self._index0 >= self.end_rows
            if late.any():
                self.counters.rows_after_end += int(late.sum())
                if late.all():
                    return None
                sel = np.flatnonzero(~late)
                samples, t_ns, row_index, rif, fidx = (samples[sel], t_ns[sel], row_index[sel],
                                                        rif[sel], fidx[sel])
        cfg = self.config
        if cfg.fmt is SampleFormat.FLOAT32:
            values = samples.astype(np.float64) * cfg.scale
            raw = np.zeros(samples.shape, np.int32)
        else:
            raw = samples.astype(np.int32, copy=False)
            values = raw.astype(np.float64) * cfg.scale
        status = np.zeros(samples.shape, np.uint8)
        if self._lo is not None:
            status[(raw <= self._lo) | (raw >= self._hi)] |= np.uint8(Status.SATURATED)
        first_after_gap = (rif == 0) & (gap_rows[fidx] > 0)
        status[first_after_gap] |= np.uint8(Status.GAP_BEFORE)
        self.counters.rows_out += int(t_ns.shape[0])
        return SampleBlock(cfg.name, cfg.names, t_ns, values, raw, status,
                           row_index - self._index0, int(recv_ns or recv[-1]), cfg.units)

    def _gaps_before_start(self, before, gap_rows, lost) -> None:
        """Gaps before the first row logged are not in the recording (the log cannot
        show them): their rows were sampled before the start, like the early ones."""
        if not before.any():
            return
        g = int(gap_rows[before].sum())
        k = self.counters
        k.rows_lost -= g
        k.rows_early += g
        k.frames_lost -= int(lost[before].sum())
        k.seq_gaps -= int((lost[before] > 0).sum())

    def _segment(self, seq, tw, rows, recv, d, new_epoch, index, dev, gap_rows) -> None:
        """Bookkeeping for frames of one device epoch (no restart inside)."""
        T = self.T
        n = seq.shape[0]
        prev_tw = np.empty(n, np.int64)
        prev_tw[0] = self._last_tw
        prev_tw[1:] = tw[:-1]
        dt = (tw - prev_tw) & _U32
        dt = np.where(dt >= _HALF, dt - (1 << 32), dt)
        lost = np.where(d > 1, d - 1, 0)
        if new_epoch:
            dt[0] = 0
            lost[0] = 0
            base = float(tw[0])
            if self._have:  # device restart: a new clock epoch, loss estimated from host time
                self.counters.seq_resets += 1
                self.clock.reset()
        else:
            base = self._last_dev
        dev[:] = base + np.cumsum(dt).astype(np.float64)
        ends = dev + rows * T  # device time just after each frame's last row
        expected = np.empty(n, np.float64)
        expected[0] = self._last_dev + self._last_rows * T if not new_epoch else dev[0]
        expected[1:] = ends[:-1]
        by_time = np.rint((dev - expected) / T).astype(np.int64)
        plausible = (by_time >= lost) & (by_time <= lost * self.config.max_rows)
        gap_rows[:] = np.where(lost > 0, np.where(plausible, by_time, lost * self.config.rows), 0)
        if new_epoch and self._have:
            # restart: rows missing judged from arrival times (an estimate)
            elapsed = (int(recv[0]) - self._last_recv) * 1e-9 * self.config.rate
            gap_rows[0] = max(1, int(round(elapsed)) - int(rows[0]))
        gaps = int((lost > 0).sum())
        self.counters.seq_gaps += gaps
        self.counters.frames_lost += int(lost.sum())
        self.counters.rows_lost += int(gap_rows.sum())
        if gaps:
            i = int(np.flatnonzero(lost > 0)[-1])
            self.last_gap = (int(lost[i]), int(gap_rows[i]))
        index[:] = self._next_index + np.cumsum(gap_rows) + np.r_[0, np.cumsum(rows)[:-1]]
        if self.first_frame is None:
            self.first_frame = (int(seq[0]), int(tw[0]))
        fresh = recv >= self._observe_from if self._observe_from is not None else None
        if fresh is not None and (fresh.any() or self.clock.ready):
            self.clock.observe((ends - T)[fresh], recv[fresh])
        else:
            self.clock.observe(ends - T, recv)
        self._have = True
        self._last_seq = int(seq[-1])
        self._last_tw = int(tw[-1])
        self._last_dev = float(dev[-1])
        self._last_rows = int(rows[-1])
        self._last_recv = int(recv[-1])
        self._next_index = int(index[-1] + rows[-1])


# =========================================================================== source

def open_port(port: str, baud: int, *, timeout: float = 0.05):
    """Open a device path or pyserial URL; failures are DeviceError (exit 3)."""
    import serial

    try:
        if "://" in port:
            return serial.serial_for_url(port, baudrate=baud, timeout=timeout)
        return serial.Serial(port, baudrate=baud, timeout=timeout, exclusive=True)
    except ValueError as e:
        raise BadInput(f"serial port {port!r}: {e}") from None
    except (serial.SerialException, OSError) as e:
        raise DeviceError(f"cannot open serial port {port}: {e}") from None


class _Limiter:
    """At most one event per kind per ``interval_ns``: counts add up in between."""

    def __init__(self, interval_ns: int = 1_000_000_000) -> None:
        self.interval = interval_ns
        self.last: dict[str, int] = {}
        self.pending: dict[str, dict] = {}

    def add(self, kind: str, **counts) -> None:
        acc = self.pending.setdefault(kind, {})
        for k, v in counts.items():
            acc[k] = acc.get(k, 0) + v

    def due(self, now_ns: int, *, force: bool = False) -> list[tuple[str, dict]]:
        out = []
        for kind in list(self.pending):
            last = self.last.get(kind)
            if force or last is None or now_ns - last >= self.interval:
                out.append((kind, self.pending.pop(kind)))
                self.last[kind] = now_ns
        return out


_DAMAGE = ("cobs_errors", "length_errors", "oversize", "malformed", "mismatched",
           "bad_lines", "too_long")


class SerialSource(Source):
    """A serial array as a recorder source (see :mod:`hil.recorder`).

    The port is opened (and its stale input discarded) when the source is
    built; a thread reads it from then on and stamps each chunk with
    ``time.monotonic_ns``. What it read before the first poll is dropped, and
    the first rows wait ``settle_s`` or more until a backlog the device
    buffered has drained (:class:`SerialStream`, start-up). ``poll(now_ns)`` decodes what arrived, maps device
    time to the recorder's time base and returns one block plus events:

    ``sync``       (info) the first frame: its sequence number and device time;
    ``crc_error``  frames dropped for a CRC mismatch;
    ``resync``     other damage (COBS, length, bad lines...) and bytes skipped;
    ``seq_gap``    frames and rows lost by sequence number;
    ``seq_reset``  the device restarted;
    ``hangup``     the port failed (pyserial raised, the pty closed);
    ``reconnect``  the port is open again (with ``reconnect``).

    Damage and gap events are summaries, at most one per kind per second.
    After a hang-up without ``reconnect`` the poll returns what was received
    and the hang-up event, and the next poll raises :class:`DeviceError`
    (the recorder logs it, finalizes the file and the CLI exits 3). With
    ``reconnect`` the thread reopens the port with back-off (50 ms doubling
    to 2 s) until it is back; the rows lost meanwhile show as a sequence gap.
    """

    def __init__(self, config: SerialConfig, *, port: str | None = None,
                 reconnect: bool | None = None, host_time_ns=time.monotonic_ns,
                 read_size: int = 1 << 16, event_interval_s: float = 1.0,
                 settle_s: float = 0.2) -> None:
        if port is not None or reconnect is not None:
            config = config.replace(port=port if port is not None else config.port,
                                    reconnect=config.reconnect if reconnect is None else reconnect)
        self.config = config
        self.name = config.name
        self.stream = SerialStream(config, settle_ns=int(settle_s * 1e9))
        self._host_time = host_time_ns
        self._read_size = int(read_size)
        self._limiter = _Limiter(int(event_interval_s * 1e9))
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._mono0: int | None = None
        self._reported: dict[str, int] = {}
        self._failed: str | None = None
        self._synced_reported = False
        self.hangups = 0
        self.reconnects = 0
        self.bytes_before_start = 0
        self._jumps_reported = 0
        # Compile the decoder before the port is opened: a device that starts
        # streaming when the host connects is then read from its first bytes.
        config.warm_up()
        self._ser = open_port(config.port, config.baud)
        self._discard_input()
        # the decoder starts unsynchronised: that first discard is not damage
        self._reported["resyncs"] = self.stream.decoder_counters()["resyncs"]
        self._thread = threading.Thread(target=self._run, name=f"serial-{config.name}", daemon=True)
        self._thread.start()

    # -- reader thread ------------------------------------------------------
    def _discard_input(self) -> None:
        try:
            self._ser.reset_input_buffer()
        except Exception:  # noqa: BLE001 - not every URL handler supports it
            pass

    def _run(self) -> None:
        import serial

        ser = self._ser
        while not self._stop.is_set():
            if ser is None:
                ser = self._reopen()
                if ser is None:
                    return
                continue
            try:
                waiting = ser.in_waiting
                data = ser.read(min(max(1, waiting), self._read_size))
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                if self._stop.is_set():
                    return
                self._queue.append(("hangup", self._host_time(), str(e) or type(e).__name__))
                try:
                    ser.close()
                except Exception:  # noqa: BLE001
                    pass
                ser = self._ser = None
                if not self.config.reconnect:
                    return
                continue
            if data:
                self._queue.append(("data", self._host_time(), data))

    def _reopen(self):
        delay = 0.05
        attempts = 0
        t_down = self._host_time()
        while not self._stop.wait(delay):
            attempts += 1
            try:
                ser = open_port(self.config.port, self.config.baud)
            except (DeviceError, BadInput):
                delay = min(2.0, delay * 2)
                continue
            self._ser = ser
            self._queue.append(("reconnect", self._host_time(),
                                (attempts, (self._host_time() - t_down) / 1e9)))
            return ser
        return None

    # -- source protocol ----------------------------------------------------
    def devices(self) -> list[dict]:
        c = self.config
        return [{"name": c.name, "part": "serial-stream", "bus": "serial", "port": c.port,
                 "baud": c.baud, "mode": c.mode, "format": c.fmt.name.lower(),
                 "rate_hz": repr(c.rate), "rows": c.rows, "units": c.units, "scale": repr(c.scale),
                 "channels": list(c.names)}]

    def limit(self, duration_ns: int) -> None:
        """The recording lasts ``duration_ns``: it holds that much device time,
        ``duration × rate`` rows (lost rows counted), and nothing after it."""
        self.stream.end_rows = int(round(duration_ns * 1e-9 * self.config.rate))

    def drain(self, end_ns: int, timeout_s: float = 5.0, idle_s: float = 1.0):
        """After the end: wait for the rows sampled before it that are still in
        transit (at most ``timeout_s``, or until nothing arrives for ``idle_s``);
        the rows still missing then are counted lost. Returns (blocks, events)."""
        blocks: list[SampleBlock] = []
        events: list[Event] = []
        t_stop = time.monotonic() + timeout_s
        last_data = time.monotonic()
        while self._failed is None:
            had = len(self._queue)
            b, ev = self.poll(end_ns)
            blocks += b
            events += ev
            due = self.stream.rows_due
            if due == 0 or self.stream.end_rows is None:
                break
            now = time.monotonic()
            if had:
                last_data = now
            if now >= t_stop or now - last_data >= idle_s:
                break
            time.sleep(0.01)
        self.stream.finish()
        lost = self.stream.counters.rows_lost_at_end
        if lost:
            events.append(Event(int(end_ns), "rows_lost_at_end",
                                f"{lost} rows sampled before the end did not arrive "
                                f"(after the last row logged); counted lost", "warn", self.name))
        events.extend(self._summaries(int(end_ns), force=True))
        return blocks, events

    def loss_counters(self) -> dict[str, int]:
        """What the recording lost or left out, by cause (logged by the recorder)."""
        c = self.counters
        keys = ("rows_lost", "frames_lost", "seq_gaps", "seq_resets", "rows_lost_at_end",
                "rows_after_end", "rows_early", "crc_errors", "resyncs", "bytes_skipped",
                "hangups", "reconnects", "clock_jumps")
        out = {k: int(c.get(k, 0)) for k in keys}
        out["bytes_before_start"] = int(self.bytes_before_start)
        out["rows_out"] = int(c.get("rows_out", 0))
        return out

    def poll(self, now_ns: int):
        if self._failed is not None:
            raise DeviceError(self._failed)
        host_now = self._host_time()
        if self._mono0 is None:
            self._mono0 = host_now - int(now_ns)
            # Bytes that queued up between opening the port and the start of the
            # recording are a backlog from before it: drop them, so the recording
            # starts with what arrives from now on (the decoder has seen nothing yet).
            kept = []
            for _ in range(len(self._queue)):  # the reader thread only appends
                item = self._queue.popleft()
                if item[0] == "data":
                    self.bytes_before_start += len(item[2])
                else:
                    kept.append(item)
            self._queue.extendleft(reversed(kept))
        events: list[Event] = []
        n = len(self._queue)
        for _ in range(n):
            kind, t_host, payload = self._queue.popleft()
            if kind == "data":
                self.stream.feed(payload, t_host - self._mono0)
            elif kind == "hangup":
                self.hangups += 1
                what = "reopening" if self.config.reconnect else "stopping"
                events.append(Event(int(now_ns), "hangup",
                                    f"{self.config.port}: port failed ({payload}); {what}",
                                    "warn" if self.config.reconnect else "error", self.name))
                if not self.config.reconnect:
                    self._failed = (f"serial array {self.name}: {self.config.port}: hang-up "
                                    f"({payload})")
            elif kind == "reconnect":
                attempts, down_s = payload
                self.reconnects += 1
                self.stream.resync()
                self._reported["resyncs"] = self._reported.get("resyncs", 0) + 1
                events.append(Event(int(now_ns), "reconnect",
                                    f"{self.config.port}: reopened after {down_s:.3f} s "
                                    f"({attempts} attempts)", "info", self.name))
        block = self.stream.block(int(now_ns), now_ns=self._host_time() - self._mono0)
        jumps = self.stream.clock.jumps
        for x_us, size in jumps[self._jumps_reported:]:
            self.stream.counters.clock_jumps += 1
            events.append(Event(int(now_ns), "clock_jump",
                                f"output clock jumped forward by {size / 1e6:.3f} ms "
                                f"(device time {x_us / 1e6:.6f} s) to follow the device clock",
                                "warn", self.name))
        self._jumps_reported = len(jumps)
        if not self._synced_reported and self.stream.first_frame is not None:
            seq0, t0 = self.stream.first_frame
            self._synced_reported = True
            events.append(Event(int(now_ns), "sync",
                                f"first frame: seq {seq0}, device time {t0} us", "info", self.name))
        events.extend(self._summaries(int(now_ns), force=self._failed is not None))
        return ([block] if block is not None else []), events

    def _summaries(self, now_ns: int, force: bool = False) -> list[Event]:
        dec = self.stream.decoder_counters()
        st = self.stream.counters.as_dict()
        cur = {**dec, **{f"s_{k}": v for k, v in st.items()}}
        delta = {k: v - self._reported.get(k, 0) for k, v in cur.items()}
        self._reported.update(cur)
        if delta.get("crc_errors", 0):
            self._limiter.add("crc_error", frames=delta["crc_errors"])
        other = {k: delta.get(k, 0) for k in _DAMAGE if delta.get(k, 0)}
        if delta.get("resyncs", 0) or other:
            self._limiter.add("resync", resyncs=delta.get("resyncs", 0),
                              bytes_skipped=delta.get("bytes_skipped", 0), **other)
        if delta.get("s_seq_gaps", 0):
            self._limiter.add("seq_gap", gaps=delta["s_seq_gaps"], frames=delta["s_frames_lost"],
                              rows=delta["s_rows_lost"])
        if delta.get("s_seq_resets", 0):
            self._limiter.add("seq_reset", resets=delta["s_seq_resets"])
        out = []
        for kind, c in self._limiter.due(now_ns, force=force):
            out.append(Event(now_ns, kind, _describe(kind, c, cur), "warn", self.name))
        return out

    @property
    def counters(self) -> dict[str, int]:
        """Decoder counters (CRC errors, resyncs, bytes skipped, ...) and sequence totals."""
        dec = self.stream.decoder_counters()
        for k in ("seq_gaps", "frames_lost", "seq_resets"):
            dec.pop(k, None)
        return {**dec, **self.stream.counters.as_dict(), "hangups": self.hangups,
                "reconnects": self.reconnects}

    def close(self) -> None:
        self._stop.set()
        ser = self._ser
        if ser is not None:
            try:
                ser.cancel_read()
            except Exception:  # noqa: BLE001
                pass
        self._thread.join(timeout=2.0)
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass
        self._ser = None


def _describe(kind: str, c: dict, totals: dict) -> str:
    if kind == "crc_error":
        return f"{c['frames']} frames failed the CRC (total {totals['crc_errors']})"
    if kind == "resync":
        parts = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in c.items()
                          if k not in ("resyncs", "bytes_skipped") and v)
        extra = f" ({parts})" if parts else ""
        return (f"{c['resyncs']} resyncs, {c['bytes_skipped']} bytes skipped{extra} "
                f"(total {totals['resyncs']} resyncs)")
    if kind == "seq_gap":
        return (f"{c['frames']} frames ({c['rows']} rows) lost in {c['gaps']} gaps "
                f"(total {totals['s_frames_lost']} frames, {totals['s_rows_lost']} rows)")
    if kind == "seq_reset":
        return f"device restarted {c['resets']} times (sequence number went back)"
    return str(c)
