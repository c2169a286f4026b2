"""Every writer's log is in log-time order, doctor-clean, and holds what was emulated.

Read with mcap-python and mcap_ros2 (not our reader): chunks of all topics do
not overlap in log time, messages come in log-time order in file order,
metadata names are unique, ``pymcap-cli doctor`` has no warnings (a recording
through the drivers only the documented publish-time one), and the samples of
a ``hil simulate`` log and of a recorder run are, message by message, the
samples the emulator produces when run directly with the same seed.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

import cli
from hil.emulator import ArraySource, EmulatedArray
from hil.recorder import VirtualClock, record
from hil.scenario import load_scenario
from hil.simulate import BLOCK_MIN_SAMPLES, BLOCK_SECONDS, simulate
from loghelpers import bits, doctor

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
#: the one warning a recording through a driver may carry (docs/log-format.md, "Times")
LIVE_NOTE = "MESSAGE_PUBLISH_TIME_AFTER_LOG_TIME"


def assert_log_time_order(path) -> int:
    """Chunks in file order cover disjoint, rising log-time spans; messages in file
    order never go back in log time; metadata names are unique. Returns the chunk count."""
    with open(path, "rb") as f:
        r = make_reader(f)
        chunks = sorted(r.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        for a, b in zip(chunks, chunks[1:]):
            assert b.message_start_time >= a.message_end_time, (a, b)
        last = -1
        for _schema, channel, m in r.iter_messages(log_time_order=False):
            assert m.log_time >= last, (channel.topic, m.log_time, last)
            last = m.log_time
        names = [m.name for m in r.iter_metadata()]
    assert len(names) == len(set(names)), names
    return len(chunks)


def assert_doctor_clean(path, allowed=()) -> None:
    s = doctor(path)
    codes = [f["code"] for f in s["findings"] if f["severity"] in ("error", "warning")]
    assert s["errors"] == 0 and all(c in allowed for c in codes), sorted(set(codes))


def decoded(path, topic):
    """(log_time, message) of ``topic``, decoded by mcap_ros2 from the schema in the file."""
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, d) for _s, _c, m, d in r.iter_decoded_messages(topics=[topic])]


def direct_blocks(scenario, gyros, seed, sizes):
    emu = EmulatedArray(scenario, gyros=gyros, seed=seed)
    out = [emu.read(n) for n in sizes]
    return np.concatenate([b.t_ns for b, _ in out]), np.concatenate([b.values for b, _ in out]), \
        np.concatenate([t.omega for _, t in out])


def samples_of(path, topic):
    msgs = decoded(path, topic)
    t = np.concatenate([np.asarray(d.t_ns, np.int64) for _, d in msgs])
    v = np.concatenate([np.asarray(d.values).reshape(d.n_samples, -1) for _, d in msgs])
    assert all(lt == d.t_ns[0] for lt, d in msgs)      # log time = first sample time
    return t, v


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("order") / "sim.mcap"
    simulate(load_scenario("seed"), 0.6, p, gyros=2, seed=3, progress=False)
    return p


def test_simulate_log_is_ordered_clean_and_holds_the_emulated_samples(sim_log):
    assert assert_log_time_order(sim_log) >= 2
    assert_doctor_clean(sim_log)
    sc = load_scenario("seed")
    n_total = int(round(0.6 * sc.sample_rate))
    per = max(BLOCK_MIN_SAMPLES, int(round(BLOCK_SECONDS * sc.sample_rate)))
    sizes = [min(per, n_total - k) for k in range(0, n_total, per)]
    t, v, omega = direct_blocks(sc, 2, 3, sizes)
    lt, lv = samples_of(sim_log, "/gyro/" + EmulatedArray(sc, gyros=2, seed=3).array)
    assert np.array_equal(lt, t) and np.array_equal(bits(lv), bits(v))
    tt, tv = samples_of(sim_log, "/truth")
    assert np.array_equal(tt, t) and np.array_equal(bits(tv), bits(omega))
    with open(sim_log, "rb") as f:
        names = {m.name for m in make_reader(f).iter_metadata()}
    assert {"device/g00", "device/g01"} <= names and "device" not in names


def test_recorder_run_is_ordered_clean_and_holds_the_emulated_samples(tmp_path):
    sc = load_scenario("static")
    p = tmp_path / "demo.mcap"
    src = ArraySource(EmulatedArray(sc, gyros=3, seed=5))
    record([src], p, 4.0, clock=VirtualClock(100_000_000), progress=False)
    assert assert_log_time_order(p) >= 4
    assert_doctor_clean(p)
    lt, lv = samples_of(p, "/gyro/" + src.name)
    emu = EmulatedArray(sc, gyros=3, seed=5)
    sizes, k = [], 0                         # the recorder's polls: every 100 ms of clock time
    while k < lt.size:
        n = min(int(round(0.1 * sc.sample_rate)), lt.size - k)
        sizes.append(n)
        k += n
    t, v, _ = direct_blocks(sc, 3, 5, sizes)
    assert np.array_equal(lt, t) and np.array_equal(bits(lv), bits(v))
    tt, tv = samples_of(p, "/truth")
    assert np.array_equal(tt, t)


def _cli(*args) -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            cli.main(list(map(str, args)))
        except SystemExit as e:
            assert e.code in (0, None), err.getvalue()


def test_every_writer_is_ordered_and_doctor_clean(sim_log, tmp_path):
    rec = tmp_path / "rec.mcap"
    _cli("record", EXAMPLES / "emulated-16.toml", "--duration", "1.5s", "--clock", "virtual",
         "-o", rec)
    assert assert_log_time_order(rec) >= 3
    assert_doctor_clean(rec, allowed=(LIVE_NOTE,))
    outs = {}
    outs["fuse"] = tmp_path / "fused.mcap"
    _cli("fuse", sim_log, "--method", "average", "-o", outs["fuse"])
    outs["recover"] = tmp_path / "recovered.mcap"
    _cli("recover", sim_log, "-o", outs["recover"])
    csv = tmp_path / "rec.csv"
    _cli("export", rec, "-o", csv)
    outs["import"] = tmp_path / "imported.mcap"
    _cli("import", csv, "-o", outs["import"])
    bag = tmp_path / "bag"
    _cli("export", rec, "--format", "ros2-imu", "-o", bag, "--average")
    outs["export"] = bag / "bag_0.mcap"
    for name, p in outs.items():
        assert assert_log_time_order(p) >= 1, name
        assert_doctor_clean(p)
    assert assert_log_time_order(outs["fuse"]) >= 2


def _late_topic_log(path, wall_clock: bool, monkeypatch) -> list[tuple[str, int]]:
    """Samples for 0.2 s of log time, a wall-time pause longer than flush_s (a busy
    host, faked by moving time.monotonic forward), 0.2 s more samples, then the
    estimates of the first 0.2 s: all inside the first flush_s of log time.
    Returns (topic, log_time) in file order."""
    import time as _time

    from hil import log as hil_log

    offset = [0.0]
    real = _time.monotonic
    monkeypatch.setattr(hil_log.time, "monotonic", lambda: real() + offset[0])
    t = np.arange(0, 200_000_000, 1_000_000, dtype=np.int64)
    x = np.zeros((t.size, 2))
    with hil_log.LogWriter(path, wall_clock=wall_clock, autoflush=False) as w:
        w.write_samples("a", ("g0", "g1"), t, x)
        offset[0] += 2.0
        w.write_samples("a", ("g0", "g1"), t + 200_000_000, x)
        w.write_estimates("a", "average", t, x[:, 0], x[:, 0])
    with open(path, "rb") as f:
        return [(c.topic, m.log_time) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]


def test_an_offline_writer_follows_log_time_only(tmp_path, monkeypatch):
    """A writer fed from a file (fuse, import, simulate) does not let a wall-time pause
    decide the file: estimates that arrive late are merged in at their own log time,
    as on a quiet host. A real-time writer releases the samples after the pause, and
    the late estimates are then logged at the latest log time written."""
    off = _late_topic_log(tmp_path / "off.mcap", False, monkeypatch)
    fused = [lt for topic, lt in off if topic.startswith("/fused/")]
    assert fused[0] == 0                                   # at its first row's time
    assert [lt for _, lt in off] == sorted(lt for _, lt in off)
    live = _late_topic_log(tmp_path / "live.mcap", True, monkeypatch)
    assert [lt for topic, lt in live if topic.startswith("/fused/")][0] > 0
    assert [lt for _, lt in live] == sorted(lt for _, lt in live)
