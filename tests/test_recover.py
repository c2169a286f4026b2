"""Recovery of killed, truncated and damaged logs; crash behaviour of a live writer."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.block import concat
from hil.errors import BadInput
from hil.log import LogWriter
from replay.reader import LogReader, read_blocks
from replay.recover import recover
from loghelpers import assert_doctor_ok, bits, make_blocks

ROOT = Path(__file__).resolve().parents[1]


def _finalized(tmp_path, n_blocks=120):
    """A finalized log with many small chunks, and its chunk index (read by mcap)."""
    p = tmp_path / "good.mcap"
    blocks = make_blocks(n_blocks, 20, 4)
    with LogWriter(p, autoflush=False, chunk_bytes=6000, min_block_rows=1) as w:
        for b in blocks:
            w.write_block(b)
    with open(p, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    return p, concat(blocks), chunks


def test_footerless_file(tmp_path):
    p, ref, chunks = _finalized(tmp_path)
    data = p.read_bytes()
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length + 200   # after the last chunk's indexes
    bad = tmp_path / "nofooter.mcap"
    bad.write_bytes(data[:cut])
    with pytest.raises(Exception):
        with open(bad, "rb") as f:
            make_reader(f).get_summary() or list(make_reader(f).iter_messages())
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    got = read_blocks(out)
    assert np.array_equal(got.seq, ref.seq) and np.array_equal(bits(got.values), bits(ref.values))
    windows = len(np.unique(ref.t_ns // 10_000_000))          # one message per 10 ms window
    assert st.messages_kept == windows and st.samples_kept == ref.n and not st.input_finalized
    assert f"kept {windows} messages" in st.line()


@pytest.mark.parametrize("frac", [0.13, 0.5, 0.77, 0.999])
def test_truncated_tail(tmp_path, frac):
    p, ref, chunks = _finalized(tmp_path)
    data = p.read_bytes()
    cut = int(len(data) * frac)
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    t_done = max(c.message_end_time for c in complete)
    got = read_blocks(out)
    must = ref.seq[ref.t_ns <= t_done]
    assert np.array_equal(got.seq[:must.size], must)             # every complete chunk kept
    assert np.array_equal(got.seq, ref.seq[:got.n])               # and nothing invented
    assert np.array_equal(bits(got.values), bits(ref.values[:got.n]))
    assert st.tail_bytes_lost > 0 or cut > chunks[-1].chunk_start_offset + chunks[-1].chunk_length


def test_damaged_chunk_loses_only_that_chunk(tmp_path):
    p, ref, chunks = _finalized(tmp_path)
    data = bytearray(p.read_bytes())
    k = len(chunks) // 2
    c = chunks[k]
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid:mid + 64] = bytes(64)                               # zero out compressed bytes
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInput, match="byte"):
        read_blocks(bad)
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    got = read_blocks(out)
    lost = (ref.t_ns >= c.message_start_time) & (ref.t_ns <= c.message_end_time + 9_999_999)
    in_chunk = set(ref.seq[(ref.t_ns // 10_000_000 >= c.message_start_time // 10_000_000) &
                           (ref.t_ns // 10_000_000 <= c.message_end_time // 10_000_000)].tolist())
    assert set(got.seq.tolist()) == set(ref.seq.tolist()) - in_chunk
    assert lost.sum() == len(in_chunk)
    assert st.chunks_damaged == 1 and st.chunks_kept == len(chunks) - 1
    n_msgs = len({t // 10_000_000 for t in ref.t_ns[list(in_chunk)].tolist()})
    assert st.messages_lost == n_msgs


def test_corrupt_length_field_resyncs(tmp_path):
    p, ref, chunks = _finalized(tmp_path)
    data = bytearray(p.read_bytes())
    c = chunks[3]
    struct.pack_into("<Q", data, c.chunk_start_offset + 1, 7 << 30)    # claims 7 GiB
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length    # and no footer
    bad = tmp_path / "len.mcap"
    bad.write_bytes(bytes(data[:cut]))
    out = tmp_path / "fixed.mcap"
    st = recover(bad, out)
    assert_doctor_ok(out)
    got = read_blocks(out)
    # the chunk's own header gives its true length and its CRC matches: nothing is lost
    assert np.array_equal(got.seq, ref.seq) and np.array_equal(bits(got.values), bits(ref.values))
    assert st.bytes_skipped == 0 and st.lost_chunks == [] and st.chunks_kept == len(chunks)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all" * 10, b"\x89MCAP0\r\n\x01"])
def test_recover_rejects_non_mcap(tmp_path, content):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(BadInput) as e:
        recover(p, tmp_path / "y.mcap")
    assert str(p) in str(e.value) and "\n" not in str(e.value)


# -- a live writer, killed ---------------------------------------------------------

WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from hil.block import SampleBlock
    from hil.log import LogWriter, finalize_on_signals
    out, side = sys.argv[1], sys.argv[2]
    rate, n, c = 1000, 10, 16
    names = [f"g{i:02d}.x" for i in range(c)]
    rng = np.random.default_rng(0)
    f = open(side, "w", buffering=1)
    with LogWriter(out, config_toml="x = 1\\n") as w, finalize_on_signals(w):
        seq = 0
        t_start = time.time_ns()
        f.write("start\\n")
        while True:
            t = t_start + (seq + np.arange(n)) * (10**9 // rate)
            wait = (int(t[-1]) - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            b = SampleBlock.from_values("rt", names, t, rng.normal(size=(n, c)), seq0=seq,
                                        recv_ns=time.time_ns())
            w.write_block(b)
            seq += n
            f.write(f"{seq - 1} {int(t[-1])}\\n")
""")


def _start_writer(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    out, side = tmp_path / "rt.mcap", tmp_path / "rt.seq"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, str(script), str(out), str(side)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if side.exists() and side.read_text().startswith("start"):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        raise AssertionError("writer did not start: " + proc.stderr.read().decode()[-2000:])
    return proc, out, side


def _reported(side):
    rows = [ln.split() for ln in side.read_text().splitlines()[1:] if ln.strip()]
    return np.array([[int(a), int(b)] for a, b in rows if b], dtype=np.int64)


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    proc, out, side = _start_writer(tmp_path)
    time.sleep(3.0)
    kill_ns = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)                          # reaps it and closes its pipes
    rep = _reported(side)
    with LogReader(out) as r:
        assert not r.finalized
    fixed = tmp_path / "fixed.mcap"
    st = recover(out, fixed)
    assert_doctor_ok(fixed)
    got = read_blocks(fixed)
    old = rep[rep[:, 1] < kill_ns - 1_000_000_000]
    need = int(old[-1, 0]) + 1                            # samples 0..need-1 are > 1 s old
    print(f"\nSIGKILL after ~3 s: writer reported {int(rep[-1, 0]) + 1} samples, "
          f"{need} older than 1 s; recovered {got.n}; {st.line()}")
    assert need >= 1500
    assert got.n >= need
    assert np.array_equal(got.seq, np.arange(got.n))      # a gap-free prefix
    assert got.n <= int(rep[-1, 0]) + 1 + 10


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_sigterm_finalize(tmp_path, sig):
    proc, out, side = _start_writer(tmp_path)
    time.sleep(1.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=15)
    rc = proc.returncode
    assert rc in (1, 130, 143, -sig), err.decode()[-2000:]
    rep = _reported(side)
    assert_doctor_ok(out)
    with LogReader(out) as r:
        assert r.finalized and r.config_toml() == "x = 1\n"
        got = concat(list(r.blocks()))
    assert got.n >= int(rep[-1, 0]) + 1                  # everything written is there
    assert np.array_equal(got.seq, np.arange(got.n))


# -- mutants of a multi-chunk log: what recover keeps and what it says it lost ------------

import contextlib
import io
import zlib

import zstandard
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

_REC_HEAD = struct.Struct("<BQ")


def _top_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of a valid MCAP file (spec layout)."""
    out, off = [], 8
    while off + 9 <= len(data) - 8:
        op, n = _REC_HEAD.unpack_from(data, off)
        out.append((off, op, 9 + n))
        if op == 0x02:          # footer
            break
        off += 9 + n
    return out


def _chunk_messages(data: bytes, off: int, length: int):
    """Messages of the chunk record at ``off`` (``length`` bytes in the original layout) when
    its uncompressed data matches its CRC, else None. Independent of the project: the zstd
    library, zlib and mcap-python's own record parser; the chunk's size, time and records
    length fields, which the CRC does not cover, are not trusted: the compressed records are
    the rest of the record in the original layout (MCAP spec, Chunk: start, end, uncompressed
    size, CRC, compression string, then the records' length and bytes)."""
    if off + length > len(data):
        return None
    body = data[off + 9:off + length]
    try:
        (ucrc, n_comp) = struct.unpack_from("<II", body, 24)
        if body[32:32 + n_comp] != b"zstd":
            return None
        records = body[32 + n_comp + 8:]
        raw = zstandard.ZstdDecompressor().decompressobj().decompress(records)
    except Exception:
        return None
    c = Chunk(compression="zstd", data=records, message_start_time=0, message_end_time=0,
              uncompressed_crc=ucrc, uncompressed_size=len(raw))
    if zlib.crc32(raw) != c.uncompressed_crc:
        return None
    try:
        recs = breakup_chunk(c, validate_crc=True)
    except Exception:
        return None
    return [(m.channel_id, m.log_time, m.sequence, bytes(m.data)) for m in recs if isinstance(m, Message)]


def _messages_of(path) -> list:
    with open(path, "rb") as f:
        return [(ch.id, m.log_time, m.sequence, bytes(m.data))
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.fixture(scope="module")
def multichunk(tmp_path_factory):
    """A finalized log of 16 chunks, two arrays and an event stream, with its layout."""
    d = tmp_path_factory.mktemp("mutants")
    p = d / "orig.mcap"
    a = make_blocks(16, 30, 3, seed=1, array="arrA")
    b = make_blocks(16, 30, 2, seed=2, array="arrB")
    with LogWriter(p, autoflush=False, chunk_bytes=1500, min_block_rows=1, config_toml="k = 1\n",
                   metadata={"bench": {"clock": "virtual"}}) as w:
        for x, y in zip(a, b):
            w.write_block(x)
            w.write_block(y)
            w.write_event(int(x.t_ns[0]), "tick", "block written", level="info")
    data = p.read_bytes()
    recs = _top_records(data)
    chunks = [(o, n) for o, op, n in recs if op == 0x06]
    msgs = {o: _chunk_messages(data, o, n) for o, n in chunks}
    assert len(chunks) >= 16 and all(v for v in msgs.values())
    rows = {}
    from hil.cdr import decode_sample_block
    for o, ms in msgs.items():
        rows[o] = sum(decode_sample_block(m[3]).t_ns.shape[0] for m in ms if len(m[3]) > 200
                      and m[0] in _sample_channels(p))
    return {"dir": d, "data": data, "records": recs, "chunks": chunks, "messages": msgs, "rows": rows}


def _sample_channels(p) -> set:
    with open(p, "rb") as f:
        s = make_reader(f).get_summary()
    return {cid for cid, c in s.channels.items() if c.topic.startswith("/gyro/")}


def _mutants(orig: bytes, recs, n_trunc=104, n_flip=104, n_head=104, seed=12):
    rng = np.random.default_rng(seed)
    size = len(orig)
    for cut in np.sort(rng.choice(np.arange(9, size), n_trunc, replace=False)):
        yield f"cut@{cut}", orig[:int(cut)]
    for pos in rng.choice(np.arange(8, size), n_flip, replace=False):
        m = bytearray(orig)
        m[int(pos)] ^= 1 << int(rng.integers(8))
        yield f"flip@{pos}", bytes(m)
    for i in rng.choice(len(recs), n_head):
        off, _, _ = recs[int(i)]
        pos = off + int(rng.integers(9))
        m = bytearray(orig)
        m[pos] ^= 1 << int(rng.integers(8))
        yield f"head@{pos}", bytes(m)
    # every byte of two chunks' headers, whatever this run's layout: opcode, length, times,
    # size, CRC, compression string and records length (the random flips above land on a
    # header field only when the layout happens to put one there)
    chunks = [o for o, op, _ in recs if op == 0x06]
    for o in (chunks[1], chunks[-2]):
        for i in range(9 + 8 * 3 + 4 + 4 + 4 + 8):
            m = bytearray(orig)
            m[o + i] ^= 1 << (i % 8)
            yield f"chunk-head@{o + i}", bytes(m)


def test_mutants_keep_every_chunk_whose_crc_verifies(multichunk, tmp_path):
    """418 mutants (truncations, random bit flips, flips in record and chunk headers) of a finalized
    multi-chunk log: recover keeps every message of every chunk whose data still matches its
    CRC, invents none, names every other chunk present as lost with its true message count
    when it reports one, and never reports an intact chunk's bytes as lost."""
    orig, recs = multichunk["data"], multichunk["records"]
    chunks, msgs = multichunk["chunks"], multichunk["messages"]
    every = set().union(*map(set, msgs.values()))
    n_cases = rows_intact = rows_kept = 0
    worst = []
    for name, mutant in _mutants(orig, recs):
        n_cases += 1
        src, out = tmp_path / "m.mcap", tmp_path / "r.mcap"
        src.write_bytes(mutant)
        # a chunk whose bytes are those of the original is intact (its CRC verified above)
        intact = {o for o, n in chunks if mutant[o:o + n] == orig[o:o + n]
                  or _chunk_messages(mutant, o, n) is not None}
        try:
            st = recover(src, out)
        except BadInput:
            # only a damaged header record with nothing after it may be refused
            assert mutant[:8] == orig[:8] and not intact, name
            continue
        assert src.read_bytes() == mutant, name                         # the input is untouched
        got = set(_messages_of(out))                                    # mcap-python reads the output
        want = set().union(*(set(msgs[o]) for o in intact)) if intact else set()
        assert want <= got, (name, len(want - got))
        assert got <= every, name                                       # nothing invented
        rows_intact += sum(multichunk["rows"][o] for o in intact)
        rows_kept += sum(multichunk["rows"][o] for o in intact if set(msgs[o]) <= got)
        # the report: lost chunks are exactly the damaged chunks whose header is in the file
        lost = {c["offset"]: c for c in st.lost_chunks}
        present = {o for o, n in chunks if o + 9 <= len(mutant)}
        assert not (set(lost) & intact), name
        damaged = present - intact
        missing = {o for o in damaged if o not in lost}
        for o in missing:     # not named as a chunk: then its bytes are inside a lost range
            assert any(s <= o < e for s, e in st.lost_ranges), (name, o)
        for o, c in lost.items():
            if c["messages"] is not None:
                assert c["messages"] == len(msgs[o]), (name, o, c)
        for o in intact:
            n = dict(chunks)[o]
            assert not any(s < o + n and o < e for s, e in st.lost_ranges), (name, o, st.lost_ranges)
        ranges = st.lost_ranges
        assert all(0 <= s < e <= len(mutant) for s, e in ranges)
        assert all(a[1] < b[0] for a, b in zip(ranges, ranges[1:]))
        assert st.bytes_skipped + st.tail_bytes_lost == sum(e - s for s, e in ranges)
        if not damaged and len(mutant) == len(orig) and name.startswith("flip"):
            worst.append(name)
    print(f"\n{n_cases} mutants: kept {rows_kept} of {rows_intact} rows of CRC-intact chunks")
    assert n_cases >= 400
    assert rows_kept == rows_intact


# -- the damage cases of issue 12, one by one -------------------------------------------

def _recover_bytes(tmp_path, data: bytes, name="bad.mcap"):
    src, out = tmp_path / name, tmp_path / f"fixed-{name}"
    src.write_bytes(data)
    st = recover(src, out)
    assert src.read_bytes() == data
    return st, out


def _rec(multichunk, op, k=0):
    return [r for r in multichunk["records"] if r[1] == op][k]


@pytest.mark.parametrize("finalized", [True, False])
def test_chunk_opcode_flipped_to_footer_keeps_every_chunk(multichunk, tmp_path, finalized):
    """0x06 -> 0x02 in the middle chunk used to end the scan with 'lost: nothing'."""
    orig = multichunk["data"]
    off, n = multichunk["chunks"][len(multichunk["chunks"]) // 2]
    data = bytearray(orig)
    data[off] ^= 0x04                                          # chunk 0x06 -> footer 0x02
    if not finalized:                                          # and no summary to lean on
        last, ln = multichunk["chunks"][-1]
        data = data[:last + ln]
    st, out = _recover_bytes(tmp_path, bytes(data))
    every = set().union(*map(set, multichunk["messages"].values()))
    assert set(_messages_of(out)) == every                    # mcap-python: all of them
    assert st.lost_chunks == [] and st.lost_ranges == [] and "lost: nothing" in st.line()


@pytest.mark.parametrize("finalized", [True, False])
def test_chunk_opcode_flipped_to_summary_offset_keeps_the_chunk(multichunk, tmp_path, finalized):
    """0x06 -> 0x0e (one bit) made a chunk look like a Summary Offset record, which the data
    section's scan skipped as an index: the chunk's rows were gone and nothing said so."""
    orig = multichunk["data"]
    off, n = multichunk["chunks"][1]
    data = bytearray(orig)
    data[off] ^= 0x08                                          # chunk 0x06 -> summary offset 0x0e
    if not finalized:
        last, ln = multichunk["chunks"][-1]
        data = data[:last + ln]
    st, out = _recover_bytes(tmp_path, bytes(data))
    every = set().union(*map(set, multichunk["messages"].values()))
    assert set(_messages_of(out)) == every
    assert st.lost_chunks == [] and st.lost_ranges == []


@pytest.mark.parametrize("extra", [1, 4096, 1 << 20, -4])
def test_damaged_header_length_keeps_every_chunk(multichunk, tmp_path, extra):
    """The Header's length field is outside every CRC: grown by a flipped bit it made the scan
    start thousands of bytes into the data section, dropping every chunk before that without
    naming a lost byte; the Header's own two strings say where it ends."""
    orig = multichunk["data"]
    data = bytearray(orig)
    (n,) = struct.unpack_from("<Q", data, 9)
    struct.pack_into("<Q", data, 9, n + extra)
    st, out = _recover_bytes(tmp_path, bytes(data))
    every = set().union(*map(set, multichunk["messages"].values()))
    assert set(_messages_of(out)) == every
    assert st.lost_chunks == [] and st.lost_ranges == [] and st.samples_kept == sum(multichunk["rows"].values())


def test_damaged_schema_is_taken_from_the_summary(multichunk, tmp_path):
    orig = multichunk["data"]
    sample_schema = next((o, n) for o, op, n in multichunk["records"]
                         if op == 0x03 and b"SampleBlock" in orig[o:o + n])
    data = bytearray(orig)
    i = orig.index(b"SampleBlock", sample_schema[0])
    data[i] ^= 0x20                                            # 'S' -> 's' in the data-section copy
    struct.pack_into("<H", data, sample_schema[0] + 9, 0)     # and an invalid schema id
    st, out = _recover_bytes(tmp_path, bytes(data))
    every = set().union(*map(set, multichunk["messages"].values()))
    assert set(_messages_of(out)) == every
    with open(out, "rb") as f:
        names = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert "gyrobench_msgs/msg/SampleBlock" in names
    assert st.samples_kept == sum(multichunk["rows"].values()) and st.definitions_from_summary > 0
    assert st.lost_ranges == [[sample_schema[0], sample_schema[0] + sample_schema[1]]]


@pytest.mark.parametrize("finalized", [True, False])
def test_damaged_metadata_length_loses_only_that_record(multichunk, tmp_path, finalized):
    orig = multichunk["data"]
    off, _, n = _rec(multichunk, 0x0C)
    data = bytearray(orig)
    struct.pack_into("<Q", data, off + 1, n + 1000)            # claims 1000 bytes too many
    if not finalized:
        last, ln = multichunk["chunks"][-1]
        data = data[:last + ln]
    st, out = _recover_bytes(tmp_path, bytes(data))
    assert st.samples_kept == sum(multichunk["rows"].values())
    assert st.lost_ranges == [[off, off + n]] and st.bytes_skipped == n and st.lost_chunks == []


def test_inflated_message_index_length_does_not_hide_the_next_chunk(multichunk, tmp_path):
    orig = multichunk["data"]
    chunks = multichunk["chunks"]
    k = len(chunks) // 3
    after = [r for r in multichunk["records"] if r[1] == 0x07 and chunks[k][0] < r[0] < chunks[k + 1][0]]
    off, _, n = after[-1]
    data = bytearray(orig)
    struct.pack_into("<Q", data, off + 1, n - 9 + 4096)        # swallows the next chunk
    last, ln = chunks[-1]
    st, out = _recover_bytes(tmp_path, bytes(data[:last + ln]))   # without the summary
    every = set().union(*map(set, multichunk["messages"].values()))
    assert set(_messages_of(out)) == every
    assert st.lost_ranges == [[off, off + n]] and st.chunks_kept == len(chunks)


def _crafted_huge_chunk(path, usize=1 << 30):
    """A 40 KB file with one chunk of ``usize`` zero bytes (valid CRC) and no summary."""
    from hil.mcap import MAGIC
    comp = zstandard.ZstdCompressor(level=1).compressobj(size=usize)
    crc, piece = 0, bytes(16 << 20)
    payload = []
    for _ in range(usize // len(piece)):
        crc = zlib.crc32(piece, crc)
        payload.append(comp.compress(piece))
    payload.append(comp.flush())
    payload = b"".join(payload)
    body = struct.pack("<QQQI", 1, 2, usize, crc) + struct.pack("<I", 4) + b"zstd" + \
        struct.pack("<Q", len(payload)) + payload
    hdr = struct.pack("<I", 4) + b"ros2" + struct.pack("<I", 0)
    data = MAGIC + _REC_HEAD.pack(0x01, len(hdr)) + hdr + _REC_HEAD.pack(0x06, len(body)) + body
    path.write_bytes(data)
    return data


PEAK = textwrap.dedent("""
    import resource, sys
    sys.argv = ["hil"] + sys.argv[1:]
    import cli
    try:
        cli.main(sys.argv[1:])
    except SystemExit as e:
        code = e.code
    # VmHWM is this process's own peak: ru_maxrss survives execve(2) and so can
    # report the parent's size (the test runner's) instead of the command's
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
    peak = int(hwm[0].split()[1]) // 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
    print("PEAK", peak, "CODE", code)
""")


def test_a_1gib_zero_chunk_is_streamed_not_held(tmp_path):
    """recover (3.1 GB peak) and replay (2.1 GB) held the whole chunk; both stream it now."""
    bad = tmp_path / "zero.mcap"
    data = _crafted_huge_chunk(bad)
    assert len(data) < 100_000
    script = tmp_path / "peak.py"
    script.write_text(PEAK)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for args in (["recover", str(bad), "-o", str(tmp_path / "out.mcap")], ["replay", str(bad), "--max"]):
        r = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, env=env,
                           timeout=300)
        peak = int(r.stdout.split("PEAK")[1].split()[0])
        code = int(r.stdout.split("CODE")[1].split()[0])
        print(f"\n{args[0]} of a 1 GiB zero chunk: peak RSS {peak} MB, exit {code}: {r.stderr.strip()}")
        assert peak < 400, peak
        assert "Traceback" not in r.stderr
        if args[0] == "recover":
            assert code == 0 and "1 chunk(s)" in r.stdout
        else:
            assert code == 2 and len(r.stderr.strip().splitlines()) == 1 and "opcode 0x00" in r.stderr
    assert bad.read_bytes() == data


def test_a_block_with_empty_units_is_one_line_exit_2(tmp_path):
    """replay and fuse crashed with `SampleBlock.units: ''` on a block of zeros."""
    import cli
    from hil.cdr import SAMPLE_BLOCK_MSG, SAMPLE_BLOCK_TYPE
    from hil.mcap import McapFileWriter
    p = tmp_path / "units.mcap"
    w = McapFileWriter(p)
    sid = w.add_schema(SAMPLE_BLOCK_TYPE, "ros2msg", SAMPLE_BLOCK_MSG.encode())
    cid = w.add_channel("/gyro/a", sid, metadata={"array": "a"})
    w.add_message(cid, 1000, 1000, b"\x00\x01\x00\x00" + bytes(64))
    w.finish()
    before = p.read_bytes()
    for args in (["replay", str(p), "--max"], ["fuse", str(p), "--method", "average", "-o",
                                                 str(tmp_path / "f.mcap")]):
        err = io.StringIO()
        with pytest.raises(SystemExit) as e, contextlib.redirect_stderr(err):
            cli.main(args)
        lines = err.getvalue().strip().splitlines()
        assert e.value.code == 2 and len(lines) == 1 and "not a valid sample block" in lines[0], lines
        assert str(p) in lines[0]
    assert p.read_bytes() == before
