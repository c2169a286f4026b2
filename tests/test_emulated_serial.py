"""The emulated serial device over a real pty with pyserial: 16 ch x 20 kHz for 30 s
end to end, exact accounting of injected faults, speed, device clock wrap, CSV mode,
and the `hil emulate serial` command."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.bench import build_emulators
from drivers.config import EmulationConf, load_bench
from drivers.emulated_serial import FATE, EmulatedSerialDevice
from drivers.serial import SerialConfig, SerialSource
from hil.block import Status, concat

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "serial-16.toml"
HIL = [sys.executable, "-c", "import cli; cli.main()"]


def small(**changes) -> SerialConfig:
    table = {"name": "s", "port": "unused", "channels": 4, "rate": 10000.0, "rows": 10,
             "format": "int16", "scale": 1e-5, "units": "z", **changes}
    return SerialConfig.from_dict(table, "t: [[serial]][0]")


@pytest.fixture(autouse=True, scope="module")
def compiled_decoders():
    """These tests start the device first and the host a moment later, as on a bench;
    on a fresh checkout the host's first start would also compile the decoder
    kernels while the device is already streaming. Compile them up front."""
    for fmt in ("int16", "int24", "int32", "float32"):
        small(format=fmt).warm_up()
    small(mode="csv", format="int32", rows=1).warm_up()


def collect(src: SerialSource, seconds: float, until=None):
    """Poll like the recorder (every 10 ms) for ``seconds``; blocks and events."""
    blocks, events = [], []
    t0 = time.monotonic_ns()
    while time.monotonic_ns() - t0 < seconds * 1e9:
        time.sleep(0.01)
        b, ev = src.poll(time.monotonic_ns() - t0)
        blocks += b
        events += ev
    return blocks, events


def test_injected_faults_are_counted_exactly_and_every_intact_frame_is_recovered():
    cfg = small()
    emu = EmulationConf.from_dict({"scenario": "seed", "seed": 5, "faults": [
        {"kind": "bitflip", "start": 0.3, "duration": 1.5, "rate": 40, "bits": 2},
        {"kind": "drop", "start": 0.3, "duration": 1.5, "rate": 30, "bytes": 3},
        {"kind": "garbage", "start": 0.3, "duration": 1.5, "rate": 30, "bytes": 40},
        {"kind": "truncate", "start": 0.3, "duration": 1.5, "rate": 20},
    ]}, "t: [emulation]")
    dev = EmulatedSerialDevice(cfg, emu, keep_samples=True)
    with dev:
        src = SerialSource(cfg, port=dev.path)
        try:
            blocks, events = collect(src, 2.4)
        finally:
            src.close()
    b = concat(blocks)
    led = dev.ledger.arrays()
    R = cfg.rows
    # the frames the receiver could have seen: from its first to its last accepted frame
    first = int(np.flatnonzero(led["seq"] == src.stream.first_frame[0])[0])
    last = int(np.flatnonzero(led["seq"] == src.stream._last_seq)[-1])
    fate = led["fate"][first:last + 1]
    intact = np.flatnonzero(fate == 0) + first
    damaged = int((fate != 0).sum())
    hits = {k: dev.counters[k] for k in ("bitflip", "drop", "garbage", "truncate")}
    print(f"faults injected {hits}; frames in span {last - first + 1}, damaged {damaged} "
          f"(bitflip {int((fate & FATE['bitflip'] != 0).sum())}, drop "
          f"{int((fate & FATE['drop'] != 0).sum())}, truncate "
          f"{int((fate & FATE['truncate'] != 0).sum())}, merged "
          f"{int((fate & FATE['merged'] != 0).sum())}); driver: {src.counters}")
    assert all(v >= 20 for v in hits.values())
    assert not (fate & (FATE["overflow"] | FATE["no_host"])).any()  # the host kept up
    c = src.counters
    assert c["frames_lost"] == damaged
    assert c["frames"] == intact.shape[0] == last - first + 1 - damaged
    assert c["rows_lost"] == damaged * R
    # every intact frame, bit for bit, at its place in the sample index
    early = c["rows_early"]  # rows sampled before the first poll (time 0) are not recorded
    want = np.concatenate([led["samples"][k * R:(k + 1) * R] for k in intact])[early:]
    assert np.array_equal(b.raw, want.astype(np.int32))
    want_seq = np.concatenate([np.arange((k - first) * R, (k - first + 1) * R)
                               for k in intact])[early:]
    assert np.array_equal(b.seq, want_seq - want_seq[0])
    after_loss = np.flatnonzero(np.diff(intact) > 1) + 1  # intact frames right after lost ones
    gap_rows = np.flatnonzero(b.status[:, 0] & Status.GAP_BEFORE)
    assert np.array_equal(gap_rows, after_loss * R - early)
    # rejected segments are counted by cause; CRC failures are the majority of them
    assert c["crc_errors"] > 0 and c["resyncs"] - 1 >= damaged
    # rate-limited summaries: at most one per kind per second, and they add up
    for kind in ("crc_error", "resync", "seq_gap"):
        ts = [e.t_ns for e in events if e.kind == kind]
        assert 1 <= len(ts) <= 4, (kind, len(ts))
        assert np.all(np.diff(ts) >= 1e9)
    gap_text = [e.text for e in events if e.kind == "seq_gap"]
    reported = sum(int(t.split(" frames")[0]) for t in gap_text)
    assert reported <= c["frames_lost"] and reported > 0.5 * c["frames_lost"]


def test_emulator_is_fast_enough_for_16ch_at_20khz():
    bench, (dev,) = build_emulators(EXAMPLE)
    dev._connected = True  # measure making + encoding, no pty
    dev._make(dev.block_frames, 0.0)
    # CPU time of this thread: what the emulator costs, whatever else the host runs
    t0 = time.thread_time()
    frames = 0
    while frames < 1000:  # one second of device time
        dev._make(dev.block_frames, 0.0)
        dev._tx.clear()
        dev._tx_bytes = 0
        frames += dev.block_frames
    dt = time.thread_time() - t0
    print(f"emulator: 1 s of 16 ch x 20 kHz (truth model at 4 internal steps/sample, "
          f"ADC, framing) made in {dt * 1e3:.0f} ms of CPU: {1 / dt:.1f}x real time")
    assert dt < 0.5


def test_device_clock_wrap_and_drift_over_a_pty():
    cfg = small(rate=20000.0, rows=20, channels=2)
    start_us = 2**32 - 1_000_000  # the u32 µs counter wraps 1 s in
    emu = EmulationConf.from_dict({"scenario": "seed", "clock_ppm": 100.0,
                                     "clock_start_us": start_us, "seq_start": 2**32 - 500},
                                    "t: [emulation]")
    dev = EmulatedSerialDevice(cfg, emu)
    with dev:
        src = SerialSource(cfg, port=dev.path)
        mono_before = time.monotonic_ns()
        try:
            blocks, _ = collect(src, 2.5)
        finally:
            src.close()
    b = concat(blocks)
    c = src.counters
    assert c["frames_lost"] == 0 and c["seq_resets"] == 0 and c["seq_gaps"] == 0
    assert np.array_equal(b.seq, np.arange(b.n))
    assert np.all(np.diff(b.t_ns) > 0)
    seq0 = src.stream.first_frame[0]
    k0 = (seq0 - (2**32 - 500)) % 2**32  # frames the device made before the first one read
    # true host time of each row: device start + row / (rate · (1 + 100 ppm))
    rows = k0 * 20 + np.arange(b.n) + c["rows_early"]
    expect = (dev._t0 * 1e9 + rows / (20000.0 * (1 + 1e-4)) * 1e9) - (src._mono0)
    err = (b.t_ns - expect) / 1e3  # µs; latency >= 0 plus the device's 5 ms blocks
    crossed = int(((start_us + rows[-1] * 50) >> 32))
    print(f"pty: device clock wrapped {crossed}x; mapped - true sample time: "
          f"{err.min():.0f} .. {err.max():.0f} us (median {np.median(err):.0f})")
    assert crossed >= 1
    assert -500 < err.min() and err.max() < 20_000
    assert mono_before  # (time base taken from the first poll)


def test_csv_mode_over_a_pty():
    cfg = SerialConfig.from_dict({"name": "c", "port": "x", "mode": "csv", "channels": 3,
                                  "rate": 1000.0, "scale": 1e-4, "format": "int32"}, "t")
    dev = EmulatedSerialDevice(cfg, EmulationConf.from_dict({"scenario": "seed"}, "t"),
                               keep_samples=True)
    with dev:
        src = SerialSource(cfg, port=dev.path)
        try:
            blocks, _ = collect(src, 1.0)
        finally:
            src.close()
    b = concat(blocks)
    led = dev.ledger.arrays()
    first = int(np.flatnonzero(led["seq"] == src.stream.first_frame[0])[0])
    skip = src.counters["rows_early"]
    assert src.counters["frames_lost"] == 0 and b.n > 800
    assert np.array_equal(b.raw, led["samples"][first + skip:first + skip + b.n])


def test_hil_emulate_serial_prints_path_and_exits_0_on_sigterm(tmp_path):
    p = subprocess.Popen([*HIL, "emulate", "serial", str(EXAMPLE), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = p.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        import serial

        with serial.Serial(path, 921600, timeout=0.5) as s:
            data = s.read(20000)
        assert data.count(b"\x00") > 10  # frames are flowing
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    summary = json.loads(out)
    assert summary["version"] == 1 and summary["arrays"][0]["frames_sent"] > 10


def test_hil_emulate_serial_bad_config_exits_2(tmp_path):
    bad = tmp_path / "b.toml"
    bad.write_text(EXAMPLE.read_text().replace('format = "int16"', 'format = "int12"'))
    r = subprocess.run([*HIL, "emulate", "serial", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "[[serial]][0].format" in r.stderr and not r.stdout


def test_end_to_end_16ch_20khz_30s_over_a_pty(tmp_path):
    """`hil emulate serial` and `hil record` as separate processes for 30 s of real time."""
    from replay.reader import read_blocks, read_events

    out = tmp_path / "run.mcap"
    emu = subprocess.Popen([*HIL, "emulate", "serial", str(EXAMPLE), "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().strip()
        rec = subprocess.run([*HIL, "record", str(EXAMPLE), "--port", path, "--duration", "30s",
                              "-o", str(out), "--json"], capture_output=True, text=True,
                             timeout=120)
        emu.send_signal(signal.SIGINT)
        emu_out, emu_err = emu.communicate(timeout=30)
    finally:
        if emu.poll() is None:
            emu.kill()
    assert rec.returncode == 0, rec.stderr
    assert emu.returncode == 0, emu_err
    summary = json.loads(rec.stdout)
    c = summary["serial"]["adc16"]
    device = json.loads(emu_out)["arrays"][0]
    b = read_blocks(out)
    print(f"30 s end to end: log {b.n} rows x {len(b.channels)} ch; driver frames {c['frames']}, "
          f"lost {c['frames_lost']}, crc {c['crc_errors']}, resyncs {c['resyncs']}; device "
          f"overflow {device['overflow_frames']}, sent {device['frames_sent']}")
    assert c["crc_errors"] == 0
    assert b.n == summary["samples"]["adc16"] == c["rows_out"]
    assert len(b.channels) == 16
    # a busy host may make the device overflow its buffer: the frames it dropped show
    # as counted gaps, and the log still holds 30 s of device time
    lost = summary["losses"]["adc16"]
    assert abs(b.n + lost["rows_lost"] + lost["rows_lost_at_end"] - 30 * 20000) <= 20
    assert b.seq[-1] + 1 == b.n + lost["rows_lost"]
    gaps = np.flatnonzero(b.status[:, 0] & Status.GAP_BEFORE)
    assert len(gaps) == c["seq_gaps"]
    assert np.array_equal(np.diff(b.seq)[gaps - 1] > 1, np.ones(len(gaps), bool))
    d = np.diff(b.t_ns)
    assert d.min() > 0 and abs(np.median(d) - 50_000) < 50
    # the samples are the emulator's, bit for bit: regenerate them from the config's seed
    sync = next(e for e in read_events(out) if e.kind == "sync")
    seq0 = int(sync.text.split("seq ")[1].split(",")[0])
    _, (twin,) = build_emulators(EXAMPLE)
    skip = seq0 * 20 + c["rows_early"]
    while skip > 0:
        n = min(skip, 200_000)
        twin.array.read(n)
        skip -= n
    want = twin.quantize(twin.array.read(int(b.seq[-1]) + 1)[0].values)[b.seq]
    assert np.array_equal(b.raw, want.astype(np.int32))
    assert np.allclose(b.values, want * 2**-17)
