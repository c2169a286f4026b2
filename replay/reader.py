"""Reading gyrobench logs back: SampleBlocks in log-time order, streamed.

``LogReader(path)`` opens a log (finalized or not). Its iterators decode one
chunk at a time, so memory stays bounded by the chunk size (a few MB) plus
the chunks whose time ranges overlap, however long the log. A finalized file
is read through its chunk index (chunks outside a time window or without the
wanted topics are never read, messages come out in log-time order across
chunks); a file without a footer (a killed writer) is read in file order,
which is log-time order per topic for files our writer produced. Damage
raises :class:`hil.errors.BadInput` naming the file and byte offset;
``hil recover`` salvages what is around it.

The blocks are the same :class:`hil.block.SampleBlock` the live drivers
produce (values in rad/s or z; arrays are read-only views into the chunk).
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from hil.block import EstimateBlock, SampleBlock, concat
from hil.cdr import (ESTIMATE_BLOCK_TYPE, LOG_TYPE, RATE_BLOCK_TYPE, SAMPLE_BLOCK_TYPE, CdrError,
                     RateBlock, SampleDecoder, StoredSamples, decode_estimate_block, decode_event,
                     decode_rate_block)
from hil.errors import BadInput
from hil.events import Event
from hil.log import EVENTS_TOPIC, TRUTH_TOPIC, metadata_kind, sample_topic
from hil.mcap import Channel, McapError, McapFile, Op, parse_channel, parse_message, parse_schema

_DEFAULT_MARGIN_NS = 1_000_000_000
#: Rows :meth:`LogReader.row_blocks` aims at per block, and the decompressed chunk bytes
#: it locates messages in at a time (a bound on its memory, whatever the array's width).
JOIN_ROWS = 1 << 16
JOIN_BYTES = 4 << 20


def _define(op: int, b, schemas: dict, channels: dict) -> None:
    """Add a Schema or Channel record's definition to ``schemas``/``channels``."""
    if op == Op.SCHEMA:
        s = parse_schema(b)
        schemas[s.id] = s
    elif op == Op.CHANNEL:
        c = parse_channel(b)
        channels[c.id] = c


@dataclass(frozen=True)
class RawMessage:
    """One message as stored: its channel, times and CDR payload."""

    channel: Channel
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: memoryview


class LogReader:
    """An open gyrobench log. Use as a context manager.

    Attributes: ``path``, ``finalized`` (footer and summary present),
    ``profile``, ``library``, ``truncated_at`` (byte offset where a linear read
    of an unfinalized file stopped, or None).
    """

    def __init__(self, path, *, verify_crc: bool = True):
        self.path = str(path)
        #: the open :class:`hil.mcap.McapFile`
        self.container = McapFile(self.path, verify_crc=verify_crc)
        self.finalized = self.container.finalized
        self.profile = self.container.profile
        self.library = self.container.library
        self.truncated_at: int | None = None
        #: why the file counts as not finalized ("" when it is)
        self.not_finalized_reason = self.container.not_finalized_reason
        #: the :class:`hil.cdr.SampleDecoder` of this log's sample blocks (what it remembers
        #: of their headers and layouts is this reader's own)
        self.samples = SampleDecoder()
        if self.finalized:
            self._schemas = dict(self.container.summary.schemas)
            self._channels = dict(self.container.summary.channels)
        else:
            self._schemas, self._channels = self._linear_definitions()

    def close(self) -> None:
        self.container.close()

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- definitions -------------------------------------------------------
    def _linear_definitions(self):
        schemas, channels = {}, {}
        chunk_offsets = []
        for off, op, n in self.container.scan():
            if op in (Op.SCHEMA, Op.CHANNEL):
                _define(op, self.container.body(off, n), schemas, channels)
            elif op == Op.CHUNK and not channels:
                chunk_offsets.append(off)
        self.truncated_at = self.container.truncated_at
        if not channels:  # definitions inside chunks (other writers)
            for off in chunk_offsets:
                try:
                    records = list((op, b) for op, b in self.container.chunk_at(off) if op != Op.MESSAGE)
                except McapError:
                    break
                for op, b in records:
                    _define(op, b, schemas, channels)
        return schemas, channels

    @property
    def channels(self) -> dict[int, Channel]:
        """Channel id -> Channel (topic, message encoding, metadata)."""
        return dict(self._channels)

    def schema_name(self, channel: Channel) -> str:
        s = self._schemas.get(channel.schema_id)
        return s.name if s else ""

    def topics(self) -> dict[str, str]:
        """Topic -> schema name."""
        return {c.topic: self.schema_name(c) for c in self._channels.values()}

    def arrays(self) -> list[str]:
        """Names of the arrays with sample blocks in this log."""
        out = []
        for c in self._channels.values():
            if self.schema_name(c) == SAMPLE_BLOCK_TYPE:
                out.append(c.metadata.get("array") or c.topic.rsplit("/", 1)[-1])
        return sorted(set(out))

    def array_channels(self, array: str) -> tuple[str, ...]:
        """Channel names of ``array`` (from the channel metadata, else the first block)."""
        for c in self._channels.values():
            if c.topic == sample_topic(array) and c.metadata.get("channels"):
                return tuple(c.metadata["channels"].split(","))
        for b in self.blocks(array):
            return b.channels
        return ()

    def metadata(self) -> list[tuple[str, dict]]:
        """All metadata records as ``(name, {key: value})``, in file order."""
        return self.container.metadata()

    def devices(self) -> list[dict]:
        """Device identity records (metadata ``device/<name>``)."""
        return [d for name, d in self.metadata() if metadata_kind(name) == "device"]

    def attachments(self) -> list[dict]:
        """Attachments: dicts with name, media_type, log_time, create_time, data."""
        return self.container.attachments()

    def config_toml(self) -> str | None:
        """The bench config attached to the log (first ``application/toml`` attachment)."""
        for a in self.attachments():
            if a["media_type"] == "application/toml" or a["name"].endswith(".toml"):
                return a["data"].decode("utf-8", "replace")
        return None

    # -- messages ----------------------------------------------------------
    def _wanted(self, topics) -> set[int] | None:
        if topics is None:
            return None
        topics = set(topics)
        return {cid for cid, c in self._channels.items() if c.topic in topics}

    def messages(self, topics=None, t0: int | None = None, t1: int | None = None,
                 margin_ns: int = 0) -> Iterator[RawMessage]:
        """Raw messages on ``topics`` with ``t0 - margin_ns <= log_time < t1``.

        Log-time order for finalized files (chunk-index merge); file order
        otherwise.
        """
        lo = None if t0 is None else t0 - margin_ns
        try:
            if self.finalized and (self.container.summary.chunks or not self.container.summary.statistics
                                   or not self.container.summary.statistics["message_count"]):
                yield from self._indexed(topics, lo, t1)
            else:
                yield from self._linear(topics, lo, t1)
        except McapError as e:
            raise BadInput(f"{e}; `hil recover` can salvage the rest of the file") from None

    def sample_rows(self, array: str) -> int:
        """Rows of ``array``'s sample blocks in the whole log, from each block's header.
        A finalized file's chunks are read in file order with no merge (a count needs no
        log-time order) and each message's row count is read in place."""
        topic = sample_topic(array)
        cids = {cid for cid, c in self._channels.items()
                if c.topic == topic and self.schema_name(c) == SAMPLE_BLOCK_TYPE}
        s = self.container.summary
        if not (self.finalized and (s.chunks or not s.statistics or not s.statistics["message_count"])):
            return sum(self.header(m)[3] for m in self.messages([topic]) if m.schema_name == SAMPLE_BLOCK_TYPE)
        f = self.container
        rows = 0
        chunks = sorted((c for c in s.chunks if not c.channels or cids.intersection(c.channels)),
                        key=lambda c: c.offset)
        try:
            for c, data in f.read_chunks(chunks):
                for cid, seq, lt, pt, payload in f.messages_of(c, data):
                    if cid in cids:
                        try:
                            rows += self.samples.header(payload)[3]
                        except CdrError as e:
                            raise BadInput(f"{self.path}: message on {topic} at log time {lt} ns does not "
                                           f"decode as {SAMPLE_BLOCK_TYPE}: {e}") from None
        except McapError as e:
            raise BadInput(f"{e}; `hil recover` can salvage the rest of the file") from None
        return rows

    def header(self, m: RawMessage) -> tuple[str, tuple[str, ...], str, int]:
        """(array, channels, units, rows) of a SampleBlock message, from its header only."""
        return self.decode(self.samples.header, m)

    def _mk(self, cid, seq, lt, pt, data) -> RawMessage | None:
        ch = self._channels.get(cid)
        if ch is None:
            return None
        return RawMessage(ch, self.schema_name(ch), lt, pt, seq, data)

    def _indexed(self, topics, lo, hi):
        wanted = self._wanted(topics)
        chunks = [c for c in sorted(self.container.summary.chunks, key=lambda c: (c.start_time, c.offset))
                  if not (wanted is not None and c.channels and not wanted.intersection(c.channels))
                  and not (hi is not None and c.start_time >= hi) and not (lo is not None and c.end_time < lo)]
        heap: list = []
        lo_ = -1 if lo is None else lo
        hi_ = 1 << 64 if hi is None else hi
        channels, names = self._channels, {cid: self.schema_name(ch) for cid, ch in self._channels.items()}
        push, pop = heapq.heappush, heapq.heappop
        f = self.container
        for c, data in f.read_chunks(chunks):
            while heap and heap[0][0] < c.start_time:
                yield pop(heap)[3]
            i = 0
            for cid, seq, lt, pt, payload in f.messages_of(c, data):
                if (wanted is not None and cid not in wanted) or lt < lo_ or lt >= hi_:
                    continue
                ch = channels.get(cid)
                if ch is not None:
                    push(heap, (lt, c.offset, i, RawMessage(ch, names[cid], lt, pt, seq, payload)))
                    i += 1
        while heap:
            yield pop(heap)[3]

    def _linear(self, topics, lo, hi):
        topics = None if topics is None else set(topics)
        f = self.container

        def keep(cid, lt):
            ch = self._channels.get(cid)
            return ch is not None and (topics is None or ch.topic in topics) and \
                (lo is None or lt >= lo) and (hi is None or lt < hi)

        for off, op, n in f.scan():
            records = f.iter_chunk(f.body(off, n), off) if op == Op.CHUNK else ((op, f.body(off, n)),)
            for op2, b in records:
                if op2 == Op.MESSAGE:
                    cid, seq, lt, pt, payload = parse_message(b)
                    if keep(cid, lt):
                        yield self._mk(cid, seq, lt, pt, payload)
                else:
                    _define(op2, b, self._schemas, self._channels)
        self.truncated_at = f.truncated_at

    # -- typed iterators ------------------------------------------------------
    def _margin(self, topics) -> int:
        m = 0
        for c in self._channels.values():
            if topics is None or c.topic in topics:
                try:
                    m = max(m, int(c.metadata.get("max_block_ns", c.metadata.get("block_ns", _DEFAULT_MARGIN_NS))))
                except ValueError:
                    m = _DEFAULT_MARGIN_NS
        return m or _DEFAULT_MARGIN_NS

    def decode(self, fn, m: RawMessage):
        """``fn(m.data)`` (a :mod:`hil.cdr` decoder); a message that does not decode is a
        :class:`BadInput` naming the file, topic and log time."""
        try:
            return fn(m.data)
        except CdrError as e:
            raise BadInput(f"{self.path}: message on {m.channel.topic} at log time {m.log_time} ns "
                           f"does not decode as {m.schema_name}: {e}") from None

    def _block(self, s: StoredSamples, m: RawMessage) -> SampleBlock:
        try:
            return s.to_block(m.publish_time)
        except ValueError as e:   # a block that decodes but is not a valid one (units '', shapes)
            raise BadInput(f"{self.path}: message on {m.channel.topic} at log time {m.log_time} ns "
                           f"is not a valid sample block: {e}") from None

    def stored_blocks(self, array: str | None = None, t0: int | None = None,
                      t1: int | None = None) -> Iterator[tuple[StoredSamples, RawMessage]]:
        """Sample-block messages as stored (units as written), with their raw message."""
        arrays = self.arrays() if array is None else [array]
        if array is not None and array not in self.arrays():
            raise BadInput(f"{self.path}: no array {array!r} in the log "
                           f"(arrays: {', '.join(self.arrays()) or 'none'})")
        topics = [sample_topic(a) for a in arrays]
        for m in self.messages(topics, t0, t1, self._margin(topics)):
            if m.schema_name == SAMPLE_BLOCK_TYPE:
                yield self.decode(self.samples.decode, m), m

    def blocks(self, array: str | None = None, channels=None, t0: int | None = None,
               t1: int | None = None, speed: float | None = None) -> Iterator[SampleBlock]:
        """SampleBlocks of ``array`` (all arrays when None), in log-time order.

        ``channels``: a subset (and order) of channel names. ``[t0, t1)``:
        a time window in ns; blocks are cut to it. ``speed``: pace the
        blocks at ``speed`` x real time (None: as fast as possible).
        """
        check_channel_pick(self.path, self.arrays(), array, channels)
        it = (self._block(s, m) for s, m in self.stored_blocks(array, t0, t1))
        return shape_blocks(_window(it, t0, t1), channels, speed)

    def row_blocks(self, array: str, rows: int = JOIN_ROWS) -> Iterator[SampleBlock]:
        """The rows of :meth:`blocks` ``(array)``, bit for bit and in the same order, in
        blocks of about ``rows`` rows (a block's ``recv_ns`` is its last message's; a
        run of messages shorter than ``rows`` is a block of its own), for
        consumers that need the rows and not the message boundaries.

        In a finalized log whose chunks follow each other in log time (every gyrobench
        writer's), the messages of a few MB of chunks are located in place and their
        arrays copied out by one strided (or gathered) numpy copy per array and run of
        equal-sized messages, with no Python object per message; any other log is read
        through :meth:`blocks` and joined."""
        check_channel_pick(self.path, self.arrays(), array, None)
        topic = sample_topic(array)
        cids = {cid for cid, c in self._channels.items()
                if c.topic == topic and self.schema_name(c) == SAMPLE_BLOCK_TYPE}
        s = self.container.summary
        chunks = [] if not self.finalized else sorted(
            (c for c in s.chunks if not c.channels or cids.intersection(c.channels)),
            key=lambda c: (c.start_time, c.offset))
        in_order = self.finalized and len(cids) == 1 and bool(s.chunks) and all(
            b.start_time >= a.end_time and b.offset > a.offset for a, b in zip(chunks, chunks[1:]))
        if not in_order:
            yield from join_blocks(self.blocks(array), rows)
            return
        f = self.container
        group, size = [], 0
        try:
            for c, data in f.read_chunks(chunks):
                if data is None:          # a chunk too large to hold: message by message
                    yield from _cut_rows(_join_alike(self._spans_block(group, cids)), rows)
                    group, size = [], 0
                    blocks = (self._block(self.decode(self.samples.decode, m), m) for m in
                              (self._mk(*r) for r in f.messages_of(c, None))
                              if m is not None and m.channel.id in cids)
                    yield from join_blocks(blocks, rows)
                    continue
                group.append((c, data))
                size += len(data)
                if size >= JOIN_BYTES:
                    yield from _cut_rows(_join_alike(self._spans_block(group, cids)), rows)
                    group, size = [], 0
            yield from _cut_rows(_join_alike(self._spans_block(group, cids)), rows)
        except McapError as e:
            raise BadInput(f"{e}; `hil recover` can salvage the rest of the file") from None

    def _spans_block(self, group, cids):
        """The sample rows of the chunks ``[(chunk, data)]`` as one SampleBlock per run of
        messages with one header (see :meth:`row_blocks`)."""
        if not group:
            return
        f = self.container
        spans = []          # (log time, chunk offset, index, payload start, end, publish time)
        base = 0
        for c, data in group:
            for i, (cid, _seq, lt, pt, a, b) in enumerate(f.message_spans(data, c.offset)):
                if cid in cids:
                    spans.append((lt, c.offset, i, base + a, base + b, pt, cid))
            base += len(data)
        if not spans:
            return
        spans.sort()
        buf = b"".join(d for _, d in group)
        run, key = [], None
        for sp in spans:
            lay = self.samples.layout(buf, sp[3], sp[4])
            k = None if lay is None else (lay[0], lay[1], lay[2], lay[3], lay[4])
            if lay is None or k != key:
                if run:
                    yield self._gather(buf, run, key, layout)
                run, key = [], k
                if lay is None:      # not the plain layout: decoded field by field (errors named)
                    ch = self._channels[sp[6]]
                    m = RawMessage(ch, SAMPLE_BLOCK_TYPE, sp[0], sp[5], 0, memoryview(buf)[sp[3]:sp[4]])
                    yield self._block(self.decode(self.samples.decode, m), m)
                    continue
                layout = lay[5]
            run.append(sp)
        if run:
            yield self._gather(buf, run, key, layout)

    def _gather(self, buf, run, key, layout) -> SampleBlock:
        array, channels, units, n, c = key
        starts = np.fromiter((sp[3] for sp in run), np.int64, len(run))
        k = len(run)
        u8 = np.frombuffer(buf, np.uint8)
        steps = np.diff(starts)
        cols = []
        for at, dtype, count in layout:
            dt = np.dtype(dtype)
            nbytes = count * dt.itemsize
            if count == 0:
                cols.append(np.zeros(0, dt.newbyteorder("=")))
                continue
            if k == 1:
                part = u8[starts[0] + at:starts[0] + at + nbytes]
            elif np.all(steps == steps[0]):
                part = np.lib.stride_tricks.as_strided(u8[starts[0] + at:], (k, nbytes), (int(steps[0]), 1))
            else:
                part = u8[(starts + at)[:, None] + np.arange(nbytes)]
            cols.append(np.ascontiguousarray(part).view(dt.newbyteorder("=")).reshape(-1))
        t_ns, values, raw, status, seq = cols
        if units == "deg/s":
            values, units = values * (np.pi / 180.0), "rad/s"
        try:
            return SampleBlock(array, channels, t_ns, values.reshape(k * n, c), raw.reshape(k * n, c),
                               status.reshape(k * n, c), seq, int(run[-1][5]), units)
        except ValueError as e:
            raise BadInput(f"{self.path}: message on {sample_topic(array)} at log time {run[0][0]} ns "
                           f"is not a valid sample block: {e}") from None

    def truth(self, t0: int | None = None, t1: int | None = None) -> Iterator[RateBlock]:
        """Blocks of the true rate Ω (``/truth``), in log-time order."""
        for m in self.messages([TRUTH_TOPIC], t0, t1, self._margin([TRUTH_TOPIC])):
            if m.schema_name == RATE_BLOCK_TYPE:
                b = self.decode(decode_rate_block, m)
                yield from _window((RateBlock(b.axes, b.t_ns, b.values, m.publish_time, b.units),), t0, t1)

    def estimates(self, array: str | None = None, method: str | None = None,
                  t0: int | None = None, t1: int | None = None) -> Iterator[EstimateBlock]:
        """Fused estimate blocks (``/fused/<array>/<method>``), in log-time order."""
        topics = [c.topic for c in self._channels.values()
                  if self.schema_name(c) == ESTIMATE_BLOCK_TYPE
                  and (array is None or c.metadata.get("array") == array)
                  and (method is None or c.metadata.get("method") == method)]
        if not topics:
            return
        # Estimates the fusion held back (until it had its noise variances) are logged when
        # they are made, at the latest log time written: a window's end does not bound their
        # log time. A topic's rows follow each other in time, though, so the topic is done
        # at its first message whose rows start at or after t1, or once the log time read
        # has passed the end of its last chunk; the read stops when every topic is done.
        open_, last_end = set(topics), self._last_chunk_end(topics)
        for m in self.messages(topics, t0, None, self._margin(topics)):
            b = self.decode(decode_estimate_block, m)
            if t1 is not None:
                if b.t_ns.size and b.t_ns[0] >= t1:
                    open_.discard(m.channel.topic)
                open_.difference_update([t for t in open_ if last_end.get(t, 1 << 64) < m.log_time])
                if not open_:
                    return
                if m.channel.topic not in open_:
                    continue
            b = EstimateBlock(b.array, b.method, b.axes, b.t_ns, b.value, b.var, m.publish_time)
            yield from _window((b,), t0, t1)

    def _last_chunk_end(self, topics) -> dict[str, int]:
        """Topic -> the end log time of the last indexed chunk holding it (finalized files
        whose chunk index names the channels; other topics are left out)."""
        out: dict[str, int] = {}
        if not self.finalized:
            return out
        ids = {cid: c.topic for cid, c in self._channels.items() if c.topic in set(topics)}
        for c in self.container.summary.chunks:
            if not c.channels:      # a chunk without message indexes may hold any topic
                return {}
            for cid in c.channels:
                t = ids.get(cid)
                if t is not None:
                    out[t] = max(out.get(t, 0), c.end_time)
        return out

    def events(self, t0: int | None = None, t1: int | None = None) -> Iterator[Event]:
        """Events (``/events``), in log-time order."""
        topics = [c.topic for c in self._channels.values() if self.schema_name(c) == LOG_TYPE]
        for m in self.messages(topics or [EVENTS_TOPIC], t0, t1):
            yield self.decode(decode_event, m)


def _join_alike(blocks):
    """Consecutive blocks of the same array, channels and units joined into one."""
    pend = []
    for b in blocks:
        if pend and (b.array, b.channels, b.units) != (pend[0].array, pend[0].channels, pend[0].units):
            yield pend[0] if len(pend) == 1 else concat(pend)
            pend = []
        pend.append(b)
    if pend:
        yield pend[0] if len(pend) == 1 else concat(pend)


def _cut_rows(blocks, rows: int):
    """Blocks of more than twice ``rows`` rows cut into pieces of ``rows`` (views)."""
    for b in blocks:
        if b.n <= 2 * rows:
            yield b
        else:
            for i in range(0, b.n, rows):
                yield b.slice(i, min(i + rows, b.n))


def join_blocks(blocks, rows: int):
    """Consecutive SampleBlocks joined into blocks of at least ``rows`` rows."""
    pend, n = [], 0
    for b in blocks:
        pend.append(b)
        n += b.n
        if n >= rows:
            yield pend[0] if len(pend) == 1 else concat(pend)
            pend, n = [], 0
    if pend:
        yield pend[0] if len(pend) == 1 else concat(pend)


def check_channel_pick(path, arrays, array, channels) -> None:
    """A channel selection needs the array named when the log has several."""
    if channels is not None and array is None and len(arrays) > 1:
        raise BadInput(f"{path}: name the array to select channels from (arrays: {', '.join(arrays)})")


def shape_blocks(blocks, channels=None, speed: float | None = None):
    """``blocks`` cut to ``channels`` (names, in that order) and paced at ``speed`` x real time."""
    if channels is not None:
        channels = tuple(channels)
        blocks = (b.select(channels) for b in blocks)
    return blocks if speed is None else pace(blocks, speed)


def _window(it, t0, t1):
    """Cut blocks (anything with ``t_ns`` and ``slice`` or array fields) to [t0, t1)."""
    for b in it:
        t = b.t_ns
        if (t0 is None or t[0] >= t0) and (t1 is None or t[-1] < t1):
            yield b
            continue
        i = 0 if t0 is None else int(np.searchsorted(t, t0, "left"))
        j = len(t) if t1 is None else int(np.searchsorted(t, t1, "left"))
        if j <= i:
            continue
        if isinstance(b, SampleBlock):
            yield b.slice(i, j)
        elif isinstance(b, RateBlock):
            yield RateBlock(b.axes, t[i:j], b.values[i:j], b.recv_ns, b.units)
        else:
            yield EstimateBlock(b.array, b.method, b.axes, t[i:j], b.value[i:j],
                                b.var[i:j], b.recv_ns)


def pace(blocks, speed: float, *, clock=time.monotonic, sleep=time.sleep):
    """Yield blocks no faster than ``speed`` x real time (by their first sample time)."""
    if speed <= 0:
        raise BadInput(f"speed must be > 0, got {speed}")
    start_wall = None
    start_t = 0
    for b in blocks:
        t = int(b.t_ns[0])
        if start_wall is None:
            start_wall, start_t = clock(), t
        else:
            due = start_wall + (t - start_t) / 1e9 / speed
            delay = due - clock()
            if delay > 0:
                sleep(delay)
        yield b


# -- module-level conveniences --------------------------------------------------

def iter_blocks(path, array: str | None = None, channels=None, t0: int | None = None,
                t1: int | None = None, speed: float | None = None) -> Iterator[SampleBlock]:
    """Stream the SampleBlocks of a log (see :meth:`LogReader.blocks`)."""
    with LogReader(path) as r:
        yield from r.blocks(array, channels, t0, t1, speed)


def read_blocks(path, array: str | None = None, channels=None, t0: int | None = None,
                t1: int | None = None) -> SampleBlock:
    """All samples of one array joined into one SampleBlock (loads them into memory)."""
    with LogReader(path) as r:
        if array is None:
            arrays = r.arrays()
            if len(arrays) != 1:
                raise BadInput(f"{path}: {len(arrays)} arrays in the log, name one "
                               f"({', '.join(arrays)})")
            array = arrays[0]
        blocks = list(r.blocks(array, channels, t0, t1))
    if not blocks:
        raise BadInput(f"{path}: no samples of array {array!r} in the window")
    return concat(blocks)


def read_truth(path, t0: int | None = None, t1: int | None = None) -> RateBlock | None:
    """The whole truth record joined, or None when the log has none."""
    with LogReader(path) as r:
        blocks = list(r.truth(t0, t1))
    if not blocks:
        return None
    b0 = blocks[0]
    return RateBlock(b0.axes, np.concatenate([b.t_ns for b in blocks]),
                     np.concatenate([b.values for b in blocks]), blocks[-1].recv_ns, b0.units)


def read_events(path) -> list[Event]:
    """All events of a log."""
    with LogReader(path) as r:
        return list(r.events())


def read_metadata(path) -> list[tuple[str, dict]]:
    """All metadata records of a log."""
    with LogReader(path) as r:
        return r.metadata()


def read_attachments(path) -> list[dict]:
    """All attachments of a log."""
    with LogReader(path) as r:
        return r.attachments()
