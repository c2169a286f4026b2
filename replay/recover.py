"""Recovery of damaged or unfinished logs (``hil recover IN.mcap -o OUT.mcap``).

Handles a file without footer/summary (a killed writer), a truncated tail,
damaged chunks (bad CRC, bad zstd data), damaged record headers (a flipped
opcode, a corrupt length) and damaged definitions. The input is walked record
by record in file order (the stock seeking reader needs the footer; this does
not), and nothing in it is trusted without a check:

- a chunk is kept when it decompresses and its ``uncompressed_crc`` matches
  (MCAP spec, Chunk record); every message of such a chunk is kept;
- any record that does not validate (an opcode out of range, a length past
  the end, content that does not parse exactly, a chunk whose CRC fails)
  is not skipped by its own length, which may be the damaged field: the scan
  resynchronises on the next offset where a record validates by opcode,
  plausible length and content (a chunk's CRC, an attachment's CRC, the exact
  layout of a definition or message index);
- schemas and channels come from the summary section when its CRC verifies
  (else from each summary record that parses), so a damaged data-section
  copy loses nothing; the chunk index of a verified summary names every
  chunk, so one that the scan could not reach is still found.

The output is a finalized file with the same profile, schemas, channel ids,
metadata and attachments. :class:`RecoverStats` says exactly what was lost:
each dropped chunk (offset, length, time range, message count when a message
index tells it), each byte range not part of a kept record, and the messages
whose channel definition was lost.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import asdict, dataclass, field

import numpy as np

from hil.cdr import SAMPLE_BLOCK_TYPE, CdrError, SampleDecoder
from hil.errors import BadInput
from hil.mcap import (MAX_CHUNK_BYTES, Fields, McapError, McapFile, McapFileWriter, Op,
                      parse_attachment, parse_channel, parse_header, parse_message, parse_metadata,
                      parse_schema)
from hil.paths import check_output, input_file

_WINDOW = 8 << 20
#: Records the resync may land on: each has a check strong enough that a
#: random byte pattern (compressed data) does not pass it.
_RESYNC_OPS = np.array([Op.SCHEMA, Op.CHANNEL, Op.CHUNK, Op.MESSAGE_INDEX, Op.ATTACHMENT, Op.METADATA,
                        Op.DATA_END], np.uint8)
#: Summary-section records: valid framing is enough to step over them.
_INDEX_OPS = {Op.CHUNK_INDEX, Op.ATTACHMENT_INDEX, Op.METADATA_INDEX, Op.STATISTICS, Op.SUMMARY_OFFSET}
_ENCODINGS = ("ros2msg", "ros2idl", "protobuf", "jsonschema", "flatbuffer", "ros1msg", "omgidl", "")
_COMPRESSIONS = ("zstd", "lz4", "")
_FOOTER_BYTES = 9 + 20 + 8


@dataclass
class LostChunk:
    """A chunk that was not kept (its CRC failed, it does not decompress, or it is cut)."""

    offset: int
    length: int | None          # bytes of the record, when its header or an index tells
    start_time: int | None
    end_time: int | None
    messages: int | None        # from its message indexes, when they survived
    reason: str


@dataclass
class RecoverStats:
    """What :func:`recover` kept and lost."""

    input: str
    output: str
    input_finalized: bool
    messages_kept: int = 0
    samples_kept: int = 0
    chunks_kept: int = 0
    chunks_damaged: int = 0
    messages_lost: int = 0          # messages of lost chunks (counted from their message indexes)
    messages_no_channel: int = 0    # messages whose channel definition was lost
    bytes_skipped: int = 0          # bytes in lost ranges before the end of the data
    tail_bytes_lost: int = 0        # bytes after the last record that validates
    metadata_kept: int = 0
    attachments_kept: int = 0
    definitions_from_summary: int = 0   # schemas/channels taken from the summary section
    lost_chunks: list = field(default_factory=list)      # [LostChunk as dict]
    lost_ranges: list = field(default_factory=list)      # [[start, end)] byte ranges of the input

    def line(self) -> str:
        lost = []
        if self.chunks_damaged:
            known = [c["messages"] for c in self.lost_chunks if c["messages"] is not None]
            unknown = len(self.lost_chunks) - len(known)
            msgs = f"{sum(known)} messages" + (f", {unknown} chunk(s) with no index" if unknown else "")
            lost.append(f"{self.chunks_damaged} chunk(s) ({msgs}) at byte "
                        + ", ".join(str(c["offset"]) for c in self.lost_chunks[:5])
                        + (" …" if len(self.lost_chunks) > 5 else ""))
        if self.messages_no_channel:
            lost.append(f"{self.messages_no_channel} messages without channel")
        if self.bytes_skipped:
            lost.append(f"{self.bytes_skipped} unreadable bytes in {len(self.lost_ranges)} range(s)")
        if self.tail_bytes_lost:
            lost.append(f"{self.tail_bytes_lost} bytes of truncated tail")
        return (f"{self.input}: kept {self.messages_kept} messages ({self.samples_kept} samples) "
                f"in {self.chunks_kept} chunks; lost: {', '.join(lost) or 'nothing'} -> {self.output}")

    def as_dict(self) -> dict:
        return asdict(self)


# -- opening ---------------------------------------------------------------------

def _open(path: str) -> McapFile:
    """The input as :class:`McapFile`; a damaged Header record (good magic) is scanned past,
    or ended where its own two strings end when only its length field is damaged."""
    try:
        src = McapFile(path, verify_crc=True)
    except McapError:       # past the magic, only the Header record is read before the summary
        pass
    else:
        _header_end(src)
        return src
    src = McapFile.__new__(McapFile)    # magic good, header record damaged
    src.path, src.verify_crc = path, True
    src.size = os.path.getsize(path)
    src.f = open(path, "rb")
    src.profile, src.library = "", ""
    src.data_start = 8
    src.summary, src.finalized, src.not_finalized_reason = None, False, "damaged header"
    if src.size >= 8 + 9 + 8:
        src.f.seek(8)
        op = src.f.read(1)[0]
        b = src.body(8, min(src.size - 17, 1 << 16))       # the strings, whatever the length says
        try:
            profile, library = parse_header(b)
        except (McapError, UnicodeError):
            return src
        own = 17 + b.o
        if op == Op.HEADER and _printable(profile, library) and _record_at(src, own):
            src.profile, src.library, src.data_start = profile, library, own
    return src


def _header_end(src: McapFile) -> None:
    """Where the data section starts when the Header's length field disagrees with its own
    two strings (the length is outside every CRC): the end the strings give, unless a record
    validates where the length says and none where the strings end."""
    told = src.data_start
    own = 8 + 9 + 8 + len(src.profile.encode()) + len(src.library.encode())
    if told == own or _record_at(src, told) and not _record_at(src, own):
        return
    src.data_start = own


def _record_at(src: McapFile, off: int) -> bool:
    """Does a record that validates strictly start at ``off``?"""
    if off + 9 > src.size:
        return off == src.size - 8 and src.magic_at(off)
    src.f.seek(off)
    op, length = struct.unpack("<BQ", src.f.read(9))
    return _valid(src, off, op, length, strict=True) is not None


class _Footer:
    """Where the summary starts, from a footer at the end of the file (CRC or not)."""

    def __init__(self, src: McapFile):
        self.summary_start = None
        if src.size < src.data_start + _FOOTER_BYTES or not src.magic_at(src.size - 8):
            return
        src.f.seek(src.size - _FOOTER_BYTES)
        raw = src.f.read(29)
        op, length = struct.unpack_from("<BQ", raw)
        s_start = struct.unpack_from("<Q", raw, 9)[0]
        if op == Op.FOOTER and length == 20 and src.data_start <= s_start <= src.size - _FOOTER_BYTES:
            self.summary_start = s_start
            self.offset = src.size - _FOOTER_BYTES


def _summary_records(src: McapFile, start: int, end: int):
    """``(op, Fields)`` of the summary records that frame correctly (best effort, no CRC)."""
    src.f.seek(start)
    body = src.f.read(end - start)
    o = 0
    while len(body) - o >= 9:
        op, n = struct.unpack_from("<BQ", body, o)
        if n > len(body) - o - 9:
            return
        yield op, Fields(body, o + 9, o + 9 + n, start, src.path)
        o += 9 + n


# -- validation of one record ------------------------------------------------------

def _chunk_header(b: Fields, strict: bool = False):
    """Header fields of a chunk body if its layout is self-consistent, else None.

    ``strict`` (resync) also wants start time <= end time; the times are outside
    the CRC, so a chunk reached in order is kept whatever they say."""
    try:
        t0, t1, usize, ucrc = b.u64(), b.u64(), b.u64(), b.u32()
        n = b.u32()
        if n > 8:
            return None
        comp = bytes(b.raw(n)).decode("ascii")
        rlen = b.u64()
    except (McapError, UnicodeError):
        return None
    if comp not in _COMPRESSIONS:
        return None
    if strict and (rlen != b.end - b.o or t0 > t1 or usize > MAX_CHUNK_BYTES or (comp == "" and usize != rlen)):
        return None
    return t0, t1, usize, ucrc, comp


def _printable(*texts: str) -> bool:
    return all(t.isprintable() and "\ufffd" not in t for t in texts)


def _message_index_ok(b: Fields, strict: bool = True) -> int | None:
    """Number of entries of a well-formed message index body, else None (``strict``: the
    entries must also be in time order with offsets inside a chunk)."""
    if b.end - b.o < 6:
        return None
    _cid, n = struct.unpack_from("<HI", b.d, b.o)
    if n != b.end - b.o - 6 or n % 16:
        return None
    if n and strict:
        e = np.frombuffer(bytes(b.d[b.o + 6:b.end]), "<u8").reshape(-1, 2)
        if np.any(np.diff(e[:, 0].astype(np.float64)) < 0) or np.any(e[:, 1] >= MAX_CHUNK_BYTES):
            return None
    return n // 16


def _valid(src: McapFile, off: int, op: int, length: int, strict: bool) -> object:
    """The parsed content if the record at ``off`` validates, else None.

    ``strict`` (resync): only records whose check is strong are accepted.
    Chunks return ``(body, data)`` once their CRC is checked (``data``: the
    decompressed bytes of a small chunk, None for a large one, which is
    streamed), or the string "crc" when the layout is right but the content
    is damaged.
    """
    if length > src.size - off - 9:
        return None
    if op == Op.DATA_END:
        return True if length == 4 else None
    if op in _INDEX_OPS:
        return None if strict else True
    if op == Op.MESSAGE and not strict:
        return True if length >= 22 else None
    if op not in (Op.SCHEMA, Op.CHANNEL, Op.CHUNK, Op.MESSAGE_INDEX, Op.ATTACHMENT, Op.METADATA):
        return None
    if op == Op.CHUNK and length > MAX_CHUNK_BYTES + 64:
        return None
    b = src.body(off, length)
    try:
        if op == Op.CHUNK:
            if _chunk_header(b, strict) is None:
                return None
            b.o = 0
            try:
                data = src.verify_chunk(b, off, trust_size=False)
            except McapError:
                return "crc"
            b.o = 0
            return b, data
        if op == Op.MESSAGE_INDEX:
            return _message_index_ok(b, strict)
        if op == Op.SCHEMA:
            s = parse_schema(b)
            ok = b.o == b.end and s.id > 0 and s.encoding in _ENCODINGS and _printable(s.name) and s.name
            return s if ok else None
        if op == Op.CHANNEL:
            c = parse_channel(b)
            ok = (b.o == b.end and c.topic and _printable(c.topic, c.message_encoding)
                  and len(c.message_encoding) < 32 and all(_printable(k, v) for k, v in c.metadata.items()))
            return c if ok else None
        if op == Op.METADATA:
            name, md = parse_metadata(b)
            ok = b.o == b.end and _printable(name) and all(_printable(k) for k in md)
            return (name, md) if ok else None
        if op == Op.ATTACHMENT:
            a = parse_attachment(b)
            if b.end - b.o != 4:
                return None
            crc = struct.unpack_from("<I", b.d, b.o)[0]
            return a if crc == 0 and not strict or crc == zlib.crc32(b.d[:b.o]) else None
    except (McapError, UnicodeError, struct.error):
        return None
    return None


def _resync(src: McapFile, start: int, limit: int) -> int | None:
    """Offset of the next record at or after ``start`` that validates strictly."""
    pos = start
    while pos < limit - 9:
        src.f.seek(pos)
        win = src.f.read(min(_WINDOW, limit - pos) + 9)
        arr = np.frombuffer(win, np.uint8)
        n = min(len(arr) - 9, limit - pos - 9)
        if n <= 0:
            return None
        cand = np.flatnonzero(np.isin(arr[:n], _RESYNC_OPS))
        # the record length's high bytes must be zero (< 2**40)
        cand = cand[(arr[cand + 6] == 0) & (arr[cand + 7] == 0) & (arr[cand + 8] == 0)]
        for i in cand.tolist():
            op = win[i]
            length = struct.unpack_from("<Q", win, i + 1)[0]
            v = _valid(src, pos + i, op, length, strict=True)
            if v is not None and not isinstance(v, str):
                return pos + i
        pos += n
    return None


# -- the walk ------------------------------------------------------------------------

class _Recoverer:
    def __init__(self, src: McapFile, out: McapFileWriter, stats: RecoverStats):
        self.src, self.out, self.stats = src, out, stats
        self.samples = SampleDecoder()
        self.schemas: dict[int, object] = {}
        self.channels: dict[int, object] = {}
        self.sample_cids: set[int] = set()
        self.pending_channels: dict[int, object] = {}
        self.spare_schemas: dict[int, object] = {}     # unverified summary copies, used when needed
        self.spare_channels: dict[int, object] = {}
        self.last_lost: LostChunk | None = None         # message indexes after it count its messages
        self.kept_chunks: set[int] = set()
        self.lost: dict[int, LostChunk] = {}

    # definitions --------------------------------------------------------
    def schema(self, s) -> None:
        if s.id in self.schemas or s.id == 0:
            return
        self.schemas[s.id] = s
        self.out.add_schema(s.name, s.encoding, s.data, schema_id=s.id)
        for cid, c in list(self.pending_channels.items()):
            if c.schema_id == s.id:
                del self.pending_channels[cid]
                self.channel(c)

    def channel(self, c) -> None:
        if c.id in self.channels:
            return
        if c.schema_id and c.schema_id not in self.schemas:
            spare = self.spare_schemas.get(c.schema_id)
            if spare is None:
                self.pending_channels[c.id] = c
                return
            self.schema(spare)
            self.stats.definitions_from_summary += 1
        self.channels[c.id] = c
        self.out.add_channel(c.topic, c.schema_id, c.message_encoding, c.metadata, channel_id=c.id)
        s = self.schemas.get(c.schema_id)
        if s is not None and s.name == SAMPLE_BLOCK_TYPE:
            self.sample_cids.add(c.id)

    def message(self, b: Fields) -> None:
        cid, seq, lt, pt, data = parse_message(b)
        if cid not in self.channels and cid in self.spare_channels:
            self.channel(self.spare_channels[cid])
            self.stats.definitions_from_summary += 1
        if cid not in self.channels:
            self.stats.messages_no_channel += 1
            return
        self.out.add_message(cid, lt, pt, bytes(data), sequence=seq)
        self.stats.messages_kept += 1
        if cid in self.sample_cids:
            try:
                self.stats.samples_kept += self.samples.decode(data).t_ns.shape[0]
            except CdrError:
                pass

    # records ------------------------------------------------------------
    def chunk(self, off: int, value) -> None:
        body, data = value
        kept = self.stats.messages_kept
        try:
            for op2, b2 in self.src.iter_chunk(body, off, data, trust_size=False):
                if op2 == Op.SCHEMA:
                    self.schema(parse_schema(b2))
                elif op2 == Op.CHANNEL:
                    self.channel(parse_channel(b2))
                elif op2 == Op.MESSAGE:
                    self.message(b2)
        except McapError as e:
            # the CRC matched the writer's bytes: a chunk the writer framed badly
            lc = self.lose_chunk(off, None, f"records inside do not parse ({e.what}); "
                                 f"{self.stats.messages_kept - kept} messages before that kept")
            lc.messages = None
            return
        self.last_lost = None
        self.kept_chunks.add(off)
        self.stats.chunks_kept += 1

    def lose_chunk(self, off: int, length: int | None, reason: str) -> LostChunk:
        lc = self.lost.get(off)
        if lc is None:
            src = self.src
            t0 = t1 = None
            if length is None and src.size - off >= 9:
                src.f.seek(off + 1)
                claim = struct.unpack("<Q", src.f.read(8))[0]
                length = 9 + claim if claim <= src.size - off - 9 else None
            if src.size - off >= 25:    # the chunk's first fields: start and end time
                src.f.seek(off + 9)
                t0, t1 = struct.unpack("<QQ", src.f.read(16))
            lc = LostChunk(off, length, t0, t1, None, reason)
            self.lost[off] = lc
        self.last_lost = lc
        return lc

    def handle(self, off: int, op: int, length: int, value) -> None:
        if op != Op.MESSAGE_INDEX:
            self.last_lost = None
        if op == Op.SCHEMA:
            self.schema(value)
        elif op == Op.CHANNEL:
            self.channel(value)
        elif op == Op.MESSAGE:
            self.message(self.src.body(off, length))
        elif op == Op.CHUNK:
            self.chunk(off, value)
        elif op == Op.MESSAGE_INDEX:
            if self.last_lost is not None:
                self.last_lost.messages = (self.last_lost.messages or 0) + int(value)
        elif op == Op.METADATA:
            self.out.add_metadata(*value)
            self.stats.metadata_kept += 1
        elif op == Op.ATTACHMENT:
            a = value
            self.out.add_attachment(a["name"], a["data"], a["media_type"], a["log_time"], a["create_time"])
            self.stats.attachments_kept += 1


def _load_summary(src: McapFile, rec: _Recoverer, footer: _Footer) -> list:
    """Definitions from the summary section (verified ones defined now, others kept as
    spares); the chunk index entries ``(offset, length, t0, t1, message_index_offsets)``."""
    chunks = []
    if footer.summary_start is None:
        return chunks
    verified = src.summary is not None
    for op, b in _summary_records(src, footer.summary_start, footer.offset):
        try:
            if op == Op.SCHEMA:
                s = parse_schema(b)
                if s.id > 0 and s.encoding in _ENCODINGS and _printable(s.name):
                    (rec.schema(s) if verified else rec.spare_schemas.setdefault(s.id, s))
            elif op == Op.CHANNEL:
                c = parse_channel(b)
                if c.topic and _printable(c.topic, c.message_encoding):
                    (rec.channel(c) if verified else rec.spare_channels.setdefault(c.id, c))
            elif op == Op.CHUNK_INDEX and verified:
                t0, t1, coff, clen = b.u64(), b.u64(), b.u64(), b.u64()
                mlen = b.u32()
                mend = b.o + mlen
                idx = []
                while b.o < mend:
                    b.u16()
                    idx.append(b.u64())
                chunks.append((coff, clen, t0, t1, idx))
        except (McapError, UnicodeError, struct.error):
            continue
    if verified:
        rec.stats.definitions_from_summary += len(rec.schemas) + len(rec.channels)
    return chunks


def recover(in_path, out_path, *, quiet: bool = True) -> RecoverStats:
    """Salvage ``in_path`` into a finalized ``out_path``; returns what was kept and lost.

    Raises :class:`BadInput` when the input is not an MCAP file at all
    (empty, bad magic, nothing that validates after the magic).
    """

    in_path, out_path = input_file(in_path, "log"), str(out_path)
    check_output(out_path, [in_path])
    src = _open(in_path)
    try:
        return _recover(src, in_path, out_path, quiet)
    finally:
        src.close()


def _data_limit(src: McapFile, footer: _Footer) -> int:
    """Where the data section ends: the summary start of a footer whose DataEnd record is
    where it says (so a damaged footer cannot cut the scan short), else the end of file."""
    s = footer.summary_start
    if s is not None and s - 13 >= src.data_start:
        src.f.seek(s - 13)
        if struct.unpack("<BQ", src.f.read(9)) == (Op.DATA_END, 4):
            return s
    return src.size


def _repair_chunk(src: McapFile, off: int):
    """A chunk at ``off`` whose opcode or length field is damaged but whose body is
    intact: its length is inferred from its own header and the CRC must match."""
    if src.size - off < 9 + 40:
        return None
    src.f.seek(off + 9)
    head = src.f.read(48)
    n = struct.unpack_from("<I", head, 28)[0]
    if n > 4 or 40 + n > len(head):
        return None
    rlen = struct.unpack_from("<Q", head, 32 + n)[0]
    length = 28 + 4 + n + 8 + rlen
    v = _valid(src, off, Op.CHUNK, length, strict=False)
    return (length, v) if v is not None and not isinstance(v, str) else None


def _data_crc_ok(src: McapFile, off: int) -> bool:
    """Does the DataEnd record at ``off`` hold the CRC of every byte before it?"""
    src.f.seek(off + 9)
    want = struct.unpack("<I", src.f.read(4))[0]
    if want == 0:
        return False
    src.f.seek(0)
    crc, left = 0, off
    while left:
        block = src.f.read(min(left, 1 << 22))
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc == want


def _recover(src: McapFile, in_path: str, out_path: str, quiet: bool) -> RecoverStats:
    stats = RecoverStats(in_path, out_path, src.finalized)
    footer = _Footer(src)
    limit = _data_limit(src, footer)
    if src.data_start == 8 and src.profile == "" and _resync(src, 8, limit) is None \
            and _repair_chunk(src, 8) is None:
        raise BadInput(f"{in_path}: byte 8: damaged header and no intact MCAP record after it")
    out = McapFileWriter(out_path, profile=src.profile, library=(src.library + " recovered").strip())
    rec = _Recoverer(src, out, stats)
    ranges: list[list[int]] = []
    try:
        index = _load_summary(src, rec, footer)
        indexed = {c[0] for c in index}
        off = src.data_start
        while off < limit:
            left = limit - off
            if left < 9:
                if not (left == 8 and src.magic_at(off)):
                    ranges.append([off, limit])
                break
            src.f.seek(off)
            op, length = struct.unpack("<BQ", src.f.read(9))
            value = _valid(src, off, op, length, strict=False) if op not in (Op.HEADER, Op.FOOTER) else None
            if op == Op.MESSAGE and (index or rec.kept_chunks or rec.lost):
                # a chunked file has no top-level messages: this is a damaged opcode
                value = None
            if op in _INDEX_OPS and value is not None and _repair_chunk(src, off) is not None:
                # an index record (weakly checked) whose body is a chunk with a good CRC: a
                # chunk whose opcode was damaged (0x06 -> 0x0e is one bit)
                value = None
            if value is None or isinstance(value, str):
                fixed = _repair_chunk(src, off)
                if fixed is not None:
                    op, (length, value) = Op.CHUNK, fixed
                elif op == Op.CHUNK and length > left - 9 and limit == src.size:
                    rec.lose_chunk(off, 9 + length, "cut off by the end of the file")
                elif isinstance(value, str) or off in indexed:
                    # a chunk whose layout is right but whose data is not (or one the index names)
                    rec.lose_chunk(off, 9 + length if isinstance(value, str) else None,
                                   "CRC mismatch or bad compressed data" if value else "damaged chunk header")
                    value = None
            if value is None:
                nxt = _resync(src, off + 1, limit)
                end = limit if nxt is None else nxt
                ranges.append([off, end])
                if nxt is None:
                    break
                off = nxt
                continue
            if op == Op.DATA_END and (limit == footer.summary_start or _data_crc_ok(src, off)):
                break
            rec.handle(off, op, length, value)
            off += 9 + length
        _chunks_not_reached(src, rec, index, ranges)
        out.finish()
    except BaseException:
        out.abandon()
        raise
    _account(stats, rec, ranges)
    if not quiet:
        print(stats.line())
    return stats


def _chunks_not_reached(src: McapFile, rec: _Recoverer, index: list, ranges: list) -> None:
    """Chunks of a verified chunk index inside a lost byte range: keep the intact ones,
    report the others with the index's facts."""
    for coff, clen, t0, t1, mi_offsets in index:
        if coff in rec.kept_chunks:
            continue
        inside = next((r for r in ranges if r[0] <= coff < r[1]), None)
        if inside is None and coff not in rec.lost:
            continue
        value = _valid(src, coff, Op.CHUNK, clen - 9, strict=False) if coff + clen <= src.size else None
        if value is not None and not isinstance(value, str):
            rec.chunk(coff, value)
            if coff in rec.kept_chunks:
                rec.lost.pop(coff, None)
                _carve(ranges, coff, coff + clen)
                continue
        lc = rec.lost.get(coff) or rec.lose_chunk(coff, clen, "damaged (found by the chunk index)")
        lc.length, lc.start_time, lc.end_time = clen, t0, t1
        if lc.messages is None:
            n = 0
            for mo in mi_offsets:
                if mo + 15 > src.size:
                    n = None
                    break
                src.f.seek(mo)
                op, length = struct.unpack("<BQ", src.f.read(9))
                cnt = _message_index_ok(src.body(mo, length)) if op == Op.MESSAGE_INDEX and \
                    length <= src.size - mo - 9 else None
                if cnt is None:
                    n = None
                    break
                n += cnt
            lc.messages = n


def _carve(ranges: list, a: int, b: int) -> None:
    """Remove [a, b) from the lost ranges (a chunk kept after all)."""
    out = []
    for s, e in ranges:
        if e <= a or s >= b:
            out.append([s, e])
            continue
        if s < a:
            out.append([s, a])
        if e > b:
            out.append([b, e])
    ranges[:] = out


def _account(stats: RecoverStats, rec: _Recoverer, ranges: list) -> None:
    merged: list[list[int]] = []
    for s, e in sorted(ranges):
        if e <= s:
            continue
        if merged and s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    stats.lost_ranges = merged
    if merged and merged[-1][1] == rec.src.size:     # nothing validates after it: a cut tail
        stats.tail_bytes_lost = merged[-1][1] - merged[-1][0]
        stats.bytes_skipped = sum(e - s for s, e in merged[:-1])
    else:
        stats.bytes_skipped = sum(e - s for s, e in merged)
    lost = sorted(rec.lost.values(), key=lambda c: c.offset)
    stats.lost_chunks = [asdict(c) for c in lost]
    stats.chunks_damaged = len(lost)
    stats.messages_lost = sum(c.messages or 0 for c in lost)
