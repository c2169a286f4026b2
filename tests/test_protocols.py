"""The recorder's contract (hil.protocols), the one clock pair, the one Event, typed run metadata."""

from __future__ import annotations

import numpy as np
import pytest

import drivers.emulated
import drivers.i2c
import hil.clock
import hil.events
import hil.log
import hil.recorder
from hil.block import SampleBlock
from hil.metadata import Bench, Recording, RunMetadata, Simulation
from hil.protocols import Sink, Source


def test_one_clock_pair_and_one_event_type():
    # the recorder's and the emulated bus's clocks were two pairs with now_ns an
    # attribute in one and a method in the other; drivers.i2c had a third clock
    assert drivers.emulated.VirtualClock is hil.recorder.VirtualClock is hil.clock.VirtualClock
    assert drivers.emulated.RealClock is hil.recorder.RealClock is hil.clock.RealClock
    assert not hasattr(drivers.i2c, "MonotonicClock")
    assert drivers.i2c.Event is hil.log.Event is hil.events.Event


def test_virtual_clock_serves_the_recorder_and_the_bus():
    c = hil.clock.VirtualClock(7_000_000, start_ns=-5, per_transaction_ns=3)
    assert c.now_ns() == -5
    assert c.tick() == 6_999_995 and c.now_ns() == 6_999_995
    assert c.transaction() == 6_999_998
    c.sleep_until(10)  # never backwards
    assert c.now_ns() == 6_999_998
    c.sleep(-4)
    assert c.advance(2) == 7_000_000


def test_real_clock_ticks_on_the_poll_grid():
    import time

    c = hil.clock.RealClock(20_000_000)
    t0 = time.monotonic()
    ticks = [c.tick() for _ in range(3)]
    dt = time.monotonic() - t0
    assert ticks == sorted(ticks) and ticks[0] >= 20_000_000
    assert dt >= 0.059  # three 20 ms poll instants waited for
    assert abs(c.now_ns() - ticks[-1]) < 50_000_000
    raw = hil.clock.RealClock(origin_ns=0)
    assert abs(raw.now_ns() - time.monotonic_ns()) < 5_000_000


class _Minimal(Source):
    """Only the required methods: the recorder must not need the others."""

    name = "m"

    def __init__(self, rate=1000.0):
        self.seq = 0
        self.rate = rate
        self.closed = False

    def devices(self):
        return [{"name": "m0", "part": "test"}]

    def poll(self, now_ns):
        n = int(now_ns * self.rate // 1e9) - self.seq
        seq = np.arange(self.seq, self.seq + n, dtype=np.int64)
        self.seq += n
        t = np.round((seq + 1) * 1e9 / self.rate).astype(np.int64)
        return [SampleBlock.from_values("m", ("m0.z",), t, np.sin(seq * 0.01)[:, None], seq=seq)], []

    def close(self):
        self.closed = True


class _Doubler(Sink):
    """A sink without flush: the default gives nothing."""

    def __init__(self):
        self.rows = 0

    def process(self, block):
        from hil.block import EstimateBlock

        self.rows += block.n
        return [EstimateBlock(array=block.array, method="double", axes=("z",), t_ns=block.t_ns,
                              value=2 * block.values, var=np.zeros_like(block.values))]


def test_record_calls_only_the_protocol(tmp_path):
    from replay.reader import LogReader

    src, sink = _Minimal(), _Doubler()
    assert isinstance(src, Source) and isinstance(sink, Sink)
    res = hil.recorder.record([src], tmp_path / "r.mcap", 0.25, clock=hil.clock.VirtualClock(10_000_000),
                              sinks=[sink], metadata=RunMetadata(bench=Bench("virtual", ("m",))),
                              progress=False)
    assert src.closed and res.samples == {"m": 250} and sink.rows == 250 and res.estimates == 250
    assert res.losses == {}  # no counters: no losses record
    with LogReader(tmp_path / "r.mcap") as r:
        meta = RunMetadata.from_records(r.metadata())
        names = [n for n, _ in r.metadata()]
        est = list(r.estimates("m", "double"))
    assert meta.recording == Recording("virtual", 0.25) and meta.bench == Bench("virtual", ("m",))
    assert meta.simulation is None and "losses" not in names
    v = np.concatenate([e.value[:, 0] for e in est])
    np.testing.assert_array_equal(v, 2 * np.sin(np.arange(250) * 0.01))


def test_rewrite_runs_the_recorder_loop(tmp_path):
    from replay.rewrite import rewrite

    hil.recorder.record([_Minimal()], tmp_path / "a.mcap", 0.1, progress=False)
    sink = _Doubler()
    counts = rewrite(tmp_path / "a.mcap", tmp_path / "b.mcap", [sink])
    assert counts == {"blocks": counts["blocks"], "samples": 100, "truth": 0, "events": 0, "estimates": 100,
                      "arrays": {"m": 1}} and counts["blocks"] >= 1
    assert sink.rows == 100


def test_run_metadata_round_trip_through_a_log(tmp_path):
    """Written by LogWriter, read back with the mcap library (not our reader), parsed by RunMetadata."""
    from mcap.reader import make_reader

    md = RunMetadata(recording=Recording("real", 2.5),
                     simulation=Simulation("seed", 7, 16, 20000.0, "z", 0.974461938690384, 0.05),
                     bench=Bench("real", ("a", "b")), emulation={"scenario": "static"})
    with hil.log.LogWriter(tmp_path / "m.mcap", metadata=md.records()):
        pass
    with open(tmp_path / "m.mcap", "rb") as f:
        recs = [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata()]
    by = dict(recs)
    assert by["simulation"] == {"scenario": "seed", "seed": "7", "gyros": "16", "sample_rate_hz": "20000.0",
                                "output": "z", "scale_factor": "0.974461938690384", "settle_s": "0.05"}
    assert by["recording"] == {"clock": "real", "duration_s": "2.5"} and by["bench"]["sources"] == "a,b"
    back = RunMetadata.from_records(recs)
    assert back == md and back.emulation == {"scenario": "static"}
    assert back.scale_factor == 0.974461938690384 and back.settle_ns == 50_000_000
    assert RunMetadata.from_records([]).settle_ns == 0 and RunMetadata().scale_factor is None


@pytest.mark.parametrize("scenario", ["seed", "static"])
def test_simulate_goes_through_the_recorder(tmp_path, scenario):
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario
    from hil.simulate import simulate
    from replay.reader import LogReader

    sc = load_scenario(scenario)
    seconds = 0.25 if scenario == "seed" else 25.0
    simulate(sc, seconds, tmp_path / "s.mcap", gyros=3, seed=4, progress=False)
    # the same samples as the array read in one go
    ref, truth = EmulatedArray(sc, gyros=3, seed=4).read(int(round(seconds * sc.sample_rate)))
    with LogReader(tmp_path / "s.mcap") as r:
        meta = RunMetadata.from_records(r.metadata())
        blocks = list(r.blocks())
        tr = list(r.truth())
    got = np.concatenate([b.values for b in blocks])
    np.testing.assert_array_equal(got, ref.values)
    np.testing.assert_array_equal(np.concatenate([b.t_ns for b in blocks]), ref.t_ns)
    np.testing.assert_array_equal(np.concatenate([t.values for t in tr]), truth.omega)
    assert meta.recording == Recording("virtual", ref.n / sc.sample_rate)
    assert meta.simulation == Simulation(sc.name, 4, 3, float(sc.sample_rate), sc.output,
                                         float(EmulatedArray(sc, gyros=3, seed=4).nominal_S), float(sc.settle))


def test_array_source_reads_exactly_n_samples_at_an_awkward_rate():
    from dataclasses import replace

    from hil.emulator import ArraySource, EmulatedArray
    from hil.scenario import load_scenario

    sc = load_scenario("static")
    sc = replace(sc, sample_rate=3.0)
    emu = EmulatedArray(sc, gyros=1, seed=0)
    src = ArraySource(emu)
    for n in (1, 10, 11, 1000):
        end = src.end_ns(n)
        assert src.due(end) + emu.seq == n and src.due(end - 1) + emu.seq == n - 1
