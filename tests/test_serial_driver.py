"""The serial driver: bench-config entries, sequence bookkeeping, device-clock mapping,
and `hil record` against an emulated device (hang-up: exit 3 or reconnect)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.bench import build_sources
from drivers.config import EmulationConf, load_bench
from drivers.emulated_serial import EmulatedSerialDevice
from drivers.serial import ClockMapper, SerialConfig, SerialStream
from drivers.serial_protocol import encode_csv_line, encode_frame
from hil.block import Status
from hil.errors import BadInput, DeviceError

HIL = [sys.executable, "-c", "import cli; cli.main()"]
GOOD = {"name": "adc", "port": "/dev/ttyACM0", "channels": 4, "rate": 10000.0, "rows": 10,
        "format": "int16", "scale": 1e-4, "units": "z"}


def cfg(**changes) -> SerialConfig:
    return SerialConfig.from_dict({**GOOD, **changes}, "t.toml: [[serial]][0]")


# --------------------------------------------------------------------------- config

BAD = [
    ({"name": None}, "name", "missing"),
    ({"name": "9lives"}, "name", "valid array name"),
    ({"port": None}, "port", "missing"),
    ({"port": " "}, "port", "empty"),
    ({"port": 5}, "port", "expected a string"),
    ({"baud": 0}, "baud", "> 0"),
    ({"baud": 9600.5}, "baud", "integer"),
    ({"mode": "ascii"}, "mode", "'binary', 'csv'"),
    ({"channels": 0}, "channels", ">= 1"),
    ({"channels": 70000}, "channels", "65535"),
    ({"channels": "16"}, "channels", "number"),
    ({"format": "int12"}, "format", "int16"),
    ({"mode": "csv", "format": "float32", "rows": 1}, "format", "CSV"),
    ({"rate": -20000}, "rate", "> 0"),
    ({"rate": None}, "rate", "missing"),
    ({"rows": 0}, "rows", ">= 1"),
    ({"mode": "csv", "rows": 4}, "rows", "one row"),
    ({"rows": 2000}, "rows", "11450"),
    ({"rows": 10, "max_rows": 5}, "max_rows", ">= rows"),
    ({"scale": None}, "scale", "missing"),
    ({"scale": 0.0}, "scale", "> 0"),
    ({"units": "deg/s"}, "units", "'z', 'rad/s'"),
    ({"channel_names": ["a", "b"]}, "channel_names", "2 names for 4 channels"),
    ({"channel_names": ["a", "b", "c", "a"]}, "channel_names", "twice"),
    ({"channel_names": ["a", "b", "c", "d e"]}, "channel_names", "valid channel name"),
    ({"reconnect": "yes"}, "reconnect", "true or false"),
    ({"bogus": 1}, "bogus", "unknown key"),
]


@pytest.mark.parametrize("change,key,words", BAD, ids=[f"{k}-{i}" for i, (_, k, _) in enumerate(BAD)])
def test_bad_serial_entry_names_the_key(change, key, words):
    table = {**GOOD, **change}
    table = {k: v for k, v in table.items() if v is not None}
    with pytest.raises(BadInput) as e:
        SerialConfig.from_dict(table, "bench.toml: [[serial]][0]")
    msg = str(e.value)
    assert msg.startswith(f"bench.toml: [[serial]][0].{key}:"), msg
    assert words in msg, msg
    assert "\n" not in msg


def test_bench_file_errors_name_file_and_table(tmp_path):
    p = tmp_path / "bench.toml"
    p.write_text('[[serial]]\nname = "a"\nport = "x"\nchannels = 2\nrate = 100\nscale = 1\n'
                 '[[serial]]\nname = "b"\nport = "y"\nchannels = 2\nrate = 100\nscale = 1\nbaud = -1\n')
    with pytest.raises(BadInput, match=r"bench.toml: \[\[serial\]\]\[1\]\.baud: must be > 0"):
        load_bench(p)
    p.write_text('[[serial]]\nname = "a"\nport = "x"\nchannels = 2\nrate = 100\nscale = 1\n'
                 '[emulation]\nscenario = "seed"\n[[emulation.faults]]\nkind = "sparks"\n')
    with pytest.raises(BadInput, match=r"\[emulation\]\.faults\[0\]\.kind: expected one of"):
        load_bench(p)  # [emulation] is checked with the rest of the file
    p.write_text('[[serial]]\nname = "a"\nport = "x"\nchannels = 2\nrate = 100\nscale = 1\n[blah]\n')
    with pytest.raises(BadInput, match="blah: unknown table"):
        load_bench(p)
    # two arrays: a bare --port is ambiguous
    p.write_text('[[serial]]\nname = "a"\nport = "x"\nchannels = 2\nrate = 100\nscale = 1\n'
                 '[[serial]]\nname = "b"\nport = "y"\nchannels = 2\nrate = 100\nscale = 1\n')
    with pytest.raises(BadInput, match="NAME=PATH"):
        load_bench(p, port="/dev/null")
    assert load_bench(p, port=["b=/dev/pts/9"]).serial[1].port == "/dev/pts/9"


def test_config_defaults():
    c = SerialConfig.from_dict({"name": "a", "port": "p", "channels": 3, "rate": 20000.0,
                                "scale": 2.0}, "x")
    assert (c.mode, c.fmt.name, c.rows, c.max_rows, c.units, c.reconnect) == \
        ("binary", "INT16", 20, 20, "z", False)
    assert c.names == ("g00.z", "g01.z", "g02.z")
    f = SerialConfig.from_dict({"name": "a", "port": "p", "channels": 1, "rate": 10.0,
                                "format": "float32"}, "x")
    assert f.scale == 1.0


# --------------------------------------------------------------------------- stream

def frames_wire(seqs, t_us, samples, rows, fmt="int16") -> list[bytes]:
    return [encode_frame(int(s) & 0xFFFFFFFF, int(t) & 0xFFFFFFFF,
                         samples[i * rows:(i + 1) * rows], fmt)
            for i, (s, t) in enumerate(zip(seqs, t_us))]


def test_gaps_across_seq_wrap_are_counted_in_rows_and_flagged():
    c = cfg()
    R, C = c.rows, c.channels
    n = 60
    rng = np.random.default_rng(1)
    counts = rng.integers(-30000, 30000, (n * R, C)).astype(np.int16)
    seqs = (2**32 - 7 + np.arange(n))  # wraps at frame 7
    t = 2**32 - 3000 + np.arange(n) * R * 100  # device µs, wraps too
    wire = frames_wire(seqs, t, counts, R)
    lost = {3, 8, 9, 10, 30}  # frames 8..10 straddle nothing special; 3 before the wrap
    stream = SerialStream(c)
    stream.feed(b"\x00", 0)
    for i, w in enumerate(wire):
        if i not in lost:
            stream.feed(w, 1_000_000 + i * 1_000_000)
    b = stream.block()
    kept = [i for i in range(n) if i not in lost]
    assert b.n == len(kept) * R
    want_rows = np.concatenate([np.arange(i * R, (i + 1) * R) for i in kept])
    assert np.array_equal(b.seq, want_rows)  # sample index counts lost rows
    assert np.array_equal(b.raw, counts[want_rows].astype(np.int32))
    assert np.allclose(b.values, counts[want_rows] * 1e-4)
    gap_rows = np.flatnonzero(b.status[:, 0] & Status.GAP_BEFORE)
    assert np.array_equal(b.seq[gap_rows], [4 * R, 11 * R, 31 * R])
    assert np.all(b.status[gap_rows] & Status.GAP_BEFORE)  # every channel of that row
    k = stream.counters
    assert (k.seq_gaps, k.frames_lost, k.rows_lost, k.seq_resets) == (3, 5, 5 * R, 0)
    assert np.all(np.diff(b.t_ns) > 0)


def test_device_restart_is_a_reset_not_a_loss():
    c = cfg()
    R = c.rows
    counts = np.zeros((40 * R, c.channels), np.int16)
    stream = SerialStream(c)
    stream.feed(b"\x00", 0)
    w1 = frames_wire(np.arange(100, 120), 5_000_000 + np.arange(20) * 1000, counts, R)
    w2 = frames_wire(np.arange(0, 20), 77 + np.arange(20) * 1000, counts, R)  # restart
    for i, w in enumerate(w1):
        stream.feed(w, 10_000_000 + i * 1_000_000)
    for i, w in enumerate(w2):
        stream.feed(w, 40_000_000 + i * 1_000_000)  # 10 ms silence before the restart
    b = stream.block()
    assert stream.counters.seq_resets == 1 and stream.counters.frames_lost == 0
    first_new = 20 * R
    assert b.status[first_new, 0] & Status.GAP_BEFORE
    assert np.all(np.diff(b.seq) >= 1) and b.seq[first_new] - b.seq[first_new - 1] > 1


def test_csv_mode_bad_line_is_a_gap():
    c = SerialConfig.from_dict({"name": "c", "port": "p", "mode": "csv", "channels": 2,
                                "rate": 100.0, "scale": 0.5}, "x")
    lines = [b"seq,t_us,a,b\n", b"# hello\n"] + [
        encode_csv_line(i, 10_000 * i, [i, -i]) for i in range(5)] + [b"5,50000,1\n"] + [
        encode_csv_line(i, 10_000 * i, [i, -i]) for i in range(6, 9)]
    stream = SerialStream(c)
    stream.feed(b"\n", 0)
    for i, line in enumerate(lines):
        stream.feed(line, 1_000_000_000 + i * 10_000_000)
    b = stream.block()
    assert list(b.seq) == [0, 1, 2, 3, 4, 6, 7, 8]
    assert list(b.values[:, 1]) == [-0.0, -0.5, -1.0, -1.5, -2.0, -3.0, -3.5, -4.0]
    assert b.status[5, 0] & Status.GAP_BEFORE and stream.counters.frames_lost == 1


def test_float32_and_saturation():
    f = SerialConfig.from_dict({"name": "f", "port": "p", "channels": 2, "rate": 1000.0,
                                "rows": 2, "format": "float32", "scale": 2.0,
                                "units": "rad/s"}, "x")
    s = SerialStream(f)
    s.feed(b"\x00" + encode_frame(0, 0, np.array([[0.5, -1.25], [3.0, 0.0]], np.float32),
                                  "float32"), 10**9)
    b = s.block()
    assert b.units == "rad/s" and np.array_equal(b.values, [[1.0, -2.5], [6.0, 0.0]])
    assert not b.raw.any()
    i = cfg()
    s = SerialStream(i)
    s.feed(b"\x00" + encode_frame(0, 0, np.array([[32767, -32768, 5, 0]] * 10, np.int16)), 10**9)
    b = s.block()
    assert list(b.status[0] & Status.SATURATED) == [1, 1, 0, 0]


# --------------------------------------------------------------------------- clock mapping

def _clock_run(ppm: float, seed: int, seconds: float = 20.0):
    """Frames of a device whose µs clock starts 3 s before its u32 wrap and runs
    ``ppm`` fast, arriving with a latency of 200 µs + exponential(0.8 ms), one
    frame in fifty 20-60 ms late, read in chunks of 1-30 frames, some cut mid-frame."""
    c = SerialConfig.from_dict({"name": "clk", "port": "p", "channels": 2, "rate": 20000.0,
                                "rows": 20, "scale": 1.0}, "x")
    rng = np.random.default_rng(seed)
    R, T = 20, 50.0  # rows per frame, device µs per row
    nf = int(seconds * 1000)
    dev0 = 2**32 - 3_000_000
    rows = np.arange(nf * R)
    host_row = 5e9 + rows * T * 1000 / (1 + ppm * 1e-6)  # true host ns of each row
    lat = 200_000 + rng.exponential(800_000, nf)
    late = rng.random(nf) < 0.02
    lat[late] += rng.uniform(20e6, 60e6, late.sum())
    arrive = np.maximum.accumulate(host_row[R - 1::R] + lat)
    counts = np.zeros((nf * R, 2), np.int16)
    wire = frames_wire(np.arange(nf), dev0 + np.arange(nf) * R * 50, counts, R)
    ends = np.cumsum([len(w) for w in wire])
    data = b"\x00" + b"".join(wire)
    stream = SerialStream(c)
    out_t, out_seq = [], []
    pos = 0
    done = 0  # frames whose last byte has been fed
    while pos < len(data):
        # a read returns what has arrived: whole frames, sometimes part of the next
        done = min(nf, done + int(rng.integers(1, 30)))
        k = done - 1
        stop = 1 + int(ends[k])
        if done < nf and rng.random() < 0.3:
            k = done
            stop += int(rng.integers(1, len(wire[done])))
        stream.feed(data[pos:stop], int(arrive[k]))
        pos = stop
        if rng.random() < 0.3:
            b = stream.block()
            if b is not None:
                out_t.append(b.t_ns)
                out_seq.append(b.seq)
    b = stream.block()
    if b is not None:
        out_t.append(b.t_ns)
        out_seq.append(b.seq)
    t = np.concatenate(out_t)
    seq = np.concatenate(out_seq)
    return stream, t, seq, host_row


@pytest.mark.parametrize("ppm", [100.0, -100.0])
def test_clock_mapping_wrap_and_drift(ppm):
    stream, t, seq, host_row = _clock_run(ppm, seed=7 if ppm > 0 else 8)
    assert stream.counters.frames_lost == 0 and stream.counters.seq_resets == 0
    assert np.array_equal(seq, np.arange(seq.shape[0]))
    assert np.all(np.diff(t) > 0)
    err = t - host_row[:t.shape[0]] - 200_000  # minus the smallest latency
    after1 = np.abs(err[seq >= 20000]).max()
    settled = err[seq >= 5 * 20000]  # after 5 s
    worst = np.abs(settled).max()
    print(f"ppm {ppm:+.0f}: mapping error after 1 s: max {after1 / 1e3:.1f} us; after 5 s: "
          f"max {worst / 1e3:.1f} us, rms {np.sqrt(np.mean(settled**2)) / 1e3:.1f} us; "
          f"skew {stream.clock.skew() * 1e6:+.2f} ppm")
    assert after1 < 1_000_000  # 1 ms, against latencies of 0.2 + exp(0.8) ms and 60 ms stalls
    assert worst < 150_000  # 150 µs
    # device fast by ppm: host runs 1/(1+ppm) per device µs
    assert abs(stream.clock.skew() * 1e6 + ppm) < 5
    # at the wrap (3 s in) nothing special happens
    wrap = 3 * 20000
    d = np.diff(t[wrap - 100:wrap + 100])
    assert d.min() > 45_000 and d.max() < 55_000


def test_clock_mapper_ignores_late_points_and_steers_smoothly():
    m = ClockMapper()
    x = np.arange(0, 10e6, 1000.0)  # device µs, 1 kHz frames for 10 s
    h = (x * 1000 * (1 + 50e-6) + 1e9).astype(np.int64)
    late = h.copy()
    late[::7] += 5_000_000
    m.observe(x, late)
    a, b = m.line()
    assert abs(b / 1000 - 50e-6) < 1e-7
    assert abs(m.fit_ns(np.array([5e6]))[0] - (5e6 * 1000 * (1 + 50e-6) + 1e9)) < 100
    # output continues from an anchor that is 2 ms off: corrected at most 2 % per step
    m2 = ClockMapper()
    m2.observe(x[:10], h[:10] + 2_000_000)
    t1 = m2.to_host(x[:10], x[10])
    m2.observe(x[10:], h[10:])
    t2 = m2.to_host(x[10:20], x[20])
    assert t2[0] > t1[-1]
    assert np.all(np.diff(np.r_[t1, t2]) > 0)


def _mapped(m: ClockMapper, x_us: np.ndarray, host_ns: np.ndarray, batch: int = 10):
    """Observe frames ``batch`` at a time and map each batch, as SerialStream does."""
    out = []
    for i in range(0, x_us.shape[0], batch):
        xs, hs = x_us[i:i + batch], host_ns[i:i + batch]
        m.observe(xs, hs)
        nxt = x_us[i + batch] if i + batch < x_us.shape[0] else xs[-1] + 1000.0
        out.append(m.to_host(xs, nxt))
    return np.concatenate(out)


def test_clock_mapper_slews_backward_corrections_never_steps_back():
    # Under load the first second of frames arrives 150 ms late; then the latency
    # drops to 0.2 ms and the lower envelope (the fit) moves back by ~150 ms. A step
    # there sent timestamps 150 ms backwards; the output is slewed instead.
    x = np.arange(0, 14e6, 1000.0)  # device µs, 1 kHz frames for 14 s
    true = 1e9 + x * 1000
    lat = np.where(x < 1e6, 150e6, 0.2e6)
    m = ClockMapper()
    t = _mapped(m, x, (true + lat).astype(np.int64))
    d = np.diff(t)
    assert d.min() > 0  # strictly increasing
    # slewed at most 2 % off the fitted slope (itself within the ±1e-3 skew clamp)
    assert d.min() >= 0.98 * 0.999 * 1e6 - 2 and d.max() <= 1.02 * 1.001 * 1e6 + 2
    assert m.jumps == []
    err = t - (true + 0.2e6)
    assert err[x < 1e6].max() > 100e6  # it did start 150 ms ahead of the truth
    assert np.abs(err[x >= 10e6]).max() < 1e6  # and converged (150 ms / 2 % = 7.5 s)


def test_clock_mapper_jumps_forward_and_records_the_size():
    # The host sees every frame 200 ms later from 5 s on: once the old bins leave
    # the window the fit moves forward, the output jumps to it and says by how much.
    x = np.arange(0, 10e6, 1000.0)
    true = 1e9 + x * 1000 + np.where(x >= 5e6, 200e6, 0.0)
    m = ClockMapper(window_s=2.0)
    t = _mapped(m, x, (true + 0.2e6).astype(np.int64))
    assert np.diff(t).min() > 0
    assert len(m.jumps) == 1
    x_jump, size = m.jumps[0]
    assert 5e6 < x_jump < 8e6 and 150e6 < size <= 200e6
    assert np.abs(t[x >= 9e6] - (true[x >= 9e6] + 0.2e6)).max() < 1e6


def test_clock_mapper_restart_never_goes_back():
    m = ClockMapper()
    x = np.arange(0, 1e6, 1000.0)
    t1 = _mapped(m, x, (2e9 + x * 1000).astype(np.int64))
    m.reset()  # a device restart: its clock starts again at 0, host time 1 s earlier
    t2 = _mapped(m, x, (1e9 + x * 1000).astype(np.int64))
    assert t2[0] > t1[-1] and np.diff(t2).min() > 0


def test_stream_holds_the_recordings_rows_and_counts_the_rest():
    c = cfg()  # 10 rows per frame
    R = c.rows
    counts = np.zeros((60 * R, c.channels), np.int16)
    wire = frames_wire(np.arange(60), np.arange(60) * R * 100, counts, R)
    stream = SerialStream(c)
    stream.end_rows = 405
    stream.feed(b"\x00", 0)
    for i, w in enumerate(wire):
        if i not in (20, 21):  # two frames lost in transit
            stream.feed(w, 1_000_000_000 + i * 1_000_000)
    b = stream.block()
    k = stream.counters
    assert b.n == 405 - 2 * R and b.seq[-1] == 404
    assert (k.rows_lost, k.rows_after_end) == (2 * R, 600 - 2 * R - b.n)
    assert stream.rows_due == 0 and stream.finish() == 0
    # the end of a recording arrives late: what has not come is counted lost
    s2 = SerialStream(c)
    s2.end_rows = 405
    s2.feed(b"\x00" + b"".join(wire[:30]), 10**9)
    b2 = s2.block()
    assert b2.n == 300 and s2.rows_due == 105
    assert s2.finish() == 105 and s2.counters.rows_lost_at_end == 105
    # frames lost across the end: the rows before it are lost at the end (no logged
    # row follows them, so the log cannot show them as a gap), the others are after it
    s3 = SerialStream(c)
    s3.end_rows = 405
    s3.feed(b"\x00", 0)
    for i, w in enumerate(wire):
        if i not in (20, 21, 39, 40, 41):
            s3.feed(w, 1_000_000_000 + i * 1_000_000)
    b3 = s3.block()
    k3 = s3.counters
    assert (b3.n, k3.rows_lost, k3.rows_lost_at_end) == (370, 20, 15)
    assert s3.finish() == 0 and b3.n + k3.rows_lost + k3.rows_lost_at_end == 405


def test_info_counts_gaps_in_row_order_not_timestamp_order(tmp_path):
    # A block whose timestamps went back (as the old clock mapping did) must show
    # as non-monotonic, not as thousands of fake drops.
    from hil.block import SampleBlock
    from hil.log import LogWriter
    from replay.info import log_info

    def blk(seq, t):
        n = len(seq)
        return SampleBlock("a", ("c0",), np.asarray(t, np.int64), np.zeros((n, 1)),
                           np.zeros((n, 1), np.int32), np.zeros((n, 1), np.uint8),
                           np.asarray(seq, np.int64), 0, "z")

    out = tmp_path / "back.mcap"
    period = 1_000_000
    with LogWriter(out, block_ns=100 * period) as w:
        seq = np.arange(0, 3000)
        t = seq * period + 1_000_000_000
        t[1500:] -= 150_000_000  # one backwards step of 150 ms, rows continue
        w.write_block(blk(seq[:1500], t[:1500]))
        w.write_block(blk(seq[1500:2800], t[1500:2800]))
        w.write_block(blk(seq[2810:], t[2810:]))  # a real gap of 10 rows
    a = log_info(out)["arrays"][0]
    assert a["drops"] == 10 and a["gap_count"] == 1
    assert a["non_monotonic"] == 1
    assert a["rows"] == 2990


def test_record_says_it_compiles_before_it_opens_the_port(tmp_path, monkeypatch):
    # first run after install: the message comes before any device is touched
    import drivers.serial
    import drivers.warm
    import hil.numbacache
    from click.testing import CliRunner

    import cli

    calls = []
    monkeypatch.setattr(hil.numbacache, "kernels_cached", lambda f, env=None: False)
    monkeypatch.setattr(drivers.warm, "warm_bench", lambda b, i=None: calls.append("warm"))

    def fake_open(port, baud, timeout=0.05):
        calls.append("open")
        raise DeviceError(f"cannot open serial port {port}: test")

    monkeypatch.setattr(drivers.serial, "open_port", fake_open)
    r = CliRunner().invoke(
        cli.cli, ["record", str(_write_bench(tmp_path)), "--duration", "1s",
                  "-o", str(tmp_path / "r.mcap")])
    assert r.stderr.splitlines()[0] == "compiling kernels (first run after install)…"
    assert calls == ["warm", "open"]


def test_numba_cache_falls_back_to_a_user_dir_when_the_tree_is_not_writable(tmp_path):
    # An install where the package tree cannot be written: its __pycache__ cannot
    # be made (here a file stands in the way, which stops root too).
    import shutil

    import hil.numbacache as nc

    root = Path(nc.__file__).resolve().parent.parent
    site = tmp_path / "site"
    for pkg in ("hil", "drivers", "fusion"):
        shutil.copytree(root / pkg, site / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (site / "hil" / "__pycache__").write_text("not a directory")
    home = tmp_path / "cache-home"
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(home), PYTHONPATH=str(site), PYTHONDONTWRITEBYTECODE="1")
    code = ("import os, hil, numba.core.config as c; "
            "print(os.environ['NUMBA_CACHE_DIR']); print(c.CACHE_DIR)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    want = str(home / "gyrobench" / "numba")
    assert r.stdout.split() == [want, want] and Path(want).is_dir()
    # a writable tree keeps numba's own place; a user setting always wins
    assert nc.choose(site, {}, lambda d: True) is None
    assert nc.choose(site, {"NUMBA_CACHE_DIR": "/x"}, lambda d: False) is None
    assert nc.choose(site, {"XDG_CACHE_HOME": "/c"}, lambda d: d.name != "fusion") == \
        "/c/gyrobench/numba"


def test_cache_location_is_where_numba_looks(tmp_path):
    from numba.core.caching import UserProvidedCacheLocator

    import drivers.serial_protocol
    import hil.numbacache as nc

    f = drivers.serial_protocol.__file__
    env = {"NUMBA_CACHE_DIR": str(tmp_path)}
    d = nc.cache_dir_of(f, env)
    assert d == tmp_path / UserProvidedCacheLocator.get_suitable_cache_subpath(f)
    assert nc.cache_dir_of(f, {}) == Path(f).parent / "__pycache__"
    assert not nc.kernels_cached(f, env)
    d.mkdir()
    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    (d / f"serial_protocol._decode_stream-568.{tag}.nbi").write_bytes(b"")
    assert nc.kernels_cached(f, env)
    assert not nc.kernels_cached(str(Path(f).with_name("serial.py")), env)


# --------------------------------------------------------------------------- hil record

BENCH = """
[[serial]]
name = "small"
port = "{port}"
channels = 4
rate = 5000.0
rows = 10
format = "int16"
scale = 1e-5
units = "z"

[emulation]
scenario = "seed"
seed = 3
"""


def _write_bench(tmp_path, port="/dev/null", extra=""):
    p = tmp_path / "bench.toml"
    p.write_text(BENCH.format(port=port) + extra)
    return p


def _device(tmp_path, faults):
    bench = load_bench(_write_bench(tmp_path))
    emu = EmulationConf.from_dict({"scenario": "seed", "seed": 3, "faults": faults},
                                    "t: [emulation]")
    return EmulatedSerialDevice(bench.serial[0], emu, link=str(tmp_path / "tty"))


def _events(path):
    from replay.reader import read_events

    return read_events(path)


def test_record_bad_config_exits_2_and_writes_nothing(tmp_path):
    p = tmp_path / "bench.toml"
    p.write_text(BENCH.format(port="/dev/null").replace("rate = 5000.0", "rate = 0"))
    out = tmp_path / "run.mcap"
    r = subprocess.run([*HIL, "record", str(p), "--duration", "1s", "-o", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "bench.toml: [[serial]][0].rate: must be > 0" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
    r = subprocess.run([*HIL, "record", str(p.with_name("nope.toml")), "--duration", "1s",
                        "-o", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and not out.exists()


def test_record_missing_port_exits_3_without_a_file(tmp_path):
    p = _write_bench(tmp_path)
    out = tmp_path / "run.mcap"
    r = subprocess.run([*HIL, "record", str(p), "--port", str(tmp_path / "no-such-tty"),
                        "--duration", "1s", "-o", str(out)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3, r.stderr
    assert "cannot open serial port" in r.stderr and not out.exists()


def test_hangup_finalizes_the_log_and_exits_3(tmp_path):
    from replay.reader import LogReader, read_blocks

    dev = _device(tmp_path, [{"kind": "hangup", "start": 1.5, "duration": 0.5}])
    out = tmp_path / "run.mcap"
    # However long the recorder takes to start (a cold numba cache in a fresh clone
    # compiles for seconds), it compiles before it opens the port and the device's
    # faults count from the moment a host connects: the hang-up lands 1.5 s in.
    with dev:
        r = subprocess.run([*HIL, "record", str(_write_bench(tmp_path)), "--port", dev.path,
                            "--duration", "20s", "-o", str(out)], capture_output=True,
                           text=True, timeout=180)
    assert r.returncode == 3, r.stderr
    assert "hang-up" in r.stderr and "Traceback" not in r.stderr
    with LogReader(out) as lr:
        assert lr.finalized
    ev = _events(out)
    kinds = [e.kind for e in ev]
    assert "hangup" in kinds and "transport" in kinds
    # the recording stopped at the hang-up (1.5 s in), not at the requested 20 s
    assert next(e.t_ns for e in ev if e.kind == "transport") < 5e9
    b = read_blocks(out)
    assert b.n > 0.3 * 5000  # what came before the hang-up is kept
    assert np.array_equal(b.seq, np.arange(b.n))


def test_hangup_reconnects_when_asked(tmp_path):
    from replay.reader import read_blocks

    dev = _device(tmp_path, [{"kind": "hangup", "start": 1.0, "duration": 0.4}])
    out = tmp_path / "run.mcap"
    with dev:
        r = subprocess.run([*HIL, "record", str(_write_bench(tmp_path)), "--port", dev.path,
                            "--reconnect", "--duration", "3s", "-o", str(out), "--json"],
                           capture_output=True, text=True, timeout=60)
        led = dev.ledger.arrays()
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)["serial"]["small"]
    assert summary["hangups"] == 1 and summary["reconnects"] == 1
    assert summary["seq_gaps"] == 1 and summary["frames_lost"] > 0
    ev = _events(out)
    kinds = [e.kind for e in ev]
    assert kinds.index("hangup") < kinds.index("reconnect") < kinds.index("seq_gap")
    b = read_blocks(out)
    gaps = np.flatnonzero(b.status[:, 0] & Status.GAP_BEFORE)
    assert len(gaps) == 1
    jump = int(b.seq[gaps[0]] - b.seq[gaps[0] - 1] - 1)
    assert jump == summary["rows_lost"] == summary["frames_lost"] * 10
    # the emulator lost at least the frames made while its pty was closed
    assert summary["frames_lost"] >= int((led["fate"] & 64).astype(bool).sum())
    assert b.n + jump == b.seq[-1] + 1
    from replay.info import log_info

    a = log_info(out)["arrays"][0]
    losses = json.loads(r.stdout)["losses"]["small"]
    assert a["recorder_losses"] == losses and a["drops"] == losses["rows_lost"] == jump
    assert a["non_monotonic"] == 0
    # samples on both sides of the gap keep arriving: ~3 s minus the outage
    assert 0.6 * 3 * 5000 < b.n < 3 * 5000


# --------------------------------------------------------------------------- start-up

def test_backlog_from_before_the_start_is_not_logged_as_new(tmp_path):
    """A host slow to start (a cold compile, a busy machine) leaves a second of frames
    buffered on the device side; they arrive after the recording started, in a burst.
    None of them may be logged as if sampled now: every logged row carries the time it
    was sampled (within the transport latency), the first one at or after the start."""
    from drivers.serial import SerialSource

    c = SerialConfig.from_dict({**GOOD, "channels": 4, "rate": 20000.0, "rows": 20},
                               "t.toml: [[serial]][0]")
    c.warm_up()
    dev = EmulatedSerialDevice(c, EmulationConf.from_dict({"scenario": "seed"}, "t"))
    with dev:
        hold = os.open(dev.path, os.O_RDONLY | os.O_NOCTTY)  # a host that connects, reads nothing
        try:
            time.sleep(1.0)  # the device buffers this second of frames
            src = SerialSource(c, port=dev.path)
        finally:
            os.close(hold)
        try:
            blocks, t0 = [], time.monotonic_ns()
            while time.monotonic_ns() - t0 < 1.5e9:
                time.sleep(0.01)
                b, _ = src.poll(time.monotonic_ns() - t0)
                blocks += b
        finally:
            src.close()
    from hil.block import concat

    b = concat(blocks)
    k = src.counters
    assert dev.counters["overflow_frames"] == 0
    # true sampling instant of each logged row, on the recorder's time base
    seq0 = src.stream.first_frame[0]
    rows = seq0 * c.rows + k["rows_early"] + b.seq
    true_ns = dev._t0 * 1e9 + rows / c.rate * 1e9 - src._mono0
    err_ms = (b.t_ns - true_ns) / 1e6
    print(f"backlog start-up: {b.n} rows logged, {k['rows_early']} early, "
          f"{src.bytes_before_start} bytes dropped unread; mapped - true: "
          f"{err_ms.min():.2f} .. {err_ms.max():.2f} ms; first row sampled at "
          f"{true_ns[0] / 1e6:.2f} ms")
    # the buffered second is dropped: as early rows, or unread (what the port held at the
    # open; more of it the slower the host). A frame is at most one COBS byte per 254
    # longer than this one, so the unread rows are counted from below
    wire = len(encode_frame(0, 0, np.zeros((c.rows, c.channels), np.int16)))
    unread_rows = src.bytes_before_start // (wire + wire // 254 + 1) * c.rows
    assert k["rows_early"] + unread_rows > 0.5 * c.rate
    # each row is stamped when it was sampled, up to the link's latency (a few ms; tens
    # on a loaded host), never the second it waited: so the first logged row was
    # sampled after the start, less that latency
    assert err_ms.max() < 50 and err_ms.min() > -5
    assert true_ns[0] >= -err_ms.max() * 1e6 - 1e5
    assert np.all(np.diff(b.t_ns) > 0) and np.array_equal(b.seq, np.arange(b.n))
    assert b.n > 1.2 * c.rate  # and what was sampled since is there


def _backlog_then_live(settle_ns: int):
    """A device whose clock started 2 s before the recording: frames 0..2099 (2.1 s)
    were buffered and arrive in a 0.1 s burst from the start, then frames arrive as
    sampled (0.3 ms later); frames 2500..2980 (4810 rows) are lost on the link."""
    c = cfg()  # 10 kHz, 10 rows per frame: 1 ms per frame
    R = c.rows
    n = 4000
    counts = np.zeros((n * R, c.channels), np.int16)
    counts[:, 0], counts[:, 1] = np.divmod(np.arange(n * R), 10_000)  # the device's row number
    wire = frames_wire(np.arange(n), np.arange(n) * R * 100, counts, R)
    sampled = -2_000_000_000 + (np.arange(n) * R + R - 1) * 100_000  # host ns of each last row
    arrive = np.where(np.arange(n) < 2100, np.arange(n) * 100_000_000 // 2100,
                      sampled + 300_000)
    stream = SerialStream(c, settle_ns=settle_ns)
    stream.end_rows = 15_000  # a 1.5 s recording
    stream.feed(b"\x00", 0)
    blocks = []
    for k0 in range(0, n, 5):  # the host reads every 5 ms
        ks = [k for k in range(k0, k0 + 5) if not 2500 <= k <= 2980]
        if ks:
            stream.feed(b"".join(wire[k] for k in ks), int(arrive[ks[-1]]))
        b = stream.block(int(arrive[min(k0 + 4, n - 1)]))
        if b is not None:
            blocks.append(b)
    from hil.block import concat

    return concat(blocks), stream


def test_a_start_up_backlog_is_dropped_and_a_real_hole_is_counted():
    b, stream = _backlog_then_live(200_000_000)
    k = stream.counters
    row = b.raw[:, 0].astype(np.int64) * 10_000 + b.raw[:, 1]  # the device's row number
    true_ns = -2_000_000_000 + row * 100_000
    err_us = (b.t_ns - true_ns) / 1e3
    print(f"backlog + hole: {b.n} rows, {k.rows_early} early, rows_lost {k.rows_lost} in "
          f"{k.seq_gaps} gaps; first row sampled at {true_ns[0] / 1e6:.3f} ms; "
          f"mapped - true {err_us.min():.0f} .. {err_us.max():.0f} us")
    # the first row sampled after the start, less the transport latency no clock fit sees
    assert -300_000 <= true_ns[0] <= 0 and row[0] == 20_000 - 3
    assert k.rows_early == row[0]
    assert (k.rows_lost, k.frames_lost, k.seq_gaps) == (4810, 481, 1)
    assert b.n + k.rows_lost == 15_000 and b.seq[-1] + 1 == 15_000
    assert np.count_nonzero(np.diff(b.seq) != 1) == 1 and np.diff(b.seq).max() == 4811
    assert np.all(np.diff(b.t_ns) > 0)
    assert 0 <= err_us.min() and err_us.max() < 1000  # the 0.3 ms latency, less its envelope


def test_without_the_start_up_hold_the_backlog_is_stamped_as_new():
    # what the hold prevents: the burst's rows read as sampled after the start
    b, stream = _backlog_then_live(0)
    row0 = int(b.raw[0, 0]) * 10_000 + int(b.raw[0, 1])
    assert stream.counters.rows_early < 20_000 and row0 < 20_000
