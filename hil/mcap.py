"""The MCAP container: opcodes, record writers and parsers, a file writer and a reader.

Each record kind has its writer (``*_record``, bytes of a whole record) beside
its parser (``parse_*``, the fields from a record body), the way the ``mcap``
library keeps them together, so the two layouts are read side by side.
:class:`McapFileWriter` writes zstd, lz4 or uncompressed chunks with message indexes and a summary
without empty groups; :class:`McapFile` opens a file (finalized or not) and
walks its records. Every length read from a file is checked against the bytes
that remain before anything is allocated, so a corrupt length field cannot make
us read gigabytes; every failure is a :class:`McapError` (a
:class:`hil.errors.BadInput`) whose message names the file and the byte offset.

Container facts are from the MCAP specification (https://mcap.dev/spec, major
version 0): records are ``opcode u8 | length u64 | content``; strings are
``u32 length | utf-8``; maps and arrays carry a ``u32`` byte-length prefix; the
footer CRC covers the summary section and the footer fields before the CRC.
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Mapping

import numpy as np
import zstandard

try:  # ISA-L's CRC-32: the polynomial and reflection of zlib's (the one MCAP uses), PCLMUL-vectorised
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - a platform without the isal wheel
    from zlib import crc32

from hil.errors import BadInput
from hil.paths import disk_error, input_file, writing

MAGIC = b"\x89MCAP0\r\n"


class Op(IntEnum):
    """MCAP record opcodes (spec "Records")."""

    HEADER = 1
    FOOTER = 2
    SCHEMA = 3
    CHANNEL = 4
    MESSAGE = 5
    CHUNK = 6
    MESSAGE_INDEX = 7
    CHUNK_INDEX = 8
    ATTACHMENT = 9
    ATTACHMENT_INDEX = 10
    STATISTICS = 11
    METADATA = 12
    METADATA_INDEX = 13
    SUMMARY_OFFSET = 14
    DATA_END = 15


#: Largest chunk we decompress (a bound on memory for a hostile file).
MAX_CHUNK_BYTES = 1 << 30
#: Chunks larger than this (uncompressed) are never held whole: their CRC is
#: checked and their records are parsed while decompressing piece by piece.
STREAM_CHUNK_BYTES = 64 << 20
_STREAM_PIECE = 1 << 20
#: Bytes of neighbouring chunks read with one file read (:meth:`McapFile.read_chunks`), and the
#: most bytes between two chunks (their message indexes) read over rather than seeked past.
READ_BYTES = 1 << 20
_READ_GAP = 64 << 10
#: Records a chunk may hold (MCAP spec, Chunk: Schema, Channel, Message).
CHUNK_OPS = (Op.SCHEMA, Op.CHANNEL, Op.MESSAGE)
#: Bytes of a Footer record (opcode, length, summary start, summary offset start, CRC).
FOOTER_LEN = 9 + 20
#: Bytes of a Message record before its payload (opcode, length, channel, sequence, times).
MESSAGE_HEAD_LEN = 31

_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_MSG_HDR = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, CRC, compression length
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")  # start, end, chunk offset, chunk length, map length


class McapError(BadInput):
    """A damaged or malformed MCAP file (message names file and byte offset)."""

    def __init__(self, path: str, offset: int, what: str):
        super().__init__(f"{path}: byte {offset}: {what}")
        self.path = path
        self.offset = offset
        self.what = what


# ---------------------------------------------------------------------------
# Field encoding (writers) and the bounds-checked field reader (parsers)
# ---------------------------------------------------------------------------

def pack_string(v: str) -> bytes:
    """An MCAP string: u32 byte length, then the UTF-8 bytes."""
    b = v.encode("utf-8")
    return _U32.pack(len(b)) + b


def pack_map(d: Mapping[str, str]) -> bytes:
    """An MCAP ``Map<string, string>``: u32 byte length, then key/value strings."""
    body = b"".join(pack_string(str(k)) + pack_string(str(v)) for k, v in d.items())
    return _U32.pack(len(body)) + body


def record(op: int, body: bytes) -> bytes:
    """A whole record: opcode, u64 length, body."""
    return _REC.pack(op, len(body)) + body


class Fields:
    """Bounds-checked little-endian field reader over a record body.

    ``d`` is the buffer, ``o`` the read position, ``end`` the end of the
    record inside ``d``, ``base`` the file offset of ``d[0]`` (for messages).
    """

    __slots__ = ("d", "o", "end", "base", "path")

    def __init__(self, d, o: int, end: int, base: int, path: str):
        self.d, self.o, self.end, self.base, self.path = d, o, end, base, path

    def left(self) -> int:
        """Bytes of the record not read yet."""
        return self.end - self.o

    def _need(self, n: int, what: str) -> None:
        if n < 0 or self.o + n > self.end:
            raise McapError(self.path, self.base + self.o,
                            f"{what} needs {n} bytes but the record has {self.end - self.o} left")

    def _num(self, st: struct.Struct, what: str) -> int:
        self._need(st.size, what)
        v = st.unpack_from(self.d, self.o)[0]
        self.o += st.size
        return v

    def u8(self) -> int:
        return self._num(_U8, "u8")

    def u16(self) -> int:
        return self._num(_U16, "u16")

    def u32(self) -> int:
        return self._num(_U32, "u32")

    def u64(self) -> int:
        return self._num(_U64, "u64")

    def raw(self, n: int, what: str = "bytes"):
        self._need(n, what)
        v = self.d[self.o:self.o + n]
        self.o += n
        return v

    def string(self) -> str:
        n = self.u32()
        return bytes(self.raw(n, "string")).decode("utf-8", "replace")

    def smap(self) -> dict:
        n = self.u32()
        self._need(n, "map")
        end = self.o + n
        out = {}
        while self.o < end:
            k = self.string()
            out[k] = self.string()
        return out

    def pairs(self, key, value) -> list[tuple[int, int]]:
        """A u32-byte-length-prefixed map of fixed-size pairs (``key``/``value``: reader methods)."""
        n = self.u32()
        self._need(n, "map")
        end = self.o + n
        out = []
        while self.o < end:
            out.append((key(self), value(self)))
        return out


# ---------------------------------------------------------------------------
# Records: each writer beside its parser
# ---------------------------------------------------------------------------

@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict


@dataclass
class ChunkInfo:
    offset: int
    length: int
    start_time: int
    end_time: int
    channels: tuple = ()       # channel ids with a message index (empty: unknown)
    uncompressed_size: int = 0


def header_record(profile: str, library: str) -> bytes:
    return record(Op.HEADER, pack_string(profile) + pack_string(library))


def parse_header(b: Fields) -> tuple[str, str]:
    """``(profile, library)``."""
    return b.string(), b.string()


def schema_record(sid: int, name: str, encoding: str, data: bytes) -> bytes:
    return record(Op.SCHEMA, _U16.pack(sid) + pack_string(name) + pack_string(encoding)
                  + _U32.pack(len(data)) + bytes(data))


def parse_schema(b: Fields) -> Schema:
    sid = b.u16()
    name, enc = b.string(), b.string()
    n = b.u32()
    return Schema(sid, name, enc, bytes(b.raw(n, "schema data")))


def channel_record(cid: int, sid: int, topic: str, encoding: str, metadata: Mapping[str, str]) -> bytes:
    return record(Op.CHANNEL, struct.pack("<HH", cid, sid) + pack_string(topic)
                  + pack_string(encoding) + pack_map(metadata))


def parse_channel(b: Fields) -> Channel:
    cid, sid = b.u16(), b.u16()
    topic, enc = b.string(), b.string()
    return Channel(cid, sid, topic, enc, b.smap())


def message_head(cid: int, sequence: int, log_time: int, publish_time: int, size: int) -> bytes:
    """The first :data:`MESSAGE_HEAD_LEN` bytes of a Message record with a ``size``-byte payload."""
    return _MSG_HDR.pack(Op.MESSAGE, 22 + size, cid, sequence, log_time, publish_time)


def parse_message(b: Fields):
    """``(channel_id, sequence, log_time, publish_time, data)`` of a Message body."""
    if b.end - b.o < 22:
        raise McapError(b.path, b.base + b.o, "message record shorter than 22 bytes")
    cid, seq, lt, pt = _MSG.unpack_from(b.d, b.o)
    return cid, seq, lt, pt, b.d[b.o + 22:b.end]


def chunk_head(start: int, end: int, usize: int, ucrc: int, compression: str, csize: int) -> bytes:
    """Opcode, length and the fields of a Chunk record before its ``csize`` payload bytes."""
    head = struct.pack("<QQQI", start, end, usize, ucrc) + pack_string(compression) + _U64.pack(csize)
    return _REC.pack(Op.CHUNK, len(head) + csize) + head


def parse_chunk_head(b: Fields) -> tuple[int, int, int, int, str, int]:
    """``(start, end, uncompressed_size, uncompressed_crc, compression, payload_size)``."""
    o = b.o
    if b.end - o >= 32:   # the fixed fields and the compression's length in one unpack
        t0, t1, usize, ucrc, n = _CHUNK_HEAD.unpack_from(b.d, o)
        if n <= 16 and o + 40 + n <= b.end:
            b.o = o + 40 + n
            comp = bytes(b.d[o + 32:o + 32 + n]).decode("utf-8", "replace")
            return t0, t1, usize, ucrc, comp, _U64.unpack_from(b.d, o + 32 + n)[0]
    t0, t1, usize, ucrc = b.u64(), b.u64(), b.u64(), b.u32()
    return t0, t1, usize, ucrc, b.string(), b.u64()


def message_index_record(cid: int, entries: bytes) -> bytes:
    """``entries``: little-endian u64 ``(log_time, offset)`` pairs."""
    return record(Op.MESSAGE_INDEX, struct.pack("<HI", cid, len(entries)) + entries)


def parse_message_index_head(b: Fields) -> tuple[int, int]:
    """``(channel_id, entry bytes)``; the 16-byte entries follow."""
    return b.u16(), b.u32()


def chunk_index_record(start: int, end: int, offset: int, length: int, index_offsets: Mapping[int, int],
                       index_length: int, compression: str, csize: int, usize: int) -> bytes:
    omap = b"".join(struct.pack("<HQ", k, v) for k, v in index_offsets.items())
    return record(Op.CHUNK_INDEX, struct.pack("<QQQQ", start, end, offset, length) + _U32.pack(len(omap))
                  + omap + _U64.pack(index_length) + pack_string(compression)
                  + struct.pack("<QQ", csize, usize))


def parse_chunk_index(b: Fields) -> ChunkInfo:
    o, d = b.o, b.d
    if b.end - o >= 36:   # one unpack per field group; anything unusual goes the checked way below
        t0, t1, coff, clen, m = _CHUNK_INDEX_HEAD.unpack_from(d, o)
        p = o + 36 + m
        if m % 10 == 0 and p + 12 <= b.end:
            n = _U32.unpack_from(d, p + 8)[0]
            q = p + 12 + n
            if q + 16 <= b.end:
                ids = tuple(_U16.unpack_from(d, o + 36 + 10 * k)[0] for k in range(m // 10))
                b.o = q + 16
                return ChunkInfo(coff, clen, t0, t1, ids, _U64.unpack_from(d, q + 8)[0])
    t0, t1, coff, clen = b.u64(), b.u64(), b.u64(), b.u64()
    ids = [cid for cid, _ in b.pairs(Fields.u16, Fields.u64)]
    b.u64()
    b.string()
    b.u64()
    return ChunkInfo(coff, clen, t0, t1, tuple(ids), b.u64())


def attachment_record(name: str, data: bytes, media_type: str, log_time: int, create_time: int) -> bytes:
    body = struct.pack("<QQ", log_time, create_time) + pack_string(name) + pack_string(media_type) + \
        _U64.pack(len(data)) + data
    return record(Op.ATTACHMENT, body + _U32.pack(crc32(body)))


def parse_attachment(b: Fields) -> dict:
    """The fields before the CRC (``b`` is left at the CRC)."""
    log_time, create_time = b.u64(), b.u64()
    name, media_type = b.string(), b.string()
    n = b.u64()
    data = bytes(b.raw(n, "attachment data"))
    return {"name": name, "media_type": media_type, "log_time": log_time,
            "create_time": create_time, "data": data}


def attachment_index_record(offset: int, length: int, log_time: int, create_time: int, size: int,
                            name: str, media_type: str) -> bytes:
    return record(Op.ATTACHMENT_INDEX, struct.pack("<QQQQQ", offset, length, log_time, create_time, size)
                  + pack_string(name) + pack_string(media_type))


def parse_attachment_index(b: Fields) -> tuple[int, int]:
    """``(offset, length)`` of the attachment record."""
    return b.u64(), b.u64()


def metadata_record(name: str, data: Mapping[str, str]) -> bytes:
    return record(Op.METADATA, pack_string(name) + pack_map(data))


def parse_metadata(b: Fields) -> tuple[str, dict]:
    return b.string(), b.smap()


def metadata_index_record(offset: int, length: int, name: str) -> bytes:
    return record(Op.METADATA_INDEX, struct.pack("<QQ", offset, length) + pack_string(name))


def parse_metadata_index(b: Fields) -> tuple[int, int]:
    """``(offset, length)`` of the metadata record."""
    return b.u64(), b.u64()


def statistics_record(messages: int, schemas: int, channels: int, attachments: int, metadata: int,
                      chunks: int, start: int, end: int, channel_counts: Mapping[int, int]) -> bytes:
    cmap = b"".join(struct.pack("<HQ", k, v) for k, v in sorted(channel_counts.items()))
    return record(Op.STATISTICS, struct.pack("<QHIIIIQQ", messages, schemas, channels, attachments,
                                             metadata, chunks, start, end) + _U32.pack(len(cmap)) + cmap)


def parse_statistics(b: Fields) -> dict:
    mc, _sc, _cc, ac, mdc, chc, t0, t1 = (b.u64(), b.u16(), b.u32(), b.u32(),
                                         b.u32(), b.u32(), b.u64(), b.u64())
    counts = dict(b.pairs(Fields.u16, Fields.u64))
    return {"message_count": mc, "attachment_count": ac, "metadata_count": mdc,
            "chunk_count": chc, "start": t0, "end": t1, "channel_counts": counts}


def summary_offset_record(group_op: int, offset: int, length: int) -> bytes:
    return record(Op.SUMMARY_OFFSET, struct.pack("<BQQ", group_op, offset, length))


def data_end_record(crc: int) -> bytes:
    return record(Op.DATA_END, _U32.pack(crc))


def footer_head(summary_start: int, summary_offset_start: int) -> bytes:
    """A Footer record without its CRC (the CRC covers these bytes too)."""
    return _REC.pack(Op.FOOTER, 20) + struct.pack("<QQ", summary_start, summary_offset_start)


def parse_footer(raw: bytes) -> tuple[int, int, int, int, int]:
    """``(opcode, length, summary_start, summary_offset_start, crc)`` of FOOTER_LEN bytes."""
    op, length = _REC.unpack_from(raw)
    return (op, length, *struct.unpack_from("<QQI", raw, 9))


@dataclass
class Summary:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    chunks: list = field(default_factory=list)
    attachments: list = field(default_factory=list)   # (offset, length)
    metadata: list = field(default_factory=list)      # (offset, length)
    statistics: dict | None = None


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------

#: Default chunk target (uncompressed bytes).
DEFAULT_CHUNK_BYTES = 4 << 20

#: Chunk compressions written (MCAP spec, Chunk: "zstd", "lz4" — the LZ4 frame
#: format — or "" for none); all readers of the spec decode the three.
CHUNK_COMPRESSIONS = ("zstd", "lz4", "")


def compress_chunk(data, compression: str, level: int = 0, zstd=None) -> bytes:
    """A chunk's records compressed as the Chunk ``compression`` field says.
    ``level``: zstd level, or lz4's (0: the fast default, negative: faster);
    ``zstd``: a reusable :class:`zstandard.ZstdCompressor`."""
    if compression == "zstd":
        zstd = zstd or zstandard.ZstdCompressor(level=level, write_content_size=True)
        return zstd.compress(data)
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.compress(data, compression_level=level, store_size=True)
    if compression == "":
        return data
    raise ValueError(f"unknown chunk compression {compression!r}")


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

    def __init__(self, path, *, profile: str = "", library: str = "",
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, compression: str = "zstd",
                 level: int = 3):
        self.path = str(path)
        with writing(self.path):
            self._f = open(self.path, "wb", buffering=1 << 20)
        #: the OSError that stopped the writer (disk full, I/O error), if any
        self.failed: OSError | None = None
        self._pos = 0
        self._crc = 0
        self.chunk_bytes = int(chunk_bytes)
        if compression not in CHUNK_COMPRESSIONS:
            raise ValueError(f"compression must be one of {CHUNK_COMPRESSIONS}")
        self.compression = compression
        self.level = int(level)
        if compression == "zstd":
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
        self._emit(header_record(profile, library))

    # -- low level -------------------------------------------------------
    def _emit(self, b) -> None:
        self._io(self._f.write, b)
        self._crc = crc32(b, self._crc)
        self._pos += len(b)

    def _io(self, fn, *args):
        """One file operation; a failure (disk full, I/O error) closes the file, keeping
        the bytes already on disk, and raises :class:`DeviceError` naming the file."""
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
        rec = schema_record(sid, name, encoding, data)
        self._schema_recs.append(rec)
        self._emit(rec)
        return sid

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = "cdr",
                    metadata: Mapping[str, str] | None = None, channel_id: int | None = None) -> int:
        cid = channel_id if channel_id is not None else len(self.channels) + 1
        if cid in self.channels or not 0 <= cid < 1 << 16:
            raise ValueError(f"channel id {cid} is taken or out of range")
        md = {str(k): str(v) for k, v in (metadata or {}).items()}
        self.channels[cid] = (schema_id, topic, message_encoding, md)
        rec = channel_record(cid, schema_id, topic, message_encoding, md)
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
        hdr = message_head(channel_id, seqno, log_time, publish_time if publish_time > 0 else log_time, n)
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
        cids = np.asarray(channel_ids).astype(np.uint16)
        order = np.argsort(cids, kind="stable")   # radix sort: each channel's entries, in record order
        counts = np.bincount(cids)
        ids = np.flatnonzero(counts)
        counts = counts[ids]
        pairs = np.empty((k, 2), np.uint64)
        pairs[:, 0] = log_times[order]
        pairs[:, 1] = np.asarray(offsets, np.int64)[order] + base
        start = 0
        for cid, cnt in zip(ids.tolist(), counts.tolist()):
            self._cbulk.setdefault(cid, []).append(pairs[start:start + cnt])
            self._counts[cid] += cnt
            start += cnt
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
        ucrc = crc32(data)
        comp = compress_chunk(data, self.compression, self.level, getattr(self, "_zstd", None))
        chunk_start = self._pos
        head = chunk_head(self._cstart, self._cend, len(data), ucrc, self.compression, len(comp))
        self._emit(head)
        self._emit(comp)
        chunk_len = len(head) + len(comp)
        idx_start = self._pos
        offsets = {}
        recs = []
        pos = idx_start
        for cid in list(self._cindex) + [c for c in self._cbulk if c not in self._cindex]:
            entries = self._cindex.get(cid, [])
            entries.sort()
            arr = np.asarray(entries, dtype="<u8").reshape(-1, 2)
            if cid in self._cbulk and not entries and len(self._cbulk[cid]) == 1:
                arr = self._cbulk[cid][0]   # one call's records, in log-time order: sorted already
            elif cid in self._cbulk:
                arr = np.concatenate([arr] + self._cbulk[cid])
                if not _sorted_pairs(arr):
                    arr = arr[np.lexsort((arr[:, 1], arr[:, 0]))]
            arr = arr.astype("<u8").tobytes()
            rec = message_index_record(cid, arr)
            offsets[cid] = pos
            pos += len(rec)
            recs.append(rec)
        idx = b"".join(recs)
        self._emit(idx)
        self._chunk_index.append(chunk_index_record(self._cstart, self._cend, chunk_start, chunk_len, offsets,
                                                    len(idx), self.compression, len(comp), len(data)))
        self.chunk_count += 1
        self._reset_chunk()
        self._io(self._f.flush)

    # -- metadata / attachments -------------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        off = self._pos
        rec = metadata_record(name, data)
        self._emit(rec)
        self._meta_index.append(metadata_index_record(off, len(rec), name))

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time: int = 0, create_time: int = 0) -> None:
        data = bytes(data)
        off = self._pos
        rec = attachment_record(name, data, media_type, log_time, create_time)
        self._emit(rec)
        self._attach_index.append(attachment_index_record(off, len(rec), log_time, create_time, len(data),
                                                          name, media_type))

    # -- end -------------------------------------------------------------
    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary, the footer; close the file."""
        if self.closed:
            if self.failed is not None:
                raise disk_error(self.path, self.failed)
            return
        self.flush_chunk()
        self._emit(data_end_record(self._crc))
        summary_start = self._pos
        stats = statistics_record(self.message_count, len(self.schemas), len(self.channels),
                                  len(self._attach_index), len(self._meta_index), self.chunk_count,
                                  self._t_min or 0, self._t_max, self._counts)
        groups = [(Op.SCHEMA, self._schema_recs), (Op.CHANNEL, self._channel_recs),
                  (Op.STATISTICS, [stats]), (Op.CHUNK_INDEX, self._chunk_index),
                  (Op.ATTACHMENT_INDEX, self._attach_index), (Op.METADATA_INDEX, self._meta_index)]
        summary = []
        offsets = []
        pos = summary_start
        for op, recs in groups:
            if not recs:
                continue
            blob = b"".join(recs)
            offsets.append(summary_offset_record(op, pos, len(blob)))
            summary.append(blob)
            pos += len(blob)
        summary_offset_start = pos
        body = b"".join(summary) + b"".join(offsets)
        foot = footer_head(summary_start, summary_offset_start)
        crc = crc32(foot, crc32(body))
        self._io(self._f.write, body)
        self._io(self._f.write, foot + _U32.pack(crc) + MAGIC)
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



def _sorted_pairs(a: np.ndarray) -> bool:
    """True when the ``(log_time, offset)`` rows of ``a`` are in lexicographic order."""
    if a.shape[0] < 2:
        return True
    t, o = a[:, 0], a[:, 1]
    dt = t[1:] > t[:-1]
    return bool(np.all(dt | ((t[1:] == t[:-1]) & (o[1:] >= o[:-1]))))


# ---------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------

_VALID_OPS = set(Op)
#: Summaries parsed lately, with the exact bytes they were parsed from: a command that
#: opens one log several times (a first look, then the read) parses its chunk index once.
_SUMMARIES: list[tuple[tuple, bytes, Summary]] = []
_SUMMARIES_KEPT = 2


class McapFile:
    """An open MCAP file: header checked, footer/summary read when present."""

    def __init__(self, path, *, verify_crc: bool = True):
        self.path = str(path)
        self.verify_crc = verify_crc
        input_file(self.path, "log")   # a FIFO or device would block or never end
        try:
            self.size = os.path.getsize(self.path)
            self.f = open(self.path, "rb")
        except OSError as e:
            raise BadInput(f"{self.path}: cannot open: {e.strerror}") from None
        if self.size == 0:
            self.close()
            raise BadInput(f"{self.path}: empty file (0 bytes), not an MCAP log")
        head = self.f.read(8)
        if head != MAGIC:
            self.close()
            raise BadInput(f"{self.path}: byte 0: not an MCAP file (bad magic)")
        try:
            op, length = self._record_head(8, "header")
            if op != Op.HEADER:
                raise McapError(self.path, 8, f"expected a Header record (opcode 0x01), found 0x{op:02x}")
            self.profile, self.library = parse_header(self.body(8, length))
        except BaseException:
            self.close()   # the caller gets the error, not an open handle
            raise
        self.data_start = 8 + 9 + length
        self.summary: Summary | None = None
        self.not_finalized_reason = ""
        try:
            self.summary = self._read_summary()
        except McapError as e:
            self.not_finalized_reason = e.what
        self.finalized = self.summary is not None

    def close(self) -> None:
        f = getattr(self, "f", None)
        if f is not None:
            f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- records ---------------------------------------------------------
    def _record_head(self, offset: int, what: str = "record") -> tuple[int, int]:
        """Opcode and length at ``offset``; the whole record must fit in the file."""
        left = self.size - offset
        if left < 9:
            raise McapError(self.path, offset, f"truncated {what}: 9 header bytes needed, {left} in the file")
        self.f.seek(offset)
        op, length = _REC.unpack(self.f.read(9))
        if length > left - 9:
            raise McapError(self.path, offset,
                            f"{what} (opcode 0x{op:02x}) claims {length} bytes but only "
                            f"{left - 9} remain in the file")
        return op, length

    def body(self, offset: int, length: int) -> Fields:
        """The body of the ``length``-byte record at ``offset``, read into memory."""
        self.f.seek(offset + 9)
        data = self.f.read(length)
        return Fields(data, 0, len(data), offset + 9, self.path)

    def record(self, offset: int, expect: int | None = None, length: int | None = None):
        op, n = self._record_head(offset)
        if expect is not None and op != expect:
            raise McapError(self.path, offset, f"expected opcode 0x{expect:02x}, found 0x{op:02x}")
        if length is not None and 9 + n != length:
            raise McapError(self.path, offset, f"record claims {9 + n} bytes, the index says {length}")
        return op, self.body(offset, n)

    def scan(self, start: int | None = None):
        """Yield ``(offset, opcode, length)`` of top-level data-section records.

        Stops at DataEnd or at the footer. A record that does not fit in the
        file (a truncated tail, a killed writer) ends the scan and sets
        ``self.truncated_at``; an invalid opcode raises :class:`McapError`.
        """
        self.truncated_at = None
        off = self.data_start if start is None else start
        end = self.size
        while off < end:
            left = end - off
            if left < 9:
                if not (left == 8 and self.magic_at(off)):
                    self.truncated_at = off
                return
            self.f.seek(off)
            op, length = _REC.unpack(self.f.read(9))
            if op not in _VALID_OPS and op < 0x80:
                raise McapError(self.path, off, f"invalid record opcode 0x{op:02x} (damaged file)")
            if length > left - 9:
                self.truncated_at = off
                return
            yield off, op, length
            if op in (Op.DATA_END, Op.FOOTER):
                return
            off += 9 + length

    def magic_at(self, off: int) -> bool:
        """True when the 8 bytes at ``off`` are the MCAP magic."""
        self.f.seek(off)
        return self.f.read(8) == MAGIC

    # -- summary -----------------------------------------------------------
    def _read_summary(self) -> Summary | None:
        if self.size < self.data_start + FOOTER_LEN + 8:
            raise McapError(self.path, self.size, "no footer (file ends early)")
        if not self.magic_at(self.size - 8):
            raise McapError(self.path, self.size - 8, "no trailing magic (writer did not finish)")
        foff = self.size - 8 - FOOTER_LEN
        self.f.seek(foff)
        raw = self.f.read(FOOTER_LEN)
        op, length, s_start, so_start, crc = parse_footer(raw)
        if op != Op.FOOTER or length != 20:
            raise McapError(self.path, foff, "no footer record before the trailing magic")
        if s_start == 0:
            return Summary()
        if not self.data_start <= s_start <= foff or (so_start and not s_start <= so_start <= foff):
            raise McapError(self.path, foff, f"footer points outside the file (summary at {s_start})")
        self.f.seek(s_start)
        body = self.f.read(foff - s_start)
        if crc and crc32(raw[:25], crc32(body)) != crc:
            raise McapError(self.path, s_start, "summary CRC mismatch")
        key = (self.size, self.data_start, s_start, raw)
        for k, b, known in _SUMMARIES:
            if k == key and b == body:   # the same summary bytes of a file of the same size
                return known
        s = self._parse_summary(body, s_start)
        _SUMMARIES.insert(0, (key, body, s))
        del _SUMMARIES[_SUMMARIES_KEPT:]
        return s

    def _parse_summary(self, body: bytes, s_start: int) -> Summary:
        s = Summary()
        o = 0
        while o < len(body):
            if len(body) - o < 9:
                raise McapError(self.path, s_start + o, "truncated summary record")
            op, n = _REC.unpack_from(body, o)
            if n > len(body) - o - 9:
                raise McapError(self.path, s_start + o, f"summary record claims {n} bytes")
            b = Fields(body, o + 9, o + 9 + n, s_start, self.path)
            if op == Op.SCHEMA:
                sc = parse_schema(b)
                s.schemas[sc.id] = sc
            elif op == Op.CHANNEL:
                ch = parse_channel(b)
                s.channels[ch.id] = ch
            elif op == Op.CHUNK_INDEX:
                ci = parse_chunk_index(b)
                if ci.offset + ci.length > self.size:
                    raise McapError(self.path, s_start + o,
                                    f"chunk index points past the end ({ci.offset}+{ci.length})")
                s.chunks.append(ci)
            elif op == Op.ATTACHMENT_INDEX:
                s.attachments.append(parse_attachment_index(b))
            elif op == Op.METADATA_INDEX:
                s.metadata.append(parse_metadata_index(b))
            elif op == Op.STATISTICS:
                s.statistics = parse_statistics(b)
            o += 9 + n
        return s

    # -- chunks ------------------------------------------------------------
    def chunk_data(self, offset: int, length: int | None = None) -> tuple[bytes, int, int]:
        """Decompressed records of the chunk at ``offset`` (CRC checked)."""
        _, b = self.record(offset, Op.CHUNK, length)
        return self.decode_chunk(b, offset)

    def _chunk_head(self, b: Fields, offset: int, trust_size: bool = True):
        """Chunk header fields and payload. ``trust_size=False`` (recovery) takes the
        payload to the end of the record and the uncompressed size from the zstd frame
        when it has one: the size fields are outside the CRC, and a damaged one must
        not lose data the CRC vouches for."""
        t0, t1, usize, ucrc, comp, n = parse_chunk_head(b)
        if not trust_size and b.end - b.o <= STREAM_CHUNK_BYTES:
            n = b.end - b.o         # the record's own length bounds the payload
        payload = b.raw(n, "chunk records")
        if not trust_size and comp == "zstd":
            try:
                size = zstandard.frame_content_size(payload)
            except zstandard.ZstdError:
                size = -1
            if size >= 0:
                usize = size
        if usize > MAX_CHUNK_BYTES:
            raise McapError(self.path, offset, f"chunk claims {usize} uncompressed bytes (limit {MAX_CHUNK_BYTES})")
        return t0, t1, usize, ucrc, comp, payload

    def _zstd_pieces(self, payload, usize: int, offset: int):
        """Decompressed pieces of a zstd chunk payload, at most ``usize`` bytes in all."""
        try:
            size = zstandard.frame_content_size(payload)
            if size not in (-1, usize):
                raise McapError(self.path, offset, f"zstd frame size {size} != chunk size {usize}")
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(payload)) as r:
                got = 0
                while True:
                    piece = r.read(_STREAM_PIECE)
                    if not piece:
                        break
                    got += len(piece)
                    if got > usize:
                        raise McapError(self.path, offset, f"chunk decompresses past its {usize} bytes")
                    yield piece
        except zstandard.ZstdError as e:
            raise McapError(self.path, offset, f"chunk does not decompress (zstd: {e})") from None

    def verify_chunk(self, b: Fields, offset: int, trust_size: bool = True):
        """Check a chunk (size and CRC); its decompressed bytes when small, else None
        (a large chunk is checked piece by piece and never held whole)."""
        start = b.o
        t0, t1, usize, ucrc, comp, payload = self._chunk_head(b, offset, trust_size)
        if usize <= STREAM_CHUNK_BYTES or comp != "zstd":
            b.o = start
            return self.decode_chunk(b, offset, trust_size)[0]
        crc = got = 0
        for piece in self._zstd_pieces(payload, usize, offset):
            crc = crc32(piece, crc)
            got += len(piece)
        if got != usize:
            raise McapError(self.path, offset, f"chunk decompresses to {got} bytes, header says {usize}")
        if self.verify_crc and ucrc and crc != ucrc:
            raise McapError(self.path, offset, "chunk CRC mismatch (damaged chunk)")
        return None

    def iter_chunk(self, b: Fields, offset: int, data=None, trust_size: bool = True):
        """``(opcode, Fields)`` of the records of a chunk, CRC checked first; memory stays
        bounded by :data:`STREAM_CHUNK_BYTES` plus one record whatever the chunk size.
        ``data``: what :meth:`verify_chunk` returned, if it was called already."""
        start = b.o
        if data is None:
            data = self.verify_chunk(b, offset, trust_size)
            b.o = start
        if data is not None:
            yield from self.chunk_records(data, offset)
            return
        *_, usize, _ucrc, _comp, payload = self._chunk_head(b, offset, trust_size)
        buf = bytearray()
        pos = 0                      # offset of buf[0] in the chunk's records
        pieces = self._zstd_pieces(payload, usize, offset)
        for piece in pieces:
            buf += piece
            while len(buf) >= 9:
                op, n = _REC.unpack_from(buf, 0)
                self._check_chunk_record(op, n, usize - pos, pos, offset)
                if len(buf) < 9 + n:
                    break
                body = bytes(buf[9:9 + n])
                del buf[:9 + n]
                pos += 9 + n
                yield op, Fields(body, 0, n, 0, self.path)
        if buf:
            raise McapError(self.path, offset, f"chunk record at +{pos} truncated")

    def _check_chunk_record(self, op: int, n: int, left: int, at: int, offset: int) -> None:
        if op not in CHUNK_OPS:
            raise McapError(self.path, offset, f"chunk record at +{at}: opcode 0x{op:02x} is not "
                            "a schema, channel or message (damaged chunk)")
        if n > left - 9:
            raise McapError(self.path, offset, f"chunk record at +{at} claims {n} bytes")

    def chunk_at(self, offset: int, length: int | None = None):
        """The records of the chunk record at ``offset`` (see :meth:`iter_chunk`)."""
        _, b = self.record(offset, Op.CHUNK, length)
        return self.iter_chunk(b, offset)

    def decode_chunk(self, b: Fields, offset: int, trust_size: bool = True) -> tuple[bytes, int, int]:
        t0, t1, usize, ucrc, comp, payload = self._chunk_head(b, offset, trust_size)
        if comp == "zstd":
            try:
                size = zstandard.frame_content_size(payload)
                if size not in (-1, usize):
                    raise McapError(self.path, offset, f"zstd frame size {size} != chunk size {usize}")
                if trust_size or size == -1:
                    data = self._zstd().decompress(payload, max_output_size=usize)
                else:   # the payload must be exactly one frame: no bytes of the next record
                    dobj = zstandard.ZstdDecompressor().decompressobj()
                    data = dobj.decompress(payload)
                    if dobj.unused_data or not dobj.eof:
                        raise McapError(self.path, offset, "chunk payload is not exactly one zstd frame")
            except zstandard.ZstdError as e:
                raise McapError(self.path, offset, f"chunk does not decompress (zstd: {e})") from None
        elif comp == "lz4":
            import lz4.frame
            try:
                data = lz4.frame.decompress(payload)
            except RuntimeError as e:
                raise McapError(self.path, offset, f"chunk does not decompress (lz4: {e})") from None
        elif comp == "":
            data = bytes(payload)
        else:
            raise McapError(self.path, offset, f"unknown chunk compression {comp!r}")
        if trust_size and len(data) != usize:
            raise McapError(self.path, offset, f"chunk decompresses to {len(data)} bytes, header says {usize}")
        if self.verify_crc and ucrc and crc32(data) != ucrc:
            raise McapError(self.path, offset, "chunk CRC mismatch (damaged chunk)")
        return data, t0, t1

    def _zstd(self) -> "zstandard.ZstdDecompressor":
        """One decompressor for the file's chunks (making one costs more than a small chunk)."""
        d = getattr(self, "_dctx", None)
        if d is None:
            d = self._dctx = zstandard.ZstdDecompressor()
        return d

    def read_chunks(self, chunks, read_bytes: int = READ_BYTES):
        """``(chunk, data)`` for each :class:`ChunkInfo` of ``chunks``, in the order given:
        ``data`` is the chunk's decompressed records, CRC checked (as :meth:`chunk_data`), or
        None for a chunk larger than :data:`STREAM_CHUNK_BYTES` (read that one with
        :meth:`chunk_at`, which never holds it whole). Chunks that follow each other in the
        file are read with one file read of up to ``read_bytes``, the message indexes between
        them included, so a log of many small chunks costs few system calls."""
        i, k = 0, len(chunks)
        while i < k:
            first = chunks[i]
            if first.uncompressed_size > STREAM_CHUNK_BYTES:
                yield first, None
                i += 1
                continue
            end = first.offset + first.length
            j = i + 1
            while j < k:
                c = chunks[j]
                if c.offset < end or c.offset - end > _READ_GAP or c.uncompressed_size > STREAM_CHUNK_BYTES \
                        or c.offset + c.length - first.offset > read_bytes:
                    break
                end = c.offset + c.length
                j += 1
            self.f.seek(first.offset)
            buf = memoryview(self.f.read(end - first.offset))
            if len(buf) != end - first.offset:
                raise McapError(self.path, first.offset + len(buf), "file ends inside a chunk")
            for c in chunks[i:j]:
                at = c.offset - first.offset
                op, n = _REC.unpack_from(buf, at)
                if op != Op.CHUNK:
                    raise McapError(self.path, c.offset, f"expected opcode 0x{Op.CHUNK:02x}, found 0x{op:02x}")
                if 9 + n != c.length:
                    raise McapError(self.path, c.offset, f"record claims {9 + n} bytes, the index says {c.length}")
                yield c, self.decode_chunk(Fields(buf, at + 9, at + 9 + n, first.offset, self.path), c.offset)[0]
            i = j

    def chunk_messages(self, data, offset: int, other=None):
        """``(channel_id, sequence, log_time, publish_time, payload)`` of each Message record in
        decompressed chunk ``data`` (``payload``: a memoryview into it); ``other(op, Fields)``
        is called for its Schema and Channel records (skipped when None)."""
        mv = memoryview(data)
        for cid, seq, lt, pt, start, end in self.message_spans(data, offset, other):
            yield cid, seq, lt, pt, mv[start:end]

    def messages_of(self, chunk: ChunkInfo, data):
        """``(channel_id, sequence, log_time, publish_time, payload)`` of each Message record
        of the indexed ``chunk``, given ``data`` as :meth:`read_chunks` yields it: from the
        decompressed records in memory, or, when ``data`` is None (a chunk too large to
        hold), parsed as the chunk streams out of :meth:`chunk_at`."""
        if data is not None:
            return self.chunk_messages(data, chunk.offset)
        return (parse_message(b) for op, b in self.chunk_at(chunk.offset, chunk.length) if op == Op.MESSAGE)

    def message_spans(self, data, offset: int, other=None, base: int = 0):
        """As :meth:`chunk_messages`, with the payload as its ``(start, end)`` in ``data``;
        the chunk's records start at ``data[base]``."""
        o = base
        end = len(data)
        rec, msg = _REC.unpack_from, _MSG.unpack_from
        while o < end:
            if end - o < 9:
                raise McapError(self.path, offset, f"chunk record at +{o - base} truncated")
            op, n = rec(data, o)
            if op == Op.MESSAGE and 22 <= n <= end - o - 9:
                yield (*msg(data, o + 9), o + 31, o + 9 + n)
            else:
                self._check_chunk_record(op, n, end - o, o - base, offset)
                if op == Op.MESSAGE:
                    raise McapError(self.path, offset,
                                    f"chunk record at +{o - base}: message record shorter than 22 bytes")
                if other is not None:
                    other(op, Fields(memoryview(data), o + 9, o + 9 + n, 0, self.path))
            o += 9 + n

    def chunk_records(self, data: bytes, offset: int):
        """Yield ``(opcode, Fields)`` for the records inside decompressed chunk data."""
        o = 0
        end = len(data)
        mv = memoryview(data)
        while o < end:
            if end - o < 9:
                raise McapError(self.path, offset, f"chunk record at +{o} truncated")
            op, n = _REC.unpack_from(data, o)
            self._check_chunk_record(op, n, end - o, o, offset)
            yield op, Fields(mv, o + 9, o + 9 + n, 0, self.path)
            o += 9 + n

    # -- metadata and attachments -------------------------------------------
    def _indexed_records(self, op: int, index: list, parse) -> list:
        """``parse`` of every ``op`` record: through the summary's index when the file
        has one, else by a scan of the data section."""
        if self.summary is not None and (index or self.summary.statistics):
            return [parse(self.record(o, op, n)[1]) for o, n in index]
        return [parse(self.body(off, n)) for off, op2, n in self.scan() if op2 == op]

    def metadata(self) -> list[tuple[str, dict]]:
        """Every Metadata record as ``(name, {key: value})``, in file order."""
        return self._indexed_records(Op.METADATA, self.summary.metadata if self.summary else [],
                                     parse_metadata)

    def attachments(self) -> list[dict]:
        """Every Attachment (see :func:`parse_attachment`), in file order."""
        return self._indexed_records(Op.ATTACHMENT, self.summary.attachments if self.summary else [],
                                     parse_attachment)



__all__ = ["MAGIC", "Op", "McapFileWriter", "McapFile", "McapError", "Fields", "Schema", "Channel",
           "ChunkInfo", "Summary", "record", "pack_string", "pack_map",
           "message_head", "parse_message", "parse_schema", "parse_channel", "parse_metadata",
           "parse_attachment", "parse_chunk_head", "parse_chunk_index", "parse_statistics",
           "MAX_CHUNK_BYTES", "STREAM_CHUNK_BYTES", "CHUNK_COMPRESSIONS", "compress_chunk", "crc32", "CHUNK_OPS", "FOOTER_LEN", "MESSAGE_HEAD_LEN"]
