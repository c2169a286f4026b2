"""Recording under CPU load: the serial and I2C real-clock paths while CPU hogs
(``python3 -c 'while True: pass'``) compete for the cores.

What must hold however busy the host is: timestamps strictly increasing in row
order, rows = duration × rate ± one frame plus the losses that were counted,
and ``hil info`` agreeing exactly with the recorder's own counters.

The default run records ``GYROBENCH_LOAD_S`` seconds (15) with four hogs; the
``soak``-marked variants record 60 s (four hogs, then eight for the serial
path) and print the figures.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.warm import warm_decoders, warm_models

ROOT = Path(__file__).resolve().parent.parent
HIL = [sys.executable, "-c", "import cli; cli.main()"]
LOAD_S = float(os.environ.get("GYROBENCH_LOAD_S", "15"))


@contextlib.contextmanager
def hogs(n: int):
    """``n`` CPU-bound processes for the duration of the block (killed by PID)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _timestamps_and_rows(path):
    from replay.reader import LogReader

    t_last = None
    rows = 0
    backwards = 0
    with LogReader(path) as r:
        for b, _ in r.stored_blocks():
            t = b.t_ns
            if t.size == 0:
                continue
            if t_last is not None and t[0] <= t_last:
                backwards += 1
            backwards += int(np.count_nonzero(np.diff(t) <= 0))
            t_last = int(t[-1])
            rows += t.size
    return rows, backwards


def _serial_bench(tmp_path, link):
    text = (ROOT / "examples" / "serial-16.toml").read_text()
    p = tmp_path / "serial-16.toml"
    p.write_text(text.replace('port = "/dev/ttyACM0"', f'port = "{link}"'))
    return p


def record_serial_under_load(tmp_path, seconds: float, n_hogs: int) -> dict:
    """16 ch × 20 kHz from the emulated pty, recorded by ``hil record`` while ``n_hogs``
    hogs run; the figures that the acceptance checks compare."""
    from drivers.config import load_bench
    from drivers.emulated_serial import EmulatedSerialDevice
    from replay.info import log_info

    link = tmp_path / "tty"
    bench_path = _serial_bench(tmp_path, link)
    bench = load_bench(bench_path)
    cfg = bench.serial[0]
    dev = EmulatedSerialDevice(cfg, bench.emulation, link=str(link))
    out = tmp_path / "serial.mcap"
    # what is measured is the recording under load, not a cold compile under it: the
    # kernels go into the cache the recorder then loads (a fresh clone has none)
    warm_decoders(bench.serial)
    with dev, hogs(n_hogs):
        r = subprocess.run([*HIL, "record", str(bench_path), "--duration", f"{seconds}s",
                            "-o", str(out), "--json"], capture_output=True, text=True,
                           timeout=seconds + 300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    summary = json.loads(r.stdout)
    info = log_info(out)
    rows, backwards = _timestamps_and_rows(out)
    assert info["arrays"], (json.dumps(summary["losses"]), json.dumps(summary["serial"]), json.dumps(dev.counters))
    arr = info["arrays"][0]
    lost = summary["losses"][cfg.name]
    fig = {"rows": rows, "expected": int(round(seconds * cfg.rate)), "rows_per_frame": cfg.rows,
           "backwards": backwards, "info_drops": arr["drops"], "info_gaps": arr["gap_count"],
           "non_monotonic": arr["non_monotonic"], "losses": lost,
           "info_losses": arr["recorder_losses"], "device": dict(dev.counters)}
    print(f"serial, {n_hogs} hogs, {seconds:g} s: {rows} rows (expected {fig['expected']}), "
          f"rows_lost {lost['rows_lost']} (+{lost['rows_lost_at_end']} at the end), "
          f"info drops {arr['drops']} in {arr['gap_count']} gaps, non-monotonic "
          f"{arr['non_monotonic']}, clock jumps {lost['clock_jumps']}, "
          f"device overflow frames {dev.counters['overflow_frames']}")
    return fig


def check_serial(fig: dict) -> None:
    lost = fig["losses"]
    assert fig["backwards"] == 0 and fig["non_monotonic"] == 0
    assert fig["info_losses"] == lost  # the counters in the log are the recorder's
    assert fig["info_drops"] == lost["rows_lost"]  # counted from the rows = counted live
    total = fig["rows"] + lost["rows_lost"] + lost["rows_lost_at_end"]
    assert abs(total - fig["expected"]) <= fig["rows_per_frame"], fig
    assert lost["rows_out"] == fig["rows"]


def record_i2c_under_load(tmp_path, seconds: float, n_hogs: int) -> dict:
    from replay.info import log_info

    out = tmp_path / "i2c.mcap"
    warm_models()  # as above: the emulated chips' truth model into the cache first
    with hogs(n_hogs):
        r = subprocess.run([*HIL, "record", str(ROOT / "examples" / "emulated-16.toml"),
                            "--clock", "real", "--duration", f"{seconds}s", "-o", str(out),
                            "--json"], capture_output=True, text=True, timeout=seconds + 300,
                           cwd=ROOT)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    info = log_info(out)
    arr = info["arrays"][0]
    rows, backwards = _timestamps_and_rows(out)
    lost = summary["losses"][arr["name"]]
    # chip-samples with no data, counted from the log: rows minus samples of each chip's x
    missing = sum(arr["rows"] - c["samples"] for c in arr["channels"] if c["name"].endswith(".x"))
    fig = {"rows": rows, "expected": int(round(seconds * 250.0)), "backwards": backwards,  # 250 Hz example
           "info_drops": arr["drops"], "non_monotonic": arr["non_monotonic"], "losses": lost,
           "info_losses": arr["recorder_losses"], "missing_in_log": missing}
    print(f"i2c, {n_hogs} hogs, {seconds:g} s: {rows} rows (expected {fig['expected']}), "
          f"missing chip-samples {lost['missing']} (log: {missing}), gaps {lost['gaps']}, "
          f"non-monotonic {arr['non_monotonic']}, seq drops {arr['drops']}")
    return fig


def check_i2c(fig: dict) -> None:
    lost = fig["losses"]
    assert fig["backwards"] == 0 and fig["non_monotonic"] == 0
    assert fig["info_drops"] == 0  # rows are a grid of device time: none skipped
    assert fig["info_losses"] == lost
    assert fig["missing_in_log"] == lost["missing"]
    assert lost["rows_out"] == fig["rows"]
    assert abs(fig["rows"] - fig["expected"]) <= 1, fig


def test_serial_under_four_hogs(tmp_path):
    check_serial(record_serial_under_load(tmp_path, LOAD_S, 4))


def test_i2c_real_clock_under_four_hogs(tmp_path):
    check_i2c(record_i2c_under_load(tmp_path, LOAD_S, 4))


@pytest.mark.soak
@pytest.mark.parametrize("run", [1, 2, 3])
def test_serial_60s_four_hogs(tmp_path, run):
    check_serial(record_serial_under_load(tmp_path, 60.0, 4))


@pytest.mark.soak
def test_i2c_60s_four_hogs(tmp_path):
    check_i2c(record_i2c_under_load(tmp_path, 60.0, 4))


@pytest.mark.soak
def test_serial_60s_eight_hogs_counts_every_loss(tmp_path):
    check_serial(record_serial_under_load(tmp_path, 60.0, 8))
