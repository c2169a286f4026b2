"""The fast read path: many small chunks read in few file reads, the summary's chunk
index parsed in one unpack per field group, SampleBlock payloads decoded by layout.

References are independent of our reader: mcap-python's summary and message
iteration, mcap_ros2's decoder generated from the schema text in the log.
"""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic

import hil.cdr as C
from hil.block import SampleBlock
from hil.log import LogWriter
from hil.mcap import McapFile
from replay.reader import LogReader


def _write_100hz(path, rows: int, channels: int = 3, seed: int = 0) -> np.ndarray:
    """A 100 Hz array through LogWriter with its default chunking (about 2 messages a chunk)."""
    rng = np.random.default_rng(seed)
    names = tuple(f"g{i:02d}.z" for i in range(channels))
    v = rng.normal(size=(rows, channels))
    raw = rng.integers(-32768, 32767, size=(rows, channels)).astype(np.int32)
    st = rng.integers(0, 32, size=(rows, channels)).astype(np.uint8)
    with LogWriter(path, autoflush=False) as w:
        for a in range(0, rows, 777):
            m = min(777, rows - a)
            seq = np.arange(a, a + m, dtype=np.int64)
            w.write_block(SampleBlock("arr", names, (seq + 1) * 10_000_000, v[a:a + m], raw[a:a + m],
                                      st[a:a + m], seq))
    return v, raw, st


def _reference(path):
    """Rows of /gyro/arr decoded by mcap-python + mcap_ros2 (message by message, file order)."""
    out = {k: [] for k in ("t_ns", "values", "raw", "status", "seq")}
    with open(path, "rb") as f:
        r = make_reader(f)
        dec = None
        for schema, channel, m in r.iter_messages(topics=["/gyro/arr"], log_time_order=True):
            dec = dec or generate_dynamic(schema.name, schema.data.decode())[schema.name]
            msg = dec(m.data)
            n, c = msg.n_samples, msg.n_channels
            out["t_ns"].append(np.asarray(msg.t_ns, np.int64))
            out["values"].append(np.asarray(msg.values, np.float64).reshape(n, c))
            out["raw"].append(np.asarray(msg.raw, np.int32).reshape(n, c))
            out["status"].append(np.frombuffer(bytes(msg.status), np.uint8).reshape(n, c)
                                 if isinstance(msg.status, (bytes, bytearray)) else
                                 np.asarray(msg.status, np.uint8).reshape(n, c))
            out["seq"].append(np.asarray(msg.seq, np.int64))
    return {k: np.concatenate(v) for k, v in out.items()}


def test_many_small_chunks_read_bit_exact_in_few_reads(tmp_path):
    p = tmp_path / "small.mcap"
    v, raw, st = _write_100hz(p, 6000)
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
    n_chunks = len(summary.chunk_indexes)
    assert n_chunks > 50     # 60 s of a 100 Hz array, flushed every 0.5 s of log time

    reads = []
    with LogReader(p) as r:
        f = r.container.f
        real = f.read

        def counted(*a):
            b = real(*a)
            reads.append(len(b))
            return b

        f.read = counted
        blocks = list(r.blocks("arr"))
    ref = _reference(p)
    t = np.concatenate([b.t_ns for b in blocks])
    assert np.array_equal(t, ref["t_ns"]) and np.array_equal(t, (np.arange(6000) + 1) * 10_000_000)
    got = {k: np.concatenate([getattr(b, k) for b in blocks]) for k in ("values", "raw", "status", "seq")}
    for k in got:
        assert np.array_equal(got[k], ref[k]), k
    assert got["values"].tobytes() == v.tobytes()
    assert np.array_equal(got["raw"], raw) and np.array_equal(got["status"], st)
    # the chunks come in reads of up to 1 MiB, not two reads (head, body) per chunk
    assert len(reads) <= 3, (len(reads), n_chunks)
    assert sum(reads) < p.stat().st_size


def test_chunk_index_parse_matches_mcap_python(tmp_path):
    p = tmp_path / "idx.mcap"
    _write_100hz(p, 3000, channels=5)
    with open(p, "rb") as f:
        ref = make_reader(f).get_summary().chunk_indexes
    with McapFile(p) as m:
        ours = m.summary.chunks
    assert len(ours) == len(ref) > 10
    for a, b in zip(ours, ref):
        assert (a.offset, a.length, a.start_time, a.end_time, a.uncompressed_size) == \
            (b.chunk_start_offset, b.chunk_length, b.message_start_time, b.message_end_time,
             b.uncompressed_size)
        assert set(a.channels) == set(b.message_index_offsets)


@pytest.mark.parametrize("array", ["a", "ab", "abc", "abcd", "arr_77x"])
@pytest.mark.parametrize("channels", [1, 2, 5])
def test_sample_block_decoded_by_layout_equals_mcap_ros2(array, channels):
    """The second and later messages of a header take the layout path; every padding case
    (array name length, channel count, 0 to 3 rows) decodes as mcap_ros2 decodes it."""
    dec = generate_dynamic(C.SAMPLE_BLOCK_TYPE, C.SCHEMAS[C.SAMPLE_BLOCK_TYPE])[C.SAMPLE_BLOCK_TYPE]
    names = tuple(f"c{i}" * (i + 1) for i in range(channels))
    rng = np.random.default_rng(channels)
    samples = C.SampleDecoder()
    for rep in range(2):                   # first: field by field (learns the header); then by layout
        for n in (0, 1, 2, 3):
            v = rng.normal(size=(n, channels))
            raw = rng.integers(-9, 9, size=(n, channels)).astype(np.int32)
            st = rng.integers(0, 255, size=(n, channels)).astype(np.uint8)
            seq = np.arange(n, dtype=np.int64) + 7
            data = C.encode_sample_block(SampleBlock(array, names, seq * 3 + 1, v, raw, st, seq))
            assert (samples.layout(data) is None) == (rep == 0 and n == 0)
            got = samples.decode(memoryview(data))
            ref = dec(data)
            assert got.array == ref.array == array and got.channels == tuple(ref.channels) == names
            assert got.units == ref.units
            assert got.values.tobytes() == np.asarray(ref.values, np.float64).tobytes()
            assert np.array_equal(got.raw.ravel(), np.asarray(ref.raw, np.int32))
            assert bytes(got.status.ravel()) == bytes(ref.status)
            assert np.array_equal(got.t_ns, np.asarray(ref.t_ns)) and np.array_equal(got.seq, seq)
            assert got.values.shape == (n, channels)
            assert samples.header(data) == C.sample_block_header(data) == (array, names, "rad/s", n)


def test_a_damaged_count_after_a_known_header_is_still_an_error():
    names = ("x", "y")
    seq = np.arange(4, dtype=np.int64)
    good = C.encode_sample_block(SampleBlock("arr", names, seq, np.ones((4, 2)), np.zeros((4, 2), np.int32),
                                             np.zeros((4, 2), np.uint8), seq))
    samples = C.SampleDecoder()
    samples.decode(good)                   # the header is known from here on
    assert samples.layout(good) is not None
    v_count = good.index(np.uint32(8).tobytes(), 60)   # the values' element count (4 x 2)
    bad = bytearray(good)
    bad[v_count:v_count + 4] = np.uint32(9).tobytes()
    with pytest.raises(C.CdrError):
        samples.decode(bytes(bad))
    with pytest.raises(C.CdrError):
        samples.decode(good[:-5])          # the seq array runs past the end


def _message(array: str, rows: int = 3) -> bytes:
    seq = np.arange(rows, dtype=np.int64)
    return C.encode_sample_block(SampleBlock(array, ("x", "y"), seq + 1, np.ones((rows, 2)),
                                             np.zeros((rows, 2), np.int32), np.zeros((rows, 2), np.uint8), seq))


def test_what_a_decoder_remembers_is_its_own_and_bounded():
    """Headers and layouts learnt by one decoder (one reader's) are not seen by another, nor
    left behind by the one-message functions; a decoder keeps the last HEADERS_KEPT headers."""
    first = _message("first")
    one, other = C.SampleDecoder(), C.SampleDecoder()
    assert one.layout(first) is None
    one.decode(first)
    C.decode_sample_block(_message("module"))
    assert one.layout(first) is not None
    assert other.layout(first) is None and C.SampleDecoder().layout(_message("module")) is None
    assert other.decode(first).values.tobytes() == one.decode(first).values.tobytes()
    for k in range(C.SampleDecoder.HEADERS_KEPT):          # as many other headers as it keeps
        one.decode(_message(f"a{k}"))
    assert one.layout(first) is None                        # the oldest is gone
    assert one.layout(_message(f"a{C.SampleDecoder.HEADERS_KEPT - 1}")) is not None


def test_two_readers_do_not_share_what_they_learnt(tmp_path):
    p = tmp_path / "r.mcap"
    _write_100hz(p, 500)
    with LogReader(p) as a, LogReader(p) as b:
        m = next(a.messages(["/gyro/arr"]))
        assert a.samples is not b.samples
        assert a.samples.layout(m.data) is None
        list(a.blocks("arr"))
        assert a.samples.layout(m.data) is not None and b.samples.layout(m.data) is None


def test_row_count_from_headers_finalized_and_not(tmp_path):
    p = tmp_path / "rows.mcap"
    _write_100hz(p, 4321)
    with LogReader(p) as r:
        assert r.sample_rows("arr") == len(_reference(p)["t_ns"]) == 4321
    cut = tmp_path / "cut.mcap"          # no footer: counted in file order
    cut.write_bytes(p.read_bytes()[:p.stat().st_size // 2])
    with LogReader(cut) as r:
        assert not r.finalized
        assert r.sample_rows("arr") == sum(b.n for b in r.blocks("arr")) > 0


def test_a_summary_changed_in_place_is_parsed_again(tmp_path):
    """Summaries are parsed once per content: the same file with other summary bytes (same
    size, changed in place) is not read from the earlier parse."""
    import struct

    p = tmp_path / "s.mcap"
    _write_100hz(p, 2000)
    data = bytearray(p.read_bytes())
    foot = len(data) - 8 - 29
    struct.pack_into("<I", data, foot + 25, 0)                 # no summary CRC: only the bytes tell
    p.write_bytes(bytes(data))
    with McapFile(p) as m:
        assert m.finalized
        first = m.summary.chunks[0]
    s_start = struct.unpack_from("<Q", data, foot + 9)[0]
    i = data.index(bytes([0x08]), s_start)           # the first Chunk Index record of the summary
    while struct.unpack_from("<Q", data, i + 9 + 16)[0] != first.offset:
        i = data.index(bytes([0x08]), i + 1)
    struct.pack_into("<Q", data, i + 9 + 16, len(data) + 5)   # its chunk offset now points past the end
    p.write_bytes(bytes(data))
    with McapFile(p) as m:
        assert not m.finalized and "past the end" in m.not_finalized_reason


def _rows(blocks):
    bl = list(blocks)
    return {k: np.concatenate([getattr(b, k) for b in bl]) for k in ("t_ns", "values", "raw", "status", "seq")}, bl


def test_row_blocks_give_the_rows_of_blocks_bit_for_bit(tmp_path):
    """Joined rows equal the message-by-message rows: one array of many small chunks, two
    arrays and a truth topic interleaved (rows of unequal messages), and a cut file."""
    p = tmp_path / "one.mcap"
    _write_100hz(p, 5000, channels=4)
    two = tmp_path / "two.mcap"
    rng = np.random.default_rng(5)
    with LogWriter(two, autoflush=False) as w:
        for k in range(40):
            n = 50 + (k % 7) * 13
            t = 10**9 + (k * 1000 + np.arange(n, dtype=np.int64) * (1000 // n)) * 1_000_000
            w.write_block(SampleBlock.from_values("a", ["a0", "a1"], t, rng.normal(size=(n, 2)), seq0=k * 200))
            w.write_block(SampleBlock.from_values("b", ["b0"], t, rng.normal(size=(n, 1)), seq0=k * 200))
            w.write_truth(t, rng.normal(size=(n, 3)))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes()[:p.stat().st_size * 2 // 3])
    for path, array in ((p, "arr"), (two, "a"), (two, "b"), (cut, "arr")):
        with LogReader(path) as r:
            ref, _ = _rows(r.blocks(array))
            got, blocks = _rows(r.row_blocks(array, rows=1000))
        for k in ref:
            assert got[k].dtype == ref[k].dtype and got[k].tobytes() == ref[k].tobytes(), (path.name, array, k)
        assert all(b.array == array for b in blocks)
        assert max(b.n for b in blocks) <= 2000      # long runs are cut to about `rows`
    with LogReader(p) as r:
        assert [b.n for b in r.row_blocks("arr", rows=2500)] == [5000]   # ~150 messages located at once


def test_a_chunk_too_large_to_hold_is_read_as_it_streams(tmp_path, monkeypatch):
    """Chunks above the streaming limit are parsed as they decompress: the messages, row count
    and joined rows are those of the in-memory path, checked against mcap-python."""
    import hil.mcap as M

    p = tmp_path / "big.mcap"
    _write_100hz(p, 3000, channels=2)
    ref = _reference(p)
    with LogReader(p) as r:
        mem_rows = r.sample_rows("arr")
        mem_msgs = [(m.log_time, bytes(m.data)) for m in r.messages(["/gyro/arr"])]
    monkeypatch.setattr(M, "STREAM_CHUNK_BYTES", 1024)   # every chunk of this log is larger
    with LogReader(p) as r:
        assert all(c.uncompressed_size > 1024 for c in r.container.summary.chunks)
        assert all(d is None for _, d in r.container.read_chunks(r.container.summary.chunks))
        assert r.sample_rows("arr") == mem_rows == len(ref["t_ns"]) == 3000
        assert [(m.log_time, bytes(m.data)) for m in r.messages(["/gyro/arr"])] == mem_msgs
        got, _ = _rows(r.row_blocks("arr", rows=1000))
    for k in ref:
        assert got[k].tobytes() == ref[k].astype(got[k].dtype).tobytes(), k


@pytest.mark.parametrize("damage", ["opcode", "length"])
def test_a_damaged_header_record_leaves_no_file_open(tmp_path, damage):
    """The error reaches the caller; the handle opened to read it does not outlive it."""
    import os
    from hil.mcap import McapError
    p = tmp_path / "a.mcap"
    _write_100hz(p, 50)
    b = bytearray(p.read_bytes())
    if damage == "opcode":
        b[8] = 0x02                                        # a Footer's opcode where the Header is
    else:
        b[9:17] = (len(b)).to_bytes(8, "little")           # longer than the file
    p.write_bytes(bytes(b))
    before = len(os.listdir("/proc/self/fd"))
    errors = []                                            # held, as a caller's handler may
    for _ in range(20):
        with pytest.raises(McapError) as e:
            McapFile(p)
        errors.append(e)
    assert len(os.listdir("/proc/self/fd")) == before
