"""The report on two cores and on Dask (issue 18): the report split into tasks, each
accumulating its part of the series from the log, assembles to the same bits as the
report of one process; a real Dask LocalCluster gives the same report.json."""

import json
import math

import numpy as np
import pytest

from fusion.report import (ReportPart, assemble_report, axis_builders, build_report, build_shares,
                           stack_block_sums, subset_plan)
from fusion.report_tasks import LogSource, parallel_report, plan_tasks, run_task
from hil.block import SampleBlock
from hil.errors import BadInput


class _Terminal:
    """A stderr that says it is a terminal (the progress line draws only on one)."""

    def __init__(self):
        self.text = ""

    def isatty(self):
        return True

    def write(self, s):
        self.text += s
        return len(s)

    def flush(self):
        pass


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    from hil.scenario import load_scenario
    from hil.simulate import simulate

    p = tmp_path_factory.mktemp("progress") / "run.mcap"
    simulate(load_scenario("static"), 300.0, p, gyros=3, seed=2, progress=False)
    return p


@pytest.mark.parametrize("as_json", [False, True])
def test_report_draws_a_progress_line_on_a_terminal_and_none_under_json(small_log, tmp_path, monkeypatch,
                                                                        capsys, as_json):
    import json
    import sys

    import cli

    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    args = ["report", str(small_log), "-o", str(tmp_path / "rep")] + (["--json"] if as_json else [])
    cli.cli.main(args=args, standalone_mode=False)
    out = capsys.readouterr().out
    if as_json:
        assert "report " not in term.text and "%" not in term.text
        assert json.loads(out)["samples"] == 30_000
    else:
        # the line is redrawn in place (\r) and ends at 100 % of the rows
        last = term.text.split("\r")[-1]
        assert last.startswith("report ") and "100.0%" in last and " samples/s" in last
        assert "\n" in last


def test_a_bad_sample_is_named_by_row_and_channel_whole_or_in_parts():
    def stream():   # ten pieces of 64 Ki rows; the bad one is the second
        for a in range(0, 655_360, 1_024):
            v = np.full((1_024, 2), 1e-3)
            if a == 70_656:
                v[17, 1] = np.nan
            seq = np.arange(a, a + 1_024, dtype=np.int64)
            yield SampleBlock(array="a", channels=("g0.z", "g1.z"), t_ns=(seq + 1) * 10_000_000, values=v,
                              raw=np.zeros(v.shape, np.int32), status=np.zeros(v.shape, np.uint8), seq=seq), None, None

    kw = dict(log_path="x.mcap", array="a", channels=["g0.z", "g1.z"], rate=100.0, total_rows=655_360,
              units="rad/s", progress=False)
    for parts in (None, {"z": ReportPart((1,), average=False, fused=False)}):
        with pytest.raises(BadInput, match="NaN or infinite sample at row 70673, channel g1.z"):
            build_report(stream(), parts=parts, **kw)


CHANNELS = [f"g{i}.{a}" for i in range(5) for a in "xz"]


def _blocks(rows=40_000, block=777, seed=4):
    """A two-axis array with a moving truth (NaN at the start: rows without reference)
    and a fused estimate of each axis (NaN until the filter starts)."""
    rng = np.random.default_rng(seed)
    out = []
    for a in range(0, rows, block):
        n = min(block, rows - a)
        seq = np.arange(a, a + n, dtype=np.int64)
        t = (seq + 1) * 5_000_000
        truth = np.column_stack([np.sin(seq / 300.0), np.zeros(n), 0.1 * np.cos(seq / 500.0)])
        truth[seq < 50] = np.nan
        v = np.nan_to_num(truth)[:, [0, 2] * 5] + rng.normal(0, 1e-3, (n, 10)) + np.cumsum(rng.normal(0, 1e-6, (n, 10)), axis=0)
        fused = truth[:, [0, 2]] + rng.normal(0, 3e-4, (n, 2))
        fused[seq < 300] = np.nan
        out.append((SampleBlock(array="a", channels=tuple(CHANNELS), t_ns=t, values=v,
                                raw=np.zeros(v.shape, np.int32), status=np.zeros(v.shape, np.uint8), seq=seq),
                    truth, fused))
    return out


SETTINGS = dict(log_path="x.mcap", array="a", channels=CHANNELS, rate=200.0, total_rows=40_000, units="rad/s",
                has_reference=True, settle_ns=100_000_000, fused_method="ekf", fused_axes=["x", "z"], draws=3)


def _same(a, b, where="report"):
    """Equal to the bit: dicts, lists, floats (NaN equal to NaN) and numpy arrays."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), where
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), where
    else:
        assert a == b, where


@pytest.mark.parametrize("n_tasks", [2, 3, 7])
def test_parts_in_any_split_assemble_to_the_bits_of_the_whole_report(n_tasks):
    blocks = _blocks()
    whole = build_report(iter(blocks), progress=False, **SETTINGS)
    meta = {k: SETTINGS[k] for k in ("array", "channels", "rate", "total_rows", "has_reference", "settle_ns",
                                     "fused_method", "fused_axes", "draws")}
    empty = axis_builders(**meta, parts={})
    plans = {axis: b.plan for axis, (_i, b) in empty.items()}
    tasks = plan_tasks({"x": 5, "z": 5}, plans, ["x", "z"], n_tasks)
    assert len(tasks) == n_tasks
    results = [build_report(iter(blocks), parts=parts, progress=False, **SETTINGS) for parts in tasks]
    parts = {axis: [r[axis] for r in results if axis in r] for axis in ("x", "z")}
    _same(assemble_report(empty, parts, "x.mcap", method="slope"), whole)
    assert [s["kind"] for s in whole["series"]].count("fused") == 2 and whole["rows_without_reference"] > 0


@pytest.mark.parametrize("threads", [2, 3])
def test_shares_updated_on_threads_from_one_read_assemble_to_the_bits_of_the_whole_report(threads):
    """--workers on this host: the stream read once and 7 shares updated side by side on
    threads; every builder still sees the same pieces in order, so the bits are the whole report's."""
    blocks = _blocks()
    whole = build_report(iter(blocks), progress=False, **SETTINGS)
    meta = {k: SETTINGS[k] for k in ("array", "channels", "rate", "total_rows", "has_reference", "settle_ns",
                                     "fused_method", "fused_axes", "draws")}
    empty = axis_builders(**meta, parts={})
    tasks = plan_tasks({"x": 5, "z": 5}, {axis: b.plan for axis, (_i, b) in empty.items()}, ["x", "z"], 7)
    read = []

    def counted():
        for item in blocks:
            read.append(item[0].n)
            yield item

    results = build_shares(counted(), tasks, threads=threads, progress=False, **SETTINGS)
    assert sum(read) == 40_000   # one read for every share
    parts = {axis: [r[axis] for r in results if axis in r] for axis in ("x", "z")}
    _same(assemble_report(empty, parts, "x.mcap", method="slope"), whole)


def test_a_bad_sample_on_threads_is_named_as_in_one_thread():
    v = np.full((5_000, 2), 1e-3)
    v[4_321, 0] = np.inf
    seq = np.arange(5_000, dtype=np.int64)
    blk = SampleBlock(array="a", channels=("g0.z", "g1.z"), t_ns=(seq + 1) * 10_000_000, values=v,
                      raw=np.zeros(v.shape, np.int32), status=np.zeros(v.shape, np.uint8), seq=seq)
    shares = [{"z": ReportPart((0,), average=False, fused=False)}, {"z": ReportPart((1,), average=True, fused=False)}]
    with pytest.raises(BadInput, match="NaN or infinite sample at row 4321, channel g0.z"):
        build_shares(iter([(blk, None, None)]), shares, threads=2, log_path="x.mcap", array="a",
                     channels=["g0.z", "g1.z"], rate=100.0, total_rows=5_000, units="rad/s", progress=False)


def test_block_sums_stacked_once_give_each_subset_the_bits_of_stacking_its_own_channels():
    """The subsets' noise identification reads the mean of their channels' block sums;
    stacking every channel once must give each subset's rows the same mean, bit for bit,
    as stacking that subset's channels (what each subset did before)."""
    blocks = _blocks()
    part = build_report(iter(blocks), parts={"x": ReportPart.whole(5, 0)}, progress=False, **SETTINGS)["x"]
    sums = part["block_sums"]
    stacked = stack_block_sums(sums)
    assert sorted(stacked) == sorted(sums[0]) and any(v is None for v in stacked.values())
    for k, idx in subset_plan(5, 3):
        for m, rows in stacked.items():
            if rows is None:
                assert sums[0][m] is None
                continue
            own = np.stack([sums[int(c)][m] for c in idx]).mean(axis=0)
            assert own.tobytes() == rows[idx].mean(axis=0).tobytes(), (k, m)
    assert stack_block_sums({}) == {}


def test_parts_whose_subsets_spill_to_disk_travel_to_another_process_and_assemble_alike():
    """Subset accumulators keep their long τ in a spill file once 100 s of rows
    exceed the ring (here 400 Hz × 140,000 rows); a part is pickled to reach the
    parent, after its task has closed its accumulators."""
    import pickle

    from fusion.report import RING_M

    settings = dict(SETTINGS, rate=400.0, total_rows=140_000)
    assert 1 << int(math.log2(100 * settings["rate"])) > RING_M  # the subsets do spill
    blocks = _blocks(rows=140_000, block=4096)
    whole = build_report(iter(blocks), progress=False, **settings)
    meta = {k: settings[k] for k in ("array", "channels", "rate", "total_rows", "has_reference", "settle_ns",
                                     "fused_method", "fused_axes", "draws")}
    empty = axis_builders(**meta, parts={})
    plans = {axis: b.plan for axis, (_i, b) in empty.items()}
    tasks = plan_tasks({"x": 5, "z": 5}, plans, ["x", "z"], 2)
    results = [pickle.loads(pickle.dumps(build_report(iter(blocks), parts=parts, progress=False, **settings)))
               for parts in tasks]
    parts = {axis: [r[axis] for r in results if axis in r] for axis in ("x", "z")}
    _same(assemble_report(empty, parts, "x.mcap", method="slope"), whole)


def test_plan_tasks_deals_every_series_once_and_balances_the_cost():
    plan = subset_plan(64, 3)
    tasks = plan_tasks({"z": 64}, {"z": plan}, ["z"], 2)
    got = [p["z"] for p in tasks]
    assert sorted(c for p in got for c in p.channels) == list(range(64))
    assert sorted(j for p in got for j in p.subsets) == list(range(len(plan)))
    assert sum(p.average for p in got) == 1 and sum(p.fused for p in got) == 1

    def cost(p):
        return (len(p.channels) + p.average * 2.28 + p.fused
                + sum(1.0 + 0.02 * plan[j][0] for j in p.subsets))

    a, b = cost(got[0]), cost(got[1])
    assert abs(a - b) <= 1.0 + 0.02 * 64, (a, b)   # at most the dearest series apart
    # more tasks asked than series: one series each, no empty task
    assert len(plan_tasks({"z": 2}, {"z": subset_plan(2, 1)}, [], 50)) == 2 + 1 + 2


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    yield cluster
    cluster.close()


def _public(doc: dict) -> dict:
    """report.json without what names the output folder (the same report written elsewhere)."""
    doc = dict(doc)
    doc.pop("files")
    doc.get("kalibr", {}).pop("files", None)
    return doc


def test_a_dask_local_cluster_gives_the_report_json_of_one_process(small_log, tmp_path, dask_cluster, capsys):
    import cli

    docs = []
    for name, extra in (("one", ["--workers", "1"]), ("dask", ["--dask", dask_cluster.scheduler_address])):
        cli.cli.main(args=["report", str(small_log), "-o", str(tmp_path / name), "--json"] + extra,
                     standalone_mode=False)
        capsys.readouterr()
        docs.append(_public(json.loads((tmp_path / name / "report.json").read_text())))
    assert docs[0] == docs[1]
    assert (tmp_path / "one" / "allan.csv").read_bytes() == (tmp_path / "dask" / "allan.csv").read_bytes()
    assert (tmp_path / "one" / "improvement.csv").read_bytes() == (tmp_path / "dask" / "improvement.csv").read_bytes()


def test_a_worker_that_cannot_open_the_log_fails_the_report_with_one_line(small_log, tmp_path, dask_cluster):
    from fusion.cluster import task_map

    settings = dict(SETTINGS, log_path=str(small_log))
    missing = tmp_path / "elsewhere" / "run.mcap"
    with pytest.raises(BadInput, match=r"elsewhere/run.mcap: cannot be read on worker \S+ .*must be at this path"):
        run_task(LogSource(str(missing), "a"), settings, {"z": ReportPart((0,))})
    with task_map(dask=dask_cluster.scheduler_address) as tasks:
        assert tasks.workers == 2
        with pytest.raises(BadInput, match=r"run.mcap: cannot be read on worker") as e:
            parallel_report(LogSource(str(missing), "a"), settings, tasks, log_path=str(missing))
    assert "\n" not in str(e.value)


def _pid(job):
    import os

    return job, os.getpid()


def test_a_pool_of_n_workers_is_this_process_and_n_minus_1_others():
    """``map`` runs its first job here and the rest on the pool's processes, in order;
    ``submit`` gives a future computed on the pool."""
    import os

    from fusion.cluster import task_map

    with task_map(3) as tasks:
        assert tasks.workers == 3 and not tasks.serial
        got = tasks.map(_pid, list(range(6)))
        assert [j for j, _p in got] == list(range(6))
        assert got[0][1] == os.getpid()
        others = {p for _j, p in got[1:]}
        assert os.getpid() not in others and 1 <= len(others) <= 2
        assert tasks.submit(_pid, "x").result()[1] != os.getpid()
        assert tasks.map(_pid, []) == []
    with task_map(1) as tasks:
        assert tasks.serial and tasks.submit(_pid, "y").result() == ("y", os.getpid())


@pytest.mark.parametrize("workers", ["2", "3"])
def test_report_on_local_processes_writes_the_files_of_one_process(small_log, tmp_path, capsys, workers):
    """--workers N: the stream split over this process and N − 1 others, the plots that
    need no subset fits drawn on the pool while the fits run here; report.json, the CSV
    files and the three plots are those of one process, byte for byte."""
    import cli

    for name, w in (("one", "1"), ("pool", workers)):
        cli.cli.main(args=["report", str(small_log), "-o", str(tmp_path / name), "--json", "--workers", w],
                     standalone_mode=False)
        capsys.readouterr()
    one, pool = tmp_path / "one", tmp_path / "pool"
    assert _public(json.loads((one / "report.json").read_text())) == _public(json.loads((pool / "report.json").read_text()))
    for f in ("allan.csv", "improvement.csv", "coefficients.csv", "allan.png", "improvement.png", "timeseries.png"):
        assert (one / f).read_bytes() == (pool / f).read_bytes(), f
    page = (pool / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 3


def test_mean_rows_has_the_bits_of_numpy_mean_of_the_rows():
    """fusion.allan.mean_rows (the subsets' block sums) sums rows in their given order
    and divides once, as numpy's mean over axis 0 does; values over 16 decades, any
    row count and order, one row, rows repeated."""
    from fusion.allan import mean_rows

    rng = np.random.default_rng(8)
    for _ in range(200):
        n = int(rng.integers(1, 5000))
        a = rng.normal(size=(64, n)) * 10.0 ** rng.integers(-8, 8, size=(64, 1))
        idx = rng.choice(64, size=int(rng.integers(1, 65)), replace=bool(rng.integers(0, 2)))
        assert mean_rows(a, idx).tobytes() == a[idx].mean(axis=0).tobytes()
    a = rng.normal(size=(5, 7))
    assert mean_rows(a, np.array([3])).tobytes() == a[3].tobytes()
    # a pairwise or reordered sum would differ: this sum depends on the order
    b = np.array([[1e16], [1.0], [-1e16], [1.0]])
    assert mean_rows(b, np.arange(4))[0] == b.mean(axis=0)[0] == 0.25
    assert mean_rows(b, np.array([0, 2, 1, 3]))[0] == 0.5


def test_subset_averages_of_a_piece_have_the_bits_of_numpy_column_means():
    """A report piece's subset averages (fusion.allan.mean_row_sets over the channels'
    rows, all subsets in one call) have the bits of numpy's ``err[:, idx].mean(axis=1)``
    on the [rows, channels] errors: numpy lays the gathered columns out one after
    another and sums them in the subset's order, not pairwise."""
    from fusion.allan import mean_row_sets

    rng = np.random.default_rng(9)
    for _ in range(20):
        n = int(rng.integers(1, 3000))
        err = rng.normal(size=(n, 64)) * 10.0 ** rng.integers(-8, 8, size=(1, 64))
        sets = [np.sort(rng.choice(64, size=int(rng.integers(1, 65)), replace=False)) for _ in range(30)]
        got = mean_row_sets(np.ascontiguousarray(err.T), np.concatenate(sets),
                            np.cumsum([0] + [len(s) for s in sets]))
        for row, idx in zip(got, sets):
            assert row.tobytes() == err[:, idx].mean(axis=1).tobytes()
    # the order of the sum shows: 1e16 + 1 − 1e16 + 1 is 1 in this order, 2 in another
    err = np.array([[1e16, 1.0, -1e16, 1.0]])
    for idx, mean in ((np.arange(4), 0.25), (np.array([0, 2, 1, 3]), 0.5)):
        assert mean_row_sets(np.ascontiguousarray(err.T), idx, np.array([0, 4]))[0, 0] == \
            err[:, idx].mean(axis=1)[0] == mean
