"""`hil record --fuse`: the estimates the fusion holds back until it has its noise
variances (var_window rows) are logged when they are made, so the log stays in
log-time order and its chunks do not overlap (read with mcap-python and
pymcap-cli doctor, not our reader), and no estimate row is lost."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader

import cli
from loghelpers import doctor, mux_bench
from replay.reader import LogReader

EMULATION = """
seed = 4
clock = "virtual"
errors.arw = 8.7266e-05
"""
#: the one warning a recording through a driver may carry (docs/log-format.md, "Times")
LIVE_NOTE = "MESSAGE_PUBLISH_TIME_AFTER_LOG_TIME"


@pytest.fixture(scope="module")
def fused_log(tmp_path_factory):
    """8 s of 2 chips at 1 kHz recorded with ``--fuse average``: the averager holds its first
    4000 rows (4 s) for the variances."""
    d = tmp_path_factory.mktemp("fused")
    cfg = d / "bench.toml"
    cfg.write_text(mux_bench("board", 2, odr_hz=1000, range_dps=250, emulation=EMULATION))
    out = d / "rec.mcap"
    with pytest.raises(SystemExit) as e:
        cli.main([str(a) for a in ["record", cfg, "--duration", "8s", "--clock", "virtual", "--fuse",
                                   "average", "-o", out]])
    assert e.value.code == 0
    return out


def test_record_fuse_log_is_in_log_time_order_with_every_estimate(fused_log):
    out = fused_log
    with open(out, "rb") as f:
        r = make_reader(f)
        chunks = sorted(r.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        assert len(chunks) >= 8
        for a, b in zip(chunks, chunks[1:]):
            assert b.message_start_time >= a.message_end_time, (a, b)
        last, first_fused = -1, None
        for _s, channel, m in r.iter_messages(log_time_order=False):
            assert m.log_time >= last, (channel.topic, m.log_time, last)
            last = m.log_time
            if channel.topic.startswith("/fused/") and first_fused is None:
                first_fused = m.log_time
    assert first_fused is not None and first_fused >= 3_900_000_000   # logged when made, not at row 0
    s = doctor(out)
    codes = {f["code"] for f in s["findings"] if f["severity"] in ("error", "warning")}
    assert s["errors"] == 0 and codes <= {LIVE_NOTE}, codes
    with LogReader(out) as lr:
        t = np.concatenate([b.t_ns for b in lr.blocks("board")])
        est = list(lr.estimates("board", "average"))
        window = list(lr.estimates("board", "average", t0=int(t[100]), t1=int(t[200])))
    te = np.concatenate([b.t_ns for b in est])
    assert t.size >= 5000 and np.array_equal(te, t)                    # every row has its estimate
    tw = np.concatenate([b.t_ns for b in window])
    assert np.array_equal(tw, t[100:200])                              # a window finds the early rows


def _rows(blocks):
    bl = list(blocks)
    return tuple(np.concatenate([getattr(b, k) for b in bl]) for k in ("t_ns", "value", "var"))


def test_a_window_of_estimates_stops_reading_past_its_held_back_rows(fused_log):
    """A window's estimates equal the whole read's rows in it, early (rows held back and
    logged about 4 s later) or late, and the read stops at the first message past the
    window instead of going on to the end of the file (chunks decoded are counted)."""
    with LogReader(fused_log) as lr:
        t = np.concatenate([b.t_ns for b in lr.blocks("board")])
        full = _rows(lr.estimates("board", "average"))
        released = next(lr.messages(["/fused/board/average"])).log_time   # when the variances were made
        chunks = lr.container.summary.chunks
        span = max(c.end_time - c.start_time for c in chunks)
        read = []
        real = lr.container.read_chunks

        def counted(cs, *a, **k):
            for c, data in real(cs, *a, **k):
                read.append(c)
                yield c, data

        lr.container.read_chunks = counted
        assert 3_900_000_000 <= released < 5_000_000_000 and t.size >= 8000
        for i, j in ((100, 200), (3990, 4010), (5000, 5300), (6000, 6001)):
            read.clear()
            t0, t1 = int(t[i]), int(t[j])
            got = _rows(lr.estimates("board", "average", t0=t0, t1=t1))
            keep = (full[0] >= t0) & (full[0] < t1)
            for a, b in zip(got, full):
                assert a.tobytes() == b[keep].tobytes(), (i, j)
            assert np.array_equal(got[0], t[i:j])
            stop = max(c.end_time for c in read)
            assert stop <= max(t1, released) + 2 * span, (i, j, stop)     # not to the end of the file
            print(f"rows {i}-{j}: {len(read)} of {len(chunks)} chunks decoded, up to log time {stop / 1e9:.2f} s")
            assert sum(c.start_time > stop for c in chunks) >= 3, (i, j, stop)
        read.clear()
        list(lr.estimates("board", "average", t0=int(t[100])))          # no end: to the end of the file
        assert max(c.end_time for c in read) == max(c.end_time for c in chunks)
