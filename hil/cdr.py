"""The ros2msg schemas of the gyrobench log and their CDR codec.

* the message definitions embedded in every log (``SAMPLE_BLOCK_MSG`` ...), as
  ROS 2 ``.msg`` text with their dependencies appended the way rosbag2 stores
  them (:func:`ros2msg_text`);
* the decoded message types (:class:`RateBlock`, :class:`StoredSamples`;
  events decode to :class:`hil.events.Event`);
* a numpy CDR encoder and decoder for those fixed layouts: one ``tobytes`` per
  array on the way out (:class:`CdrWriter`), zero-copy ``np.frombuffer`` views
  on the way in (:class:`CdrReader`).

CDR facts are from OMG CDR as used by ROS 2 (XCDR1, little endian): a 4-byte
encapsulation header ``00 01 00 00``; every primitive aligned to its own size
(8 for int64/float64), counted from the end of that header; a string is a u32
length including the NUL terminator, then the bytes and the NUL; a sequence is a
u32 element count, then the elements. docs/log-format.md shows the schemas.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from hil.block import EstimateBlock, SampleBlock
from hil.events import Event

#: Version of the gyrobench log layout (topics + the schemas below).
FORMAT_VERSION = 1
MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"

SAMPLE_BLOCK_TYPE = "gyrobench_msgs/msg/SampleBlock"
RATE_BLOCK_TYPE = "gyrobench_msgs/msg/RateBlock"
ESTIMATE_BLOCK_TYPE = "gyrobench_msgs/msg/EstimateBlock"
LOG_TYPE = "rcl_interfaces/msg/Log"

#: Units a stored SampleBlock message may carry. "deg/s" only comes from CSV
#: imports (kept as imported so an export gives the same bits back); readers
#: convert it to rad/s when they build a :class:`SampleBlock`.
STORED_UNITS = ("rad/s", "deg/s", "z")

LEVELS = {"debug": 10, "info": 20, "warn": 30, "error": 40, "fatal": 50}
LEVEL_NAMES = {v: k for k, v in LEVELS.items()}

# ---------------------------------------------------------------------------
# Schemas (ros2msg text, dependencies appended after '=' separator lines, the
# layout rosbag2 uses so that ROS 2 tools and Foxglove parse them).
# ---------------------------------------------------------------------------

#: The line rosbag2 puts before each dependency of a message definition.
SCHEMA_SEPARATOR = "=" * 80


def ros2msg_text(definition: str, dependencies: Iterable[tuple[str, str]] = ()) -> str:
    """A ros2msg schema: ``definition``, then for each ``(type, text)`` dependency
    the separator line, ``MSG: <type>`` and that type's definition text."""
    return definition + "".join(f"{SCHEMA_SEPARATOR}\nMSG: {name}\n{text}" for name, text in dependencies)


#: builtin_interfaces/Time and std_msgs/Header as the gyrobench schemas embed them.
TIME_DEP = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n")
HEADER_DEPS = (("std_msgs/Header", "# Standard metadata for higher-level stamped data types.\n"
                                   "builtin_interfaces/Time stamp\nstring frame_id\n"), TIME_DEP)

SAMPLE_BLOCK_MSG = ros2msg_text("""\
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
""", HEADER_DEPS)

RATE_BLOCK_MSG = ros2msg_text("""\
# gyrobench_msgs/msg/RateBlock: the true platform rate of an emulated run.
std_msgs/Header header   # stamp: time of the first sample; frame_id: "truth"
string[] axes            # axis names, one per column (x, y, z)
string units             # "rad/s"
uint32 n_samples
int64[] t_ns             # [n_samples], ns
float64[] values         # [n_samples x n_axes], rad/s
""", HEADER_DEPS)

ESTIMATE_BLOCK_MSG = ros2msg_text("""\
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
""", HEADER_DEPS)

LOG_MSG = ros2msg_text("""\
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
""", (TIME_DEP,))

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


class CdrWriter:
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

    def u8(self, v: int) -> None:
        self.parts.append(bytes([v]))
        self.o += 1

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


@functools.lru_cache(maxsize=1024)
def _sample_names(array: str, channels: tuple, units: str) -> tuple[bytes, int]:
    """The strings of a SampleBlock after its stamp, the same for every message of a topic:
    (their bytes, the aligned offset after them)."""
    out = CdrWriter()
    out.stamp(0)
    out.string(array)
    out.string(array)
    out.strings(channels)
    out.string(units)
    return b"".join(out.parts[2:]), out.o


def sample_parts(array, channels, units, t_ns, values, raw, status, seq) -> CdrWriter:
    out = CdrWriter()
    n, c = values.shape
    out.stamp(int(t_ns[0]) if n else 0)
    names, out.o = _sample_names(array, tuple(channels), units)
    out.parts.append(names)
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
    out = sample_parts(block.array, block.channels, units or block.units, block.t_ns,
                        block.values, block.raw, block.status, block.seq)
    return b"".join(out.parts)


def rate_parts(axes, t_ns, values, units="rad/s") -> CdrWriter:
    out = CdrWriter()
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
    return b"".join(rate_parts(block.axes, block.t_ns, block.values, block.units).parts)


def estimate_parts(array, method, axes, t_ns, values, variance, units="rad/s") -> CdrWriter:
    out = CdrWriter()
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
    return b"".join(estimate_parts(block.array, block.method, block.axes, block.t_ns,
                                    block.value, block.var).parts)


def event_parts(ev: Event) -> CdrWriter:
    out = CdrWriter()
    out.stamp(ev.t_ns)
    out.u8(LEVELS.get(ev.level, 30))
    out.string(ev.source)
    out.string(ev.text)
    out.string("")
    out.string(ev.kind)
    out.u32(0)
    return out


def encode_event(ev: Event) -> bytes:
    """CDR bytes of an ``rcl_interfaces/msg/Log``."""
    return b"".join(event_parts(ev).parts)


# ---------------------------------------------------------------------------
# CDR decoding (zero-copy numpy views into the message buffer)
# ---------------------------------------------------------------------------


class CdrError(ValueError):
    """A message does not decode with its schema (offset inside the message)."""


class CdrReader:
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


_ARRAY_FIELDS = (("t_ns", "<i8", 8), ("values", "<f8", 8), ("raw", "<i4", 4), ("status", "u1", 1),
                 ("seq", "<i8", 8))
_TWO_U32 = struct.Struct("<II")


def _array_layout(o: int, n: int, c: int) -> tuple:
    """Where the arrays of a SampleBlock of ``n`` rows and ``c`` channels lie when its row
    count ends at ``o``: a struct reading the five element counts at once, where it
    starts, the counts it must read, each array's (offset, dtype, count) and the end;
    the offsets follow from CDR's alignment."""
    fmt, at, first, arrays = "<", None, 0, []
    counts = (n, n * c, n * c, n * c, n)
    for (_, dtype, size), count in zip(_ARRAY_FIELDS, counts):
        o += -(o - 4) % 4
        if at is None:
            at = first = o
        fmt += f"{o - at}xI"
        at = o + 4
        o += 4
        if count:
            o += -(o - 4) % size
        arrays.append((o, dtype, count))
        o += count * size
    return struct.Struct(fmt), first, counts, arrays, o


class SampleDecoder:
    """Decoder of ``gyrobench_msgs/msg/SampleBlock`` messages that remembers what the
    messages it decoded repeat: the messages of one topic carry the same header (frame
    id, array, channel names, units) and mostly the same row count, so a memcmp of the
    header and a layout looked up by (header end, rows, channels) replace parsing 100s
    of strings and five counts per message. A reader holds one for its log; what it
    remembers is bounded (:attr:`HEADERS_KEPT` headers and name sections,
    :attr:`LAYOUTS_KEPT` layouts) and only ever saves work: a message whose header or
    counts differ is read field by field, with that path's errors."""

    HEADERS_KEPT = 8
    LAYOUTS_KEPT = 64
    __slots__ = ("_headers", "_names", "_layouts")

    def __init__(self) -> None:
        #: (bytes after the stamp up to the row count, array, channels, units)
        self._headers: list[tuple[bytes, str, tuple[str, ...], str]] = []
        #: channel-name sections: (alignment, raw bytes, names)
        self._names: list[tuple[int, bytes, tuple[str, ...]]] = []
        #: (header end, rows, channels) -> :func:`_array_layout`
        self._layouts: dict[tuple[int, int, int], tuple] = {}

    # -- what it remembers ---------------------------------------------------------
    def _channel_names(self, r: CdrReader) -> tuple[str, ...]:
        start = r.o
        align = (start - 4) % 4
        for a, raw, names in self._names:
            if a == align and r.d[start:start + len(raw)] == raw:
                r.o = start + len(raw)
                return names
        names = r.strings()
        self._names.insert(0, (align, bytes(r.d[start:r.o]), names))
        del self._names[self.HEADERS_KEPT:]
        return names

    def _known_header(self, data, start: int = 0, end: int | None = None):
        """``(array, channels, units, offset after the header)`` when the little-endian
        message ``data[start:end]`` has a header seen before, else None (offsets relative
        to ``start``)."""
        end = len(data) if end is None else end
        if end - start < 16 or data[start + 1] != 1:
            return None
        for raw, array, channels, units in self._headers:
            stop = start + 12 + len(raw)
            if stop <= end and data[start + 12:stop] == raw:
                return array, channels, units, 12 + len(raw)
        return None

    def _read_header(self, data) -> tuple[CdrReader, tuple[str, tuple[str, ...], str]]:
        """The header read field by field (and remembered): the reader after it, and
        (array, channel names, units)."""
        r = CdrReader(data)
        r.stamp()
        r.string()  # frame_id
        array = r.string()
        channels = self._channel_names(r)
        head = array, channels, r.string()
        if data[1] == 1:
            self._headers.insert(0, (bytes(data[12:r.o]), *head))
            del self._headers[self.HEADERS_KEPT:]
        return r, head

    # -- decoding --------------------------------------------------------------------
    def layout(self, data, start: int = 0, end: int | None = None):
        """Where the arrays of the SampleBlock message ``data[start:end]`` lie, when it is
        little-endian with a header seen before and its five element counts are exactly
        those of its rows and channels: ``(array, channels, units, n, c, arrays)`` with
        ``arrays`` the (offset from ``start``, dtype, count) of t_ns, values, raw, status
        and seq; else None (:meth:`decode` then reads it field by field, with its errors)."""
        end = len(data) if end is None else end
        known = self._known_header(data, start, end)
        if known is None:
            return None
        array, channels, units, o = known
        o += -(o - 4) % 4
        if start + o + 8 > end:
            return None
        n, c = _TWO_U32.unpack_from(data, start + o)
        key = (o, n, c)
        lay = self._layouts.get(key)
        if lay is None:
            if c != len(channels):
                return None
            if len(self._layouts) >= self.LAYOUTS_KEPT:
                self._layouts.clear()
            lay = self._layouts[key] = _array_layout(o + 8, n, c)
        counts, first, expect, arrays, stop = lay
        if end - start < stop or counts.unpack_from(data, start + first) != expect:
            return None
        return array, channels, units, n, c, arrays

    def decode(self, data) -> StoredSamples:
        """Decode a ``gyrobench_msgs/msg/SampleBlock`` (arrays are read-only views)."""
        lay = self.layout(data)
        if lay is not None:
            array, channels, units, n, c, arrays = lay
            t_ns, values, raw, status, seq = (np.frombuffer(data, dtype, count, at) if count else
                                              np.zeros(0, np.dtype(dtype).newbyteorder("="))
                                              for at, dtype, count in arrays)
            return StoredSamples(array, channels, units, t_ns, values.reshape(n, c), raw.reshape(n, c),
                                 status.reshape(n, c), seq)
        r, (array, channels, units) = self._read_header(data)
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

    def header(self, data) -> tuple[str, tuple[str, ...], str, int]:
        """(array, channel names, units, rows) of a ``SampleBlock`` message, read from its
        header only (the arrays that follow are not touched)."""
        known = self._known_header(data)
        if known is not None:
            o = known[3] + (-(known[3] - 4) % 4)
            if o + 4 <= len(data):
                return (*known[:3], _U32.unpack_from(data, o)[0])
        r, head = self._read_header(data)
        return (*head, r.u32())


def decode_sample_block(data) -> StoredSamples:
    """Decode one ``gyrobench_msgs/msg/SampleBlock`` (arrays are read-only views); to decode
    many, keep a :class:`SampleDecoder`."""
    return SampleDecoder().decode(data)


def sample_block_header(data) -> tuple[str, tuple[str, ...], str, int]:
    """(array, channel names, units, rows) of one ``SampleBlock`` message, from its header
    (see :meth:`SampleDecoder.header`)."""
    return SampleDecoder().header(data)


def decode_rate_block(data, recv_ns: int = 0) -> RateBlock:
    """Decode a ``gyrobench_msgs/msg/RateBlock``."""
    r = CdrReader(data)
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
    r = CdrReader(data)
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
    r = CdrReader(data)
    t = r.stamp()
    level = r.u8()
    source, text, _file, kind = r.string(), r.string(), r.string(), r.string()
    return Event(t, kind, text, LEVEL_NAMES.get(level, str(level)), source)
