"""Low-level MCAP reading shared by the reader, ``hil info`` and ``hil recover``.

Every length read from the file is checked against the bytes that remain
before anything is allocated, so a corrupt length field cannot make us read
gigabytes; every failure is a :class:`hil.errors.BadInput` whose message
names the file and the byte offset. Layouts: MCAP specification v0
(https://mcap.dev/spec), the same facts as in :mod:`hil.log`.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field

from hil.errors import BadInput
from hil.log import (MAGIC, OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_CHANNEL, OP_CHUNK,
                     OP_CHUNK_INDEX, OP_DATA_END, OP_FOOTER, OP_HEADER, OP_MESSAGE,
                     OP_METADATA, OP_METADATA_INDEX, OP_SCHEMA, OP_STATISTICS)

#: Largest chunk we decompress (a bound on memory for a hostile file).
MAX_CHUNK_BYTES = 1 << 30
#: Chunks larger than this (uncompressed) are never held whole: their CRC is
#: checked and their records are parsed while decompressing piece by piece.
STREAM_CHUNK_BYTES = 64 << 20
_STREAM_PIECE = 1 << 20
#: Records a chunk may hold (MCAP spec, Chunk: Schema, Channel, Message).
_CHUNK_OPS = (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE)
_FOOTER_LEN = 9 + 20
_VALID_OPS = set(range(1, 16))

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")


class McapError(BadInput):
    """A damaged or malformed MCAP file (message names file and byte offset)."""

    def __init__(self, path: str, offset: int, what: str):
        super().__init__(f"{path}: byte {offset}: {what}")
        self.path = path
        self.offset = offset
        self.what = what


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


@dataclass
class Summary:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    chunks: list = field(default_factory=list)
    attachments: list = field(default_factory=list)   # (offset, length)
    metadata: list = field(default_factory=list)      # (offset, length)
    statistics: dict | None = None


class _Buf:
    """Bounds-checked little-endian field reader over a bytes-like object."""

    __slots__ = ("d", "o", "end", "base", "path")

    def __init__(self, d, o: int, end: int, base: int, path: str):
        self.d, self.o, self.end, self.base, self.path = d, o, end, base, path

    def _need(self, n: int, what: str) -> None:
        if n < 0 or self.o + n > self.end:
            raise McapError(self.path, self.base + self.o,
                            f"{what} needs {n} bytes but the record has {self.end - self.o} left")

    def u8(self) -> int:
        self._need(1, "u8")
        v = self.d[self.o]
        self.o += 1
        return v

    def u16(self) -> int:
        self._need(2, "u16")
        v = _U16.unpack_from(self.d, self.o)[0]
        self.o += 2
        return v

    def u32(self) -> int:
        self._need(4, "u32")
        v = _U32.unpack_from(self.d, self.o)[0]
        self.o += 4
        return v

    def u64(self) -> int:
        self._need(8, "u64")
        v = _U64.unpack_from(self.d, self.o)[0]
        self.o += 8
        return v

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


def parse_schema(b: _Buf) -> Schema:
    sid = b.u16()
    name, enc = b.string(), b.string()
    n = b.u32()
    return Schema(sid, name, enc, bytes(b.raw(n, "schema data")))


def parse_channel(b: _Buf) -> Channel:
    cid, sid = b.u16(), b.u16()
    topic, enc = b.string(), b.string()
    return Channel(cid, sid, topic, enc, b.smap())


def parse_metadata(b: _Buf) -> tuple[str, dict]:
    return b.string(), b.smap()


def parse_attachment(b: _Buf) -> dict:
    log_time, create_time = b.u64(), b.u64()
    name, media_type = b.string(), b.string()
    n = b.u64()
    data = bytes(b.raw(n, "attachment data"))
    return {"name": name, "media_type": media_type, "log_time": log_time,
            "create_time": create_time, "data": data}


class McapFile:
    """An open MCAP file: header checked, footer/summary read when present."""

    def __init__(self, path, *, verify_crc: bool = True):
        self.path = str(path)
        self.verify_crc = verify_crc
        from hil.paths import input_file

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
        op, length = self._record_head(8, "header")
        if op != OP_HEADER:
            raise McapError(self.path, 8, f"expected a Header record (opcode 0x01), found 0x{op:02x}")
        b = self._body(8, length)
        self.profile, self.library = b.string(), b.string()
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

    def _body(self, offset: int, length: int) -> _Buf:
        self.f.seek(offset + 9)
        data = self.f.read(length)
        return _Buf(data, 0, len(data), offset + 9, self.path)

    def record(self, offset: int, expect: int | None = None, length: int | None = None):
        op, n = self._record_head(offset)
        if expect is not None and op != expect:
            raise McapError(self.path, offset, f"expected opcode 0x{expect:02x}, found 0x{op:02x}")
        if length is not None and 9 + n != length:
            raise McapError(self.path, offset, f"record claims {9 + n} bytes, the index says {length}")
        return op, self._body(offset, n)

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
                if not (left == 8 and self._magic_at(off)):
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
            if op in (OP_DATA_END, OP_FOOTER):
                return
            off += 9 + length

    def _magic_at(self, off: int) -> bool:
        self.f.seek(off)
        return self.f.read(8) == MAGIC

    # -- summary -----------------------------------------------------------
    def _read_summary(self) -> Summary | None:
        if self.size < self.data_start + _FOOTER_LEN + 8:
            raise McapError(self.path, self.size, "no footer (file ends early)")
        if not self._magic_at(self.size - 8):
            raise McapError(self.path, self.size - 8, "no trailing magic (writer did not finish)")
        foff = self.size - 8 - _FOOTER_LEN
        self.f.seek(foff)
        raw = self.f.read(_FOOTER_LEN)
        op, length = _REC.unpack_from(raw)
        if op != OP_FOOTER or length != 20:
            raise McapError(self.path, foff, "no footer record before the trailing magic")
        s_start, so_start, crc = struct.unpack_from("<QQI", raw, 9)
        if s_start == 0:
            return Summary()
        if not self.data_start <= s_start <= foff or (so_start and not s_start <= so_start <= foff):
            raise McapError(self.path, foff, f"footer points outside the file (summary at {s_start})")
        self.f.seek(s_start)
        body = self.f.read(foff - s_start)
        if crc and zlib.crc32(raw[:25], zlib.crc32(body)) != crc:
            raise McapError(self.path, s_start, "summary CRC mismatch")
        s = Summary()
        o = 0
        while o < len(body):
            if len(body) - o < 9:
                raise McapError(self.path, s_start + o, "truncated summary record")
            op, n = _REC.unpack_from(body, o)
            if n > len(body) - o - 9:
                raise McapError(self.path, s_start + o, f"summary record claims {n} bytes")
            b = _Buf(body, o + 9, o + 9 + n, s_start, self.path)
            if op == OP_SCHEMA:
                sc = parse_schema(b)
                s.schemas[sc.id] = sc
            elif op == OP_CHANNEL:
                ch = parse_channel(b)
                s.channels[ch.id] = ch
            elif op == OP_CHUNK_INDEX:
                t0, t1, coff, clen = b.u64(), b.u64(), b.u64(), b.u64()
                mlen = b.u32()
                ids = []
                mend = b.o + mlen
                while b.o < mend:
                    ids.append(b.u16())
                    b.u64()
                b.u64()
                b.string()
                b.u64()
                usize = b.u64()
                if coff + clen > self.size:
                    raise McapError(self.path, s_start + o, f"chunk index points past the end ({coff}+{clen})")
                s.chunks.append(ChunkInfo(coff, clen, t0, t1, tuple(ids), usize))
            elif op == OP_ATTACHMENT_INDEX:
                s.attachments.append((b.u64(), b.u64()))
            elif op == OP_METADATA_INDEX:
                s.metadata.append((b.u64(), b.u64()))
            elif op == OP_STATISTICS:
                mc, _sc, _cc, ac, mdc, chc, t0, t1 = (b.u64(), b.u16(), b.u32(), b.u32(),
                                                     b.u32(), b.u32(), b.u64(), b.u64())
                counts = {}
                n2 = b.u32()
                e2 = b.o + n2
                while b.o < e2:
                    counts[b.u16()] = b.u64()
                s.statistics = {"message_count": mc, "attachment_count": ac, "metadata_count": mdc,
                                "chunk_count": chc, "start": t0, "end": t1, "channel_counts": counts}
            o += 9 + n
        return s

    # -- chunks ------------------------------------------------------------
    def chunk_data(self, offset: int, length: int | None = None) -> tuple[bytes, int, int]:
        """Decompressed records of the chunk at ``offset`` (CRC checked)."""
        _, b = self.record(offset, OP_CHUNK, length)
        return self.decode_chunk(b, offset)

    def _chunk_head(self, b: _Buf, offset: int, trust_size: bool = True):
        """Chunk header fields and payload. ``trust_size=False`` (recovery) takes the
        payload to the end of the record and the uncompressed size from the zstd frame
        when it has one: the size fields are outside the CRC, and a damaged one must
        not lose data the CRC vouches for."""
        t0, t1, usize, ucrc = b.u64(), b.u64(), b.u64(), b.u32()
        comp = b.string()
        n = b.u64()
        if not trust_size and b.end - b.o <= STREAM_CHUNK_BYTES:
            n = b.end - b.o         # the record's own length bounds the payload
        payload = b.raw(n, "chunk records")
        if not trust_size and comp == "zstd":
            import zstandard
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
        import io

        import zstandard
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

    def verify_chunk(self, b: _Buf, offset: int, trust_size: bool = True):
        """Check a chunk (size and CRC); its decompressed bytes when small, else None
        (a large chunk is checked piece by piece and never held whole)."""
        start = b.o
        t0, t1, usize, ucrc, comp, payload = self._chunk_head(b, offset, trust_size)
        if usize <= STREAM_CHUNK_BYTES or comp != "zstd":
            b.o = start
            return self.decode_chunk(b, offset, trust_size)[0]
        crc = got = 0
        for piece in self._zstd_pieces(payload, usize, offset):
            crc = zlib.crc32(piece, crc)
            got += len(piece)
        if got != usize:
            raise McapError(self.path, offset, f"chunk decompresses to {got} bytes, header says {usize}")
        if self.verify_crc and ucrc and crc != ucrc:
            raise McapError(self.path, offset, "chunk CRC mismatch (damaged chunk)")
        return None

    def iter_chunk(self, b: _Buf, offset: int, data=None, trust_size: bool = True):
        """``(opcode, _Buf)`` of the records of a chunk, CRC checked first; memory stays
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
                yield op, _Buf(body, 0, n, 0, self.path)
        if buf:
            raise McapError(self.path, offset, f"chunk record at +{pos} truncated")

    def _check_chunk_record(self, op: int, n: int, left: int, at: int, offset: int) -> None:
        if op not in _CHUNK_OPS:
            raise McapError(self.path, offset, f"chunk record at +{at}: opcode 0x{op:02x} is not "
                            "a schema, channel or message (damaged chunk)")
        if n > left - 9:
            raise McapError(self.path, offset, f"chunk record at +{at} claims {n} bytes")

    def chunk_at(self, offset: int, length: int | None = None):
        """The records of the chunk record at ``offset`` (see :meth:`iter_chunk`)."""
        _, b = self.record(offset, OP_CHUNK, length)
        return self.iter_chunk(b, offset)

    def decode_chunk(self, b: _Buf, offset: int, trust_size: bool = True) -> tuple[bytes, int, int]:
        t0, t1, usize, ucrc, comp, payload = self._chunk_head(b, offset, trust_size)
        if comp == "zstd":
            import zstandard
            try:
                size = zstandard.frame_content_size(payload)
                if size not in (-1, usize):
                    raise McapError(self.path, offset, f"zstd frame size {size} != chunk size {usize}")
                if trust_size or size == -1:
                    data = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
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
        if self.verify_crc and ucrc and zlib.crc32(data) != ucrc:
            raise McapError(self.path, offset, "chunk CRC mismatch (damaged chunk)")
        return data, t0, t1

    def chunk_records(self, data: bytes, offset: int):
        """Yield ``(opcode, _Buf)`` for the records inside decompressed chunk data."""
        o = 0
        end = len(data)
        mv = memoryview(data)
        while o < end:
            if end - o < 9:
                raise McapError(self.path, offset, f"chunk record at +{o} truncated")
            op, n = _REC.unpack_from(data, o)
            self._check_chunk_record(op, n, end - o, o, offset)
            yield op, _Buf(mv, o + 9, o + 9 + n, 0, self.path)
            o += 9 + n

    # -- metadata and attachments -------------------------------------------
    def metadata(self) -> list[tuple[str, dict]]:
        if self.summary is not None and (self.summary.metadata or self.summary.statistics):
            return [parse_metadata(self.record(o, OP_METADATA, n)[1]) for o, n in self.summary.metadata]
        out = []
        for off, op, n in self.scan():
            if op == OP_METADATA:
                out.append(parse_metadata(self._body(off, n)))
        return out

    def attachments(self) -> list[dict]:
        if self.summary is not None and (self.summary.attachments or self.summary.statistics):
            return [parse_attachment(self.record(o, OP_ATTACHMENT, n)[1]) for o, n in self.summary.attachments]
        out = []
        for off, op, n in self.scan():
            if op == OP_ATTACHMENT:
                out.append(parse_attachment(self._body(off, n)))
        return out


def parse_message(b: _Buf):
    """``(channel_id, sequence, log_time, publish_time, data)`` of a Message body."""
    if b.end - b.o < 22:
        raise McapError(b.path, b.base + b.o, "message record shorter than 22 bytes")
    cid, seq, lt, pt = _MSG.unpack_from(b.d, b.o)
    return cid, seq, lt, pt, b.d[b.o + 22:b.end]


__all__ = ["McapFile", "McapError", "Schema", "Channel", "ChunkInfo", "Summary", "parse_message",
           "parse_schema", "parse_channel", "parse_metadata", "parse_attachment",
           "OP_CHUNK", "OP_MESSAGE", "OP_SCHEMA", "OP_CHANNEL", "OP_METADATA", "OP_ATTACHMENT",
           "OP_ATTACHMENT_INDEX", "OP_METADATA_INDEX", "OP_STATISTICS", "OP_CHUNK_INDEX"]
