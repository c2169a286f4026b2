"""The gyrobench serial wire protocol: frame codec and streaming parsers.

The protocol itself is specified in ``docs/serial-protocol.md``; this module is
its reference implementation. Two modes:

* **Binary frames** — header + row-major samples + CRC-32, COBS-encoded, each
  frame followed by a 0x00 delimiter. :func:`encode_frame` builds one,
  :class:`FrameDecoder` turns an arbitrary chunked byte stream back into numpy
  arrays, resynchronising on the next 0x00 after any damage.
* **CSV lines** — ``seq,t_us,v0,...,v{C-1}\\n`` with integer counts, for simple
  firmware. :func:`encode_csv_line` / :func:`csv_header_line` build them,
  :class:`CsvLineDecoder` parses them.

Both decoders return a :class:`DecodedBatch` (numpy arrays only) from
``feed(data)`` and keep partial frames/lines across calls, so a transport
(pyserial, a pty, a file) just feeds whatever bytes it read. Their hot paths are
numba kernels over uint8 arrays that decode every complete frame of a chunk
into preallocated arrays: no Python per byte and none per frame.

References
----------
* COBS: S. Cheshire, M. Baker, "Consistent Overhead Byte Stuffing",
  IEEE/ACM Transactions on Networking 7(2), 1999.
* CRC-32: the IEEE 802.3 / zlib CRC (reflected polynomial 0xEDB88320, init
  0xFFFFFFFF, final xor 0xFFFFFFFF; check value of b"123456789" = 0xCBF43926,
  as catalogued in the "Catalogue of parametrised CRC algorithms", CRC-32/ISO-HDLC).
* Slicing-by-8 table CRC: M. Kounavis, F. Berry, "A Systematic Approach to
  Building High Performance Software-based CRC Generators", ISCC 2005.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass, fields

import numba
import numpy as np

from hil.errors import BadInput

__all__ = [
    "MAGIC",
    "VERSION",
    "HEADER_SIZE",
    "CRC_SIZE",
    "SampleFormat",
    "FrameHeader",
    "DecodedBatch",
    "DecoderCounters",
    "CsvCounters",
    "FrameDecoder",
    "CsvLineDecoder",
    "encode_frame",
    "encode_frames",
    "encode_payload",
    "parse_payload",
    "cobs_encode",
    "cobs_decode",
    "crc32",
    "max_frame_size",
    "encode_csv_line",
    "csv_header_line",
]

#: First header byte of every binary frame ('G').
MAGIC = 0x47
#: Protocol version carried in header byte 1.
VERSION = 1
#: Unencoded header length in bytes (docs/serial-protocol.md §3).
HEADER_SIZE = 16
#: CRC-32 trailer length in bytes.
CRC_SIZE = 4
_U32 = 0xFFFFFFFF


class SampleFormat(enum.IntEnum):
    """Sample encodings (header byte 2). Values are little-endian on the wire."""

    INT16 = 1  # two's complement, 2 bytes
    INT24 = 2  # two's complement, 3 bytes packed (sign-extended on decode)
    INT32 = 3  # two's complement, 4 bytes
    FLOAT32 = 4  # IEEE 754 binary32, 4 bytes

    @property
    def size(self) -> int:
        """Bytes per sample on the wire."""
        return _FORMAT_SIZE[int(self)]

    @property
    def dtype(self) -> np.dtype:
        """numpy dtype of decoded samples (int24 decodes to int32)."""
        return np.dtype(_FORMAT_DTYPE[int(self)])

    @classmethod
    def parse(cls, fmt: "SampleFormat | int | str") -> "SampleFormat":
        """Accept a member, its code, or its name (``"int16"``, ``"float32"``)."""
        if isinstance(fmt, cls):
            return fmt
        if isinstance(fmt, str):
            try:
                return cls[fmt.strip().upper()]
            except KeyError:
                raise BadInput(f"unknown sample format {fmt!r} "
                               f"(one of: {', '.join(m.name.lower() for m in cls)})") from None
        try:
            return cls(int(fmt))
        except (ValueError, TypeError):
            raise BadInput(f"unknown sample format code {fmt!r}") from None


_FORMAT_SIZE = {1: 2, 2: 3, 3: 4, 4: 4}
_FORMAT_DTYPE = {1: np.int16, 2: np.int32, 3: np.int32, 4: np.float32}
_FORMAT_RANGE = {1: (-(1 << 15), (1 << 15) - 1), 2: (-(1 << 23), (1 << 23) - 1),
                 3: (-(1 << 31), (1 << 31) - 1)}
# size by format code, as an array the kernels can index (code 0 and >4 invalid)
_SIZE_BY_CODE = np.array([0, 2, 3, 4, 4], dtype=np.int64)

_HEADER = struct.Struct("<BBBBIIHH")  # magic, version, format, flags, seq, t_us, channels, rows


@dataclass(frozen=True)
class FrameHeader:
    """The decoded fixed header of one frame."""

    seq: int
    t_us: int
    channels: int
    fmt: SampleFormat
    rows: int
    version: int = VERSION
    flags: int = 0


# --------------------------------------------------------------------------- CRC-32

def _make_crc_tables() -> np.ndarray:
    """Slicing-by-8 tables for the reflected IEEE polynomial 0xEDB88320."""
    t = np.zeros((8, 256), dtype=np.int64)
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        t[0, n] = c
    for k in range(1, 8):
        for n in range(256):
            prev = int(t[k - 1, n])
            t[k, n] = (prev >> 8) ^ int(t[0, prev & 0xFF])
    return t


_CRC_TABLES = _make_crc_tables()


@numba.njit(cache=True)
def _crc32_kernel(buf, start, stop, tables):
    """CRC-32/ISO-HDLC of ``buf[start:stop]`` (same value as ``zlib.crc32``)."""
    crc = np.int64(0xFFFFFFFF)
    i = start
    t0 = tables[0]
    t1 = tables[1]
    t2 = tables[2]
    t3 = tables[3]
    t4 = tables[4]
    t5 = tables[5]
    t6 = tables[6]
    t7 = tables[7]
    while i + 8 <= stop:
        lo = crc ^ (np.int64(buf[i]) | (np.int64(buf[i + 1]) << 8)
                    | (np.int64(buf[i + 2]) << 16) | (np.int64(buf[i + 3]) << 24))
        crc = (t7[lo & 0xFF] ^ t6[(lo >> 8) & 0xFF] ^ t5[(lo >> 16) & 0xFF]
               ^ t4[(lo >> 24) & 0xFF] ^ t3[buf[i + 4]] ^ t2[buf[i + 5]]
               ^ t1[buf[i + 6]] ^ t0[buf[i + 7]])
        i += 8
    while i < stop:
        crc = (crc >> 8) ^ t0[(crc ^ np.int64(buf[i])) & 0xFF]
        i += 1
    return crc ^ np.int64(0xFFFFFFFF)


def crc32(data: bytes | bytearray | memoryview | np.ndarray) -> int:
    """CRC-32 (IEEE 802.3) of ``data`` computed by the decoder's own kernel."""
    arr = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) \
        else np.ascontiguousarray(data, dtype=np.uint8)
    return int(_crc32_kernel(arr, 0, arr.shape[0], _CRC_TABLES))


# --------------------------------------------------------------------------- COBS

@numba.njit(cache=True)
def _cobs_encode_kernel(src, dst):
    """COBS-encode ``src`` into ``dst`` (len >= n + n//254 + 1); return length.

    Cheshire & Baker §3: the output is a sequence of blocks, each a code byte k
    (1..255) followed by k-1 non-zero data bytes; a block with k < 255 stands
    for its data followed by one zero. The final block's implied zero is not
    part of the packet.
    """
    code_pos = 0
    o = 1
    code = 1
    for i in range(src.shape[0]):
        b = src[i]
        if b == 0:
            dst[code_pos] = code
            code_pos = o
            o += 1
            code = 1
        else:
            dst[o] = b
            o += 1
            code += 1
            if code == 0xFF:
                dst[code_pos] = code
                code_pos = o
                o += 1
                code = 1
    dst[code_pos] = code
    return o


@numba.njit(cache=True)
def _cobs_decode_kernel(src, start, stop, dst):
    """Decode the COBS block run ``src[start:stop]`` into ``dst``.

    Returns the decoded length, or -1 if a code byte is zero or points past the
    end of the run (the frame is damaged). ``dst`` must hold stop-start bytes.
    """
    i = start
    o = 0
    while i < stop:
        code = np.int64(src[i])
        if code == 0:
            return -1
        i += 1
        run = code - 1
        if i + run > stop:
            return -1
        for k in range(run):
            dst[o + k] = src[i + k]
        o += run
        i += run
        if code != 0xFF and i < stop:
            dst[o] = 0
            o += 1
    return o


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (no delimiter added)."""
    src = np.frombuffer(bytes(data), dtype=np.uint8)
    dst = np.empty(src.shape[0] + src.shape[0] // 254 + 1, dtype=np.uint8)
    n = _cobs_encode_kernel(src, dst)
    return dst[:n].tobytes()


def cobs_decode(data: bytes) -> bytes:
    """Decode one COBS-encoded packet (without its 0x00 delimiter).

    Raises :class:`BadInput` naming the byte offset if the packet is invalid.
    """
    src = np.frombuffer(bytes(data), dtype=np.uint8)
    zeros = np.flatnonzero(src == 0)
    if zeros.size:
        raise BadInput(f"COBS packet contains a 0x00 at byte offset {int(zeros[0])}")
    dst = np.empty(src.shape[0], dtype=np.uint8)
    n = _cobs_decode_kernel(src, 0, src.shape[0], dst)
    if n < 0:
        raise BadInput("COBS packet is truncated: a code byte points past its end")
    return dst[:n].tobytes()


# --------------------------------------------------------------------------- encoder

def _as_samples(samples: np.ndarray, fmt: SampleFormat) -> np.ndarray:
    arr = np.asarray(samples)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise BadInput(f"samples must be 2-D [rows, channels], got shape {arr.shape}")
    rows, channels = arr.shape
    if not (1 <= rows <= 0xFFFF) or not (1 <= channels <= 0xFFFF):
        raise BadInput(f"samples shape {arr.shape}: rows and channels must be 1..65535")
    if fmt is SampleFormat.FLOAT32:
        return np.ascontiguousarray(arr, dtype="<f4")
    if arr.dtype.kind not in "iub":
        if arr.dtype.kind != "f" or not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise BadInput(f"samples for {fmt.name.lower()} must be integers")
    lo, hi = _FORMAT_RANGE[int(fmt)]
    if arr.size and (arr.min() < lo or arr.max() > hi):
        raise BadInput(f"samples out of range for {fmt.name.lower()}: "
                       f"[{arr.min()}, {arr.max()}] not within [{lo}, {hi}]")
    return np.ascontiguousarray(arr, dtype="<i2" if fmt is SampleFormat.INT16 else "<i4")


def encode_payload(seq: int, t_us: int, samples: np.ndarray,
                   fmt: SampleFormat | int | str = SampleFormat.INT16) -> bytes:
    """The unencoded frame: header + row-major samples + CRC-32 (little-endian).

    ``seq`` and ``t_us`` are taken modulo 2**32 (both wrap on the wire).
    """
    fmt = SampleFormat.parse(fmt)
    arr = _as_samples(samples, fmt)
    rows, channels = arr.shape
    head = _HEADER.pack(MAGIC, VERSION, int(fmt), 0, int(seq) & _U32, int(t_us) & _U32,
                        channels, rows)
    if fmt is SampleFormat.INT24:
        body = arr.reshape(-1).view(np.uint8).reshape(-1, 4)[:, :3].tobytes()
    else:
        body = arr.tobytes()
    crc = zlib.crc32(body, zlib.crc32(head))
    return head + body + struct.pack("<I", crc)


def encode_frame(seq: int, t_us: int, samples: np.ndarray,
                 fmt: SampleFormat | int | str = SampleFormat.INT16) -> bytes:
    """One wire frame: COBS(header + samples + CRC-32) followed by 0x00.

    ``samples`` is ``[rows, channels]`` (a 1-D array is one row); row ``r`` is
    the sample instant ``t_us + r * period``. Integer formats require integral
    values within range (:class:`BadInput` otherwise).
    """
    return cobs_encode(encode_payload(seq, t_us, samples, fmt)) + b"\x00"


@numba.njit(cache=True, nogil=True)
def _encode_frames_kernel(body, code, seq, t_us, channels, rows, tables, out, ends):
    """Frames ``k`` = COBS(header + ``body[k]`` + CRC-32) + 0x00, one after another in ``out``.

    The same bytes as :func:`encode_frame` frame by frame (docs/serial-protocol.md
    §3: header ``<BBBBIIHH``, row-major little-endian samples, CRC-32 of both);
    ``ends[k]``: offset after frame k's delimiter. Returns the bytes written."""
    n, nbody = body.shape
    plain = np.empty(HEADER_SIZE + nbody + CRC_SIZE, np.uint8)
    plain[0] = MAGIC
    plain[1] = VERSION
    plain[2] = code
    plain[3] = 0
    plain[12] = channels & 0xFF
    plain[13] = (channels >> 8) & 0xFF
    plain[14] = rows & 0xFF
    plain[15] = (rows >> 8) & 0xFF
    o = 0
    m = plain.shape[0] - CRC_SIZE
    for k in range(n):
        s = np.int64(seq[k]) & _U32
        t = np.int64(t_us[k]) & _U32
        for b in range(4):
            plain[4 + b] = (s >> (8 * b)) & 0xFF
            plain[8 + b] = (t >> (8 * b)) & 0xFF
        plain[HEADER_SIZE:m] = body[k]
        crc = _crc32_kernel(plain, 0, m, tables)
        for b in range(4):
            plain[m + b] = (crc >> (8 * b)) & 0xFF
        o += _cobs_encode_kernel(plain, out[o:])
        out[o] = 0
        o += 1
        ends[k] = o
    return o


def encode_frames(seq: np.ndarray, t_us: np.ndarray, samples: np.ndarray, rows: int,
                  fmt: SampleFormat | int | str = SampleFormat.INT16) -> tuple[bytes, np.ndarray]:
    """Many frames of ``rows`` rows at once: (their wire bytes, end offset of each frame).

    ``samples`` is ``[n * rows, channels]``: frame k holds rows ``k*rows ..``,
    with sequence number ``seq[k]`` and device time ``t_us[k]``. The bytes equal
    ``b"".join(encode_frame(seq[k], t_us[k], samples[k*rows:(k+1)*rows], fmt))``
    (that plain path is the reference; this one is a kernel, for streams)."""
    fmt = SampleFormat.parse(fmt)
    arr = _as_samples(samples, fmt)
    seq = np.ascontiguousarray(seq, np.int64)
    t_us = np.ascontiguousarray(t_us, np.int64)
    n = seq.shape[0]
    total, channels = arr.shape
    if rows < 1 or rows > 0xFFFF or total != n * rows or t_us.shape[0] != n:
        raise BadInput(f"samples shape {arr.shape}: not {n} frames of {rows} rows")
    if fmt is SampleFormat.INT24:
        body = arr.reshape(-1).view(np.uint8).reshape(-1, 4)[:, :3].reshape(n, -1)
    else:
        body = arr.view(np.uint8).reshape(n, -1)
    plain = HEADER_SIZE + body.shape[1] + CRC_SIZE
    out = np.empty(n * (plain + plain // 254 + 2), np.uint8)
    ends = np.empty(n, np.int64)
    used = _encode_frames_kernel(np.ascontiguousarray(body), int(fmt), seq, t_us, channels, rows,
                                 _CRC_TABLES, out, ends)
    return out[:used].tobytes(), ends


def parse_payload(payload: bytes) -> tuple[FrameHeader, np.ndarray]:
    """Check and unpack one *unencoded* frame (a slow, strict reference path).

    Raises :class:`BadInput` on a bad length, CRC, magic or version. Used for
    tooling and tests; streams go through :class:`FrameDecoder`.
    """
    if len(payload) < HEADER_SIZE + CRC_SIZE:
        raise BadInput(f"frame of {len(payload)} bytes is shorter than header + CRC")
    (crc,) = struct.unpack_from("<I", payload, len(payload) - CRC_SIZE)
    if zlib.crc32(payload[:-CRC_SIZE]) != crc:
        raise BadInput("frame CRC-32 mismatch")
    magic, version, code, flags, seq, t_us, channels, rows = _HEADER.unpack_from(payload)
    if magic != MAGIC or version != VERSION or flags != 0:
        raise BadInput(f"bad magic/version/flags {magic:#04x}/{version}/{flags:#04x}")
    fmt = SampleFormat.parse(code)
    want = HEADER_SIZE + rows * channels * fmt.size + CRC_SIZE
    if len(payload) != want or rows == 0 or channels == 0:
        raise BadInput(f"frame length {len(payload)} does not match header ({want})")
    body = np.frombuffer(payload, np.uint8, rows * channels * fmt.size, HEADER_SIZE)
    if fmt is SampleFormat.INT24:
        b = body.reshape(-1, 3).astype(np.int32)
        vals = (b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16))
        vals = np.where(vals >= 1 << 23, vals - (1 << 24), vals).astype(np.int32)
    else:
        vals = body.view({1: "<i2", 3: "<i4", 4: "<f4"}[int(fmt)]).astype(fmt.dtype)
    return (FrameHeader(seq, t_us, channels, fmt, rows, version, flags),
            vals.reshape(rows, channels))


def max_frame_size(channels: int, max_rows: int, fmt: SampleFormat | int | str) -> int:
    """Longest COBS-encoded frame (without delimiter) of a stream configuration."""
    fmt = SampleFormat.parse(fmt)
    n = HEADER_SIZE + channels * max_rows * fmt.size + CRC_SIZE
    return n + n // 254 + 1


# --------------------------------------------------------------------------- results

@dataclass(frozen=True)
class DecodedBatch:
    """Everything one ``feed()`` call recovered, as numpy arrays.

    Per frame (``n_frames``): ``seq`` and ``t_us`` (uint32 as on the wire; both
    wrap), ``rows`` (samples per channel in the frame) and ``lost_before``
    (frames missing by sequence number just before this one, u32 wrap handled).
    Per row (``n_rows``): ``samples [n_rows, channels]`` in the stream's dtype,
    ``frame_index`` (index into the per-frame arrays) and ``row_in_frame``
    (row ``r`` was sampled at ``t_us[frame_index] + r * period``).
    """

    seq: np.ndarray
    t_us: np.ndarray
    rows: np.ndarray
    lost_before: np.ndarray
    samples: np.ndarray
    frame_index: np.ndarray
    row_in_frame: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.seq.shape[0])

    @property
    def n_rows(self) -> int:
        return int(self.samples.shape[0])


class _Counters:
    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]


@dataclass(frozen=True)
class DecoderCounters(_Counters):
    """Running totals of a :class:`FrameDecoder` (a snapshot).

    Each non-empty segment between delimiters that is rejected increments
    exactly one of ``oversize``, ``cobs_errors``, ``length_errors``,
    ``crc_errors``, ``malformed``, ``mismatched``, and ``resyncs`` counts them
    all (plus the initial discard of an unsynchronised decoder).
    """

    bytes_in: int = 0
    frames_ok: int = 0
    rows_ok: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    length_errors: int = 0  # too short, or length disagrees with the header
    oversize: int = 0  # longer than the configured maximum: dropped unbuffered
    malformed: int = 0  # CRC ok but bad magic / version / flags / format code
    mismatched: int = 0  # valid frame of another channel count or format
    resyncs: int = 0  # times data was discarded up to the next 0x00
    bytes_skipped: int = 0  # encoded bytes discarded
    seq_gaps: int = 0  # gap events (a jump forward by more than one)
    frames_lost: int = 0  # frames missing by sequence number
    seq_resets: int = 0  # sequence repeated or went backwards (device restart)


@dataclass(frozen=True)
class CsvCounters(_Counters):
    """Running totals of a :class:`CsvLineDecoder` (a snapshot)."""

    bytes_in: int = 0
    lines_ok: int = 0
    bad_lines: int = 0  # wrong field count, bad number, out of range
    too_long: int = 0  # longer than the configured maximum: dropped unbuffered
    header_lines: int = 0
    header_mismatch: int = 0  # header with another channel count
    comments: int = 0
    resyncs: int = 0  # lines discarded (bad, too long, initial partial line)
    bytes_skipped: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0  # lines missing by sequence number
    seq_resets: int = 0
    #: lines dropped because their seq disagrees with their device time: seq says "a
    #: gap" or "a restart" where t_us says "the next line" (a corrupted seq digit);
    #: counted in bad_lines too, and the line as lost at the next good one
    bad_seq: int = 0


_DEC_FIELDS = [f.name for f in fields(DecoderCounters)]
_CSV_FIELDS = [f.name for f in fields(CsvCounters)]
# counter indices shared with the kernels
(_C_BYTES, _C_OK, _C_ROWS, _C_CRC, _C_COBS, _C_LEN, _C_OVER, _C_MAL, _C_MIS, _C_RESYNC,
 _C_SKIP, _C_GAPS, _C_LOST, _C_RESET) = range(len(_DEC_FIELDS))
(_V_BYTES, _V_OK, _V_BAD, _V_LONG, _V_HDR, _V_HMIS, _V_COMMENT, _V_RESYNC, _V_SKIP,
 _V_GAPS, _V_LOST, _V_RESET, _V_BAD_SEQ) = range(len(_CSV_FIELDS))
# decoder state slots: carry length, discarding (oversize/unsynced), synced, have_last, last_seq
_S_CARRY, _S_DISCARD, _S_SYNCED, _S_HAVE, _S_LAST = range(5)
# CSV only: t_us of the last accepted line, the line period in ns (0: unknown, no check)
_S_LAST_T, _S_PERIOD_NS = 5, 6


# --------------------------------------------------------------------------- frame kernels

@numba.njit(cache=True)
def _seq_step(seq, state, counters, lost_index_gaps, lost_index_lost, index_reset):
    """Update gap bookkeeping for an accepted frame; return frames lost before it."""
    lost = 0
    if state[_S_HAVE] != 0:
        d = (seq - state[_S_LAST]) & 0xFFFFFFFF
        if d == 0 or d >= 0x80000000:
            counters[index_reset] += 1
        elif d > 1:
            lost = d - 1
            counters[lost_index_gaps] += 1
            counters[lost_index_lost] += lost
    state[_S_HAVE] = 1
    state[_S_LAST] = seq
    return lost


@numba.njit(cache=True)
def _rd_u16(b, i):
    return np.int64(b[i]) | (np.int64(b[i + 1]) << 8)


@numba.njit(cache=True)
def _rd_u32(b, i):
    return (np.int64(b[i]) | (np.int64(b[i + 1]) << 8) | (np.int64(b[i + 2]) << 16)
            | (np.int64(b[i + 3]) << 24))


@numba.njit(cache=True)
def _check_frame(buf, n, channels, fmt, max_rows, tables):
    """Classify a decoded frame ``buf[:n]``: rows (>0) if valid, else -counter index."""
    size = _SIZE_BY_CODE[fmt]
    if n < HEADER_SIZE + CRC_SIZE:
        return -_C_LEN
    if _crc32_kernel(buf, 0, n - CRC_SIZE, tables) != _rd_u32(buf, n - CRC_SIZE):
        return -_C_CRC
    code = np.int64(buf[2])
    if buf[0] != MAGIC or buf[1] != VERSION or buf[3] != 0 or code < 1 or code > 4:
        return -_C_MAL
    if _rd_u16(buf, 12) != channels or code != fmt:
        return -_C_MIS
    rows = _rd_u16(buf, 14)
    if rows < 1 or rows > max_rows or n != HEADER_SIZE + CRC_SIZE + rows * channels * size:
        return -_C_LEN
    return rows


@numba.njit(cache=True)
def _store_samples(buf, fmt, count, out, out_off):
    """Convert ``count`` little-endian samples at ``buf[16:]`` into ``out[out_off:]``.

    ``out`` is int16 (int16 streams), int32 (int24/int32) or uint32 (a view of
    the float32 output, so bits are copied exactly).
    """
    p = HEADER_SIZE
    if fmt == 1:
        for k in range(count):
            v = np.int64(buf[p]) | (np.int64(buf[p + 1]) << 8)
            if v >= 0x8000:
                v -= 0x10000
            out[out_off + k] = v
            p += 2
    elif fmt == 2:
        for k in range(count):
            v = np.int64(buf[p]) | (np.int64(buf[p + 1]) << 8) | (np.int64(buf[p + 2]) << 16)
            if v >= 0x800000:
                v -= 0x1000000
            out[out_off + k] = v
            p += 3
    elif fmt == 3:
        for k in range(count):
            v = _rd_u32(buf, p)
            if v >= 0x80000000:
                v -= 0x100000000
            out[out_off + k] = v
            p += 4
    else:
        for k in range(count):
            out[out_off + k] = _rd_u32(buf, p)
            p += 4


@numba.njit(cache=True)
def _segment(src, start, stop, scratch, channels, fmt, max_rows, tables, state, counters,
             o_seq, o_t, o_rows, o_lost, o_samples, o_fidx, o_rif, nf, nr):
    """Decode and, if valid, store one delimited segment; return (nf, nr)."""
    n = _cobs_decode_kernel(src, start, stop, scratch)
    if n < 0:
        counters[_C_COBS] += 1
        counters[_C_RESYNC] += 1
        counters[_C_SKIP] += stop - start
        return nf, nr
    rows = _check_frame(scratch, n, channels, fmt, max_rows, tables)
    if rows <= 0:
        counters[-rows] += 1
        counters[_C_RESYNC] += 1
        counters[_C_SKIP] += stop - start
        return nf, nr
    seq = _rd_u32(scratch, 4)
    o_seq[nf] = seq
    o_t[nf] = _rd_u32(scratch, 8)
    o_rows[nf] = rows
    o_lost[nf] = _seq_step(seq, state, counters, _C_GAPS, _C_LOST, _C_RESET)
    _store_samples(scratch, fmt, rows * channels, o_samples, nr * channels)
    for r in range(rows):
        o_fidx[nr + r] = nf
        o_rif[nr + r] = r
    counters[_C_OK] += 1
    counters[_C_ROWS] += rows
    return nf + 1, nr + rows


@numba.njit(cache=True)
def _decode_stream(data, carry, scratch, channels, fmt, max_rows, max_enc, tables, state,
                   counters, o_seq, o_t, o_rows, o_lost, o_samples, o_fidx, o_rif):
    """Split ``data`` on 0x00 and decode every complete frame; keep the tail.

    ``carry[:state[_S_CARRY]]`` holds the bytes of the segment that began in an
    earlier call. A segment longer than ``max_enc`` is never buffered: its
    bytes are counted and discarded up to the next 0x00.
    """
    n = data.shape[0]
    counters[_C_BYTES] += n
    nf = 0
    nr = 0
    i = 0
    # 1. finish the segment carried over from the previous call
    z = 0
    while z < n and data[z] != 0:
        z += 1
    clen = state[_S_CARRY]
    if state[_S_DISCARD] != 0:
        # inside an oversize segment, or not yet synchronised: drop up to 0x00
        counters[_C_SKIP] += z
        if z < n:
            state[_S_DISCARD] = 0
            state[_S_SYNCED] = 1
            i = z + 1
        else:
            return nf, nr
    else:
        total = clen + z
        if total > max_enc:
            counters[_C_OVER] += 1
            counters[_C_RESYNC] += 1
            counters[_C_SKIP] += total
            state[_S_CARRY] = 0
            if z == n:
                state[_S_DISCARD] = 1
                return nf, nr
            i = z + 1
        elif z == n:
            carry[clen:total] = data[:z]
            state[_S_CARRY] = total
            return nf, nr
        else:
            if clen > 0:
                carry[clen:total] = data[:z]
                nf, nr = _segment(carry, 0, total, scratch, channels, fmt, max_rows, tables,
                                  state, counters, o_seq, o_t, o_rows, o_lost, o_samples,
                                  o_fidx, o_rif, nf, nr)
            elif z > 0:
                nf, nr = _segment(data, 0, z, scratch, channels, fmt, max_rows, tables,
                                  state, counters, o_seq, o_t, o_rows, o_lost, o_samples,
                                  o_fidx, o_rif, nf, nr)
            state[_S_CARRY] = 0
            i = z + 1
    # 2. whole segments inside this chunk
    while i < n:
        j = i
        limit = min(n, i + max_enc + 1)
        while j < limit and data[j] != 0:
            j += 1
        if j == limit and (j == n) and j - i <= max_enc:
            # incomplete tail: keep it for the next call
            carry[:j - i] = data[i:j]
            state[_S_CARRY] = j - i
            return nf, nr
        if j - i > max_enc:
            # oversize: skip to the next delimiter without buffering
            counters[_C_OVER] += 1
            counters[_C_RESYNC] += 1
            while j < n and data[j] != 0:
                j += 1
            counters[_C_SKIP] += j - i
            if j == n:
                state[_S_DISCARD] = 1
                return nf, nr
        elif j > i:
            nf, nr = _segment(data, i, j, scratch, channels, fmt, max_rows, tables, state,
                              counters, o_seq, o_t, o_rows, o_lost, o_samples, o_fidx,
                              o_rif, nf, nr)
        i = j + 1
    return nf, nr


# --------------------------------------------------------------------------- decoders

def _as_u8(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data.reshape(-1).view(np.uint8))
    return np.frombuffer(data, dtype=np.uint8)


class FrameDecoder:
    """Streaming decoder of binary frames for one configured stream.

    Parameters
    ----------
    channels: channel count every accepted frame must carry.
    fmt:      sample format every accepted frame must carry.
    max_rows: most rows (samples per channel) a frame may carry; with
              ``channels`` and ``fmt`` it fixes the longest frame accepted
              (:func:`max_frame_size`), and so the memory the decoder holds.
    synced:   True if the first byte fed starts a frame (a stream opened at the
              device's start, a file); False if the stream may be joined mid-
              frame (a serial port already streaming): bytes up to the first
              0x00 are then discarded and counted.

    ``feed(data)`` returns a :class:`DecodedBatch` of every complete valid frame
    and keeps an incomplete tail for the next call; ``counters`` is a snapshot
    of the running totals.
    """

    def __init__(self, channels: int, fmt: SampleFormat | int | str = SampleFormat.INT16,
                 max_rows: int = 256, *, synced: bool = True) -> None:
        if not isinstance(channels, (int, np.integer)) or not 1 <= channels <= 0xFFFF:
            raise BadInput(f"serial stream: channels must be 1..65535, got {channels!r}")
        if not isinstance(max_rows, (int, np.integer)) or not 1 <= max_rows <= 0xFFFF:
            raise BadInput(f"serial stream: max_rows must be 1..65535, got {max_rows!r}")
        self.channels = int(channels)
        self.fmt = SampleFormat.parse(fmt)
        self.max_rows = int(max_rows)
        self.max_encoded = max_frame_size(self.channels, self.max_rows, self.fmt)
        # shortest valid frame on the wire: one row, one code byte, one delimiter
        self._min_wire = HEADER_SIZE + CRC_SIZE + self.channels * self.fmt.size + 2
        self._carry = np.empty(self.max_encoded + 1, dtype=np.uint8)
        self._scratch = np.empty(self.max_encoded + 1, dtype=np.uint8)
        self._state = np.zeros(5, dtype=np.int64)
        self._counters = np.zeros(len(_DEC_FIELDS), dtype=np.int64)
        self.reset(synced=synced)

    @property
    def dtype(self) -> np.dtype:
        """dtype of ``DecodedBatch.samples``."""
        return self.fmt.dtype

    def reset(self, *, synced: bool = False) -> None:
        """Forget buffered bytes and the last sequence number (after a reopen).

        Counters keep running totals.
        """
        self._state[:] = 0
        self._state[_S_SYNCED] = 1 if synced else 0
        self._state[_S_DISCARD] = 0 if synced else 1
        if not synced:
            self._counters[_C_RESYNC] += 1

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete frame held for the next ``feed``."""
        return int(self._state[_S_CARRY])

    @property
    def counters(self) -> DecoderCounters:
        return DecoderCounters(*(int(v) for v in self._counters))

    def feed(self, data: bytes | bytearray | memoryview | np.ndarray) -> DecodedBatch:
        """Decode every frame completed by ``data``; keep the incomplete rest."""
        buf = _as_u8(data)
        avail = buf.shape[0] + int(self._state[_S_CARRY])
        cap_frames = avail // self._min_wire + 1
        cap_rows = avail // (self.channels * self.fmt.size) + 1
        o_seq = np.empty(cap_frames, np.uint32)
        o_t = np.empty(cap_frames, np.uint32)
        o_rows = np.empty(cap_frames, np.int32)
        o_lost = np.empty(cap_frames, np.int64)
        samples = np.empty(cap_rows * self.channels, self.dtype)
        o_fidx = np.empty(cap_rows, np.int64)
        o_rif = np.empty(cap_rows, np.int32)
        target = samples.view(np.uint32) if self.fmt is SampleFormat.FLOAT32 else samples
        nf, nr = _decode_stream(buf, self._carry, self._scratch, self.channels, int(self.fmt),
                                self.max_rows, self.max_encoded, _CRC_TABLES, self._state,
                                self._counters, o_seq, o_t, o_rows, o_lost, target, o_fidx,
                                o_rif)
        return DecodedBatch(o_seq[:nf], o_t[:nf], o_rows[:nf], o_lost[:nf],
                            samples[:nr * self.channels].reshape(nr, self.channels),
                            o_fidx[:nr], o_rif[:nr])


# --------------------------------------------------------------------------- CSV lines

def encode_csv_line(seq: int, t_us: int, values) -> bytes:
    """One CSV data line ``seq,t_us,v0,...\\n`` (integer counts)."""
    vals = np.asarray(values).reshape(-1)
    if vals.dtype.kind not in "iub":
        raise BadInput("CSV line values must be integers")
    parts = [str(int(seq) & _U32), str(int(t_us) & _U32)] + [str(int(v)) for v in vals]
    return (",".join(parts) + "\n").encode("ascii")


def csv_header_line(names) -> bytes:
    """The optional CSV header line ``seq,t_us,<name0>,...\\n``."""
    for name in names:
        if not name or any(c not in _NAME_CHARS for c in name) or name[0] == "#":
            raise BadInput(f"CSV channel name {name!r}: use letters, digits and _ . -")
    return ("seq,t_us," + ",".join(names) + "\n").encode("ascii")


_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


@numba.njit(cache=True)
def _parse_uint(buf, i, stop, limit):
    """Parse ``[0-9]{1,10}`` at ``buf[i:stop]`` up to a ',' or stop; (value, next) or (-1, _)."""
    v = np.int64(0)
    j = i
    while j < stop and buf[j] != 44:  # ','
        c = np.int64(buf[j]) - 48
        if c < 0 or c > 9 or j - i >= 10:
            return np.int64(-1), j
        v = v * 10 + c
        j += 1
    if j == i or v > limit:
        return np.int64(-1), j
    return v, j


@numba.njit(cache=True)
def _csv_line(buf, start, stop, channels, state, counters, hdr, o_seq, o_t, o_lost, o_samples,
              nr):
    """Parse one line ``buf[start:stop]`` (no LF); return the new row count."""
    if stop > start and buf[stop - 1] == 13:  # CR before LF
        stop -= 1
    if stop == start:
        return nr
    if buf[start] == 35:  # '#'
        counters[_V_COMMENT] += 1
        return nr
    # header: begins with "seq,"
    if (stop - start >= 4 and buf[start] == 115 and buf[start + 1] == 101
            and buf[start + 2] == 113 and buf[start + 3] == 44):
        commas = 0
        for j in range(start, stop):
            if buf[j] == 44:
                commas += 1
        counters[_V_HDR] += 1
        if commas != channels + 1:
            counters[_V_HMIS] += 1
        else:
            m = min(stop - start, hdr.shape[0] - 1)
            hdr[1:m + 1] = buf[start:start + m]
            hdr[0] = m
        return nr
    seq, j = _parse_uint(buf, start, stop, 0xFFFFFFFF)
    ok = seq >= 0 and j < stop
    t = np.int64(0)
    if ok:
        t, j = _parse_uint(buf, j + 1, stop, 0xFFFFFFFF)
        ok = t >= 0
    base = nr * channels
    c = 0
    while ok and c < channels:
        if j >= stop:  # too few fields
            ok = False
            break
        j += 1  # skip ','
        neg = j < stop and buf[j] == 45  # '-'
        if neg:
            j += 1
        v, j = _parse_uint(buf, j, stop, 0x80000000 if neg else 0x7FFFFFFF)
        if v < 0:
            ok = False
            break
        o_samples[base + c] = -v if neg else v
        c += 1
    if ok and j != stop:  # too many fields or trailing characters
        ok = False
    if ok and state[_S_HAVE] != 0 and state[_S_PERIOD_NS] > 0 and ((seq - state[_S_LAST]) & 0xFFFFFFFF) != 1:
        # seq says a gap or a restart: a real one moves t_us by the lines lost, or starts a
        # new device clock; t_us one period on from the last line says this is the next
        # line and its seq is corrupt (no checksum: a flipped digit)
        p = state[_S_PERIOD_NS]
        dt = ((t - state[_S_LAST_T]) & 0xFFFFFFFF) * 1000
        if 2 * dt > p and 2 * dt < 3 * p:
            counters[_V_BAD_SEQ] += 1
            ok = False
    if not ok:
        counters[_V_BAD] += 1
        counters[_V_RESYNC] += 1
        counters[_V_SKIP] += stop - start
        return nr
    o_seq[nr] = seq
    o_t[nr] = t
    o_lost[nr] = _seq_step(seq, state, counters, _V_GAPS, _V_LOST, _V_RESET)
    state[_S_LAST_T] = t
    counters[_V_OK] += 1
    return nr + 1


# The carry/discard/resync scan below has the shape of the frame parser's. They stay
# two kernels, each one flat loop over the bytes with its own delimiter, counters and
# record decoder; one shared scan would put a protocol branch in the per-byte loop.
@numba.njit(cache=True)
def _csv_stream(data, carry, channels, max_line, state, counters, hdr, o_seq, o_t, o_lost,
                o_samples):
    """Split ``data`` on LF and parse every complete line; keep the tail."""
    n = data.shape[0]
    counters[_V_BYTES] += n
    nr = 0
    i = 0
    z = 0
    while z < n and data[z] != 10:
        z += 1
    clen = state[_S_CARRY]
    if state[_S_DISCARD] != 0:
        counters[_V_SKIP] += z
        if z == n:
            return nr
        state[_S_DISCARD] = 0
        i = z + 1
    else:
        total = clen + z
        if total > max_line:
            counters[_V_LONG] += 1
            counters[_V_RESYNC] += 1
            counters[_V_SKIP] += total
            state[_S_CARRY] = 0
            if z == n:
                state[_S_DISCARD] = 1
                return nr
            i = z + 1
        elif z == n:
            carry[clen:total] = data[:z]
            state[_S_CARRY] = total
            return nr
        else:
            if clen > 0:
                carry[clen:total] = data[:z]
                nr = _csv_line(carry, 0, total, channels, state, counters, hdr, o_seq, o_t,
                               o_lost, o_samples, nr)
            else:
                nr = _csv_line(data, 0, z, channels, state, counters, hdr, o_seq, o_t,
                               o_lost, o_samples, nr)
            state[_S_CARRY] = 0
            i = z + 1
    while i < n:
        j = i
        limit = min(n, i + max_line + 1)
        while j < limit and data[j] != 10:
            j += 1
        if j == n and j - i <= max_line:
            carry[:j - i] = data[i:j]
            state[_S_CARRY] = j - i
            return nr
        if j - i > max_line:
            counters[_V_LONG] += 1
            counters[_V_RESYNC] += 1
            while j < n and data[j] != 10:
                j += 1
            counters[_V_SKIP] += j - i
            if j == n:
                state[_S_DISCARD] = 1
                return nr
        else:
            nr = _csv_line(data, i, j, channels, state, counters, hdr, o_seq, o_t, o_lost,
                           o_samples, nr)
        i = j + 1
    return nr


class CsvLineDecoder:
    """Streaming parser of the CSV line mode (docs/serial-protocol.md §6).

    Every data line becomes one frame of one row in the returned
    :class:`DecodedBatch` (samples are int32). A header line
    ``seq,t_us,<names>`` sets :attr:`channel_names`. ``max_line`` bounds the
    bytes held for a line (default: the longest valid data line).

    ``period_us``: the line period (1e6 / rate). When given, a line whose ``seq``
    is not the last one's + 1 while its ``t_us`` is one period (± half) after the
    last line's is a corrupt line (``bad_seq``, a bad line), not a gap and then a
    restart: the lines have no checksum, and a flipped ``seq`` digit would else be
    counted as a gap worth the digit. Real gaps move ``t_us`` on by the lines lost,
    and a restarted device starts a new clock, so both are still counted.
    """

    def __init__(self, channels: int, *, max_line: int | None = None,
                 synced: bool = True, period_us: float = 0.0) -> None:
        if not isinstance(channels, (int, np.integer)) or not 1 <= channels <= 0xFFFF:
            raise BadInput(f"CSV stream: channels must be 1..65535, got {channels!r}")
        self.channels = int(channels)
        longest_data = 10 + 1 + 10 + self.channels * 12 + 1  # incl. CR
        self.max_line = int(max_line) if max_line is not None else max(longest_data, 256)
        self.channel_names: tuple[str, ...] | None = None
        self._carry = np.empty(self.max_line + 1, dtype=np.uint8)
        self._hdr = np.zeros(self.max_line + 2, dtype=np.int64)
        self._state = np.zeros(7, dtype=np.int64)
        self._counters = np.zeros(len(_CSV_FIELDS), dtype=np.int64)
        self.period_ns = int(round(float(period_us) * 1000.0)) if period_us and period_us > 0 else 0
        self.reset(synced=synced)

    def reset(self, *, synced: bool = False) -> None:
        """Forget a partial line and the last sequence number (after a reopen)."""
        self._state[:] = 0
        self._state[_S_PERIOD_NS] = self.period_ns
        self._state[_S_SYNCED] = 1 if synced else 0
        self._state[_S_DISCARD] = 0 if synced else 1
        if not synced:
            self._counters[_V_RESYNC] += 1

    @property
    def counters(self) -> CsvCounters:
        return CsvCounters(*(int(v) for v in self._counters))

    def feed(self, data: bytes | bytearray | memoryview | np.ndarray) -> DecodedBatch:
        """Parse every line completed by ``data``; keep the incomplete rest."""
        buf = _as_u8(data)
        cap = (buf.shape[0] + int(self._state[_S_CARRY])) // (2 * self.channels + 4) + 1
        o_seq = np.empty(cap, np.uint32)
        o_t = np.empty(cap, np.uint32)
        o_lost = np.empty(cap, np.int64)
        samples = np.empty(cap * self.channels, np.int32)
        self._hdr[0] = 0
        nr = _csv_stream(buf, self._carry, self.channels, self.max_line, self._state,
                         self._counters, self._hdr, o_seq, o_t, o_lost, samples)
        if self._hdr[0] > 0:
            text = self._hdr[1:self._hdr[0] + 1].astype(np.uint8).tobytes()
            names = tuple(text.decode("ascii", "replace").split(",")[2:])
            self.channel_names = names
        return DecodedBatch(o_seq[:nr], o_t[:nr], np.ones(nr, np.int32), o_lost[:nr],
                            samples[:nr * self.channels].reshape(nr, self.channels),
                            np.arange(nr, dtype=np.int64), np.zeros(nr, np.int32))
