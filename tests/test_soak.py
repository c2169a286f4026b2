"""Soak: a long real-time recording of the emulated 16-gyro I2C bench (marked
``soak``, out of the default run: ``pytest -m soak tests/test_soak.py -s``).

``hil record`` runs as its own process for ``GYROBENCH_SOAK_S`` seconds (3600);
a watcher samples its resident memory and the log's size every 0.1 s. Checks:
RSS growth after the first minute <= 10 MB, no rows dropped, no chip-sample
missing, timestamps strictly increasing, and data reaching the disk at least
every second (the longest time the file did not grow while recording).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HIL = [sys.executable, "-c", "import cli; cli.main()"]
SOAK_S = float(os.environ.get("GYROBENCH_SOAK_S", "3600"))


def rss_bytes(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def watch(proc: subprocess.Popen, out: Path, settle_s: float, period_s: float = 0.1) -> dict:
    """RSS samples (after ``settle_s``) and the longest stall of the file's growth
    while the recorder runs."""
    t0 = time.monotonic()
    rss = []
    size, grew_at, stall = -1, None, 0.0
    while proc.poll() is None:
        now = time.monotonic()
        r = rss_bytes(proc.pid)
        if r is not None and now - t0 >= settle_s:
            rss.append(r)
        try:
            s = out.stat().st_size
        except FileNotFoundError:
            s = -1
        if s != size:
            if grew_at is not None and size > 0:
                stall = max(stall, now - grew_at)
            size, grew_at = s, now
        time.sleep(period_s)
    return {"rss": rss, "max_stall_s": stall}


@pytest.mark.soak
def test_soak_real_time_i2c_recording(tmp_path):
    from replay.info import log_info
    from replay.reader import LogReader

    out = tmp_path / "soak.mcap"
    settle = min(60.0, SOAK_S / 4)
    proc = subprocess.Popen([*HIL, "record", str(ROOT / "examples" / "emulated-16.toml"),
                             "--clock", "real", "--duration", f"{SOAK_S}s", "-o", str(out),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        w = watch(proc, out, settle)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    info = log_info(out)
    arr = info["arrays"][0]
    lost = summary["losses"][arr["name"]]
    backwards = 0
    last = None
    with LogReader(out) as r:
        for b, _ in r.stored_blocks():
            t = b.t_ns
            if t.size:
                backwards += int(last is not None and t[0] <= last) + int((t[1:] <= t[:-1]).sum())
                last = int(t[-1])
    growth = (max(w["rss"]) - w["rss"][0]) if w["rss"] else 0
    tenths = [w["rss"][i * (len(w["rss"]) - 1) // 10] / 2**20 for i in range(11)]
    print(f"soak {SOAK_S:g} s: {arr['rows']} rows, RSS {w['rss'][0] / 2**20:.1f} MB after "
          f"{settle:g} s, growth {growth / 2**20:.2f} MB (max {max(w['rss']) / 2**20:.1f} MB, "
          f"at each tenth of the rest: {' '.join(f'{x:.1f}' for x in tenths)} MB), "
          f"drops {arr['drops']}, missing chip-samples {lost['missing']}, gaps {lost['gaps']}, "
          f"non-monotonic {arr['non_monotonic']} (backwards {backwards}), "
          f"max flush stall {w['max_stall_s']:.2f} s; load average {os.getloadavg()[0]:.1f}")
    assert growth <= 10 * 2**20
    assert arr["drops"] == 0 and lost["missing"] == 0 and lost["gaps"] == 0
    assert arr["non_monotonic"] == 0 and backwards == 0
    assert w["max_stall_s"] <= 1.0
    assert abs(arr["rows"] - SOAK_S * 250) <= 1  # the example runs at 250 Hz
