"""`hil record` with emulated I2C benches: round trip against the model, faults, identities, Ctrl-C."""

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import chips
from drivers import config as bench_config
from drivers.emulated import model_hub
from drivers.emulated import EmulatedBus
from drivers.i2c import GyroDriver, MuxSelector
from hil.block import Status, concat
from replay.reader import LogReader
from loghelpers import run_cli

ROOT = Path(__file__).resolve().parents[1]
EX16 = ROOT / "examples" / "emulated-16.toml"
MIXED = ROOT / "examples" / "emulated-mixed.toml"
S = 1_000_000_000


def read_log(path):
    with LogReader(path) as r:
        arrays = {a: concat(list(r.blocks(a))) for a in r.arrays()}
        events = list(r.events())
        devices = r.devices()
        config = r.config_toml()
        truth = list(r.truth())
    return arrays, events, devices, config, truth


def expected_counts(rates, spec, range_dps):
    lsb = spec.range_for(range_dps).lsb_per_dps
    return np.clip(np.rint(rates * (lsb / chips.DEG)), -32768, 32767).astype(np.int32)


def match_stream(raw, t_first, t_model, counts_model):
    """Offset k0 at which the recorded counts are a contiguous run of the model's."""
    k_guess = int(np.searchsorted(t_model, t_first))
    n = raw.shape[0]
    for k0 in range(max(0, k_guess - 3), k_guess + 4):
        if k0 + n <= counts_model.shape[0] and np.array_equal(raw, counts_model[k0:k0 + n]):
            return k0
    return None


def test_round_trip_16_mpu6050_60s_exactly_the_model_samples(tmp_path, capsys):
    out = tmp_path / "run.mcap"
    code, stdout, err = run_cli(["record", EX16, "--duration", "60s", "-o", out], capsys)
    assert code == 0, err
    arrays, events, devices, config_text, truth = read_log(out)
    b = arrays["board16"]
    assert b.n == 15_000 and len(b.channels) == 48  # 60 s x 250 Hz: none lost, none duplicated
    assert np.all(np.diff(b.seq) == 1) and np.all(np.diff(b.t_ns) > 0)
    assert not (b.status & (Status.MISSING | Status.GAP_BEFORE)).any()
    assert not events
    assert config_text == EX16.read_text()
    # an independent run of the same model source
    cfg = bench_config.load_bench(EX16)
    hub = model_hub(cfg)
    total = 0
    for i, g in enumerate(cfg.gyros):
        t_model, rates = hub.table(g.name, 15_500)
        spec = chips.part(g.part)
        want = expected_counts(rates, spec, g.range_dps)
        col = slice(3 * i, 3 * i + 3)
        assert b.channels[col] == (f"{g.name}.x", f"{g.name}.y", f"{g.name}.z")
        k0 = match_stream(b.raw[:, col], b.t_ns[0], t_model, want)
        assert k0 is not None, g.name
        lsb = spec.range_for(g.range_dps).rad_per_lsb
        assert np.max(np.abs(b.values[:, col] - rates[k0:k0 + b.n])) <= lsb
        # rows sit within one sample period of the model's instants
        assert np.max(np.abs(b.t_ns - t_model[k0:k0 + b.n])) <= 4_000_000
        total += b.n
    assert total == 16 * 15_000
    # the true rate is logged beside it, at the model's instants
    tr = np.concatenate([t.values for t in truth])
    tt = np.concatenate([t.t_ns for t in truth])
    assert tt[0] >= 0 and np.all(np.diff(tt) > 0) and abs(tt.shape[0] - 15_000) <= 2
    np.testing.assert_allclose(tr[:, 2], 1.0 * np.sin(2 * np.pi * 2.0 * tt * 1e-9), atol=1e-12)


def test_nack_and_vanish_the_rest_record_without_a_gap(tmp_path, capsys):
    text = EX16.read_text() + '''
[[faults]]
device = "g03"
kind = "nack"
start = 3.0
duration = 2.0

[[faults]]
device = "g09"
kind = "vanish"
start = 4.0
duration = "3s"
'''
    path = tmp_path / "faulty.toml"
    path.write_text(text)
    out = tmp_path / "run.mcap"
    code, stdout, err = run_cli(["record", path, "--duration", "10s", "-o", out, "--json"], capsys)
    assert code == 0, err
    arrays, events, devices, _, _ = read_log(out)
    b = arrays["board16"]
    assert b.n == 2_500
    rt = b.t_ns / S
    for i in range(16):
        miss = (b.status[:, 3 * i] & Status.MISSING) != 0
        if i in (3, 9):
            continue
        assert not miss.any() and not (b.status[:, 3 * i:3 * i + 3] & Status.GAP_BEFORE).any(), i
    m3 = np.isnan(b.values[:, 9])
    assert m3[(rt > 3.1) & (rt < 4.99)].all() and not m3[(rt < 2.9) | (rt > 6.4)].any()
    m9 = np.isnan(b.values[:, 27])
    assert m9[(rt > 4.1) & (rt < 6.99)].all() and not m9[(rt < 3.9) | (rt > 8.4)].any()
    ev = [(e.source, e.level, e.t_ns / S, e.kind) for e in events]
    assert {s for s, *_ in ev} == {"g03", "g09"} and {k for *_, k in ev} == {"device"}
    err_t = {s: t for s, lvl, t, _ in ev if lvl == "error"}
    rec_t = {s: t for s, lvl, t, _ in ev if lvl == "info"}
    assert 3.0 <= err_t["g03"] < 3.1 and 4.0 <= err_t["g09"] < 4.1
    assert 5.0 <= rec_t["g03"] < 6.3 and 7.0 <= rec_t["g09"] < 8.3
    errors = [e for e in events if e.level == "error"]
    assert "ENXIO" in errors[0].text
    import json

    summary = json.loads(stdout)
    assert summary["i2c"]["board16"]["faulty"] == 0 and summary["i2c"]["board16"]["missing"] > 0


def test_mixed_parts_identities_and_rates(tmp_path, capsys):
    out = tmp_path / "mixed.mcap"
    code, stdout, err = run_cli(["record", MIXED, "--duration", "5s", "-o", out], capsys)
    assert code == 0, err
    arrays, events, devices, _, _ = read_log(out)
    assert set(arrays) == {"mixed_main_1000Hz", "mixed_main_833Hz", "mixed_aux"}  # two buses
    assert abs(arrays["mixed_main_1000Hz"].n - 5000) <= 1 and abs(arrays["mixed_main_833Hz"].n - 4165) <= 1
    assert abs(arrays["mixed_aux"].n - 4000) <= 1
    assert arrays["mixed_main_1000Hz"].channels == ("mpu.x", "mpu.y", "mpu.z", "bmi.x", "bmi.y", "bmi.z",
                                               "icm.x", "icm.y", "icm.z")
    for a in arrays.values():
        assert not (a.status & Status.MISSING).any()
    d = {x["name"]: x for x in devices}
    assert d["mpu"]["part"] == "MPU-6050" and d["mpu"]["mux_address"] == "0x70" and d["mpu"]["mux_channel"] == "0"
    assert d["bmi"]["part"] == "BMI088-gyro" and d["bmi"]["mux_channel"] == "1" and int(d["bmi"]["who_am_i"], 16) == 0x0F
    assert d["icm"]["address"] == "0x69" and int(d["icm"]["who_am_i"], 16) == 0x47 and "mux" not in d["icm"]
    assert d["lsm"]["odr_hz"] == "833" and int(d["lsm"]["who_am_i"], 16) == 0x6C
    assert d["l3g"]["range_dps"] == "500" and int(d["l3g"]["who_am_i"], 16) == 0xD7
    # each chip's samples are its share of the model stream, in its byte order and scale
    cfg = bench_config.load_bench(MIXED)
    hub = model_hub(cfg)
    for arr in arrays.values():
        names = sorted({c.split(".")[0] for c in arr.channels}, key=lambda n: arr.channels.index(n + ".x"))
        for j, name in enumerate(names):
            g = next(x for x in cfg.gyros if x.name == name)
            t_model, rates = hub.table(name, 7000)
            want = expected_counts(rates, chips.part(g.part), g.range_dps)
            assert match_stream(arr.raw[:, 3 * j:3 * j + 3], arr.t_ns[0], t_model, want) is not None, name


def test_emulated_bus_from_toml_serves_the_model():
    bus = EmulatedBus.from_toml(MIXED, bus="main")
    assert sorted(d.name for d in bus.devices) == ["bmi", "icm", "lsm", "mpu"]  # l3g is on bus "aux"
    drv = GyroDriver(bus, "BMI088-gyro", 0x68, name="bmi", mux=(0x70, 1), range_dps=500, odr_hz=1000,
                     selector=MuxSelector(bus), clock=bus.clock)
    drv.start()
    bus.clock.advance(60_000_000)  # 60 frames: the 100-frame FIFO does not overflow
    burst = drv.poll()
    assert 55 <= burst.counts.shape[0] <= 65 and not burst.gap_before
    # the same rows as a fresh model hub built from the same config
    t_model, rates = model_hub(bench_config.load_bench(MIXED)).table("bmi", 3000)
    want = expected_counts(rates, chips.BMI088_GYRO, 500)
    assert match_stream(burst.counts.astype(np.int32), int(drv.t_first_ns), t_model, want) is not None


def test_ctrl_c_stops_with_the_log_finalized(tmp_path):
    out = tmp_path / "run.mcap"
    p = subprocess.Popen([sys.executable, "-c", "import cli; cli.main()", "record", str(EX16), "--duration", "60s",
                          "--clock", "real", "-o", str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not out.exists() and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    time.sleep(1.5)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode in (0, 130), stderr
    arrays, *_ = read_log(out)
    b = arrays["board16"]
    assert 125 <= b.n <= 2_500 and np.all(np.diff(b.seq) == 1)
    with LogReader(out) as r:
        assert r.finalized


THREE_BUSES = """
[bench]
name = "tri"
[buses]
b0 = "emulated"
b1 = "emulated"
b2 = "emulated"
[defaults]
part = "MPU-6050"
odr_hz = 1000
""" + "".join(f"""
[[gyros]]
name = "g{k}{j}"
bus = "b{k}"
address = 0x{0x68 + j:02x}
""" for k in range(3) for j in range(2)) + """
[emulation]
seed = 2
"""


def test_buses_start_streaming_together(monkeypatch):
    """Three 1 kHz buses on the real clock: every FIFO starts within a few ms of the
    others. Started bus by bus, the first bus's FIFOs ran through the next two buses'
    reset (100 ms) and start-up (30 ms) waits, longer than the 170 ms an MPU-6050's
    FIFO holds at 1 kHz on a busy host: hundreds of chip-samples lost at the start."""
    from drivers.bench import i2c_sources

    started = []
    stream = GyroDriver.stage_stream

    def stamped(self):
        started.append(time.monotonic_ns())
        return stream(self)

    monkeypatch.setattr(GyroDriver, "stage_stream", stamped)
    cfg = bench_config.loads(THREE_BUSES, "tri.toml")
    sources = i2c_sources(cfg, clock="real", duration_s=1.0)
    try:
        assert len(sources) == 3 and len(started) == 6
        # bus by bus the spread is at least two buses' reset + start-up waits: 260 ms
        assert max(started) - min(started) < 100_000_000, [(t - started[0]) / 1e6 for t in started]
        for src in sources:
            src.poll(0)  # the first read of every bus: no overflow
        for src in sources:
            assert src.stats()["gaps"] == 0 and all(m.drv.overflows == 0 for m in src.array.members)
    finally:
        for src in sources:
            src.close()


def test_a_read_after_a_long_stall_makes_the_model_rows_in_bounded_batches():
    """A chip read 20 s after the last one (a host that stalled; its FIFO overflowed)
    asks the model for rows 20 s ahead. Made in one batch, the truth model's
    temporaries (80 kHz internal steps) took 220 MB for 30 s and grew with the stall,
    so a starved recorder grew without bound; in 1 s batches the peak stays small
    and the rows are the same bits."""
    import tracemalloc

    cfg = bench_config.load_bench(EX16)
    hub = model_hub(cfg, origin_ns=0)
    a, b = hub.feed("g00"), hub.feed("g01")
    a.rates(4_000_000, 170, 250.0)
    b.rates(4_000_000, 170, 250.0)  # b stays behind: its cursor is no longer live after 10 s
    t_late = 20 * S
    tracemalloc.start()
    try:
        late = a.rates(t_late, 170, 250.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 2**20, peak / 2**20  # one batch of 20 s: ~150 MB
    t_model, want = model_hub(cfg, origin_ns=0).table("g00", 20 * 250 + 200)
    k = int(np.searchsorted(t_model, t_late))
    np.testing.assert_array_equal(late, want[k:k + 170])
