"""The emulated array: determinism, scale factor, truth, faults; the recorder on it."""

import numpy as np
import pytest

from hil.emulator import ArraySource, EmulatedArray
from hil.errormodel import ErrorModel
from hil.errors import BadInput
from hil.model import scale_factor
from hil.recorder import VirtualClock, record
from hil.scenario import Scenario, load_scenario


def test_same_seed_same_bits_any_block_sizes():
    sc = load_scenario("seed")
    a = EmulatedArray(sc, gyros=3, seed=9)
    b = EmulatedArray(sc, gyros=3, seed=9)
    one, _ = a.read(1000)
    parts = [b.read(n)[0] for n in (7, 500, 493)]
    assert np.array_equal(one.values, np.concatenate([p.values for p in parts]))
    assert np.array_equal(one.t_ns, np.concatenate([p.t_ns for p in parts]))
    assert not np.array_equal(one.values, EmulatedArray(sc, gyros=3, seed=10).read(1000)[0].values)


def test_noise_free_rate_output_tracks_truth():
    sc = load_scenario("seed").with_changes(output="rate", errors=ErrorModel())
    emu = EmulatedArray(sc, gyros=2, seed=0)
    block, truth = emu.read(20_000)
    assert block.units == "rad/s"
    err = block.values[1000:, 0] - truth.omega[1000:, 2]
    # The noise-free model output against Ω: demodulator lag and ripple only,
    # the floor of DESIGN.md §3 (≈2.7e-5 rad²/s²).
    assert 1e-5 < np.mean(err**2) < 5e-5
    assert emu.nominal_S == pytest.approx(scale_factor(sc.params), rel=1e-12)


def test_manufacturing_spread_changes_each_channels_scale_factor():
    base = load_scenario("seed")
    sc = Scenario.from_dict({"array": {"gyros": 4}, "spread": {"A": 0.05}}, "test")
    emu = EmulatedArray(sc, seed=3)
    assert len(set(emu.S.round(12))) == 4
    assert np.all(np.abs(emu.S / scale_factor(base.params) - 1) < 0.25)


def test_stuck_and_spiking_channels():
    sc = Scenario.from_dict({
        "array": {"gyros": 3, "sample_rate": 1000.0, "output": "rate"},
        "stimulus": {"z": {"type": "sine", "amplitude": 0.1, "frequency": 5.0}},
        "errors": {"sigma": 0.001},
        "faults": [{"channel": 0, "kind": "stuck", "start": 0.2},
                   {"channel": "g02.z", "kind": "spikes", "rate": 100.0, "amplitude": 5.0}],
    }, "test")
    block, _ = EmulatedArray(sc, seed=1).read(1000)
    v = block.values
    assert np.all(v[200:, 0] == v[198, 0]) and np.any(np.diff(v[:199, 0]) != 0)
    spikes = np.abs(v[:, 2] - v[:, 1]) > 2.0
    assert 60 < spikes.sum() < 140  # 100 per second expected
    with pytest.raises(BadInput, match="no channel 'g99.z'"):
        EmulatedArray(Scenario.from_dict({"faults": [{"channel": "g99.z", "kind": "stuck"}]}, "t"))
    with pytest.raises(BadInput, match=r"faults\[0\].kind"):
        Scenario.from_dict({"faults": [{"channel": 1, "kind": "melted"}]}, "t")


def test_recorder_logs_every_sample_and_truth(tmp_path):
    from replay.reader import read_blocks, read_truth

    src = ArraySource(EmulatedArray(load_scenario("seed"), gyros=4, seed=1))
    res = record([src], tmp_path / "r.mcap", 0.5, clock=VirtualClock(7_000_000))
    assert res.samples == {"seed": 10_000}
    ref, truth = EmulatedArray(load_scenario("seed"), gyros=4, seed=1).read(10_000)
    got = read_blocks(tmp_path / "r.mcap")
    assert np.array_equal(got.values, ref.values) and np.array_equal(got.t_ns, ref.t_ns)
    assert np.array_equal(got.seq, np.arange(10_000))
    tr = read_truth(tmp_path / "r.mcap")
    assert np.array_equal(tr.values, truth.omega)


def test_faults_do_not_depend_on_block_sizes():
    sc = Scenario.from_dict({
        "array": {"gyros": 2, "sample_rate": 1000.0, "output": "rate"},
        "errors": {"sigma": 0.001},
        "faults": [{"channel": 0, "kind": "stuck", "start": 0.1}, {"channel": 1, "kind": "spikes", "rate": 50.0}],
    }, "test")
    one = EmulatedArray(sc, seed=4).read(1000)[0].values
    emu = EmulatedArray(sc, seed=4)
    parts = np.concatenate([emu.read(n)[0].values for n in (99, 1, 100, 300, 500)])  # a block edge at 0.1 s
    assert np.array_equal(one, parts)
    assert np.all(one[99:, 0] == one[98, 0])


def test_zero_scale_factor_is_bad_input():
    # A = 0 (no Coriolis coupling) gives S = 0: refused at the key, before any emulation
    with pytest.raises(BadInput, match=r"nocoriolis.toml.model.A: must be > 0"):
        Scenario.from_dict({"model": {"A": 0.0}}, "nocoriolis.toml")


def test_interrupted_recording_keeps_every_estimate(tmp_path):
    """A first SIGINT ends the recording after the current poll: the fusion sink is
    flushed (the rows it held back are logged) and the log is finalized."""
    import os
    import signal

    from fusion.online import FusionSink
    from replay.reader import LogReader

    class Interrupting(ArraySource):
        polls = 0

        def poll(self, now_ns):
            self.polls += 1
            if self.polls == 30:
                os.kill(os.getpid(), signal.SIGINT)
            return super().poll(now_ns)

    src = Interrupting(EmulatedArray(load_scenario("seed"), gyros=2, seed=1))
    res = record([src], tmp_path / "r.mcap", 5.0, clock=VirtualClock(10_000_000), sinks=[FusionSink("average")])
    assert res.interrupted and res.samples["seed"] == 30 * 200
    with LogReader(tmp_path / "r.mcap") as r:
        assert r.finalized
        assert sum(b.n for b in r.estimates("seed", "average")) == 30 * 200
