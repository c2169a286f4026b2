"""Standard ROS 2 IMU logs in: MCAP files and rosbag2 directories of ``sensor_msgs/msg/Imu``.

``open_log(path, topics)`` is what ``hil info``, ``report``, ``fuse``,
``export`` and ``replay`` open: a gyrobench log gives the usual
:class:`replay.reader.LogReader`; an MCAP file or a rosbag2 directory whose
topics are ``sensor_msgs/msg/Imu`` gives an :class:`ImuBagReader`, which
offers the same reading interface, so the rest of the code sees SampleBlocks
and needs no conversion step.

How a bag maps onto gyrobench's terms (docs/log-format.md, "ROS 2 IMU input"):

* each Imu topic is one device and its own array, named after the topic
  (``/imu/data`` -> ``imu_data``), channels ``<array>.x|y|z`` in rad/s
  (``angular_velocity``); axes that are NaN in the first messages of a topic
  (not measured, e.g. a ``hil export --format ros2-imu`` of z gyros) are left out;
* ``stamp="header"`` (default) takes the sample time from ``header.stamp``;
  a topic whose stamps are all zero (a driver that does not fill them) and
  ``stamp="log"`` take the MCAP log time;
* a message with ``angular_velocity_covariance[0] == -1`` (no estimate, per the
  message definition) or a NaN axis is a MISSING sample; ``seq`` counts the
  messages of a topic.

Decoding is streamed a chunk at a time: a numba kernel walks the chunk's
records and reads the stamp and the rates of every Imu message straight from
the bytes (no Python per message).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numba
import numpy as np

from hil.block import SampleBlock, Status
from hil.cdr import SAMPLE_BLOCK_TYPE, SampleDecoder, encode_sample_block
from hil.errors import BadInput
from hil.log import sample_topic
from hil.mcap import Channel
from replay.reader import JOIN_ROWS, LogReader, RawMessage, check_channel_pick, join_blocks, shape_blocks

IMU_TYPE = "sensor_msgs/msg/Imu"
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
AXES = ("x", "y", "z")
STAMPS = ("header", "log")
#: Messages looked at to decide which axes a topic measures.
PROBE_MESSAGES = 1000


def is_ros2_bag(path) -> bool:
    """True for a rosbag2 directory (a folder with metadata.yaml)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def bag_files(path) -> list[Path]:
    """The storage files of a rosbag2 directory, in the order metadata.yaml lists them."""
    p = Path(path)
    meta = p / "metadata.yaml"
    text = meta.read_text(encoding="utf-8", errors="replace")
    m = re.search(r"^\s*storage_identifier:\s*['\"]?([A-Za-z0-9_]+)", text, re.M)
    storage = m.group(1) if m else "mcap"
    if storage != "mcap":
        raise BadInput(f"{meta}: storage_identifier {storage!r}: only mcap bags are read "
                       f"(convert with `ros2 bag convert` or rosbags-convert)")
    names: list[str] = []
    block = re.search(r"^\s*relative_file_paths:\s*\n((?:\s*-\s*.+\n?)+)", text, re.M)
    if block:
        names = [ln.split("-", 1)[1].strip().strip("'\"") for ln in block.group(1).splitlines() if ln.strip()]
    files = [p / n for n in names if (p / n).is_file()]
    if not files:
        files = sorted(q for q in p.iterdir() if q.suffix == ".mcap")
    if not files:
        raise BadInput(f"{meta}: no .mcap storage file found in {p}")
    for f in files:
        if f.suffix != ".mcap":
            raise BadInput(f"{f}: a compressed or non-MCAP storage file; only plain .mcap files are read")
    return files


def array_name(topic: str) -> str:
    """The gyrobench array name of an Imu topic: ``/imu/data`` -> ``imu_data``."""
    name = re.sub(r"[^A-Za-z0-9_]+", "_", topic.strip("/")).strip("_")
    if not name or not name[0].isalpha():
        name = "imu_" + name
    return name


def _imu_topics(files, topics) -> dict[str, str]:
    """Imu topic -> array name, in file order; ``topics`` selects (all when empty)."""
    found: dict[str, str] = {}
    other: set[str] = set()
    for f in files:
        with LogReader(f) as r:
            for c in r.channels.values():
                if r.schema_name(c) == IMU_TYPE:
                    found.setdefault(c.topic, array_name(c.topic))
                else:
                    other.add(c.topic)
    if topics:
        missing = [t for t in topics if t not in found]
        if missing:
            what = "is not a sensor_msgs/msg/Imu topic" if missing[0] in other else "is not in the bag"
            raise BadInput(f"{files[0]}: --topic {missing[0]}: {what} "
                           f"(Imu topics: {', '.join(found) or 'none'})")
        found = {t: found[t] for t in topics}
    names = list(found.values())
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise BadInput(f"{files[0]}: two Imu topics map to the array name {dup!r}; pick one with --topic")
    return found


def has_imu_topics(path) -> bool:
    """True when an MCAP file holds sensor_msgs/msg/Imu topics and no gyrobench sample blocks."""
    with LogReader(path) as r:
        kinds = {r.schema_name(c) for c in r.channels.values()}
    return IMU_TYPE in kinds and SAMPLE_BLOCK_TYPE not in kinds


def open_log(path, topics=(), *, stamp: str = "header", as_array: str | None = None):
    """Open a gyrobench log, or a ROS 2 IMU MCAP file / rosbag2 directory (see module doc).

    ``topics`` (Imu input only) picks topics; ``as_array``: read them as the
    devices of one array of that name, rows matched by stamp. On a gyrobench
    log either is an error.
    """
    topics = tuple(topics or ())
    if stamp not in STAMPS:
        raise BadInput(f"--stamp {stamp!r}: expected one of {', '.join(STAMPS)}")
    p = Path(path)
    if p.is_dir():
        if not is_ros2_bag(p):
            raise BadInput(f"{p}: a directory without metadata.yaml (not a rosbag2 bag)")
        return ImuBagReader(bag_files(p), topics, stamp=stamp, path=p, as_array=as_array)
    if not p.exists():
        raise BadInput(f"{p}: no such file")
    if has_imu_topics(p):
        return ImuBagReader([p], topics, stamp=stamp, path=p, as_array=as_array)
    if topics or as_array:
        raise BadInput(f"{p}: --topic/--as-array are for ROS 2 IMU input; this is a gyrobench log (use --array)")
    return LogReader(p)


# ---------------------------------------------------------------------------
# Decoding kernels
# ---------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _u32(d, o):  # pragma: no cover - compiled
    return np.int64(d[o]) | (np.int64(d[o + 1]) << 8) | (np.int64(d[o + 2]) << 16) | (np.int64(d[o + 3]) << 24)


@numba.njit(cache=True, nogil=True)
def _u64(d, o):  # pragma: no cover - compiled
    v = np.uint64(0)
    for k in range(8):
        v |= np.uint64(d[o + k]) << np.uint64(8 * k)
    return v


@numba.njit(cache=True, nogil=True)
def _scan_chunk(d, want):  # pragma: no cover - compiled
    """Message records of a decompressed chunk on wanted channels (``want[cid]``):
    channel id, log time, payload offset and length, in record order; ``bad`` is
    the offset of the first malformed record (-1: none)."""
    n = d.shape[0]
    cap = 1024
    cid = np.empty(cap, np.int64)
    lt = np.empty(cap, np.int64)
    off = np.empty(cap, np.int64)
    ln = np.empty(cap, np.int64)
    k = 0
    o = 0
    bad = -1
    while o < n:
        if n - o < 9:
            bad = o
            break
        op = d[o]
        length = np.int64(_u64(d, o + 1))
        if length < 0 or length > n - o - 9:
            bad = o
            break
        if op == 5:
            if length < 22:
                bad = o
                break
            c = np.int64(d[o + 9]) | (np.int64(d[o + 10]) << 8)
            if c < want.shape[0] and want[c]:
                if k == cap:
                    cap *= 2
                    cid2 = np.empty(cap, np.int64)
                    lt2 = np.empty(cap, np.int64)
                    off2 = np.empty(cap, np.int64)
                    ln2 = np.empty(cap, np.int64)
                    cid2[:k] = cid[:k]
                    lt2[:k] = lt[:k]
                    off2[:k] = off[:k]
                    ln2[:k] = ln[:k]
                    cid, lt, off, ln = cid2, lt2, off2, ln2
                cid[k] = c
                lt[k] = np.int64(_u64(d, o + 15))
                off[k] = o + 31
                ln[k] = length - 22
                k += 1
        o += 9 + length
    return cid[:k], lt[:k], off[:k], ln[:k], bad


@numba.njit(cache=True, nogil=True)
def _decode_imu(d, off, ln, stamp, rate, cov0):  # pragma: no cover - compiled
    """Fill ``stamp[i]`` (header.stamp, ns), ``rate[i, 3]`` (angular_velocity) and
    ``cov0[i]`` (angular_velocity_covariance[0]) of the Imu CDR payloads at
    ``off[i]``; returns the index of the first message that does not decode (-1)."""
    for i in range(off.shape[0]):
        p = off[i]
        m = ln[i]
        if m < 4 + 16 or d[p] != 0 or d[p + 1] != 1:  # little-endian plain CDR only
            return i
        b = p + 4
        sec = _u32(d, b)
        if sec >= 2147483648:
            sec -= 4294967296
        nsec = _u32(d, b + 4)
        flen = _u32(d, b + 8)
        end = 12 + flen
        a = end + ((8 - end % 8) % 8)
        if a + 296 > m - 4:
            return i
        stamp[i] = sec * 1000000000 + nsec
        q = b + a + 104
        for k in range(3):
            rate[i, k] = d[q + 8 * k:q + 8 * k + 8].view(np.float64)[0]
        cov0[i] = d[b + a + 128:b + a + 136].view(np.float64)[0]
    return -1


# ---------------------------------------------------------------------------
# The reader
# ---------------------------------------------------------------------------


class ImuBagReader:
    """A ROS 2 IMU bag read as a gyrobench log (the :class:`LogReader` interface).

    ``files``: the bag's MCAP files; ``topics``: Imu topics to read (all when
    empty); ``stamp``: "header" or "log" (see the module doc).
    """

    finalized = True
    not_finalized_reason = ""
    truncated_at = None
    #: Imu messages decoded by the last pass over the samples.
    source_messages = 0

    def __init__(self, files, topics=(), *, stamp: str = "header", path=None, as_array: str | None = None):
        if as_array is not None and not _NAME.match(as_array):
            raise BadInput(f"--as-array {as_array!r}: use letters, digits and '_' (starting with a letter)")
        self.group = as_array
        self.files = [Path(f) for f in files]
        self.path = str(path if path is not None else self.files[0])
        self.stamp = stamp
        self.topic_arrays = _imu_topics(self.files, topics)
        if not self.topic_arrays:
            raise BadInput(f"{self.path}: no sensor_msgs/msg/Imu topics (and no gyrobench arrays)")
        with LogReader(self.files[0]) as r:
            self.profile, self.library = r.profile, r.library
        self._axes: dict[str, tuple[int, ...]] = {}
        self._zero_stamps: dict[str, bool] = {}
        self._probe()
        self._channels = {}
        if self.group is not None:
            chans = self.array_channels(self.group)
            self._channels[1] = Channel(1, 0, sample_topic(self.group), "cdr",
                                        {"array": self.group, "units": "rad/s", "channels": ",".join(chans),
                                         "source_topic": ",".join(self.topic_arrays)})
        for i, (topic, arr) in enumerate(self.topic_arrays.items() if self.group is None else (), start=1):
            chans = self.array_channels(arr)
            self._channels[i] = Channel(i, 0, sample_topic(arr), "cdr",
                                        {"array": arr, "units": "rad/s", "channels": ",".join(chans),
                                         "source_topic": topic})

    def close(self) -> None:
        pass

    def __enter__(self) -> "ImuBagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- what is in the bag -------------------------------------------------
    def _probe(self) -> None:
        """Which axes each topic measures and whether its header stamps are filled."""
        seen: dict[str, list] = {t: [] for t in self.topic_arrays}
        for topic, _lt, st, rate, _c in self._rows(probe=True):
            if len(seen[topic]) < PROBE_MESSAGES:
                seen[topic].append((st, rate))
            if all(len(v) >= PROBE_MESSAGES for v in seen.values()):
                break
        for topic, parts in seen.items():
            if not parts:
                self._axes[topic] = (0, 1, 2)
                self._zero_stamps[topic] = False
                continue
            st = np.concatenate([p[0] for p in parts])[:PROBE_MESSAGES]
            rate = np.concatenate([p[1] for p in parts])[:PROBE_MESSAGES]
            axes = tuple(k for k in range(3) if not np.all(np.isnan(rate[:, k])))
            self._axes[topic] = axes or (0, 1, 2)
            self._zero_stamps[topic] = bool(np.all(st == 0))

    @property
    def channels(self) -> dict[int, Channel]:
        return dict(self._channels)

    def schema_name(self, channel: Channel) -> str:
        return SAMPLE_BLOCK_TYPE if channel in self._channels.values() else ""

    def topics(self) -> dict[str, str]:
        return {c.topic: SAMPLE_BLOCK_TYPE for c in self._channels.values()}

    def arrays(self) -> list[str]:
        return [self.group] if self.group is not None else sorted(self.topic_arrays.values())

    def _topic_channels(self, topic: str) -> tuple[str, ...]:
        dev = self.topic_arrays[topic]
        return tuple(f"{dev}.{AXES[k]}" for k in self._axes.get(topic, (0, 1, 2)))

    def array_channels(self, array: str) -> tuple[str, ...]:
        if self.group is not None:
            if array != self.group:
                self._topic_of(array)
            return tuple(c for t in self.topic_arrays for c in self._topic_channels(t))
        return self._topic_channels(self._topic_of(array))

    def _topic_of(self, array: str) -> str:
        if self.group is not None and array != self.group:
            raise BadInput(f"{self.path}: no array {array!r} (arrays: {self.group})")
        for t, a in self.topic_arrays.items():
            if a == array:
                return t
        raise BadInput(f"{self.path}: no array {array!r} (arrays: {', '.join(self.arrays())})")

    def metadata(self) -> list[tuple[str, dict]]:
        return [("ros2_imu_input", {"path": self.path, "stamp": self.stamp, "as_array": self.group or "",
                                    "topics": ",".join(self.topic_arrays),
                                    "files": ",".join(f.name for f in self.files)})]

    def devices(self) -> list[dict]:
        return [{"name": a, "topic": t, "type": IMU_TYPE, "channels": ",".join(self._topic_channels(t))}
                for t, a in self.topic_arrays.items()]

    def attachments(self) -> list[dict]:
        return []

    def config_toml(self) -> str | None:
        return None

    # -- reading ------------------------------------------------------------
    def _rows(self, probe: bool = False):
        """(topic, log_time[k], stamp[k], rate[k, 3], cov0[k]) per topic per chunk, file order."""
        for f in self.files:
            with LogReader(f) as r:
                cids = {cid: c.topic for cid, c in r.channels.items()
                        if c.topic in self.topic_arrays and r.schema_name(c) == IMU_TYPE}
                if not cids:
                    continue
                want = np.zeros(max(cids) + 1, np.bool_)
                want[list(cids)] = True
                yield from self._file_rows(r, f, cids, want)

    def _file_rows(self, r: LogReader, f: Path, cids: dict, want: np.ndarray):
        mf = r.container
        chunks = sorted(mf.summary.chunks, key=lambda c: (c.start_time, c.offset)) if mf.finalized else []
        if mf.finalized and chunks:
            for c in chunks:
                if c.channels and not any(ch in cids for ch in c.channels):
                    continue
                data, _, _ = mf.chunk_data(c.offset, c.length)
                d = np.frombuffer(data, np.uint8)
                cid, lt, off, ln, bad = _scan_chunk(d, want)
                if bad >= 0:
                    raise BadInput(f"{f}: chunk at byte {c.offset}: record at +{bad} is malformed")
                yield from self._decoded(f, d, cids, cid, lt, off, ln)
            return
        # not finalized or not chunked: messages one by one, decoded in batches
        batch: list = []
        for m in r.messages(list(set(cids.values()))):
            batch.append(m)
            if len(batch) >= 4096:
                yield from self._batch(f, cids, batch)
                batch = []
        if batch:
            yield from self._batch(f, cids, batch)

    def _batch(self, f, cids, msgs):
        data = [bytes(m.data) for m in msgs]
        ln = np.array([len(x) for x in data], np.int64)
        off = np.concatenate(([0], np.cumsum(ln)[:-1])).astype(np.int64)
        d = np.frombuffer(b"".join(data), np.uint8)
        cid = np.array([m.channel.id for m in msgs], np.int64)
        lt = np.array([m.log_time for m in msgs], np.int64)
        yield from self._decoded(f, d, cids, cid, lt, off, ln)

    def _decoded(self, f, d, cids, cid, lt, off, ln):
        k = cid.shape[0]
        if k == 0:
            return
        stamp = np.empty(k, np.int64)
        rate = np.empty((k, 3))
        cov0 = np.empty(k)
        bad = _decode_imu(d, off, ln, stamp, rate, cov0)
        if bad >= 0:
            raise BadInput(f"{f}: message on {cids[int(cid[bad])]} at log time {int(lt[bad])} ns "
                           f"does not decode as {IMU_TYPE} (little-endian CDR)")
        for c in np.unique(cid).tolist():
            sel = cid == c
            yield cids[c], lt[sel], stamp[sel], rate[sel], cov0[sel]

    def _topic_rows(self):
        """(topic, t[k], values[k, axes] with NaN where missing, recv) per topic per chunk."""
        self.source_messages = 0
        for topic, lt, st, rate, cov0 in self._rows():
            self.source_messages += int(lt.shape[0])
            t = lt if (self.stamp == "log" or self._zero_stamps.get(topic)) else st
            vals = np.ascontiguousarray(rate[:, list(self._axes[topic])])
            vals[np.isnan(vals) | (cov0 == -1.0)[:, None]] = np.nan
            yield topic, np.ascontiguousarray(t, np.int64), vals, int(lt[-1])

    def sample_blocks(self, array: str | None = None) -> Iterator[SampleBlock]:
        """SampleBlocks per topic per chunk, in file order (log-time order for
        bags whose chunks do not overlap, as rosbag2 and our export write them);
        with ``as_array``, the topics' rows matched by stamp."""
        if self.group is not None:
            if array is not None and array != self.group:
                raise BadInput(f"{self.path}: no array {array!r} (arrays: {self.group})")
            yield from self._grouped()
            return
        if array is not None:
            self._topic_of(array)
        seqs = {t: 0 for t in self.topic_arrays}
        for topic, t, vals, recv in self._topic_rows():
            arr = self.topic_arrays[topic]
            if array is not None and arr != array:
                continue
            n = t.shape[0]
            seq = np.arange(seqs[topic], seqs[topic] + n, dtype=np.int64)
            seqs[topic] += n
            yield _block(arr, self.array_channels(arr), t, vals, seq, recv)

    def _grouped(self) -> Iterator[SampleBlock]:
        """One array of all topics: a row per distinct stamp, NaN (MISSING) for a
        topic with no message at that stamp; rows are emitted once every topic
        has gone past them, so memory stays bounded by a chunk or so."""
        topics = list(self.topic_arrays)
        width = [len(self._axes[t]) for t in topics]
        first = np.concatenate(([0], np.cumsum(width)))
        chans = self.array_channels(self.group)
        pend: dict[str, list] = {t: [] for t in topics}
        last: dict[str, int | None] = {t: None for t in topics}
        row = 0

        def emit(upto):
            nonlocal row
            parts = {t: (np.concatenate([p[0] for p in pend[t]]), np.concatenate([p[1] for p in pend[t]]))
                     for t in topics if pend[t]}
            if not parts:
                return None
            allt = np.unique(np.concatenate([p[0] for p in parts.values()]))
            if upto is not None:
                allt = allt[allt <= upto]
            if allt.size == 0:
                return None
            vals = np.full((allt.size, len(chans)), np.nan)
            for i, t in enumerate(topics):
                if t not in parts:
                    continue
                tt, vv = parts[t]
                take = tt <= allt[-1]
                vals[np.searchsorted(allt, tt[take]), first[i]:first[i + 1]] = vv[take]
                pend[t] = [(tt[~take], vv[~take])] if (~take).any() else []
            seq = np.arange(row, row + allt.size, dtype=np.int64)
            row += allt.size
            return _block(self.group, chans, allt, vals, seq, int(allt[-1]))

        for topic, t, vals, _recv in self._topic_rows():
            pend[topic].append((t, vals))
            last[topic] = int(t[-1])
            if all(v is not None for v in last.values()):
                b = emit(min(last.values()))
                if b is not None:
                    yield b
        b = emit(None)
        if b is not None:
            yield b

    def blocks(self, array: str | None = None, channels=None, t0: int | None = None,
               t1: int | None = None, speed: float | None = None) -> Iterator[SampleBlock]:
        """As :meth:`LogReader.blocks`."""
        check_channel_pick(self.path, self.arrays(), array, channels)
        it = (b for b in (_cut(b, t0, t1) for b in self.sample_blocks(array)) if b is not None)
        return shape_blocks(it, channels, speed)

    def messages(self, topics=None, t0: int | None = None, t1: int | None = None,
                 margin_ns: int = 0) -> Iterator[RawMessage]:
        """The sample blocks as gyrobench SampleBlock messages (what log readers decode)."""
        by_array = {c.metadata["array"]: c for c in self._channels.values()}
        for b in self.blocks(t0=t0, t1=t1):
            ch = by_array[b.array]
            if topics is not None and ch.topic not in topics:
                continue
            yield RawMessage(ch, SAMPLE_BLOCK_TYPE, int(b.t_ns[0]), b.recv_ns, int(b.seq[0]),
                             memoryview(encode_sample_block(b)))

    def row_blocks(self, array: str, rows: int = JOIN_ROWS) -> Iterator[SampleBlock]:
        """As :meth:`LogReader.row_blocks`: the rows of :meth:`blocks`, joined."""
        return join_blocks(self.blocks(array), rows)

    def stored_blocks(self, array: str | None = None, t0: int | None = None, t1: int | None = None):
        topics = None if array is None else [sample_topic(array)]
        samples = SampleDecoder()
        for m in self.messages(topics, t0, t1):
            yield samples.decode(m.data), m

    def decode(self, fn, m: RawMessage):
        return fn(m.data)

    def truth(self, t0=None, t1=None):
        return iter(())

    def estimates(self, array=None, method=None, t0=None, t1=None):
        return iter(())

    def events(self, t0=None, t1=None):
        return iter(())


def _block(array, channels, t, vals, seq, recv) -> SampleBlock:
    missing = np.isnan(vals)
    status = np.where(missing, np.uint8(Status.MISSING), np.uint8(0)).astype(np.uint8)
    return SampleBlock(array, tuple(channels), t, vals, np.zeros(vals.shape, np.int32), status, seq, recv, "rad/s")


def _cut(b: SampleBlock, t0, t1) -> SampleBlock | None:
    if t0 is None and t1 is None:
        return b
    t = b.t_ns
    i = 0 if t0 is None else int(np.searchsorted(t, t0, "left"))
    j = t.size if t1 is None else int(np.searchsorted(t, t1, "left"))
    return b.slice(i, j) if j > i else None


__all__ = ["IMU_TYPE", "ImuBagReader", "open_log", "is_ros2_bag", "bag_files", "array_name",
           "has_imu_topics"]
