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
