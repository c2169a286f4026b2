"""`hil report --workers N` on local processes (issue 18): one task reads the log and
feeds its prepared pieces to the others over a Unix socket, and the subsets' fits are
shared by the pool and this process. The report keeps the bits of one process; an
error on either side ends the report with that error, not a hang."""

import os
import socket
import threading

import numpy as np
import pytest

from fusion.report import ReportPart, assemble_report, axis_builders, build_report, build_shares, fed_shares
from fusion.report_tasks import (FED_KEYS, LogSource, _receive, _segments, can_feed, parallel_report,
                                 plan_tasks)
from hil.errors import BadInput
from test_report_parallel import SETTINGS, _blocks, _same


def _through_socket(items):
    """``items`` sent with _segments and received with _receive on a real socket pair."""
    a, b = socket.socketpair()
    got = []

    def send():
        with a:
            for it in [*items, None]:
                for seg in _segments(it):
                    a.sendall(seg)

    t = threading.Thread(target=send)
    t.start()
    with b:
        while (it := _receive(b)) is not None:
            got.append(it)
    t.join()
    return got


def test_a_piece_crosses_the_socket_with_its_bits_dtype_layout_and_alignment():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(1000, 7))
    f = np.asfortranarray(c)
    col = c[:, 3].copy()
    items = [{"z": (c, f, col, np.arange(5, dtype=np.int64), None, 7, c[:, 2])}, {}, {"x": np.empty((0, 3))}]
    got = _through_socket(items)
    assert len(got) == 3
    (gc, gf, g3, gi, none, seven, strided) = got[0]["z"]
    assert np.array_equal(strided, c[:, 2])   # a strided view arrives as its values, contiguous
    for mine, theirs in ((c, gc), (f, gf), (col, g3)):
        assert theirs.dtype == mine.dtype and theirs.tobytes("A") == mine.tobytes("A")
        assert theirs.flags.c_contiguous == mine.flags.c_contiguous
        assert theirs.flags.f_contiguous == mine.flags.f_contiguous
        assert theirs.flags.aligned and theirs.ctypes.data % 16 == 0
    assert gi.dtype == np.int64 and gi.tolist() == [0, 1, 2, 3, 4] and none is None and seven == 7
    assert got[1] == {} and got[2]["x"].shape == (0, 3)


def test_shares_fed_over_the_socket_assemble_to_the_bits_of_the_whole_report():
    """Two axes, a moving truth with rows it does not cover, a fused series that starts
    late, a settling window: the first share reads the stream and feeds the others."""
    whole = build_report(iter(_blocks()), progress=False, **SETTINGS)
    meta = {k: SETTINGS[k] for k in FED_KEYS if k in SETTINGS}
    meta.update(seed=0)
    empty = axis_builders(**meta, parts={})
    columns = {axis: len(b.channels) for axis, (_i, b) in empty.items()}
    plans = {axis: b.plan for axis, (_i, b) in empty.items()}
    plan = plan_tasks(columns, plans, SETTINGS["fused_axes"], 3, reader=7.0)
    assert len(plan) == 3
    fed: list = []
    kw = {k: v for k, v in SETTINGS.items()}
    first = build_shares(iter(_blocks()), [plan[0]], sink=fed.append, **kw)[0]
    assert fed[-1] is None and len(fed) > 2   # every piece, then the end
    received = _through_socket(fed[:-1])
    others = [fed_shares(iter(received), [p], **meta)[0] for p in plan[1:]]
    parts = {axis: [r[axis] for r in (first, *others) if axis in r] for axis in columns}
    _same(assemble_report(empty, parts, SETTINGS["log_path"]), whole)


def test_the_reader_task_carries_its_reading_cost_and_is_kept_when_it_gets_no_series():
    from fusion.report import subset_plan

    plan = subset_plan(64, 3)

    def cost(p):
        return (len(p.channels) + p.average * 2.28 + p.fused + sum(1.0 + 0.02 * plan[j][0] for j in p.subsets))

    a, b = (cost(p["z"]) for p in plan_tasks({"z": 64}, {"z": plan}, ["z"], 2, reader=64.0))
    assert abs((a + 64.0) - b) <= 1.0 + 0.02 * 64, (a, b)
    got = plan_tasks({"z": 2}, {"z": subset_plan(2, 1)}, [], 2, reader=1e6)
    assert got[0] == {} and len(got) == 2   # the reader reads for the other, which has every series


def _where(job):
    return job, os.getpid()


def test_shared_jobs_run_on_both_sides_in_order_and_then_queues_behind_them():
    from fusion.cluster import task_map

    with task_map(2) as tasks:
        tasks.submit(_where, "warm").result()   # the pool's process is up
        behind = []
        got = tasks.shared(_slow_where, list(range(40)), then=lambda: behind.append(tasks.submit(_where, "then")))
        assert [j for j, _p in got] == list(range(40))
        here = [j for j, p in got if p == os.getpid()]
        pool = [j for j, p in got if p != os.getpid()]
        assert here and pool, got                      # both took jobs
        assert max(pool) < min(here)                   # the pool from the front, this process from the back
        assert behind[0].result()[1] != os.getpid()


def _slow_where(job):
    import time

    time.sleep(0.05)
    return _where(job)


def _in_thread(fn, seconds=120.0):
    """fn() in a thread, its result or its error; a hang fails the test instead of the run."""
    out: dict = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:   # noqa: BLE001 -- handed to the test
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), "the report hung"
    if "error" in out:
        raise out["error"]
    return out["value"]


def _source_of(blocks, monkeypatch, tmp_path):
    """A LogSource whose log the reader (this process) reads as ``blocks``."""
    import replay.align
    import replay.ros2_import

    class _Log:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(replay.ros2_import, "open_log", lambda *a, **k: _Log())
    monkeypatch.setattr(replay.align, "aligned", lambda *a, **k: iter(blocks))
    return LogSource(str(tmp_path / "x.mcap"), "a", truth=True)


def test_a_bad_sample_read_by_the_reader_ends_the_report_with_its_line(monkeypatch, tmp_path):
    from fusion.cluster import task_map

    blocks = _blocks()
    blocks[20][0].values[5, 3] = np.nan
    source = _source_of(blocks, monkeypatch, tmp_path)
    with task_map(2) as tasks:
        assert can_feed(tasks, 2)
        with pytest.raises(BadInput, match=r"NaN or infinite sample at row \d+, channel g1.z"):
            _in_thread(lambda: parallel_report(source, dict(SETTINGS, seed=0), tasks, log_path="x.mcap"))


def test_a_local_pool_fed_and_sharing_the_fits_of_two_axes_gives_the_bits_of_one_process(monkeypatch, tmp_path):
    """The reader feeds the pool, the time-series figure starts on the pool, both axes'
    fits are shared with it and the Allan figure waits behind the first axis's: the
    report is the one-process report's, bit for bit."""
    from fusion.cluster import task_map

    whole = build_report(iter(_blocks()), progress=False, **SETTINGS)
    source = _source_of(_blocks(), monkeypatch, tmp_path)
    drawn: dict = {}
    with task_map(2) as tasks:
        got = _in_thread(lambda: parallel_report(source, dict(SETTINGS, seed=0), tasks, log_path="x.mcap",
                                                 drawn=drawn))
        assert sorted(drawn) == ["allan_png", "timeseries_png"]
        assert all(f.result()[:8] == b"\x89PNG\r\n\x1a\n" for f in drawn.values())
    for s in got["series"]:   # the plot traces are compared too, not only the numbers
        assert "_plot" in s
    _same(got, whole)


def _boom_after_three(group, feed, _count=[0]):
    _count[0] += 1
    if _count[0] > 3:
        raise RuntimeError("a fed task's own error")
    from fusion.report import _update_group_plain

    _update_group_plain(group, feed)


def test_a_fed_task_that_fails_ends_the_report_with_its_error(monkeypatch, tmp_path):
    import fusion.report
    from fusion.cluster import task_map

    source = _source_of(_blocks(rows=120_000), monkeypatch, tmp_path)
    parent = os.getpid()
    plain = fusion.report._update_group

    def update(group, feed):   # fails in the pool's process only, after a few pieces
        if os.getpid() != parent:
            _boom_after_three(group, feed)
        else:
            plain(group, feed)

    monkeypatch.setattr(fusion.report, "_update_group_plain", plain, raising=False)
    monkeypatch.setattr(fusion.report, "_update_group", update)
    with task_map(2) as tasks:   # its process is forked below, with the patch
        with pytest.raises(RuntimeError, match="a fed task's own error"):
            _in_thread(lambda: parallel_report(source, dict(SETTINGS, total_rows=120_000, seed=0), tasks,
                                               log_path="x.mcap"))


def test_feeding_needs_a_local_pool_with_a_worker_per_task():
    from fusion.cluster import task_map

    with task_map(1) as tasks:
        assert not can_feed(tasks, 1)
    with task_map(3) as tasks:
        assert can_feed(tasks, 3) and can_feed(tasks, 2) and not can_feed(tasks, 4)


def test_a_pool_process_waits_for_the_block_sums_file_and_stops_waiting_when_it_failed(tmp_path, monkeypatch):
    """The file is written on a thread beside the fits: a reader waits until it is whole
    (written under another name, then renamed), and a failed write ends the wait."""
    import fusion.report as rp

    sums = {1: np.arange(12.0).reshape(3, 4), 2: None}
    path = str(tmp_path / "block-sums.pickle")
    t = threading.Timer(0.3, rp._write_sums, args=(path, sums))
    t.start()
    got = rp._stacked_sums(path)   # not there yet: waits for it
    t.join()
    assert got[2] is None and got[1].tobytes() == sums[1].tobytes()
    rp._SUMS_BY_FILE.clear()
    bad = str(tmp_path / "missing-folder" / "block-sums.pickle")
    rp._write_sums(bad, sums)   # its folder does not exist: nothing written, no .failed either
    monkeypatch.setattr(rp, "SUMS_WAIT_S", 0.2)
    with pytest.raises(RuntimeError, match="block sums were not written"):
        rp._stacked_sums(bad)   # gives up after its wait
    fail = str(tmp_path / "again.pickle")
    open(fail + ".failed", "w").write("disk full")
    monkeypatch.setattr(rp, "SUMS_WAIT_S", 60.0)
    import time

    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="block sums were not written"):
        rp._stacked_sums(fail)
    assert time.monotonic() - t0 < 5.0   # the failure marker ends the wait at once


def _sleep(seconds):
    import time

    time.sleep(seconds)
    return seconds


def test_a_fed_task_that_cannot_start_ends_the_report_with_one_error_not_a_hang(monkeypatch, tmp_path):
    import fusion.report_tasks as rt
    from fusion.cluster import task_map

    source = _source_of(_blocks(), monkeypatch, tmp_path)
    monkeypatch.setattr(rt, "FEED_START_S", 0.5)
    with task_map(2) as tasks:
        busy = tasks.submit(_sleep, 2.0)   # the pool's one worker is taken
        with pytest.raises(RuntimeError, match=r"1 report task\(s\) did not start within 0.5 s"):
            _in_thread(lambda: parallel_report(source, dict(SETTINGS, seed=0), tasks, log_path="x.mcap"))
        assert busy.result() == 2.0
