"""The report on two cores (issue 18): the log is read a few blocks ahead on its own
thread; what the consumer sees is the same sequence, errors included."""

import threading
import time

import pytest

from fusion.report import read_ahead
from hil.errors import BadInput


def test_read_ahead_gives_the_same_items_in_order():
    assert list(read_ahead(iter(range(1000)), depth=3)) == list(range(1000))
    assert list(read_ahead(iter([]))) == []


def test_read_ahead_raises_the_producers_error_at_its_place():
    def items():
        yield 1
        yield 2
        raise BadInput("run.mcap: chunk at offset 1234: bad CRC")

    got = []
    with pytest.raises(BadInput, match="offset 1234"):
        for x in read_ahead(items()):
            got.append(x)
    assert got == [1, 2]


def test_read_ahead_stays_at_most_depth_ahead_and_stops_when_left():
    made = []

    def items():
        for i in range(10_000):
            made.append(i)
            yield i

    it = read_ahead(items(), depth=2)
    assert next(it) == 0
    time.sleep(0.3)
    # one handed over, two queued, one waiting to be queued
    assert len(made) <= 4, len(made)
    it.close()
    assert not any(t.name == "report-read" and t.is_alive() for t in threading.enumerate())
    assert len(made) <= 5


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


def test_a_bad_sample_stops_the_reading_thread_before_the_error_leaves(tmp_path):
    import numpy as np

    from fusion.report import build_report
    from hil.block import SampleBlock

    def stream():   # ten pieces of 64 Ki rows; the bad one is the second
        for a in range(0, 655_360, 1_024):
            v = np.full((1_024, 2), 1e-3)
            if a == 70_656:
                v[17, 1] = np.nan
            seq = np.arange(a, a + 1_024, dtype=np.int64)
            yield SampleBlock(array="a", channels=("g0.z", "g1.z"), t_ns=(seq + 1) * 10_000_000, values=v,
                              raw=np.zeros(v.shape, np.int32), status=np.zeros(v.shape, np.uint8), seq=seq), None, None

    with pytest.raises(BadInput, match="NaN or infinite sample at row 70673, channel g1.z"):
        build_report(stream(), log_path="x.mcap", array="a", channels=["g0.z", "g1.z"], rate=100.0,
                     total_rows=655_360, units="rad/s", progress=False, workers=2)
    assert not any(t.name == "report-read" and t.is_alive() for t in threading.enumerate())
