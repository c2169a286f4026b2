"""The log format and writer: CDR against mcap_ros2, container against mcap and doctor."""

from __future__ import annotations

import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from hil.block import EstimateBlock, SampleBlock, concat
from hil import cdr as C
from hil import log as L
from loghelpers import assert_doctor_ok, bits, make_blocks


def _ros_decode(type_name, data):
    return generate_dynamic(type_name, C.SCHEMAS[type_name])[type_name](data)


@pytest.mark.parametrize("names", [("a",), ("bb", "c"), ("abc", "defg", "h"), ("g00.x", "g00.y", "g00.z", "g01.x"),
                                   ("x" * 5, "y" * 6, "z" * 7)])
@pytest.mark.parametrize("array", ["a", "arr01", "bench_long_name"])
@pytest.mark.parametrize("n", [1, 2, 7])
def test_sample_block_cdr_decodes_with_mcap_ros2(names, array, n):
    """Every padding case (string lengths mod 8, odd row counts) against the reference decoder."""
    rng = np.random.default_rng(len(names) * 100 + n)
    c = len(names)
    t = 1_700_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 125_000
    b = SampleBlock(array, names, t, rng.normal(size=(n, c)),
                    rng.integers(-2**31, 2**31 - 1, size=(n, c), dtype=np.int32),
                    rng.integers(0, 256, size=(n, c), dtype=np.uint8),
                    np.arange(5, 5 + n, dtype=np.int64), 0, "rad/s")
    data = C.encode_sample_block(b)
    m = _ros_decode(C.SAMPLE_BLOCK_TYPE, data)
    assert m.header.stamp.sec == 1_700_000_000 and m.header.stamp.nanosec == 123_456_789
    assert m.header.frame_id == array and m.array == array
    assert tuple(m.channels) == names and m.units == "rad/s"
    assert (m.n_samples, m.n_channels) == (n, c)
    assert np.array_equal(np.array(m.t_ns, np.int64), t)
    assert np.array_equal(bits(np.array(m.values)), bits(b.values.ravel()))
    assert np.array_equal(np.array(m.raw, np.int32), b.raw.ravel())
    assert bytes(m.status) == b.status.tobytes() if isinstance(m.status, (bytes, bytearray)) \
        else np.array_equal(np.array(m.status, np.uint8), b.status.ravel())
    assert np.array_equal(np.array(m.seq, np.int64), b.seq)
    # and the other way: mcap_ros2's encoding decodes with ours, bit for bit
    enc = serialize_dynamic(C.SAMPLE_BLOCK_TYPE, C.SAMPLE_BLOCK_MSG)[C.SAMPLE_BLOCK_TYPE]
    theirs = enc({"header": {"stamp": {"sec": 1_700_000_000, "nanosec": 123_456_789}, "frame_id": array},
                  "array": array, "channels": list(names), "units": "rad/s", "n_samples": n,
                  "n_channels": c, "t_ns": t.tolist(), "values": b.values.ravel().tolist(),
                  "raw": b.raw.ravel().tolist(), "status": b.status.ravel().tolist(),
                  "seq": b.seq.tolist()})
    assert bytes(theirs) == data
    s = C.decode_sample_block(theirs)
    assert np.array_equal(bits(s.values), bits(b.values)) and s.channels == names


def test_rate_estimate_and_log_cdr_match_mcap_ros2():
    rng = np.random.default_rng(3)
    t = np.arange(11, dtype=np.int64) * 50_000 + 7
    rb = C.RateBlock(("z",), t, rng.normal(size=(11, 1)))
    m = _ros_decode(C.RATE_BLOCK_TYPE, C.encode_rate_block(rb))
    assert m.axes == ["z"] and np.array_equal(np.array(m.values), rb.values.ravel())
    assert np.array_equal(np.array(m.t_ns), t)
    eb = EstimateBlock("arr0", "ekf", ("x", "y", "z"), t, rng.normal(size=(11, 3)), rng.random((11, 3)))
    m = _ros_decode(C.ESTIMATE_BLOCK_TYPE, C.encode_estimate_block(eb))
    assert (m.array, m.method, list(m.axes)) == ("arr0", "ekf", ["x", "y", "z"])
    assert np.array_equal(np.array(m.values), eb.value.ravel())
    assert np.array_equal(np.array(m.variance), eb.var.ravel())
    back = C.decode_estimate_block(C.encode_estimate_block(eb))
    assert np.array_equal(back.var, eb.var) and back.axes == eb.axes
    ev = C.Event(3_000_000_001, "fifo_overflow", "g03 FIFO overflow, 12 samples lost", "error", "arr0/g03")
    m = _ros_decode(C.LOG_TYPE, C.encode_event(ev))
    assert (m.stamp.sec, m.stamp.nanosec, m.level) == (3, 1, 40)
    assert (m.name, m.msg, m.function, m.file, m.line) == ("arr0/g03", ev.text, "fifo_overflow", "", 0)
    assert C.decode_event(C.encode_event(ev)) == ev


def _write_full(path, blocks, **kw):
    t = np.concatenate([b.t_ns for b in blocks])
    with L.LogWriter(path, config_toml="[bench]\nname = 'x'\n",
                     devices=[{"name": "g00", "part": "mpu6050", "address": 0x68, "mux_channel": 0,
                               "who_am_i": 0x68, "range": "250dps", "odr_hz": 1000}],
                     attachments=[("notes.txt", b"hello", "text/plain")], **kw) as w:
        for b in blocks:
            w.write_block(b)
        w.write_truth(t, np.sin(t * 1e-9))
        w.write_estimates("arr0", "average", t, np.ones((len(t), 3)), np.full((len(t), 3), 0.25))
        w.write_event(int(t[3]), "nack", "g01 NACK", level="warn", source="arr0/g01")
    return t


def test_written_file_passes_doctor_and_stock_reader(tmp_path):
    p = tmp_path / "run.mcap"
    blocks = make_blocks(30, 41, 9)
    t = _write_full(p, blocks)
    s = assert_doctor_ok(p)
    assert s["complete"] is True
    ref = concat(blocks)
    vals, seqs, topics = [], [], set()
    with open(p, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summ = r.get_summary()
        assert r.get_header().profile == "ros2"
        assert {sc.encoding for sc in summ.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summ.channels.values()} == {"cdr"}
        for schema, ch, msg, ros in r.iter_decoded_messages(log_time_order=True):
            topics.add(ch.topic)
            if ch.topic == "/gyro/arr0":
                v = np.array(ros.values).reshape(ros.n_samples, ros.n_channels)
                assert msg.log_time == ros.t_ns[0]            # log_time = first sample time
                assert msg.publish_time == blocks[0].recv_ns or msg.publish_time > msg.log_time
                vals.append(v)
                seqs.extend(ros.seq)
        atts = {a.name: a for a in r.iter_attachments()}
        meta = [m for m in r.iter_metadata()]
    assert topics == {"/gyro/arr0", "/truth", "/fused/arr0/average", "/events"}
    assert np.array_equal(bits(np.concatenate(vals)), bits(ref.values))
    assert seqs == ref.seq.tolist()
    assert atts["bench.toml"].data == b"[bench]\nname = 'x'\n" and atts["notes.txt"].data == b"hello"
    dev = [m.metadata for m in meta if m.name == "device/g00"][0]
    assert dev["part"] == "mpu6050" and dev["address"] == "0x68" and dev["odr_hz"] == "1000"
    assert len(t) == ref.n


def test_empty_log_passes_doctor(tmp_path):
    p = tmp_path / "empty.mcap"
    L.LogWriter(p).close()
    assert_doctor_ok(p)


def test_messages_follow_the_block_grid(tmp_path):
    """Blocks of any size come out as 10 ms grid windows; nothing lost or reordered."""
    rng = np.random.default_rng(5)
    sizes = rng.integers(1, 300, size=60)
    total = int(sizes.sum())
    t = 5_000_000 + np.arange(total, dtype=np.int64) * 125_000        # 8 kHz
    v = rng.normal(size=(total, 2))
    p = tmp_path / "grid.mcap"
    with L.LogWriter(p, autoflush=False) as w:
        i = 0
        for s in sizes:
            w.write_block(SampleBlock.from_values("a", ["c0", "c1"], t[i:i + s], v[i:i + s], seq0=i))
            i += s
    got_t = []
    with open(p, "rb") as f:
        for _, ch, msg, ros in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            tt = np.array(ros.t_ns)
            assert len(set((tt // L.DEFAULT_BLOCK_NS).tolist())) == 1
            got_t.append(tt)
    got_t = np.concatenate(got_t)
    assert np.array_equal(got_t, t)
    # full windows hold exactly 80 samples at 8 kHz
    counts = np.bincount((t // L.DEFAULT_BLOCK_NS - t[0] // L.DEFAULT_BLOCK_NS).astype(int))
    assert set(counts[1:-1].tolist()) == {80}


def test_chunks_flushed_every_half_second_of_log_time(tmp_path):
    p = tmp_path / "flush.mcap"
    blocks = make_blocks(500, 10, 4, rate=1000.0)          # 5 s of data
    with L.LogWriter(p, autoflush=False) as w:
        for b in blocks:
            w.write_block(b)
    with open(p, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    spans = [c.message_end_time - c.message_start_time for c in chunks]
    assert len(chunks) >= 10
    assert max(spans) < 0.5e9


def test_chunks_flushed_by_wall_time_while_open(tmp_path):
    """A stalled source: the background flush puts the data on disk within ~0.6 s."""
    p = tmp_path / "wall.mcap"
    w = L.LogWriter(p, flush_s=0.3)
    try:
        b = make_blocks(1, 25, 3)[0]
        w.write_block(b)
        deadline = time.monotonic() + 3.0
        n = 0
        while time.monotonic() < deadline:
            time.sleep(0.1)
            with open(p, "rb") as f:
                data = f.read()
            import io
            n = 0
            try:
                for rec in StreamReader(io.BytesIO(data), skip_magic=False).records:
                    if isinstance(rec, Message):
                        n += 1
            except Exception:
                pass
            if n:
                break
        assert n >= 1, "nothing reached the file while the writer was open"
        assert time.monotonic() - (deadline - 3.0) < 1.0
    finally:
        w.close()
    assert_doctor_ok(p)


def test_bad_names_and_layout_changes(tmp_path):
    from hil.errors import BadInput
    with L.LogWriter(tmp_path / "x.mcap", autoflush=False) as w:
        with pytest.raises(BadInput, match="array name"):
            w.write_block(SampleBlock.from_values("bad/name", ["a"], [1], [[0.0]]))
        w.write_block(SampleBlock.from_values("ok", ["a"], [1], [[0.0]]))
        with pytest.raises(BadInput, match="column layout"):
            w.write_block(SampleBlock.from_values("ok", ["a", "b"], [2], [[0.0, 1.0]]))
    assert_doctor_ok(tmp_path / "x.mcap")


def test_signal_deferred_until_write_finished(tmp_path):
    """A signal that arrived during a write finalizes right after it (never mid-chunk)."""
    import signal
    from replay.reader import read_blocks
    p = tmp_path / "sig.mcap"
    w = L.LogWriter(p, autoflush=False)
    b = make_blocks(1, 10, 2)[0]
    w._pending_signal = signal.SIGTERM      # what the handler records when a write is busy
    with pytest.raises(SystemExit) as e:
        w.write_block(b)
    assert e.value.code == 143 and w.closed
    assert_doctor_ok(p)
    assert np.array_equal(read_blocks(p).seq, b.seq)


def test_low_rate_topics_get_longer_blocks(tmp_path):
    """≥ 32 rows per message for slow arrays, a whole number of 10 ms windows, ≤ 500 ms."""
    from replay.reader import LogReader

    cases = {"fast": (20_000.0, 10_000_000), "imu": (100.0, 320_000_000), "slow": (10.0, 500_000_000),
             "khz": (1000.0, 40_000_000)}
    p = tmp_path / "grid.mcap"
    with L.LogWriter(p, autoflush=False) as w:
        for name, (rate, _) in cases.items():
            n = int(rate * 3)
            t = (np.arange(n) + 1) * int(round(1e9 / rate))
            w.write_samples(name, ["a.z"], t, np.arange(n, dtype=float)[:, None])
    with LogReader(p) as r:
        for name, (rate, block) in cases.items():
            blocks = list(r.blocks(name))
            starts = [int(b.t_ns[0]) // block for b in blocks]
            assert len(set(starts)) == len(blocks), name  # one message per window
            assert all(int(b.t_ns[-1]) // block == s for b, s in zip(blocks, starts)), name
            assert np.array_equal(np.concatenate([b.values[:, 0] for b in blocks]), np.arange(int(rate * 3))), name
