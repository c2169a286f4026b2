"""`hil record --fuse`: the estimates the fusion holds back until it has its noise
variances (var_window rows) are logged when they are made, so the log stays in
log-time order and its chunks do not overlap (read with mcap-python and
pymcap-cli doctor, not our reader), and no estimate row is lost."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader

from loghelpers import doctor, mux_bench, run_cli
from replay.reader import LogReader

EMULATION = """
seed = 4
clock = "virtual"
errors.arw = 8.7266e-05
"""
#: the one warning a recording through a driver may carry (docs/log-format.md, "Times")
LIVE_NOTE = "MESSAGE_PUBLISH_TIME_AFTER_LOG_TIME"


def test_record_fuse_log_is_in_log_time_order_with_every_estimate(tmp_path, capsys):
    cfg = tmp_path / "bench.toml"
    cfg.write_text(mux_bench("board", 2, odr_hz=1000, range_dps=250, emulation=EMULATION))
    out = tmp_path / "rec.mcap"
    # 5 s at 1 kHz: the averager holds its first 4000 rows (4 s) for the variances
    code, _, err = run_cli(["record", cfg, "--duration", "5s", "--clock", "virtual", "--fuse", "average",
                            "-o", out], capsys)
    assert code == 0, err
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
