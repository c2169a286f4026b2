"""The live view: a Foxglove WebSocket server fed by a recording or a replay.

:class:`LiveView` serves, on a Foxglove WebSocket server (``foxglove-sdk``,
protocol ``foxglove.websocket.v1``), JSON messages decimated for display:

* ``/live/gyro/<array>``: every channel's rate, ``{"timestamp", "channels", "values"}``;
* ``/live/average/<array>``: the equal-weight array average per axis;
* ``/live/fused/<array>/<method>``: the fused estimate (``hil record --fuse``);
* ``/live/events``: faults and bench events as ``foxglove.Log``.

Decimation keeps the extremes: time is cut into buckets of ``bucket_ns`` (10 ms:
at most 2 rows per bucket, so <= 200 points/s per channel whatever the sample
rate); a bucket gives two rows, stamped with its first and last sample times,
holding per column the minimum and maximum in the order they occurred (one row
when the bucket holds one sample). A spike of one sample therefore always shows.
The bucket still open at the end of a block waits for the next sample of a later
bucket (or :meth:`LiveView.flush`), so a row is at most one bucket late.

The recorder hands the view the blocks through :class:`LiveSink` (a recorder
sink wrapping the fusion sink, if any) and the events through
:meth:`LiveView.watch` (source wrappers). Replay feeds :meth:`LiveView.replay`.
The server binds loopback unless told otherwise (:func:`bind_address`).
"""

from __future__ import annotations

import ipaddress
import math
import threading
import time

import numba
import numpy as np

from hil.block import EstimateBlock, SampleBlock
from hil.errors import BadInput
from hil.progress import WatchedSource
from hil.protocols import Sink

from fusion.fdi import MASK_METHOD

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Decimation bucket: 10 ms -> at most 200 points/s per channel.
BUCKET_NS = 10_000_000

#: Topics of the live view: kind -> topic pattern. A kind the log does not have
#: (e.g. FDI masks) is simply never advertised.
TOPICS = {
    "samples": "/live/gyro/{array}",
    "average": "/live/average/{array}",
    "fused": "/live/fused/{array}/{method}",
    "events": "/live/events",
}

#: foxglove.Log levels (Foxglove schema docs: UNKNOWN 0, DEBUG 1, INFO 2,
#: WARNING 3, ERROR 4, FATAL 5) for the log's event levels.
FOXGLOVE_LEVELS = {"debug": 1, "info": 2, "warn": 3, "error": 4, "fatal": 5}

_ROWS_SCHEMA = {
    "title": "gyrobench.LiveRows",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "channels": {"type": "array", "items": {"type": "string"}},
        "values": {"type": "array", "items": {"type": ["number", "null"]}},
    },
}
_LOG_SCHEMA = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "level": {"type": "integer"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}


def parse_address(text: str | None) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` (None/empty: the default 127.0.0.1:8765)."""
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = (text, str(DEFAULT_PORT)) if not text.isdigit() else (DEFAULT_HOST, text)
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not 0 <= p <= 65535:
        raise BadInput(f"--live {text!r}: port must be an integer 0..65535")
    return host, p


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind_address(text: str | None, allow_remote: bool = False) -> tuple[str, int, str | None]:
    """The address to bind and the warning to print (None for loopback).

    A non-loopback address is refused (BadInput) unless ``allow_remote``."""
    host, port = parse_address(text)
    if is_loopback(host):
        return host, port, None
    if not allow_remote:
        raise BadInput(f"--live {host}:{port}: not a loopback address; the live view has no "
                       f"authentication, pass --live-allow-remote to serve it beyond this machine")
    return host, port, (f"warning: the live view on {host}:{port} is reachable from the network "
                        f"without authentication")


# -- min/max decimation ---------------------------------------------------------

@numba.njit(cache=True)
def _emit(st_t, mn, mx, tmn, tmx, out_t, out_v, r):
    c = mn.shape[0]
    two = st_t[2] != st_t[1]
    out_t[r] = st_t[1]
    if two:
        out_t[r + 1] = st_t[2]
    for j in range(c):
        if tmn[j] < 0:  # no finite value of this column in the bucket
            out_v[r, j] = np.nan
            if two:
                out_v[r + 1, j] = np.nan
        elif not two:
            out_v[r, j] = mn[j]
        elif tmn[j] <= tmx[j]:
            out_v[r, j] = mn[j]
            out_v[r + 1, j] = mx[j]
        else:
            out_v[r, j] = mx[j]
            out_v[r + 1, j] = mn[j]
    return r + 2 if two else r + 1


@numba.njit(cache=True)
def _reset(st_t, mn, mx, tmn, tmx):
    st_t[0] = -1
    for j in range(mn.shape[0]):
        mn[j] = np.inf
        mx[j] = -np.inf
        tmn[j] = -1
        tmx[j] = -1


@numba.njit(cache=True)
def minmax_decimate(t_ns, values, bucket_ns, st_t, mn, mx, tmn, tmx, out_t, out_v):
    """Min/max decimation of ``values[n, c]`` at times ``t_ns`` into ``out_t``/``out_v``
    (room for 2 rows per bucket + 2); returns the number of rows written.

    State carried between blocks: ``st_t`` int64[3] = (open bucket index or -1,
    its first and last sample times); per column ``mn``/``mx`` and the sample
    times of the extremes ``tmn``/``tmx`` (-1: no finite value yet). Only
    complete buckets are written; ``bucket_ns <= 0`` writes the open one (flush).
    """
    r = 0
    if bucket_ns <= 0:
        if st_t[0] >= 0:
            r = _emit(st_t, mn, mx, tmn, tmx, out_t, out_v, r)
        _reset(st_t, mn, mx, tmn, tmx)
        return r
    n, c = values.shape
    for i in range(n):
        t = t_ns[i]
        b = t // bucket_ns
        if st_t[0] >= 0 and b != st_t[0]:
            r = _emit(st_t, mn, mx, tmn, tmx, out_t, out_v, r)
            _reset(st_t, mn, mx, tmn, tmx)
        if st_t[0] < 0:
            st_t[0] = b
            st_t[1] = t
        st_t[2] = t
        for j in range(c):
            v = values[i, j]
            if not np.isfinite(v):
                continue
            if tmn[j] < 0 or v < mn[j]:
                mn[j] = v
                tmn[j] = t
            if tmx[j] < 0 or v > mx[j]:
                mx[j] = v
                tmx[j] = t
    return r


class Decimator:
    """Min/max decimation of one stream of rows (columns fixed), block by block."""

    def __init__(self, columns: int, bucket_ns: int = BUCKET_NS) -> None:
        if bucket_ns <= 0:
            raise ValueError("bucket_ns must be > 0")
        self.bucket_ns = int(bucket_ns)
        self.columns = int(columns)
        self._st = np.array([-1, 0, 0], np.int64)
        self._mn = np.full(columns, np.inf)
        self._mx = np.full(columns, -np.inf)
        self._tmn = np.full(columns, -1, np.int64)
        self._tmx = np.full(columns, -1, np.int64)

    def _run(self, t_ns, values, bucket_ns, rows):
        out_t = np.empty(rows, np.int64)
        out_v = np.empty((rows, self.columns))
        k = minmax_decimate(t_ns, values, bucket_ns, self._st, self._mn, self._mx, self._tmn, self._tmx,
                            out_t, out_v)
        return out_t[:k], out_v[:k]

    def push(self, t_ns: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the buckets this block completes: (t_ns [k], values [k, c])."""
        t_ns = np.ascontiguousarray(t_ns, np.int64)
        values = np.ascontiguousarray(values, np.float64).reshape(len(t_ns), self.columns)
        if len(t_ns) == 0:
            return self._run(t_ns, values, self.bucket_ns, 0)
        changes = int(np.count_nonzero(np.diff(t_ns // self.bucket_ns)))
        rows = 2 * (changes + 2)  # each bucket closed here (<= changes + 1) gives <= 2 rows
        return self._run(t_ns, values, self.bucket_ns, rows)

    def flush(self) -> tuple[np.ndarray, np.ndarray]:
        """The open bucket's rows (then the state is empty)."""
        return self._run(np.empty(0, np.int64), np.empty((0, self.columns)), 0, 2)


# -- the server -----------------------------------------------------------------

def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns) // 1_000_000_000, "nsec": int(t_ns) % 1_000_000_000}


def _num(v: float):
    return v if math.isfinite(v) else None  # JSON has no NaN


class _Stream:
    """One decimated topic: its channel, column names and decimator."""

    def __init__(self, view: "LiveView", topic: str, columns: tuple[str, ...]) -> None:
        self.topic = topic
        self.columns = columns
        self.decimator = Decimator(len(columns), view.bucket_ns)
        self.channel = view._channel(topic, _ROWS_SCHEMA)
        self.view = view

    def publish(self, t: np.ndarray, v: np.ndarray) -> None:
        if len(t) == 0 or not self.channel.has_sinks():
            return
        cols = list(self.columns)
        for ti, row in zip(t.tolist(), v.tolist()):
            self.channel.log({"timestamp": _stamp(ti), "channels": cols, "values": [_num(x) for x in row]},
                             log_time=int(ti))
            self.view.messages += 1

    def push(self, t_ns, values) -> None:
        self.publish(*self.decimator.push(t_ns, values))

    def flush(self) -> None:
        self.publish(*self.decimator.flush())


class LiveView:
    """A Foxglove WebSocket server publishing decimated rates, averages, estimates and events.

    ``port=0`` picks a free port (:attr:`port`). Use as a context manager, or call :meth:`close`."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, bucket_ns: int = BUCKET_NS,
                 name: str = "gyrobench") -> None:
        try:
            import foxglove
        except ImportError:
            raise BadInput("--live needs the foxglove-sdk package: pip install 'gyrobench[live]'") from None
        self.bucket_ns = int(bucket_ns)
        self._ctx = foxglove.Context()
        self._foxglove = foxglove
        self._subscribed = threading.Event()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                 server_listener=_listener(self._subscribed))
        except Exception as e:  # the SDK raises its own error type for bind failures
            raise BadInput(f"--live {host}:{port}: cannot serve the live view: {e}") from None
        self.host = host
        self.port = int(self._server.port)
        self._channels: dict = {}
        self._streams: dict[str, _Stream] = {}
        self._averagers: dict = {}
        self.messages = 0
        self.closed = False
        # Compile (or load) the kernel now, not on the first block: rows are never late by a JIT.
        warm = Decimator(1, self.bucket_ns)
        warm.push(np.array([0, self.bucket_ns], np.int64), np.zeros((2, 1)))
        warm.flush()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, schema: dict):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._foxglove.Channel(topic, schema=schema, context=self._ctx)
        return ch

    def _stream(self, topic: str, columns: tuple[str, ...]) -> _Stream:
        s = self._streams.get(topic)
        if s is None or s.columns != columns:
            if s is not None:
                s.flush()
            s = self._streams[topic] = _Stream(self, topic, columns)
        return s

    def wait_for_client(self, timeout_s: float, settle_s: float = 0.2) -> bool:
        """Wait up to ``timeout_s`` for a client's first subscription (then ``settle_s`` for the
        rest of its subscriptions); True if one came."""
        if not self._subscribed.wait(timeout_s):
            return False
        time.sleep(settle_s)
        return True

    def announce(self, arrays, methods=()) -> list[str]:
        """Advertise the topics of ``arrays`` (and their fused estimates by ``methods``) and the
        events before any data, so that a client can subscribe from the first row; returns them."""
        topics = [TOPICS["samples"].format(array=a) for a in arrays]
        topics += [TOPICS["average"].format(array=a) for a in arrays]
        topics += [TOPICS["fused"].format(array=a, method=m) for a in arrays for m in methods]
        for t in topics:
            self._channel(t, _ROWS_SCHEMA)
        self._channel(TOPICS["events"], _LOG_SCHEMA)
        return topics + [TOPICS["events"]]

    def publish_block(self, block: SampleBlock) -> None:
        """Publish a block's channels and its array average (decimated)."""
        if block.n == 0:
            return
        self._stream(TOPICS["samples"].format(array=block.array), tuple(block.channels)).push(block.t_ns, block.values)
        avg = self._averagers.get((block.array, block.channels))
        if avg is None:
            from fusion.average import Averager

            avg = self._averagers[(block.array, block.channels)] = Averager(block.channels, array=block.array,
                                                                             sigma=1.0)
        out = avg.process(block.values, block.status)
        self._stream(TOPICS["average"].format(array=block.array), tuple(out.axes)).push(block.t_ns, out.value)

    def publish_estimate(self, est: EstimateBlock) -> None:
        """Publish a fused estimate block (decimated)."""
        if est.n == 0:
            return
        topic = TOPICS["fused"].format(array=est.array, method=est.method)
        self._stream(topic, tuple(est.axes)).push(est.t_ns, est.value)

    def publish_event(self, ev) -> None:
        """Publish one event (hil.log.Event) as foxglove.Log on /live/events."""
        ch = self._channel(TOPICS["events"], _LOG_SCHEMA)
        if ch.has_sinks():
            ch.log({"timestamp": _stamp(ev.t_ns), "level": FOXGLOVE_LEVELS.get(ev.level, 0),
                    "message": f"{ev.kind}: {ev.text}", "name": ev.source or "gyrobench", "file": "", "line": 0},
                   log_time=int(ev.t_ns))
            self.messages += 1

    def flush(self) -> None:
        """Publish the rows of every open bucket."""
        for s in self._streams.values():
            s.flush()

    def watch(self, sources) -> list:
        """Recorder sources that also publish their events here."""
        return [_WatchedSource(s, self) for s in sources]

    def sink(self, inner=None) -> "LiveSink":
        """A recorder sink publishing every block, and the estimates of ``inner`` (a fusion sink)."""
        return LiveSink(self, inner)

    def tee(self, blocks, events=()):
        """Yield ``blocks`` (paced by the caller's iterator) after publishing each, with the
        ``events`` published as the blocks pass their times (log-time order)."""
        pending = sorted(events, key=lambda e: e.t_ns)
        k = 0
        for b in blocks:
            while k < len(pending) and b.n and pending[k].t_ns <= int(b.t_ns[-1]):
                self.publish_event(pending[k])
                k += 1
            self.publish_block(b)
            yield b
        for ev in pending[k:]:
            self.publish_event(ev)
        self.flush()

    def replay(self, blocks, events=()) -> int:
        """Publish ``blocks`` and ``events`` (see :meth:`tee`); returns the number of blocks."""
        return sum(1 for _ in self.tee(blocks, events))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.flush()
        for ch in self._channels.values():
            ch.close()
        self._server.stop()


def _listener(subscribed: threading.Event):
    """Server callbacks (foxglove.websocket.ServerListener, whose other callbacks do nothing):
    notes the first subscription."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            subscribed.set()

    return Listener()


class LiveSink(Sink):
    """A recorder sink (hil.recorder) that publishes each block on a :class:`LiveView`
    and passes it to an inner sink (a fusion sink), whose estimates it publishes and returns."""

    def __init__(self, view: LiveView, inner=None) -> None:
        self.view = view
        self.inner = inner

    def process(self, block: SampleBlock) -> list[EstimateBlock]:
        out = self.inner.process(block) if self.inner is not None else []
        self.view.publish_block(block)
        for est in out:
            if est.method != MASK_METHOD:  # the FDI mask is logged, not an estimate to plot
                self.view.publish_estimate(est)
        return out

    def take_events(self) -> list:
        """The inner sink's events (FDI decisions), published here as well."""
        out = list(getattr(self.inner, "take_events", lambda: [])()) if self.inner is not None else []
        for ev in out:
            self.view.publish_event(ev)
        return out

    def flush(self) -> list[EstimateBlock]:
        out = list(self.inner.flush()) if self.inner is not None else []
        for est in out:
            if est.method != MASK_METHOD:
                self.view.publish_estimate(est)
        self.view.flush()
        return out


class _WatchedSource(WatchedSource):
    """Forwards a recorder source and publishes its events on the live view."""

    def __init__(self, source, view: LiveView) -> None:
        super().__init__(source)
        self.view = view

    def observe(self, blocks, events, now_ns: int) -> None:
        for ev in events:
            self.view.publish_event(ev)


def open_view(address: str, allow_remote: bool = False, say=print) -> LiveView:
    """The live view of ``--live ADDRESS``, serving; ``say`` gets the warning of a
    remote address (allowed by ``allow_remote``) and the URL to open in Foxglove."""
    host, port, warning = bind_address(address, allow_remote)
    if warning:
        say(warning)
    view = LiveView(host, port)
    say(f"live view: {view.url} (Foxglove: open connection, Foxglove WebSocket)")
    return view


__all__ = ["BUCKET_NS", "DEFAULT_HOST", "DEFAULT_PORT", "Decimator", "LiveSink", "LiveView", "TOPICS",
           "bind_address", "is_loopback", "minmax_decimate", "open_view", "parse_address"]
