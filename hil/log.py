"""The gyrobench log writer (MCAP, profile ``ros2``, CDR messages).

See docs/log-format.md for the user-facing description. The schemas and the
CDR codec are in :mod:`hil.cdr`, the MCAP container in :mod:`hil.mcap`; this
module holds the log's topics and :class:`LogWriter`, the recorder-facing
writer: it re-blocks samples on a 10 ms grid, writes the messages of all
topics in log-time order, flushes a chunk at least every ``flush_s`` of log
time and of wall time, and finalizes on close; :func:`finalize_on_signals`
makes SIGINT/SIGTERM close the file cleanly.

``hil`` imports nothing from drivers, fusion or replay.
"""

from __future__ import annotations

import contextlib
import heapq
import math
import re
import signal
import threading
import time
from typing import Iterable, Mapping

import numpy as np

from hil.block import EstimateBlock, SampleBlock
from hil.cdr import (ESTIMATE_BLOCK_TYPE, FORMAT_VERSION, LEVELS, LOG_TYPE, MESSAGE_ENCODING,
                     RATE_BLOCK_TYPE, SAMPLE_BLOCK_TYPE, SCHEMA_ENCODING, SCHEMAS, STORED_UNITS,
                     estimate_parts, event_parts, rate_parts, sample_parts)
from hil.errors import BadInput
from hil.events import Event
from hil.mcap import DEFAULT_CHUNK_BYTES, McapFileWriter

PROFILE = "ros2"
LIBRARY = f"gyrobench-log/{FORMAT_VERSION}"

TRUTH_TOPIC = "/truth"
EVENTS_TOPIC = "/events"
SAMPLES_PREFIX = "/gyro/"
FUSED_PREFIX = "/fused/"

#: Default block grid: 10 ms (80 rows at 8 kHz; ~200 kB for 64 chips x 3 axes).
DEFAULT_BLOCK_NS = 10_000_000
#: Low-rate topics get longer blocks: at least this many rows per message, and at
#: most this long (so a crash still loses about a second at most).
MIN_BLOCK_ROWS = 32
MAX_BLOCK_NS = 500_000_000
#: Default flush interval (log time and wall time).
DEFAULT_FLUSH_S = 0.5
#: Messages held back for log-time order beyond this many bytes are written at once
#: (a topic that stopped must not make the writer buffer the others without bound).
MAX_HELD_BYTES = 16 << 20
#: zstd level of the log's chunks. Level 1, not zstd's default 3: on sample blocks
#: (float64 values + int32 raw counts of noisy gyros) it compresses 3x faster (200 vs
#: 64 MB/s of CPU) for a ratio only 1 % worse (2.41 vs 2.44), and a live recording
#: of 16 ch x 20 kHz writes 4.5 MB/s of it on a host that may be busy
#: (benchmarks/bench_record_load.py cost). Every zstd reader decodes every level.
ZSTD_LEVEL = 1

_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def sample_topic(array: str) -> str:
    """Topic of an array's sample blocks: ``/gyro/<array>``."""
    return SAMPLES_PREFIX + array


def metadata_name(kind: str, key: str) -> str:
    """Name of one of several metadata records of a kind: ``device/g03``, ``losses/arr0``
    (unique names, so ``mcap get metadata --name`` finds each one)."""
    return f"{kind}/{key}"


def metadata_kind(name: str) -> str:
    """The kind of a metadata record: ``device`` for ``device/g03`` (and for the plain
    ``device`` of logs written before the names were unique)."""
    return name.split("/", 1)[0]


def fused_topic(array: str, method: str) -> str:
    """Topic of fused estimates: ``/fused/<array>/<method>``."""
    return f"{FUSED_PREFIX}{array}/{method}"


def _check_name(kind: str, name: str) -> str:
    if not _NAME_RE.match(name or ""):
        raise BadInput(f"{kind} name {name!r}: use letters, digits and '_' "
                       f"(starting with a letter), it becomes part of a ROS topic name")
    return name


class _Stream:
    """Re-blocking state of one topic: pending rows not yet sent as a message."""

    __slots__ = ("cid", "key", "pending", "wall", "recv", "count", "block_ns", "horizon", "seen")

    def __init__(self, cid: int, key) -> None:
        self.cid = cid
        self.block_ns: int | None = None  # this topic's grid, set from its sample period
        self.key = key          # identity of the column layout (channels, units ...)
        self.pending: list[tuple[np.ndarray, ...]] = []
        self.wall = 0.0         # monotonic time the oldest pending row arrived
        self.recv = 0
        self.count = 0
        self.horizon = 0        # no later message of this topic has a log time before this
        self.seen = 0.0         # monotonic time of the last write to this topic


class LogWriter:
    """Write a gyrobench log (MCAP). Use as a context manager.

    Parameters
    ----------
    path:        output file (overwritten).
    config_toml: bench config text, stored as attachment ``config_name``.
    devices:     device identities, one dict each (keys such as name, part,
                 address, bus, mux, mux_channel, who_am_i, range, odr_hz,
                 serial, channels); one ``device`` metadata record each.
    metadata:    extra metadata records ``{name: {key: value}}``.
    attachments: extra attachments ``[(name, data, media_type), ...]``.
    block_ns:    re-blocking grid: each message holds the samples of one
                 ``block_ns`` window (default 10 ms); a topic whose sample
                 period is long gets a whole multiple of it, so a message holds
                 at least ``min_block_rows`` rows (default MIN_BLOCK_ROWS;
                 1 keeps the plain ``block_ns`` grid), up to MAX_BLOCK_NS.
    chunk_bytes: uncompressed chunk size that triggers a flush.
    flush_s:     the open chunk is written when it holds more than this much
                 log time, or is older than this in wall time (checked on every
                 write and by a background thread when ``autoflush``).
    wall_clock:  False for a writer fed faster than real time from a file or a
                 virtual clock (fuse, import, simulate): every rule then follows
                 log time only, no wall-time flush and no background thread, so
                 the same input gives the same file on a quiet or a busy host.
    """

    def __init__(self, path, *, config_toml: str | bytes | None = None,
                 config_name: str = "bench.toml", devices: Iterable[Mapping] = (),
                 metadata: Mapping[str, Mapping[str, str]] | None = None,
                 attachments: Iterable[tuple] = (), block_ns: int = DEFAULT_BLOCK_NS,
                 min_block_rows: int = MIN_BLOCK_ROWS,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, flush_s: float = DEFAULT_FLUSH_S,
                 autoflush: bool = True, compression: str = "zstd", level: int = ZSTD_LEVEL,
                 wall_clock: bool = True):
        if block_ns <= 0:
            raise ValueError("block_ns must be positive")
        self.path = str(path)
        self.block_ns = int(block_ns)
        self.min_block_rows = int(min_block_rows)
        self.flush_ns = int(flush_s * 1e9)
        self.flush_s = float(flush_s)
        self.wall_clock = bool(wall_clock)
        autoflush = autoflush and self.wall_clock
        self._mcap = McapFileWriter(path, profile=PROFILE, library=LIBRARY, chunk_bytes=chunk_bytes,
                                    compression=compression, level=level)
        self._lock = threading.RLock()
        self._busy = 0
        self._pending_signal: int | None = None
        self._schema_ids: dict[str, int] = {}
        self._streams: dict[str, _Stream] = {}
        self._events_cid: int | None = None
        self._chunk_wall: float | None = None
        # messages waiting for log-time order: (log_time, order, cid, publish, parts, size, wall,
        # sequence); the sequence number is the write order of the topic (row order)
        self._held: list[tuple] = []
        self._sequence: dict[int, int] = {}
        self._held_bytes = 0
        self._order = 0
        self._last_log_time = 0
        self._first: tuple[int, float] | None = None   # first log time written to, its wall time
        self._newest = 0
        self.samples_written = 0
        self.closed = False
        now = time.time_ns()
        self._mcap.add_metadata("gyrobench", {
            "format": "gyrobench-log", "format_version": str(FORMAT_VERSION),
            "block_ns": str(self.block_ns), "created_unix_ns": str(now)})
        names: set[str] = set()
        for i, dev in enumerate(devices):
            d = {str(k): (",".join(map(str, v)) if isinstance(v, (list, tuple)) else
                          (hex(v) if k in ("address", "who_am_i") and isinstance(v, int) else str(v)))
                 for k, v in dev.items()}
            name = metadata_name("device", d.get("name") or str(i))
            if name in names:
                name = f"{name}.{i}"
            names.add(name)
            self._mcap.add_metadata(name, d)
        for name, md in (metadata or {}).items():
            self._mcap.add_metadata(str(name), {str(k): str(v) for k, v in md.items()})
        if config_toml is not None:
            data = config_toml.encode() if isinstance(config_toml, str) else bytes(config_toml)
            self._mcap.add_attachment(config_name, data, "application/toml", 0, now)
        for att in attachments:
            name, data, *rest = att
            self._mcap.add_attachment(str(name), data, rest[0] if rest else "application/octet-stream", 0, now)
        self._stop = threading.Event()
        self._thread = None
        if autoflush:
            self._thread = threading.Thread(target=self._autoflush, name="logwriter-flush", daemon=True)
            self._thread.start()

    # -- context / signals -------------------------------------------------
    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def _critical(self):
        with self._lock:
            if self.closed:
                raise ValueError(f"{self.path}: log already closed")
            self._busy += 1
            try:
                yield
            finally:
                self._busy -= 1
        if self._pending_signal is not None and not self._busy:
            sig, self._pending_signal = self._pending_signal, None
            self.close()
            _raise_for_signal(sig)

    # -- schema/channel registration ----------------------------------------
    def _schema(self, name: str) -> int:
        sid = self._schema_ids.get(name)
        if sid is None:
            sid = self._mcap.add_schema(name, SCHEMA_ENCODING, SCHEMAS[name].encode())
            self._schema_ids[name] = sid
        return sid

    def _stream(self, topic: str, schema: str, key, metadata: dict) -> _Stream:
        st = self._streams.get(topic)
        if st is None:
            md = {"block_ns": str(self.block_ns), "max_block_ns": str(max(self.block_ns, MAX_BLOCK_NS)),
                  **metadata}
            cid = self._mcap.add_channel(topic, self._schema(schema), MESSAGE_ENCODING, md)
            st = self._streams[topic] = _Stream(cid, key)
        elif st.key != key:
            raise BadInput(f"{self.path}: topic {topic} was started with {st.key!r}, "
                           f"got {key!r}; the column layout of a topic is fixed")
        return st

    # -- public writes -----------------------------------------------------
    def write_block(self, block: SampleBlock) -> None:
        """Log one SampleBlock (any length; re-blocked on the ``block_ns`` grid)."""
        self.write_samples(block.array, block.channels, block.t_ns, block.values,
                           raw=block.raw, status=block.status, seq=block.seq,
                           recv_ns=block.recv_ns, units=block.units)

    def write_samples(self, array: str, channels, t_ns, values, *, raw=None, status=None,
                      seq=None, recv_ns: int = 0, units: str = "rad/s") -> None:
        """Log samples given as arrays; ``units`` may also be "deg/s" (CSV imports)."""
        if units not in STORED_UNITS:
            raise BadInput(f"units {units!r} not one of {STORED_UNITS}")
        t_ns = np.ascontiguousarray(t_ns, np.int64)
        values = np.ascontiguousarray(values, np.float64)
        n = t_ns.shape[0]
        channels = tuple(channels)
        c = len(channels)
        if values.shape != (n, c):
            raise ValueError(f"values shape {values.shape} != ({n}, {c})")
        raw = np.zeros((n, c), np.int32) if raw is None else np.ascontiguousarray(raw, np.int32)
        status = np.zeros((n, c), np.uint8) if status is None else np.ascontiguousarray(status, np.uint8)
        seq = np.arange(n, dtype=np.int64) if seq is None else np.ascontiguousarray(seq, np.int64)
        if n == 0:
            return
        with self._critical():
            _check_name("array", array)
            st = self._stream(sample_topic(array), SAMPLE_BLOCK_TYPE, (channels, units),
                              {"array": array, "units": units, "channels": ",".join(channels)})
            self._add(st, recv_ns, (t_ns, values, raw, status, seq))
            self.samples_written += n

    def write_truth(self, t_ns, omega, *, axes=None, recv_ns: int = 0) -> None:
        """Log the true rate Ω (rad/s) of an emulated run on ``/truth``."""
        t_ns = np.ascontiguousarray(t_ns, np.int64)
        omega = np.ascontiguousarray(omega, np.float64)
        if omega.ndim == 1:
            omega = omega[:, None]
        axes = _default_axes(axes, omega.shape[1])
        if omega.shape[0] != t_ns.shape[0] or t_ns.shape[0] == 0:
            if t_ns.shape[0] == 0:
                return
            raise ValueError("truth: t_ns and omega differ in length")
        with self._critical():
            st = self._stream(TRUTH_TOPIC, RATE_BLOCK_TYPE, axes, {"axes": ",".join(axes)})
            self._add(st, recv_ns, (t_ns, omega))

    def write_estimates(self, array: str, method: str, t_ns, values, variance, *,
                        axes=None, recv_ns: int = 0) -> None:
        """Log fused estimates and their variance on ``/fused/<array>/<method>``."""
        t_ns = np.ascontiguousarray(t_ns, np.int64)
        values = np.ascontiguousarray(values, np.float64)
        variance = np.ascontiguousarray(variance, np.float64)
        if values.ndim == 1:
            values = values[:, None]
        if variance.ndim == 1:
            variance = variance[:, None]
        axes = _default_axes(axes, values.shape[1])
        if values.shape != variance.shape or values.shape[0] != t_ns.shape[0]:
            raise ValueError("estimates: t_ns, values and variance shapes differ")
        if t_ns.shape[0] == 0:
            return
        with self._critical():
            _check_name("array", array)
            _check_name("method", method)
            st = self._stream(fused_topic(array, method), ESTIMATE_BLOCK_TYPE, (array, method, axes),
                              {"array": array, "method": method, "axes": ",".join(axes)})
            self._add(st, recv_ns, (t_ns, values, variance))

    def write_estimate_block(self, block: EstimateBlock) -> None:
        """Log a :class:`hil.block.EstimateBlock` (see :meth:`write_estimates`)."""
        self.write_estimates(block.array, block.method, block.t_ns, block.value, block.var,
                             axes=block.axes, recv_ns=block.recv_ns)

    def write_event(self, t_ns: int, kind: str, text: str = "", *, level: str = "warn",
                    source: str = "", recv_ns: int = 0) -> None:
        """Log a fault or bench event on ``/events`` (rcl_interfaces/msg/Log)."""
        if level not in LEVELS:
            raise ValueError(f"level {level!r} not one of {tuple(LEVELS)}")
        ev = Event(int(t_ns), str(kind), str(text), level, str(source))
        with self._critical():
            if self._events_cid is None:
                self._events_cid = self._mcap.add_channel(EVENTS_TOPIC, self._schema(LOG_TYPE), MESSAGE_ENCODING)
            out = event_parts(ev)
            # an event reported after later samples were written keeps its time in ``stamp``
            # and is logged at the latest log time, so that log time never goes back
            self._message(self._events_cid, max(ev.t_ns, self._last_log_time), recv_ns or time.time_ns(),
                          out.parts, out.size())
            self._release()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (e.g. a device found after the start)."""
        with self._critical():
            self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Add an attachment (e.g. a plot, a calibration file)."""
        with self._critical():
            self._mcap.add_attachment(name, data, media_type, 0, time.time_ns())

    # -- re-blocking -------------------------------------------------------
    def _add(self, st: _Stream, recv_ns: int, cols: tuple) -> None:
        t = cols[0]
        if np.any(t < 0):
            raise ValueError("timestamps must be >= 0 ns")
        recv = int(recv_ns)
        old = 0                      # rows that were pending, received at st.recv
        if st.pending:
            old = sum(p[0].shape[0] for p in st.pending)
            st.pending.append(cols)
            cols = tuple(np.concatenate(parts) for parts in zip(*st.pending))
            st.pending = []
            t = cols[0]
        else:
            st.wall = time.monotonic()
            st.recv = 0
        if st.block_ns is None:
            st.block_ns = self._grid_for(t)
        g = t // (st.block_ns or self.block_ns)
        cuts = np.flatnonzero(g[1:] != g[:-1]) + 1
        start = 0
        prev = st.recv
        for stop in cuts.tolist():
            # a message's publish time: when the last of its rows was received
            st.recv = prev if stop <= old else max(prev, recv) if start < old else recv
            self._send(st, tuple(a[start:stop] for a in cols))
            start = stop
        st.recv = max(prev, recv) if start < old else recv
        st.pending = [tuple(a[start:] for a in cols)]
        st.seen = time.monotonic()
        if start:
            st.wall = st.seen
        st.horizon = int(t[start]) if start < t.shape[0] else int(t[-1]) + 1
        if self._first is None:
            self._first = (int(t[0]), st.seen)
        self._newest = max(self._newest, int(t[-1]))
        self._release()
        self._maybe_flush()

    def _grid_for(self, t: np.ndarray) -> int | None:
        """A topic's block length: ``block_ns``, or longer for a low sample rate so a
        message holds at least MIN_BLOCK_ROWS rows, a whole multiple of ``block_ns``
        (topics of one rate share the grid) and at most MAX_BLOCK_NS."""
        if t.shape[0] < 2:
            return None
        d = np.diff(t)
        d = d[d > 0]
        if d.size == 0:
            return None
        want = int(np.median(d)) * self.min_block_rows
        k = max(1, -(-want // self.block_ns))
        return int(min(k * self.block_ns, max(self.block_ns, MAX_BLOCK_NS)))

    def _emit_pending(self, st: _Stream) -> None:
        if st.pending:
            cols = st.pending[0] if len(st.pending) == 1 else \
                tuple(np.concatenate(p) for p in zip(*st.pending))
            st.pending = []
            if cols[0].shape[0]:
                self._send(st, cols)
                st.horizon = int(cols[0][-1]) + 1

    def _send(self, st: _Stream, cols: tuple) -> None:
        topic_kind = st.key
        t = cols[0]
        if len(cols) == 5:
            channels, units = topic_kind
            array = self._array_of(st)
            out = sample_parts(array, channels, units, *cols)
        elif len(cols) == 2:
            out = rate_parts(topic_kind, *cols)
        else:
            array, method, axes = topic_kind
            out = estimate_parts(array, method, axes, *cols)
        self._message(st.cid, int(t[0]), st.recv, out.parts, out.size())
        st.count += 1

    def _array_of(self, st: _Stream) -> str:
        return self._mcap.channels[st.cid][3]["array"]

    def _message(self, cid: int, log_time: int, publish: int, parts, size) -> None:
        """Queue a message; :meth:`_release` writes the queue in log-time order."""
        seq = self._sequence.get(cid, 0)
        self._sequence[cid] = seq + 1
        heapq.heappush(self._held, (log_time, self._order, cid, publish, parts, size, time.monotonic(), seq))
        self._order += 1
        self._held_bytes += size

    def _horizon(self) -> int:
        """Log time before which every topic has sent all its messages: the least
        ``horizon`` of the topics written to in the last ``flush_s`` of wall time (a
        stalled topic does not hold the others back). Nothing is released in the
        first ``flush_s`` of log and wall time, so topics that start one write later
        (truth after the first block, estimates after the first fused block) are
        merged in order from their first message."""
        now = time.monotonic() if self.wall_clock else -math.inf
        if self._first is not None and self._newest - self._first[0] < self.flush_ns \
                and now - self._first[1] < self.flush_s:
            return -1
        live = [st.horizon for st in self._streams.values() if now - st.seen < self.flush_s]
        return min(live) if live else 1 << 63

    def _release(self, everything: bool = False) -> None:
        """Write the held messages whose log time is before the horizon, in log-time
        order, starting a new chunk when the open one would span ``flush_s`` of log time."""
        limit = 1 << 63 if everything else self._horizon()
        held, m = self._held, self._mcap
        while held and (held[0][0] < limit or self._held_bytes > MAX_HELD_BYTES):
            log_time, _, cid, publish, parts, size, wall, seq = heapq.heappop(held)
            self._held_bytes -= size
            # a message that comes after later ones were written (a topic that starts late, such
            # as estimates held back for the noise estimate) is logged at the latest log time:
            # its samples keep their times in the message, and log time never goes back
            log_time = max(log_time, self._last_log_time)
            c0 = m.chunk_start_time
            if c0 is not None and log_time - c0 >= self.flush_ns:
                m.flush_chunk()
            if m.chunk_pending == 0:
                self._chunk_wall = wall
            m.add_message(cid, log_time, publish, parts, sequence=seq, size=size)
            if m.chunk_pending == 0:
                self._chunk_wall = None
            self._last_log_time = max(self._last_log_time, log_time)

    def _maybe_flush(self) -> None:
        m = self._mcap
        if self.wall_clock and m.chunk_pending and self._chunk_wall is not None and \
                time.monotonic() - self._chunk_wall >= self.flush_s:
            self._flush_all(stale_only=True)

    def _flush_all(self, stale_only: bool = False) -> None:
        """Write the open chunk; first send pending rows (only those that have
        waited ``flush_s`` of wall time when ``stale_only``)."""
        now = time.monotonic()
        for st in self._streams.values():
            if st.pending and (not stale_only or now - st.wall >= self.flush_s):
                self._emit_pending(st)
        self._release(everything=not stale_only)
        self._mcap.flush_chunk()
        self._chunk_wall = None

    def _autoflush(self) -> None:
        period = max(self.flush_s / 4, 0.01)
        while not self._stop.wait(period):
            with self._lock:
                if self.closed:
                    return
                now = time.monotonic()
                stale = any(st.pending and now - st.wall >= self.flush_s for st in self._streams.values())
                stale = stale or bool(self._held) and now - min(h[6] for h in self._held) >= self.flush_s
                if stale or (self._chunk_wall is not None and now - self._chunk_wall >= self.flush_s):
                    self._flush_all(stale_only=True)

    # -- end -------------------------------------------------------------
    def flush(self) -> None:
        """Send pending rows and write the open chunk now."""
        with self._critical():
            self._flush_all()

    def close(self) -> None:
        """Finalize the file (last chunk, summary, index, footer). Idempotent."""
        with self._lock:
            if self.closed:
                return
            try:
                self._flush_all()
                self._mcap.finish()
            finally:
                self.closed = True
                self._stop.set()

    @property
    def message_count(self) -> int:
        """Messages logged so far (written, or held for log-time order)."""
        return self._mcap.message_count + len(self._held)


def _default_axes(axes, c: int) -> tuple[str, ...]:
    if axes is not None:
        axes = tuple(str(a) for a in axes)
        if len(axes) != c:
            raise ValueError(f"{len(axes)} axis names for {c} columns")
        return axes
    if c == 3:
        return ("x", "y", "z")
    if c == 1:
        return ("z",)
    raise ValueError(f"{c} columns: pass axes=")


def _raise_for_signal(sig: int):
    if sig == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + sig)


@contextlib.contextmanager
def finalize_on_signals(writer: LogWriter, signals=(signal.SIGINT, signal.SIGTERM)):
    """While active, SIGINT/SIGTERM finalize ``writer`` and then raise.

    SIGINT raises KeyboardInterrupt, SIGTERM ``SystemExit(143)``, after the
    file is closed (footer, summary, index). A signal that arrives in the
    middle of a write is deferred to the end of that write, so the file is
    never finalized half-way through a chunk. Main thread only.
    """

    def handler(sig, frame):
        if writer._busy:
            writer._pending_signal = sig
            return
        writer.close()
        _raise_for_signal(sig)

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield writer
    finally:
        for s, h in old.items():
            signal.signal(s, h)
