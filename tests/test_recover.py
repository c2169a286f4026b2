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
    proc.wait(10)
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
    rc = proc.wait(15)
    assert rc in (1, 130, 143, -sig), proc.stderr.read().decode()[-2000:]
    rep = _reported(side)
    assert_doctor_ok(out)
    with LogReader(out) as r:
        assert r.finalized and r.config_toml() == "x = 1\n"
        got = concat(list(r.blocks()))
    assert got.n >= int(rep[-1, 0]) + 1                  # everything written is there
    assert np.array_equal(got.seq, np.arange(got.n))


# -- mutants of a multi-chunk log: what recover keeps and what it says it lost ------------

import io
import zlib

import zstandard
from mcap.data_stream import ReadDataStream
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
    library, zlib and mcap-python's own chunk parser; the chunk's size and time fields,
    which the CRC does not cover, are not trusted."""
    if off + length > len(data):
        return None
    try:
        c = Chunk.read(ReadDataStream(io.BytesIO(data[off + 9:off + length])))
        if c.compression != "zstd":
            return None
        raw = zstandard.ZstdDecompressor().decompressobj().decompress(c.data)
    except Exception:
        return None
    if zlib.crc32(raw) != c.uncompressed_crc:
        return None
    c.uncompressed_size = len(raw)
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
    from hil.log import decode_sample_block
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


def test_mutants_keep_every_chunk_whose_crc_verifies(multichunk, tmp_path):
    """312 mutants (truncations, random bit flips, flips in record headers) of a finalized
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
    assert n_cases >= 300
    assert rows_kept == rows_intact
