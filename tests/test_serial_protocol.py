"""Serial wire protocol: codec, streaming decoders, and docs/serial-protocol.md.

Independent references used here (not the module under test): ``zlib.crc32``
for the CRC, ``struct`` for the header layout, a COBS codec written in the
plain split-on-zero style of Cheshire & Baker §3, a regex CSV parser, and the
C encoder printed in the doc, compiled with the system C compiler.
"""

from __future__ import annotations

import ast
import contextlib
import re
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.serial_protocol import (
    CsvLineDecoder,
    FrameDecoder,
    SampleFormat,
    cobs_decode,
    cobs_encode,
    crc32,
    csv_header_line,
    encode_csv_line,
    encode_frame,
    encode_frames,
    encode_payload,
    max_frame_size,
    parse_payload,
)
from hil.errors import BadInput

DOC = Path(__file__).resolve().parent.parent / "docs" / "serial-protocol.md"
U32 = 1 << 32
RANGES = {SampleFormat.INT16: (-(1 << 15), (1 << 15) - 1),
          SampleFormat.INT24: (-(1 << 23), (1 << 23) - 1),
          SampleFormat.INT32: (-(1 << 31), (1 << 31) - 1)}
FAST = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                  HealthCheck.data_too_large])


# --------------------------------------------------------------------------- references

def ref_cobs_encode(data: bytes) -> bytes:
    """COBS by splitting on zeros; pieces of >= 254 bytes become 0xFF blocks."""
    out = bytearray()
    for piece in data.split(b"\x00"):
        while len(piece) >= 254:
            out += b"\xff" + piece[:254]
            piece = piece[254:]
        out += bytes([len(piece) + 1]) + piece
    return bytes(out)


def ref_payload(seq, t_us, samples, fmt) -> bytes:
    rows, channels = samples.shape
    head = struct.pack("<BBBBIIHH", 0x47, 1, int(fmt), 0, seq % U32, t_us % U32, channels, rows)
    flat = samples.reshape(-1)
    if fmt == SampleFormat.INT16:
        body = struct.pack(f"<{flat.size}h", *map(int, flat))
    elif fmt == SampleFormat.INT32:
        body = struct.pack(f"<{flat.size}i", *map(int, flat))
    elif fmt == SampleFormat.FLOAT32:
        body = flat.astype("<f4").tobytes()
    else:
        body = b"".join(struct.pack("<i", int(v))[:3] for v in flat)
    data = head + body
    return data + struct.pack("<I", zlib.crc32(data))


def same_samples(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-exact comparison (NaN payloads of float32 included)."""
    a = np.ascontiguousarray(a)
    b = np.ascontiguousarray(b, dtype=a.dtype)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def frame_key(seq, t_us, samples, dtype) -> tuple:
    return (int(seq) % U32, int(t_us) % U32,
            np.ascontiguousarray(samples, dtype=dtype).tobytes(), samples.shape)


# --------------------------------------------------------------------------- strategies

def make_samples(fmt, rows, channels, seed, style):
    """Samples from a drawn seed (hypothesis drawing each value is ~10x slower).

    Styles: all zero, extremes of the range, zero-heavy mix, uniform random.
    """
    rng = np.random.default_rng(seed)
    n = rows * channels
    if fmt == SampleFormat.FLOAT32:
        special = np.array([0.0, -0.0, 1.5, -np.inf, np.inf, np.nan, 1e-45, 3.4e38], np.float32)
        uniform = rng.integers(0, U32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)
    else:
        lo, hi = RANGES[fmt]
        special = np.array([0, lo, hi, -1, 1, 256, -256], np.int64)
        uniform = rng.integers(lo, hi + 1, n)
    if style == "zeros":
        vals = np.zeros(n, special.dtype)
    elif style == "extremes":
        vals = rng.choice(special, n)
    elif style == "mixed":
        vals = np.where(rng.random(n) < 0.6, special[0], uniform)
    else:
        vals = uniform
    return vals.reshape(rows, channels).astype(fmt.dtype)


@st.composite
def streams(draw, max_frames=8, max_channels=6, max_rows=5):
    fmt = draw(st.sampled_from(list(SampleFormat)))
    channels = draw(st.integers(1, max_channels))
    rows_cap = draw(st.integers(1, max_rows))
    n = draw(st.integers(1, max_frames))
    seq0 = draw(st.one_of(st.integers(0, U32 - 1), st.integers(U32 - n - 1, U32 - 1)))
    style = draw(st.sampled_from(["zeros", "extremes", "mixed", "uniform"]))
    seed = draw(st.integers(0, 2**32 - 1))
    frames = []
    for k in range(n):
        rows = draw(st.integers(1, rows_cap))
        samples = make_samples(fmt, rows, channels, seed + k, style)
        t_us = draw(st.one_of(st.just(0), st.integers(0, U32 - 1)))
        frames.append(((seq0 + k) % U32, t_us, samples))
    return fmt, channels, rows_cap, frames


def chunked(data: bytes, cuts: list[int]):
    points = sorted({c % (len(data) + 1) for c in cuts})
    prev = 0
    for p in points + [len(data)]:
        yield data[prev:p]
        prev = p


def decode_all(dec, data: bytes, cuts: list[int]):
    """Feed ``data`` in pieces; return the concatenated batch fields."""
    seq, t_us, rows, lost, samples, fidx, rif = [], [], [], [], [], [], []
    base = 0
    for piece in chunked(data, cuts):
        b = dec.feed(piece)
        seq.append(b.seq)
        t_us.append(b.t_us)
        rows.append(b.rows)
        lost.append(b.lost_before)
        samples.append(b.samples)
        fidx.append(b.frame_index + base)
        rif.append(b.row_in_frame)
        base += b.n_frames
        assert b.samples.shape == (b.n_rows, dec.channels)
        assert b.frame_index.shape == b.row_in_frame.shape == (b.n_rows,)
        assert int(b.rows.sum()) == b.n_rows
    cat = np.concatenate
    return cat(seq), cat(t_us), cat(rows), cat(lost), cat(samples), cat(fidx), cat(rif)


@pytest.fixture(scope="module", autouse=True)
def warm_kernels():
    """Load/compile every numba specialisation once, outside hypothesis timing."""
    for fmt in SampleFormat:
        FrameDecoder(1, fmt).feed(encode_frame(0, 0, np.zeros((1, 1)), fmt))
    CsvLineDecoder(1).feed(b"seq,t_us,a\n0,0,0\n")
    crc32(b"x")


# --------------------------------------------------------------------------- CRC and COBS

def test_crc32_check_value():
    # CRC-32/ISO-HDLC check value from the CRC catalogue
    assert crc32(b"123456789") == 0xCBF43926


@settings(max_examples=1500, **FAST)
@given(st.binary(max_size=300))
def test_crc32_matches_zlib(data):
    assert crc32(data) == zlib.crc32(data)


@settings(max_examples=1500, **FAST)
@given(st.lists(st.one_of(st.just(b"\x00"), st.binary(max_size=8),
                          st.integers(250, 520).map(lambda n: b"\x5a" * n)), max_size=6)
       .map(b"".join))
def test_cobs_matches_reference_and_round_trips(data):
    enc = cobs_encode(data)
    assert enc == ref_cobs_encode(data)
    assert b"\x00" not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(enc) == data


def test_cobs_decode_rejects_damage():
    with pytest.raises(BadInput, match="past its end"):
        cobs_decode(b"\x05\x01\x02")
    with pytest.raises(BadInput, match="offset 1"):
        cobs_decode(b"\x02\x00")


# --------------------------------------------------------------------------- round trips

@settings(max_examples=2500, **FAST)
@given(streams(), st.lists(st.integers(0, 10_000), max_size=12), st.booleans())
def test_round_trip_random_chunking(stream, cuts, leading_zero):
    fmt, channels, rows_cap, frames = stream
    wire = b"\x00" if leading_zero else b""
    for seq, t_us, samples in frames:
        payload = encode_payload(seq, t_us, samples, fmt)
        assert payload == ref_payload(seq, t_us, samples, fmt)
        frame = encode_frame(seq, t_us, samples, fmt)
        assert frame == ref_cobs_encode(payload) + b"\x00"
        wire += frame
    dec = FrameDecoder(channels, fmt, max_rows=rows_cap)
    seq, t_us, rows, lost, samples, fidx, rif = decode_all(dec, wire, cuts)
    assert seq.tolist() == [f[0] for f in frames]
    assert t_us.tolist() == [f[1] for f in frames]
    assert rows.tolist() == [f[2].shape[0] for f in frames]
    assert lost.tolist() == [0] * len(frames)
    assert samples.dtype == fmt.dtype
    assert same_samples(samples, np.concatenate([f[2] for f in frames]))
    assert fidx.tolist() == [k for k, f in enumerate(frames) for _ in range(f[2].shape[0])]
    assert rif.tolist() == [r for f in frames for r in range(f[2].shape[0])]
    c = dec.counters
    assert (c.frames_ok, c.rows_ok, c.bytes_in) == (len(frames), samples.shape[0], len(wire))
    assert c.resyncs == c.bytes_skipped == c.frames_lost == c.seq_resets == 0
    assert dec.buffered == 0


# --------------------------------------------------------------------------- corruption

corruptions = st.lists(
    st.tuples(st.sampled_from(["flip", "delete", "insert", "truncate"]),
              st.integers(0, 1 << 20), st.integers(0, 7),
              st.binary(min_size=1, max_size=24)),
    min_size=1, max_size=5)


def corrupt(wire: bytes, ops) -> tuple[bytes, list[int], list[bool]]:
    """Apply ``ops``; return the bytes, each byte's original index (-1 if
    inserted) and whether it was bit-flipped."""
    data = list(wire)
    orig = list(range(len(wire)))
    flipped = [False] * len(wire)
    for kind, pos, bit, blob in ops:
        if not data and kind != "insert":
            continue
        k = pos % (len(data) + (kind == "insert"))
        if kind == "flip":
            data[k] ^= 1 << bit
            flipped[k] = True
        elif kind == "delete":
            n = 1 + bit
            del data[k:k + n], orig[k:k + n], flipped[k:k + n]
        elif kind == "insert":
            data[k:k] = blob
            orig[k:k] = [-1] * len(blob)
            flipped[k:k] = [False] * len(blob)
        else:
            del data[k:], orig[k:], flipped[k:]
    return bytes(data), orig, flipped


@settings(max_examples=3000, **FAST)
@given(streams(max_frames=10), corruptions, st.lists(st.integers(0, 10_000), max_size=6))
def test_corruption_never_accepts_a_wrong_frame(stream, ops, cuts):
    fmt, channels, rows_cap, frames = stream
    # a leading delimiter, then the frames; spans[i] = (its preceding 0x00, its own 0x00)
    wire = b"\x00"
    spans = []
    for seq, t_us, samples in frames:
        start = len(wire) - 1
        wire += encode_frame(seq, t_us, samples, fmt)
        spans.append((start, len(wire) - 1))
    bad, orig, flipped = corrupt(wire, ops)
    where = {o: i for i, o in enumerate(orig) if o >= 0}

    def intact(a, b):
        # bytes a..b all present, contiguous, in order, none flipped
        if a not in where:
            return False
        i = where[a]
        return (orig[i:i + b - a + 1] == list(range(a, b + 1))
                and not any(flipped[i:i + b - a + 1]))

    dec = FrameDecoder(channels, fmt, max_rows=rows_cap)
    seq, t_us, rows, lost, samples, fidx, _ = decode_all(dec, bad, cuts)
    sent = {f[0]: frame_key(*f, fmt.dtype) for f in frames}
    first_row = np.concatenate([[0], np.cumsum(rows)])
    accepted = []
    for k in range(seq.shape[0]):
        got = samples[first_row[k]:first_row[k + 1]]
        key = frame_key(seq[k], t_us[k], got, fmt.dtype)
        assert sent.get(int(seq[k])) == key, "accepted a frame that was never sent"
        accepted.append(int(seq[k]))
    # every frame whose bytes and both delimiters survived is recovered
    for (s, e), f in zip(spans, frames):
        if intact(s, e):
            assert f[0] in accepted
    # accepted frames keep their order; lost frames are counted exactly
    order = [(s - frames[0][0]) % U32 for s in accepted]
    assert order == sorted(set(order))
    c = dec.counters
    assert c.frames_ok == len(accepted)
    assert c.seq_resets == 0
    if accepted:
        span = (accepted[-1] - accepted[0]) % U32 + 1
        assert c.frames_lost == span - len(accepted) == int(lost.sum())
        if accepted[0] == frames[0][0] and accepted[-1] == frames[-1][0]:
            assert c.frames_lost == len(frames) - len(accepted)
    rejected = (c.cobs_errors + c.length_errors + c.oversize + c.crc_errors
                + c.malformed + c.mismatched)
    assert c.resyncs == rejected
    assert dec.buffered <= dec.max_encoded


@settings(max_examples=1500, **FAST)
@given(st.binary(max_size=3000), st.sampled_from(list(SampleFormat)), st.integers(1, 4),
       st.integers(1, 4), st.lists(st.integers(0, 4000), max_size=8), st.booleans())
def test_random_bytes_never_crash_or_hang(data, fmt, channels, max_rows, cuts, synced):
    dec = FrameDecoder(channels, fmt, max_rows=max_rows, synced=synced)
    seq, _, rows, _, samples, _, _ = decode_all(dec, data, cuts)
    c = dec.counters
    assert c.bytes_in == len(data)
    assert c.frames_ok == seq.shape[0] and c.rows_ok == samples.shape[0] == int(rows.sum())
    assert 0 <= dec.buffered <= dec.max_encoded
    assert c.bytes_skipped + dec.buffered <= len(data)


def test_oversize_garbage_is_not_buffered():
    dec = FrameDecoder(4, "int16", max_rows=8)
    junk = b"\x01" * 65536
    for _ in range(64):  # 4 MiB without a delimiter
        dec.feed(junk)
        assert dec.buffered <= dec.max_encoded
    frame = encode_frame(5, 6, np.arange(8).reshape(2, 4), "int16")
    b = dec.feed(b"\x00" + frame)
    assert b.seq.tolist() == [5]
    c = dec.counters
    assert (c.oversize, c.resyncs, c.bytes_skipped) == (1, 1, 64 * 65536)


# --------------------------------------------------------------------------- rejection rules

def _frame_with(payload: bytes, **patch) -> bytes:
    """Re-pack a payload with patched header fields and a fresh, valid CRC."""
    fields = dict(zip(["magic", "version", "fmt", "flags", "seq", "t_us", "channels", "rows"],
                      struct.unpack_from("<BBBBIIHH", payload)))
    fields.update(patch)
    body = payload[16:-4]
    if "body" in patch:
        body = patch["body"]
    head = struct.pack("<BBBBIIHH", fields["magic"], fields["version"], fields["fmt"],
                       fields["flags"], fields["seq"], fields["t_us"], fields["channels"],
                       fields["rows"])
    data = head + body
    return ref_cobs_encode(data + struct.pack("<I", zlib.crc32(data))) + b"\x00"


def test_each_rejection_has_its_counter():
    good = encode_payload(1, 0, np.ones((2, 3), np.int16), "int16")
    dec = FrameDecoder(3, "int16", max_rows=4)
    cases = [
        ("malformed", _frame_with(good, magic=0x48)),
        ("malformed", _frame_with(good, version=2)),
        ("malformed", _frame_with(good, flags=1)),
        ("malformed", _frame_with(good, fmt=9)),
        ("mismatched", _frame_with(good, channels=2, body=good[16:-4][:8])),
        ("mismatched", encode_frame(1, 0, np.ones((2, 3)), "int32")),
        ("length_errors", _frame_with(good, rows=3)),  # header says 3 rows, 2 present
        ("length_errors", _frame_with(good, rows=0, body=b"")),
        ("length_errors", _frame_with(good, rows=5)),  # > max_rows (header lies)
        ("oversize", encode_frame(1, 0, np.ones((5, 3)), "int16")),  # > max_rows, honest
        ("length_errors", ref_cobs_encode(b"\x47\x01\x01") + b"\x00"),
        ("crc_errors", ref_cobs_encode(good[:-1] + bytes([good[-1] ^ 0x80])) + b"\x00"),
        ("cobs_errors", b"\x09\x47\x01\x00"),
        ("oversize", b"\x01" * (dec.max_encoded + 1) + b"\x00"),
    ]
    for name, wire in cases:
        before = dec.counters.as_dict()
        b = dec.feed(wire)
        after = dec.counters.as_dict()
        assert b.n_frames == 0, name
        assert after[name] == before[name] + 1, name
        assert after["resyncs"] == before["resyncs"] + 1, name
        assert after["bytes_skipped"] == before["bytes_skipped"] + len(wire) - 1, name
    assert dec.feed(_frame_with(good)).seq.tolist() == [1]


def test_sequence_gaps_wrap_and_resets():
    dec = FrameDecoder(1, "int16")
    one = np.zeros((1, 1), np.int16)
    wire = b"".join(encode_frame(s, 0, one) for s in [U32 - 2, U32 - 1, 2, 3, 1, 1, 7])
    b = dec.feed(wire)
    # U32-1 -> 2 skips 0 and 1 across the wrap; 3 -> 1 and 1 -> 1 are resets
    assert b.lost_before.tolist() == [0, 0, 2, 0, 0, 0, 5]
    c = dec.counters
    assert (c.seq_gaps, c.frames_lost, c.seq_resets) == (2, 7, 2)


def test_unsynced_start_and_reset():
    frame = encode_frame(3, 0, np.ones((1, 2)), "int16")
    dec = FrameDecoder(2, "int16", synced=False)
    b = dec.feed(frame[5:] + frame + encode_frame(4, 0, np.ones((1, 2)), "int16"))
    assert b.seq.tolist() == [3, 4]  # joined mid-frame: the partial frame is skipped
    c = dec.counters
    assert (c.resyncs, c.bytes_skipped, c.seq_resets) == (1, len(frame) - 6, 0)
    dec.feed(frame[:7])
    dec.reset(synced=True)
    assert dec.buffered == 0
    b = dec.feed(frame)
    assert b.seq.tolist() == [3] and b.lost_before.tolist() == [0]
    assert dec.counters.seq_resets == 0  # reset() forgot the last sequence number


def test_encoder_rejects_bad_samples():
    with pytest.raises(BadInput, match="out of range"):
        encode_frame(0, 0, np.array([[40000]]), "int16")
    with pytest.raises(BadInput, match="out of range"):
        encode_frame(0, 0, np.array([[1 << 23]]), "int24")
    with pytest.raises(BadInput, match="integers"):
        encode_frame(0, 0, np.array([[0.5]]), "int32")
    with pytest.raises(BadInput, match="unknown sample format"):
        encode_frame(0, 0, np.array([[1]]), "int8")
    with pytest.raises(BadInput):
        FrameDecoder(0, "int16")


@pytest.mark.parametrize("fmt", list(SampleFormat))
def test_bulk_encoder_equals_the_frame_by_frame_path(fmt):
    """encode_frames (one kernel call for a block) gives the bytes of encode_frame per frame,
    whose CRC is zlib's and header struct's: every format, extreme values, wrapping seq/t_us,
    zero bytes in the body (COBS) and a body over 254 bytes (COBS's long blocks)."""
    rng = np.random.default_rng(int(fmt))
    n, rows, channels = 9, 20, 16
    if fmt is SampleFormat.FLOAT32:
        s = rng.normal(size=(n * rows, channels)).astype(np.float32)
    else:
        lo, hi = {SampleFormat.INT16: (-(1 << 15), (1 << 15) - 1),
                  SampleFormat.INT24: (-(1 << 23), (1 << 23) - 1),
                  SampleFormat.INT32: (-(1 << 31), (1 << 31) - 1)}[fmt]
        s = rng.integers(lo, hi, size=(n * rows, channels), endpoint=True)
        s[0], s[1], s[2] = 0, lo, hi
    seq = (np.arange(n) + (1 << 32) - 4) & 0xFFFFFFFF
    t_us = (np.arange(n) * 1000 + (1 << 32) - 2500) & 0xFFFFFFFF
    data, ends = encode_frames(seq, t_us, s, rows, fmt)
    ref = [encode_frame(int(seq[k]), int(t_us[k]), s[k * rows:(k + 1) * rows], fmt) for k in range(n)]
    assert data == b"".join(ref)
    assert ends.tolist() == np.cumsum([len(f) for f in ref]).tolist()
    batch = FrameDecoder(channels, fmt).feed(b"\x00" + data)
    assert batch.n_frames == n and batch.seq.tolist() == seq.tolist()
    with pytest.raises(BadInput, match="frames of"):
        encode_frames(seq, t_us, s[:-1], rows, fmt)
    with pytest.raises(BadInput, match="out of range|integers") if fmt is not SampleFormat.FLOAT32 \
            else contextlib.nullcontext():
        bad = s.astype(np.float64)
        bad[5, 3] = 0.5
        encode_frames(seq, t_us, bad, rows, fmt)


def test_parse_payload_reference_path():
    s = np.array([[1, -2], [3, -4]], np.int32)
    head, out = parse_payload(encode_payload(9, 10, s, "int24"))
    assert (head.seq, head.t_us, head.rows, head.channels, head.fmt) == (9, 10, 2, 2,
                                                                         SampleFormat.INT24)
    assert np.array_equal(out, s)
    with pytest.raises(BadInput, match="CRC"):
        parse_payload(encode_payload(9, 10, s, "int24")[:-1] + b"\x00")


# --------------------------------------------------------------------------- CSV mode

CSV_LINE = re.compile(rb"(\d{1,10}),(\d{1,10})((?:,-?\d{1,10})+)")


def ref_csv(data: bytes, channels: int, max_line: int):
    """Line-by-line regex parser of docs §6 (the incomplete last line is held)."""
    out, names, bad, comments = [], None, 0, 0
    for line in data.split(b"\n")[:-1]:
        if len(line) > max_line:
            bad += 1
            continue
        if line.endswith(b"\r"):
            line = line[:-1]
        if not line:
            continue
        if line.startswith(b"#"):
            comments += 1
            continue
        if line.startswith(b"seq,"):
            if line.count(b",") == channels + 1:
                names = tuple(line.decode("ascii", "replace").split(",")[2:])
            continue
        m = CSV_LINE.fullmatch(line)
        vals = [int(v) for v in m.group(3)[1:].split(b",")] if m else []
        if (not m or len(vals) != channels or int(m.group(1)) >= U32 or int(m.group(2)) >= U32
                or any(not -(1 << 31) <= v < (1 << 31) for v in vals)):
            bad += 1
            continue
        out.append((int(m.group(1)), int(m.group(2)), vals))
    return out, names, bad, comments


csv_junk = st.one_of(
    st.binary(max_size=20).map(lambda b: b.replace(b"\n", b"")),
    st.sampled_from([b"", b"#boot", b"1,2", b"1,2,3,4,5,6,7,8", b"-1,0,0", b"1,2,+3",
                     b"1,2,3 ", b"99999999999,1,2", b"1,4294967296,0", b"1,1,2147483648",
                     b"1,1,-2147483649", b"1,1,--1", b"1,1,", b"seq,t_us", b"\r"]),
)


@st.composite
def csv_streams(draw):
    channels = draw(st.integers(1, 5))
    seq = draw(st.integers(0, U32 - 1))
    lines = []
    if draw(st.booleans()):
        lines.append(csv_header_line([f"ch{i}" for i in range(channels)]))
    for _ in range(draw(st.integers(0, 12))):
        if draw(st.integers(0, 3)) == 0:
            lines.append(draw(csv_junk) + b"\n")
        else:
            vals = draw(st.lists(st.integers(-(1 << 31), (1 << 31) - 1), min_size=channels,
                                 max_size=channels))
            seq = (seq + draw(st.sampled_from([1, 1, 1, 2, 5]))) % U32
            line = encode_csv_line(seq, draw(st.integers(0, U32 - 1)), np.array(vals))
            if draw(st.integers(0, 5)) == 0:
                line = line[:-1] + b"\r\n"
            lines.append(line)
    return channels, b"".join(lines) + draw(st.binary(max_size=6))


@settings(max_examples=1500, **FAST)
@given(csv_streams(), st.lists(st.integers(0, 2000), max_size=8))
def test_csv_matches_reference_parser(stream, cuts):
    channels, data = stream
    dec = CsvLineDecoder(channels)
    seq, t_us, rows, lost, samples, _, _ = decode_all(dec, data, cuts)
    want, names, bad, comments = ref_csv(data, channels, dec.max_line)
    assert seq.tolist() == [w[0] for w in want]
    assert t_us.tolist() == [w[1] for w in want]
    assert samples.tolist() == [w[2] for w in want]
    assert samples.dtype == np.int32
    c = dec.counters
    assert c.bad_lines + c.too_long == bad
    assert c.comments == comments
    assert dec.channel_names == names
    gaps = [0] + [(b - a - 1) % U32 for a, b in zip(seq.tolist(), seq.tolist()[1:])]
    assert lost.tolist() == gaps[:len(seq)]
    assert c.frames_lost == sum(gaps[:len(seq)])


@settings(max_examples=500, **FAST)
@given(st.binary(max_size=2000), st.integers(1, 4), st.lists(st.integers(0, 2000), max_size=6))
def test_csv_random_bytes_never_crash(data, channels, cuts):
    dec = CsvLineDecoder(channels, max_line=64)
    seq, _, _, _, samples, _, _ = decode_all(dec, data, cuts)
    assert samples.shape == (seq.shape[0], channels)
    assert dec.counters.bytes_in == len(data)


def test_csv_long_lines_are_not_buffered():
    dec = CsvLineDecoder(2)
    for _ in range(100):
        dec.feed(b"7" * 10000)
        assert dec._state[0] <= dec.max_line
    b = dec.feed(b"\n1,2,3,4\n")
    assert b.samples.tolist() == [[3, 4]]
    assert dec.counters.too_long == 1


# --------------------------------------------------------------------------- the doc

def _doc_blocks(kind: str) -> list[dict[str, str]]:
    text = DOC.read_text(encoding="utf-8")
    blocks = []
    for body in re.findall(rf"^```{kind}\n(.*?)^```", text, flags=re.S | re.M):
        fields, key = {}, None
        for line in body.splitlines():
            m = re.match(r"^(\w+)\s*:\s*(.*)$", line)
            if m:
                key = m.group(1)
                fields[key] = m.group(2)
            elif key and line.strip():
                fields[key] += " " + line.strip()
        blocks.append(fields)
    return blocks


def _hex(s: str) -> bytes:
    return bytes(int(x, 16) for x in s.split())


def _literal(s: str):
    if "*" in s:
        lit, n = s.rsplit("*", 1)
        return ast.literal_eval(lit.strip()) * int(n)
    return ast.literal_eval(s)


def test_doc_frame_vectors_are_what_the_code_produces():
    vectors = _doc_blocks("vector")
    assert len(vectors) >= 5
    zero_heavy = 0
    for v in vectors:
        fmt = SampleFormat(int(v["format"].split()[0]))
        seq, t_us, channels, rows = (int(v[k]) for k in ("seq", "t_us", "channels", "rows"))
        dtype = np.float32 if fmt == SampleFormat.FLOAT32 else np.int64
        samples = np.array(_literal(v["samples"]), dtype=dtype)
        assert samples.shape == (rows, channels), v["name"]
        payload, wire = _hex(v["payload"]), _hex(v["wire"])
        # independent references first, then the module
        assert payload == ref_payload(seq, t_us, samples, fmt), v["name"]
        assert int(v["crc32"], 16) == zlib.crc32(payload[:-4]), v["name"]
        assert wire == ref_cobs_encode(payload) + b"\x00", v["name"]
        assert encode_payload(seq, t_us, samples, fmt) == payload, v["name"]
        assert encode_frame(seq, t_us, samples, fmt) == wire, v["name"]
        b = FrameDecoder(channels, fmt, max_rows=rows).feed(wire)
        assert (b.seq.tolist(), b.t_us.tolist(), b.rows.tolist()) == ([seq], [t_us], [rows])
        assert same_samples(b.samples, samples.astype(fmt.dtype)), v["name"]
        zero_heavy += payload.count(0) > len(payload) // 2
    assert zero_heavy >= 1


def test_doc_resync_vector():
    (v,) = _doc_blocks("resync-vector")
    fmt = SampleFormat(int(v["format"].split()[0]))
    dec = FrameDecoder(int(v["channels"]), fmt, max_rows=2)
    b = dec.feed(_hex(v["input"]))
    assert b.seq.tolist() == _literal(v["seq"])
    c = dec.counters
    assert (c.resyncs, c.bytes_skipped, c.cobs_errors) == (int(v["resyncs"]),
                                                           int(v["skipped"]), 1)


def test_doc_csv_vector():
    (v,) = _doc_blocks("csv-vector")
    data = _hex(v["input"])
    dec = CsvLineDecoder(int(v["channels"]))
    b = dec.feed(data)
    assert b.seq.tolist() == _literal(v["seq"])
    assert b.t_us.tolist() == _literal(v["t_us"])
    assert b.samples.tolist() == _literal(v["samples"])
    assert b.lost_before.tolist() == _literal(v["lost_before"])
    assert dec.channel_names == tuple(_literal(v["names"]))
    assert dec.counters.bad_lines == int(v["bad_lines"])
    assert dec.counters.comments == int(v["comments"])
    # the text form printed above the block is the same bytes
    text = DOC.read_text(encoding="utf-8")
    shown = re.search(r"^```\n(seq,t_us,adc0.*?)^```", text, flags=re.S | re.M).group(1)
    as_bytes = "".join(line.strip() for line in shown.splitlines())
    assert as_bytes.replace("\\r", "\r").replace("\\n", "\n").encode() == data


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_doc_c_encoder_writes_vector_v1(tmp_path):
    text = DOC.read_text(encoding="utf-8")
    code = re.search(r"^```c\n(.*?)^```", text, flags=re.S | re.M).group(1)
    main = r"""
#include <stdio.h>
void uart_write(const uint8_t *p, size_t n) { fwrite(p, 1, n, stdout); }
int main(void) {
    static const int16_t v1[] = {1, -2, 300, -32768};
    static int16_t ff[130];
    for (int i = 0; i < 130; i++) ff[i] = -1;
    crc32_init();
    send_frame_int16(1, 1000, 2, 2, v1);
    send_frame_int16(2, 5000, 1, 130, ff);
    return 0;
}
"""
    src = tmp_path / "enc.c"
    src.write_text(code + main)
    exe = tmp_path / "enc"
    subprocess.run(["cc", "-std=c99", "-Wall", "-Werror", "-o", str(exe), str(src)], check=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True).stdout
    vectors = {v["name"]: _hex(v["wire"]) for v in _doc_blocks("vector")}
    assert out == vectors["v1-int16"] + vectors["v5-long-run-int16"]
