"""The gyrobench log format (MCAP, profile ``ros2``, CDR messages) and its writer.

See docs/log-format.md for the user-facing description. This module holds:

* the ros2msg schemas embedded in every log (``SAMPLE_BLOCK_MSG`` ...);
* a numpy CDR encoder/decoder for those fixed layouts (one ``tobytes`` per
  array on the way out, zero-copy ``np.frombuffer`` views on the way in);
* :class:`McapFileWriter`, a small MCAP container writer (zstd chunks, message
  indexes, a summary without empty groups, data-section CRC);
* :class:`LogWriter`, the recorder-facing writer: re-blocks samples on a
  10 ms grid, flushes a chunk at least every ``flush_s`` of log time and of
  wall time, and finalizes on close; :func:`finalize_on_signals` makes
  SIGINT/SIGTERM close the file cleanly.

Container facts used here are from the MCAP specification (https://mcap.dev/spec,
major version 0): records are ``opcode u8 | length u64 | content``; strings are
``u32 length | utf-8``; maps and arrays carry a ``u32`` byte-length prefix;
the footer CRC covers the summary section and the footer fields before the CRC.
CDR facts are from OMG CDR as used by ROS 2 (XCDR1, little endian): a 4-byte
encapsulation header ``00 01 00 00``; every primitive aligned to its own size
(8 for int64/float64), counted from the end of that header; a string is a u32
length including the NUL terminator, then the bytes and the NUL; a sequence is a
u32 element count, then the elements.

``hil`` imports nothing from drivers, fusion or replay.
"""

from __future__ import annotations

import contextlib
import re
import signal
import struct
import threading
import time
import zlib
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from hil.block import EstimateBlock, SampleBlock
from hil.errors import BadInput
from hil.events import Event

# ---------------------------------------------------------------------------
# Names and constants
# ---------------------------------------------------------------------------

#: Version of the gyrobench log layout (topics + schemas below).
FORMAT_VERSION = 1
PROFILE = "ros2"
MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"
LIBRARY = f"gyrobench-log/{FORMAT_VERSION}"

TRUTH_TOPIC = "/truth"
EVENTS_TOPIC = "/events"
SAMPLES_PREFIX = "/gyro/"
FUSED_PREFIX = "/fused/"

SAMPLE_BLOCK_TYPE = "gyrobench_msgs/msg/SampleBlock"
RATE_BLOCK_TYPE = "gyrobench_msgs/msg/RateBlock"
ESTIMATE_BLOCK_TYPE = "gyrobench_msgs/msg/EstimateBlock"
LOG_TYPE = "rcl_interfaces/msg/Log"

#: Units a stored SampleBlock message may carry. "deg/s" only comes from CSV
#: imports (kept as imported so an export gives the same bits back); readers
#: convert it to rad/s when they build a :class:`SampleBlock`.
STORED_UNITS = ("rad/s", "deg/s", "z")

#: Default block grid: 10 ms (80 rows at 8 kHz; ~200 kB for 64 chips x 3 axes).
DEFAULT_BLOCK_NS = 10_000_000
#: Low-rate topics get longer blocks: at least this many rows per message, and at
#: most this long (so a crash still loses about a second at most).
MIN_BLOCK_ROWS = 32
MAX_BLOCK_NS = 500_000_000
#: Default chunk target (uncompressed bytes) and flush interval.
DEFAULT_CHUNK_BYTES = 4 << 20
DEFAULT_FLUSH_S = 0.5

MAGIC = b"\x89MCAP0\r\n"

# MCAP opcodes (spec "Records").
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 7, 8, 9, 10
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 11, 12, 13, 14, 15

_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

LEVELS = {"debug": 10, "info": 20, "warn": 30, "error": 40, "fatal": 50}
LEVEL_NAMES = {v: k for k, v in LEVELS.items()}


def sample_topic(array: str) -> str:
    """Topic of an array's sample blocks: ``/gyro/<array>``."""
    return SAMPLES_PREFIX + array


def fused_topic(array: str, method: str) -> str:
    """Topic of fused estimates: ``/fused/<array>/<method>``."""
    return f"{FUSED_PREFIX}{array}/{method}"


# ---------------------------------------------------------------------------
# Schemas (ros2msg text, dependencies appended after '=' separator lines, the
# layout rosbag2 uses so that ROS 2 tools and Foxglove parse them).
# ---------------------------------------------------------------------------

_SEP = "=" * 80
_HEADER_DEPS = f"""{_SEP}
MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.
builtin_interfaces/Time stamp
string frame_id
{_SEP}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

SAMPLE_BLOCK_MSG = """\
# gyrobench_msgs/msg/SampleBlock: consecutive samples of one gyro array.
# Rows are sample instants, columns are channels; matrices are row-major.
std_msgs/Header header   # stamp: time of the first sample; frame_id: array name
string array             # array name (topic /gyro/<array>)
string[] channels        # channel names, one per column, e.g. g00.x
string units             # "rad/s", "z" (demodulator output) or "deg/s" (CSV import)
uint32 n_samples         # rows
uint32 n_channels        # columns
int64[] t_ns             # sample times [n_samples], ns
float64[] values         # [n_samples x n_channels]
int32[] raw              # raw counts [n_samples x n_channels] (0 when none)
uint8[] status           # status bits [n_samples x n_channels]: 1 saturated, 2 missing, 4 gap before, 8 stale, 16 fault
int64[] seq              # sample index since the start of the recording [n_samples]
""" + _HEADER_DEPS

RATE_BLOCK_MSG = """\
# gyrobench_msgs/msg/RateBlock: the true platform rate of an emulated run.
std_msgs/Header header   # stamp: time of the first sample; frame_id: "truth"
string[] axes            # axis names, one per column (x, y, z)
string units             # "rad/s"
uint32 n_samples
int64[] t_ns             # [n_samples], ns
float64[] values         # [n_samples x n_axes], rad/s
""" + _HEADER_DEPS

ESTIMATE_BLOCK_MSG = """\
# gyrobench_msgs/msg/EstimateBlock: fused rate estimates and their variance.
std_msgs/Header header   # stamp: time of the first sample; frame_id: array name
string array             # array the estimate was fused from
string method            # fusion method (topic /fused/<array>/<method>)
string[] axes            # axis names, one per column
string units             # "rad/s"
uint32 n_samples
int64[] t_ns             # [n_samples], ns
float64[] values         # estimate [n_samples x n_axes], rad/s
float64[] variance       # estimate variance [n_samples x n_axes], (rad/s)^2
""" + _HEADER_DEPS

LOG_MSG = f"""\
# rcl_interfaces/msg/Log (the standard ROS 2 log record, as on /rosout).
byte DEBUG=10
byte INFO=20
byte WARN=30
byte ERROR=40
byte FATAL=50
builtin_interfaces/Time stamp
uint8 level
string name       # gyrobench: the source (array, device or channel)
string msg        # gyrobench: human-readable text
string file       # gyrobench: unused ("")
string function   # gyrobench: the event kind (nack, vanished, fifo_overflow, ...)
uint32 line
{_SEP}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

SCHEMAS = {
    SAMPLE_BLOCK_TYPE: SAMPLE_BLOCK_MSG,
    RATE_BLOCK_TYPE: RATE_BLOCK_MSG,
    ESTIMATE_BLOCK_TYPE: ESTIMATE_BLOCK_MSG,
    LOG_TYPE: LOG_MSG,
}

# ---------------------------------------------------------------------------
# Decoded message types (what readers hand back besides SampleBlock)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RateBlock:
    """Truth rate Ω of an emulated run: ``values[n, axes]`` in rad/s."""

    axes: tuple[str, ...]
    t_ns: np.ndarray
    values: np.ndarray
    recv_ns: int = 0
    units: str = "rad/s"

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class StoredSamples:
    """A SampleBlock message as stored (units may be deg/s for CSV imports)."""

    array: str
    channels: tuple[str, ...]
    units: str
    t_ns: np.ndarray
    values: np.ndarray
    raw: np.ndarray
    status: np.ndarray
    seq: np.ndarray

    def to_block(self, recv_ns: int = 0) -> SampleBlock:
        """The :class:`SampleBlock` (rad/s or z) the live drivers would produce."""
        values, units = self.values, self.units
        if units == "deg/s":
            values, units = values * (np.pi / 180.0), "rad/s"
        return SampleBlock(self.array, self.channels, self.t_ns, values, self.raw,
                           self.status, self.seq, int(recv_ns), units)


# ---------------------------------------------------------------------------
# CDR encoding
# ---------------------------------------------------------------------------

_CDR_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_ZEROS = bytes(8)


class _CdrOut:
    """Accumulates CDR pieces (a list of bytes) and tracks the aligned offset."""

    __slots__ = ("parts", "o")

    def __init__(self) -> None:
        self.parts: list[bytes] = [_CDR_LE]
        self.o = 0  # offset after the encapsulation header (alignment origin)

    def _pad(self, a: int) -> None:
        r = -self.o % a
        if r:
            self.parts.append(_ZEROS[:r])
            self.o += r

    def u32(self, v: int) -> None:
        self._pad(4)
        self.parts.append(_U32.pack(v))
        self.o += 4

    def stamp(self, t_ns: int) -> None:
        self._pad(4)
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        self.parts.append(_STAMP.pack(sec, nsec))
        self.o += 8

    def string(self, s: str) -> None:
        b = s.encode("utf-8") + b"\x00"
        self.u32(len(b))
        self.parts.append(b)
        self.o += len(b)

    def strings(self, seq: Iterable[str]) -> None:
        seq = list(seq)
        self.u32(len(seq))
        for s in seq:
            self.string(s)

    def array(self, a: np.ndarray) -> None:
        """A sequence of primitives: count, pad to the element size, raw bytes."""
        self.u32(a.size)
        if a.size:
            self._pad(a.itemsize)
            self.parts.append(a.tobytes())
            self.o += a.nbytes

    def size(self) -> int:
        return 4 + self.o


def _sample_parts(array, channels, units, t_ns, values, raw, status, seq) -> _CdrOut:
    out = _CdrOut()
    n, c = values.shape
    out.stamp(int(t_ns[0]) if n else 0)
    out.string(array)
    out.string(array)
    out.strings(channels)
    out.string(units)
    out.u32(n)
    out.u32(c)
    out.array(np.ascontiguousarray(t_ns, "<i8"))
    out.array(np.ascontiguousarray(values, "<f8"))
    out.array(np.ascontiguousarray(raw, "<i4"))
    out.array(np.ascontiguousarray(status, "u1"))
    out.array(np.ascontiguousarray(seq, "<i8"))
    return out


def encode_sample_block(block: SampleBlock, units: str | None = None) -> bytes:
    """CDR bytes of a ``gyrobench_msgs/msg/SampleBlock`` for ``block``."""
    out = _sample_parts(block.array, block.channels, units or block.units, block.t_ns,
                        block.values, block.raw, block.status, block.seq)
    return b"".join(out.parts)


def _rate_parts(axes, t_ns, values, units="rad/s") -> _CdrOut:
    out = _CdrOut()
    out.stamp(int(t_ns[0]) if len(t_ns) else 0)
    out.string("truth")
    out.strings(axes)
    out.string(units)
    out.u32(len(t_ns))
    out.array(np.ascontiguousarray(t_ns, "<i8"))
    out.array(np.ascontiguousarray(values, "<f8"))
    return out


def encode_rate_block(block: RateBlock) -> bytes:
    """CDR bytes of a ``gyrobench_msgs/msg/RateBlock``."""
    return b"".join(_rate_parts(block.axes, block.t_ns, block.values, block.units).parts)


def _estimate_parts(array, method, axes, t_ns, values, variance, units="rad/s") -> _CdrOut:
    out = _CdrOut()
    out.stamp(int(t_ns[0]) if len(t_ns) else 0)
    out.string(array)
    out.string(array)
    out.string(method)
    out.strings(axes)
    out.string(units)
    out.u32(len(t_ns))
    out.array(np.ascontiguousarray(t_ns, "<i8"))
    out.array(np.ascontiguousarray(values, "<f8"))
    out.array(np.ascontiguousarray(variance, "<f8"))
    return out


def encode_estimate_block(block: EstimateBlock) -> bytes:
    """CDR bytes of a ``gyrobench_msgs/msg/EstimateBlock``."""
    return b"".join(_estimate_parts(block.array, block.method, block.axes, block.t_ns,
                                    block.value, block.var).parts)


def _event_parts(ev: Event) -> _CdrOut:
    out = _CdrOut()
    out.stamp(ev.t_ns)
    out.parts.append(bytes([LEVELS.get(ev.level, 30)]))
    out.o += 1
    out.string(ev.source)
    out.string(ev.text)
    out.string("")
    out.string(ev.kind)
    out.u32(0)
    return out


def encode_event(ev: Event) -> bytes:
    """CDR bytes of an ``rcl_interfaces/msg/Log``."""
    return b"".join(_event_parts(ev).parts)


# ---------------------------------------------------------------------------
# CDR decoding (zero-copy numpy views into the message buffer)
# ---------------------------------------------------------------------------


class CdrError(ValueError):
    """A message does not decode with its schema (offset inside the message)."""


class _CdrIn:
    __slots__ = ("d", "o", "end", "le")

    def __init__(self, data) -> None:
        if len(data) < 4:
            raise CdrError("message shorter than the 4-byte CDR header")
        kind = data[1]
        if kind not in (0, 1):
            raise CdrError(f"unsupported CDR encapsulation kind {kind}")
        self.d = data
        self.o = 4
        self.end = len(data)
        self.le = kind == 1

    def _align(self, a: int) -> None:
        self.o += -(self.o - 4) % a

    def u32(self) -> int:
        self._align(4)
        if self.o + 4 > self.end:
            raise CdrError(f"truncated at byte {self.o}")
        v = int.from_bytes(self.d[self.o:self.o + 4], "little" if self.le else "big")
        self.o += 4
        return v

    def stamp(self) -> int:
        sec = self.u32()
        if sec >= 1 << 31:
            sec -= 1 << 32
        nsec = self.u32()
        return sec * 1_000_000_000 + nsec

    def u8(self) -> int:
        if self.o + 1 > self.end:
            raise CdrError(f"truncated at byte {self.o}")
        v = self.d[self.o]
        self.o += 1
        return v

    def string(self) -> str:
        n = self.u32()
        if self.o + n > self.end:
            raise CdrError(f"string of {n} bytes at byte {self.o} runs past the message end")
        s = bytes(self.d[self.o:self.o + max(n - 1, 0)]).decode("utf-8", "replace")
        self.o += n
        return s

    def strings(self) -> tuple[str, ...]:
        n = self.u32()
        if n > self.end:
            raise CdrError(f"string count {n} larger than the message")
        return tuple(self.string() for _ in range(n))

    def array(self, dtype: str) -> np.ndarray:
        n = self.u32()
        dt = np.dtype(dtype).newbyteorder("<" if self.le else ">")
        if n == 0:
            return np.zeros(0, dt.newbyteorder("="))
        self._align(dt.itemsize)
        nbytes = n * dt.itemsize
        if self.o + nbytes > self.end:
            raise CdrError(f"array of {n} x {dt.itemsize} bytes at byte {self.o} "
                           f"runs past the message end ({self.end})")
        a = np.frombuffer(self.d, dt, n, self.o)
        self.o += nbytes
        if not self.le:
            a = a.astype(dt.newbyteorder("="))
        return a


#: Recently seen channel-name sections: (alignment, raw bytes, names). Blocks of
#: one array repeat the same names, so a memcmp replaces parsing 100s of strings.
_NAME_SECTIONS: list[tuple[int, bytes, tuple[str, ...]]] = []


def _channel_names(r: "_CdrIn") -> tuple[str, ...]:
    start = r.o
    align = (start - 4) % 4
    for a, raw, names in _NAME_SECTIONS:
        if a == align and r.d[start:start + len(raw)] == raw:
            r.o = start + len(raw)
            return names
    names = r.strings()
    _NAME_SECTIONS.insert(0, (align, bytes(r.d[start:r.o]), names))
    del _NAME_SECTIONS[8:]
    return names


def decode_sample_block(data) -> StoredSamples:
    """Decode a ``gyrobench_msgs/msg/SampleBlock`` (arrays are read-only views)."""
    r = _CdrIn(data)
    r.stamp()
    r.string()
    array = r.string()
    channels = _channel_names(r)
    units = r.string()
    n, c = r.u32(), r.u32()
    if c != len(channels):
        raise CdrError(f"n_channels={c} but {len(channels)} channel names")
    t_ns = r.array("i8")
    values, raw, status, seq = r.array("f8"), r.array("i4"), r.array("u1"), r.array("i8")
    for name, a, size in (("t_ns", t_ns, n), ("values", values, n * c), ("raw", raw, n * c),
                          ("status", status, n * c), ("seq", seq, n)):
        if a.size != size:
            raise CdrError(f"{name} has {a.size} elements, expected {size}")
    return StoredSamples(array, channels, units, t_ns, values.reshape(n, c),
                         raw.reshape(n, c), status.reshape(n, c), seq)


def decode_rate_block(data, recv_ns: int = 0) -> RateBlock:
    """Decode a ``gyrobench_msgs/msg/RateBlock``."""
    r = _CdrIn(data)
    r.stamp()
    r.string()
    axes = r.strings()
    units = r.string()
    n = r.u32()
    t_ns, values = r.array("i8"), r.array("f8")
    if t_ns.size != n or values.size != n * len(axes):
        raise CdrError("RateBlock array sizes do not match n_samples x axes")
    return RateBlock(axes, t_ns, values.reshape(n, len(axes)), recv_ns, units)


def decode_estimate_block(data, recv_ns: int = 0) -> EstimateBlock:
    """Decode a ``gyrobench_msgs/msg/EstimateBlock``."""
    r = _CdrIn(data)
    r.stamp()
    r.string()
    array, method = r.string(), r.string()
    axes = r.strings()
    units = r.string()
    n = r.u32()
    t_ns, values, var = r.array("i8"), r.array("f8"), r.array("f8")
    a = len(axes)
    if t_ns.size != n or values.size != n * a or var.size != n * a:
        raise CdrError("EstimateBlock array sizes do not match n_samples x axes")
    if units != "rad/s":
        raise CdrError(f"EstimateBlock units {units!r}, expected 'rad/s'")
    return EstimateBlock(array, method, axes, t_ns, values.reshape(n, a), var.reshape(n, a), recv_ns)


def decode_event(data) -> Event:
    """Decode an ``rcl_interfaces/msg/Log`` into an :class:`Event`."""
    r = _CdrIn(data)
    t = r.stamp()
    level = r.u8()
    source, text, _file, kind = r.string(), r.string(), r.string(), r.string()
    return Event(t, kind, text, LEVEL_NAMES.get(level, str(level)), source)


# ---------------------------------------------------------------------------
# MCAP container writer
# ---------------------------------------------------------------------------

_REC = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish


def _s(v: str) -> bytes:
    b = v.encode("utf-8")
    return _U32.pack(len(b)) + b


def _smap(d: Mapping[str, str]) -> bytes:
    body = b"".join(_s(str(k)) + _s(str(v)) for k, v in d.items())
    return _U32.pack(len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return _REC.pack(op, len(body)) + body


class McapFileWriter:
    """A minimal MCAP writer: zstd chunks with message indexes, full summary.

    Schemas, channels, metadata and attachments are written as top-level
    records of the data section (never inside a chunk), so a damaged chunk
    cannot take the definitions of later messages with it. The summary
    repeats schemas and channels and has statistics, chunk, attachment and
    metadata indexes; a Summary Offset record is written only for groups that
    are not empty (an empty group is what makes ``pymcap-cli doctor`` reject
    the default output of mcap-python's writer).
    """

    def __init__(self, path, *, profile: str = PROFILE, library: str = LIBRARY,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, compression: str = "zstd",
                 level: int = 3):
        from hil.paths import writing

        self.path = str(path)
        with writing(self.path):
            self._f = open(self.path, "wb", buffering=1 << 20)
        #: the OSError that stopped the writer (disk full, I/O error), if any
        self.failed: OSError | None = None
        self._pos = 0
        self._crc = 0
        self.chunk_bytes = int(chunk_bytes)
        if compression not in ("zstd", ""):
            raise ValueError("compression must be 'zstd' or ''")
        self.compression = compression
        if compression == "zstd":
            import zstandard
            self._zstd = zstandard.ZstdCompressor(level=level, write_content_size=True)
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[int, str, str, dict]] = {}
        self._schema_recs: list[bytes] = []
        self._channel_recs: list[bytes] = []
        self._chunk_index: list[bytes] = []
        self._attach_index: list[bytes] = []
        self._meta_index: list[bytes] = []
        self._counts: dict[int, int] = {}
        self.message_count = 0
        self.chunk_count = 0
        self._t_min: int | None = None
        self._t_max = 0
        self._reset_chunk()
        self.closed = False
        self._emit(MAGIC)
        self._emit(_record(OP_HEADER, _s(profile) + _s(library)))

    # -- low level -------------------------------------------------------
    def _emit(self, b) -> None:
        self._io(self._f.write, b)
        self._crc = zlib.crc32(b, self._crc)
        self._pos += len(b)

    def _io(self, fn, *args):
        """One file operation; a failure (disk full, I/O error) closes the file, keeping
        the bytes already on disk, and raises :class:`DeviceError` naming the file."""
        from hil.paths import disk_error

        if self.failed is not None:
            raise disk_error(self.path, self.failed)
        try:
            return fn(*args)
        except OSError as e:
            self.failed = e
            self._drop_file()
            raise disk_error(self.path, e) from None

    def _drop_file(self) -> None:
        """Close after a failed write: what reached the disk stays (``hil recover`` reads it)."""
        try:
            self._f.close()
        except OSError:
            pass
        self.closed = True

    def _reset_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._csize = 0
        self._cstart: int | None = None
        self._cend = 0
        self._cindex: dict[int, list[tuple[int, int]]] = {}
        self._cbulk: dict[int, list[np.ndarray]] = {}  # (log_time, offset) rows per channel

    @property
    def chunk_pending(self) -> int:
        """Uncompressed bytes buffered in the open chunk."""
        return self._csize

    @property
    def chunk_start_time(self) -> int | None:
        return self._cstart

    # -- definitions -----------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes, schema_id: int | None = None) -> int:
        sid = schema_id if schema_id is not None else len(self.schemas) + 1
        if sid in self.schemas or not 0 < sid < 1 << 16:
            raise ValueError(f"schema id {sid} is taken or out of range")
        self.schemas[sid] = (name, encoding, bytes(data))
        body = struct.pack("<H", sid) + _s(name) + _s(encoding) + _U32.pack(len(data)) + bytes(data)
        rec = _record(OP_SCHEMA, body)
        self._schema_recs.append(rec)
        self._emit(rec)
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = MESSAGE_ENCODING,
                    metadata: Mapping[str, str] | None = None, channel_id: int | None = None) -> int:
        cid = channel_id if channel_id is not None else len(self.channels) + 1
        if cid in self.channels or not 0 <= cid < 1 << 16:
            raise ValueError(f"channel id {cid} is taken or out of range")
        md = {str(k): str(v) for k, v in (metadata or {}).items()}
        self.channels[cid] = (schema_id, topic, message_encoding, md)
        body = struct.pack("<HH", cid, schema_id) + _s(topic) + _s(message_encoding) + _smap(md)
        rec = _record(OP_CHANNEL, body)
        self._channel_recs.append(rec)
        self._emit(rec)
        self._counts.setdefault(cid, 0)
        return cid

    # -- messages --------------------------------------------------------
    def add_message(self, channel_id: int, log_time: int, publish_time: int,
                    data, sequence: int | None = None, size: int | None = None) -> None:
        """Append a message to the open chunk. ``data`` is bytes or a list of pieces."""
        if log_time < 0 or log_time >= 1 << 64:
            raise ValueError(f"log_time {log_time} outside the unsigned 64-bit range")
        if isinstance(data, list):
            n = size if size is not None else sum(len(p) for p in data)
        else:
            n = len(data)
            data = [data]
        count = self._counts[channel_id]
        seqno = (count if sequence is None else sequence) & 0xFFFFFFFF
        hdr = _MSG_HDR.pack(OP_MESSAGE, 22 + n, channel_id, seqno, log_time,
                            publish_time if publish_time > 0 else log_time)
        self._cindex.setdefault(channel_id, []).append((log_time, self._csize))
        self._parts.append(hdr)
        self._parts.extend(data)
        self._csize += 31 + n
        if self._cstart is None or log_time < self._cstart:
            self._cstart = log_time
        if log_time > self._cend:
            self._cend = log_time
        self._counts[channel_id] = count + 1
        self.message_count += 1
        if self._t_min is None or log_time < self._t_min:
            self._t_min = log_time
        if log_time > self._t_max:
            self._t_max = log_time
        if self._csize >= self.chunk_bytes:
            self.flush_chunk()

    def add_message_records(self, records: np.ndarray, channel_ids: np.ndarray,
                            log_times: np.ndarray, offsets: np.ndarray) -> None:
        """Append ready-made Message records (opcode, length, channel, sequence,
        times and payload already encoded) to the open chunk in one piece.

        ``records`` is a uint8 buffer of whole records in log-time order;
        ``channel_ids``, ``log_times`` and ``offsets`` (byte offset of each record
        inside ``records``) describe them, one entry per record. The message
        indexes, counts and time bounds are updated as :meth:`add_message` does.
        Writers of many small fixed-layout messages (one per sample) use this.
        """
        k = int(channel_ids.shape[0])
        if k == 0:
            return
        log_times = np.asarray(log_times, np.int64)
        if log_times[0] < 0:
            raise ValueError(f"log_time {int(log_times[0])} outside the unsigned 64-bit range")
        base = self._csize
        cids = np.asarray(channel_ids)
        for cid in np.unique(cids).tolist():
            sel = cids == cid
            pairs = np.empty((int(np.count_nonzero(sel)), 2), np.uint64)
            pairs[:, 0] = log_times[sel]
            pairs[:, 1] = np.asarray(offsets)[sel] + base
            self._cbulk.setdefault(cid, []).append(pairs)
            self._counts[cid] += pairs.shape[0]
        buf = np.ascontiguousarray(records, np.uint8).reshape(-1)
        self._parts.append(memoryview(buf))  # joined (one copy) when the chunk is written
        self._csize += buf.size
        lo, hi = int(log_times.min()), int(log_times.max())
        if self._cstart is None or lo < self._cstart:
            self._cstart = lo
        self._cend = max(self._cend, hi)
        self.message_count += k
        if self._t_min is None or lo < self._t_min:
            self._t_min = lo
        self._t_max = max(self._t_max, hi)
        if self._csize >= self.chunk_bytes:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Write the open chunk and its message indexes; flush the OS buffer."""
        if not self._parts:
            return
        data = self._parts[0] if len(self._parts) == 1 else b"".join(self._parts)
        ucrc = zlib.crc32(data)
        if self.compression == "zstd":
            comp = self._zstd.compress(data)
        else:
            comp = data
        chunk_start = self._pos
        head = struct.pack("<QQQI", self._cstart, self._cend, len(data), ucrc) + \
            _s(self.compression) + struct.pack("<Q", len(comp))
        length = len(head) + len(comp)
        self._emit(_REC.pack(OP_CHUNK, length) + head)
        self._emit(comp)
        chunk_len = 9 + length
        idx_start = self._pos
        offsets = {}
        recs = []
        pos = idx_start
        for cid in list(self._cindex) + [c for c in self._cbulk if c not in self._cindex]:
            entries = self._cindex.get(cid, [])
            entries.sort()
            arr = np.asarray(entries, dtype="<u8").reshape(-1, 2)
            if cid in self._cbulk:
                arr = np.concatenate([arr] + self._cbulk[cid])
                arr = arr[np.lexsort((arr[:, 1], arr[:, 0]))]
            arr = arr.astype("<u8").tobytes()
            rec = _record(OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(arr)) + arr)
            offsets[cid] = pos
            pos += len(rec)
            recs.append(rec)
        idx = b"".join(recs)
        self._emit(idx)
        omap = b"".join(struct.pack("<HQ", k, v) for k, v in offsets.items())
        body = struct.pack("<QQQQ", self._cstart, self._cend, chunk_start, chunk_len) + \
            _U32.pack(len(omap)) + omap + struct.pack("<Q", len(idx)) + \
            _s(self.compression) + struct.pack("<QQ", len(comp), len(data))
        self._chunk_index.append(_record(OP_CHUNK_INDEX, body))
        self.chunk_count += 1
        self._reset_chunk()
        self._io(self._f.flush)

    # -- metadata / attachments -------------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        off = self._pos
        rec = _record(OP_METADATA, _s(name) + _smap(data))
        self._emit(rec)
        self._meta_index.append(_record(OP_METADATA_INDEX, struct.pack("<QQ", off, len(rec)) + _s(name)))

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time: int = 0, create_time: int = 0) -> None:
        data = bytes(data)
        off = self._pos
        body = struct.pack("<QQ", log_time, create_time) + _s(name) + _s(media_type) + \
            struct.pack("<Q", len(data)) + data
        body += _U32.pack(zlib.crc32(body))
        rec = _record(OP_ATTACHMENT, body)
        self._emit(rec)
        self._attach_index.append(_record(
            OP_ATTACHMENT_INDEX,
            struct.pack("<QQQQQ", off, len(rec), log_time, create_time, len(data)) + _s(name) + _s(media_type)))

    # -- end -------------------------------------------------------------
    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary, the footer; close the file."""
        if self.closed:
            if self.failed is not None:
                from hil.paths import disk_error

                raise disk_error(self.path, self.failed)
            return
        self.flush_chunk()
        self._emit(_record(OP_DATA_END, _U32.pack(self._crc)))
        summary_start = self._pos
        cmap = b"".join(struct.pack("<HQ", k, v) for k, v in sorted(self._counts.items()))
        stats = _record(OP_STATISTICS, struct.pack(
            "<QHIIIIQQ", self.message_count, len(self.schemas), len(self.channels),
            len(self._attach_index), len(self._meta_index), self.chunk_count,
            self._t_min or 0, self._t_max) + _U32.pack(len(cmap)) + cmap)
        groups = [(OP_SCHEMA, self._schema_recs), (OP_CHANNEL, self._channel_recs),
                  (OP_STATISTICS, [stats]), (OP_CHUNK_INDEX, self._chunk_index),
                  (OP_ATTACHMENT_INDEX, self._attach_index), (OP_METADATA_INDEX, self._meta_index)]
        summary = []
        offsets = []
        pos = summary_start
        for op, recs in groups:
            if not recs:
                continue
            blob = b"".join(recs)
            offsets.append(_record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, pos, len(blob))))
            summary.append(blob)
            pos += len(blob)
        summary_offset_start = pos
        body = b"".join(summary) + b"".join(offsets)
        footer_head = _REC.pack(OP_FOOTER, 20) + struct.pack("<QQ", summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(body))
        self._io(self._f.write, body)
        self._io(self._f.write, footer_head + _U32.pack(crc) + MAGIC)
        self._io(self._f.flush)
        self._io(self._f.close)
        self.closed = True

    def abandon(self) -> None:
        """Close the file without finalizing (tests of crash behaviour)."""
        if not self.closed:
            try:
                self._f.flush()
            except OSError:
                pass
            self._drop_file()


# ---------------------------------------------------------------------------
# The recorder-facing writer
# ---------------------------------------------------------------------------


def _check_name(kind: str, name: str) -> str:
    if not _NAME_RE.match(name or ""):
        raise BadInput(f"{kind} name {name!r}: use letters, digits and '_' "
                       f"(starting with a letter), it becomes part of a ROS topic name")
    return name


class _Stream:
    """Re-blocking state of one topic: pending rows not yet sent as a message."""

    __slots__ = ("cid", "key", "pending", "wall", "recv", "count", "block_ns")

    def __init__(self, cid: int, key) -> None:
        self.cid = cid
        self.block_ns: int | None = None  # this topic's grid, set from its sample period
        self.key = key          # identity of the column layout (channels, units ...)
        self.pending: list[tuple[np.ndarray, ...]] = []
        self.wall = 0.0         # monotonic time the oldest pending row arrived
        self.recv = 0
        self.count = 0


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
    """

    def __init__(self, path, *, config_toml: str | bytes | None = None,
                 config_name: str = "bench.toml", devices: Iterable[Mapping] = (),
                 metadata: Mapping[str, Mapping[str, str]] | None = None,
                 attachments: Iterable[tuple] = (), block_ns: int = DEFAULT_BLOCK_NS,
                 min_block_rows: int = MIN_BLOCK_ROWS,
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, flush_s: float = DEFAULT_FLUSH_S,
                 autoflush: bool = True, compression: str = "zstd", level: int = 3):
        if block_ns <= 0:
            raise ValueError("block_ns must be positive")
        self.path = str(path)
        self.block_ns = int(block_ns)
        self.min_block_rows = int(min_block_rows)
        self.flush_ns = int(flush_s * 1e9)
        self.flush_s = float(flush_s)
        self._mcap = McapFileWriter(path, chunk_bytes=chunk_bytes, compression=compression, level=level)
        self._lock = threading.RLock()
        self._busy = 0
        self._pending_signal: int | None = None
        self._schema_ids: dict[str, int] = {}
        self._streams: dict[str, _Stream] = {}
        self._events_cid: int | None = None
        self._chunk_wall: float | None = None
        self.samples_written = 0
        self.closed = False
        now = time.time_ns()
        self._mcap.add_metadata("gyrobench", {
            "format": "gyrobench-log", "format_version": str(FORMAT_VERSION),
            "block_ns": str(self.block_ns), "created_unix_ns": str(now)})
        for dev in devices:
            d = {str(k): (",".join(map(str, v)) if isinstance(v, (list, tuple)) else
                          (hex(v) if k in ("address", "who_am_i") and isinstance(v, int) else str(v)))
                 for k, v in dev.items()}
            self._mcap.add_metadata("device", d)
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
                self._events_cid = self._mcap.add_channel(EVENTS_TOPIC, self._schema(LOG_TYPE))
            out = _event_parts(ev)
            self._message(self._events_cid, ev.t_ns, recv_ns or time.time_ns(), out.parts, out.size())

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
        if st.pending:
            st.pending.append(cols)
            cols = tuple(np.concatenate(parts) for parts in zip(*st.pending))
            st.pending = []
            t = cols[0]
        else:
            st.wall = time.monotonic()
        st.recv = max(st.recv, int(recv_ns))
        if st.block_ns is None:
            st.block_ns = self._grid_for(t)
        g = t // (st.block_ns or self.block_ns)
        cuts = np.flatnonzero(g[1:] != g[:-1]) + 1
        start = 0
        for stop in cuts.tolist():
            self._send(st, tuple(a[start:stop] for a in cols))
            start = stop
        st.pending = [tuple(a[start:] for a in cols)]
        if start:
            st.wall = time.monotonic()
        # at least one chunk per flush_s of log time
        c0 = self._mcap.chunk_start_time
        if c0 is not None and t[-1] - c0 >= self.flush_ns:
            self._flush_all(stale_only=True)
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

    def _send(self, st: _Stream, cols: tuple) -> None:
        topic_kind = st.key
        t = cols[0]
        if len(cols) == 5:
            channels, units = topic_kind
            array = self._array_of(st)
            out = _sample_parts(array, channels, units, *cols)
        elif len(cols) == 2:
            out = _rate_parts(topic_kind, *cols)
        else:
            array, method, axes = topic_kind
            out = _estimate_parts(array, method, axes, *cols)
        self._message(st.cid, int(t[0]), st.recv, out.parts, out.size())
        st.count += 1

    def _array_of(self, st: _Stream) -> str:
        return self._mcap.channels[st.cid][3]["array"]

    def _message(self, cid: int, log_time: int, publish: int, parts, size) -> None:
        if self._mcap.chunk_pending == 0:
            self._chunk_wall = time.monotonic()
        self._mcap.add_message(cid, log_time, publish, parts, size=size)
        if self._mcap.chunk_pending == 0:
            self._chunk_wall = None

    def _maybe_flush(self) -> None:
        m = self._mcap
        if m.chunk_pending and self._chunk_wall is not None and \
                time.monotonic() - self._chunk_wall >= self.flush_s:
            self._flush_all(stale_only=True)

    def _flush_all(self, stale_only: bool = False) -> None:
        """Write the open chunk; first send pending rows (only those that have
        waited ``flush_s`` of wall time when ``stale_only``)."""
        now = time.monotonic()
        for st in self._streams.values():
            if st.pending and (not stale_only or now - st.wall >= self.flush_s):
                self._emit_pending(st)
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
        return self._mcap.message_count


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
