"""Real-time recording under CPU load: what it costs, and what it keeps.

Two modes, both on the two real-clock paths of `hil record`: serial
(examples/serial-16.toml: 16 channels × 20 kHz from the emulated pty) and I2C
(16 emulated MPU-6050s at 1 kHz on three buses, ``--clock real``).

``cost`` (default) runs the recording in this process, emulator included, and
prints the CPU time it takes per second recorded, split by thread (the
emulated device, the port reader, the recorder's loop, the log's flush thread).
That is the figure to make small: on a 2-core host shared with CPU hogs, a
recorder that needs a large share of one core falls behind. It is measured
quietly; the ratio of CPU seconds to wall seconds is what compares.

``load`` runs `hil record` as a child process (as a user runs it) beside N CPU
hogs (started and killed here, by PID), three times, and prints for each run:
rows, the rows expected (duration × rate), the losses the recorder counted,
what `hil info` counted (I2C: chip-samples with no data, counted again from the
log), and whether the timestamps increase strictly in row order. The figures
that count are the 60 s runs with 4 and with 8 hogs, on an otherwise quiet host:

    python benchmarks/bench_record_load.py cost [--seconds 10]
    python benchmarks/bench_record_load.py load --hogs 4 [--seconds 60] [--runs 3] [--path serial|i2c|both]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_load import hogs  # noqa: E402  the CPU hogs of the load tests, killed by PID
HIL = [sys.executable, "-c", "import cli; cli.main()"]
I2C_RATE = 1000.0
I2C_CHIPS = 16


def serial_bench(work: Path, link: Path) -> Path:
    text = (ROOT / "examples" / "serial-16.toml").read_text()
    p = work / "serial-16.toml"
    p.write_text(text.replace('port = "/dev/ttyACM0"', f'port = "{link}"'))
    return p


def i2c_bench(work: Path) -> Path:
    """16 MPU-6050s at 1 kHz: 6 per 400 kHz bus (docs/chips.md), so three buses."""
    from benchmarks.bench_record_i2c import bench_text

    p = work / "i2c-16.toml"
    p.write_text(bench_text(I2C_CHIPS, I2C_RATE).replace('clock = "virtual"', 'clock = "real"'))
    return p


def _thread_cpu() -> dict[int, float]:
    """CPU seconds (user + system) of each thread of this process, by native id."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def _rusage_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cost(path: str, seconds: float) -> float:
    """Record ``seconds`` in this process; print CPU s per recorded s, by thread."""
    from drivers.config import load_bench
    from drivers.emulated_serial import EmulatedSerialDevice
    from drivers.record_run import record_bench
    from drivers.warm import warm_decoders, warm_models

    with tempfile.TemporaryDirectory(prefix="gyrobench-cost-") as tmp:
        work = Path(tmp)
        out = work / f"{path}.mcap"
        if path == "serial":
            link = work / "tty"
            cfg_path = serial_bench(work, link)
            bench = load_bench(cfg_path)
            warm_decoders(bench.serial)
            dev = EmulatedSerialDevice(bench.serial[0], bench.emulation, link=str(link))
        else:
            cfg_path = i2c_bench(work)
            warm_models()
            dev = contextlib.nullcontext()
        main_id = threading.get_native_id()
        with dev:
            before = _thread_cpu()
            seen: dict[int, float] = {}
            names: dict[int, str] = {main_id: "recorder loop (main)"}
            done = threading.Event()

            def sample() -> None:  # threads that end before the recording does are counted too
                while not done.wait(0.2):
                    seen.update(_thread_cpu())
                    names.update({t.native_id: t.name for t in threading.enumerate()
                                  if t.native_id is not None and t.native_id not in names})

            watcher = threading.Thread(target=sample, name="cpu watcher (this benchmark)")
            watcher.start()
            cpu0, t0 = _rusage_cpu(), time.monotonic()
            rec = record_bench(str(cfg_path), seconds, str(out))
            wall = time.monotonic() - t0
            cpu = _rusage_cpu() - cpu0
            done.set()
            watcher.join()
            seen.update(_thread_cpu())
        after = seen
        rows = sum(rec.result.samples.values())
    per = {}
    for tid, c in after.items():
        d = c - before.get(tid, 0.0)
        if d > 0.005:
            name = names.get(tid, "threads that ended")
            per[name] = per.get(name, 0.0) + d
    print(f"{path}: {seconds:g} s recorded ({rows} rows) in {wall:.2f} s wall; "
          f"CPU {cpu:.2f} s = {cpu / seconds:.3f} s of CPU per second recorded "
          f"(load average {os.getloadavg()[0]:.1f})")
    for name, d in sorted(per.items(), key=lambda kv: -kv[1]):
        print(f"    {name:28s} {d / seconds:.3f} s/s")
    return cpu / seconds


def _increasing(path: Path) -> tuple[int, int]:
    """(rows, steps that do not increase) over every sample row of the log, in row order."""
    import numpy as np

    from replay.reader import LogReader

    rows = bad = 0
    last: dict[str, int] = {}
    with LogReader(path) as r:
        for b, _ in r.stored_blocks():
            t = b.t_ns
            if t.size == 0:
                continue
            if b.array in last and t[0] <= last[b.array]:
                bad += 1
            bad += int(np.count_nonzero(np.diff(t) <= 0))
            last[b.array] = int(t[-1])
            rows += t.size
    return rows, bad


def load_run(path: str, seconds: float, n_hogs: int, work: Path, run: int, runs: int) -> bool:
    """One `hil record` child beside ``n_hogs`` hogs; print its figures; True if they hold."""
    tag = f"{path} run {run}/{runs}, {n_hogs} hogs"
    from drivers.config import load_bench
    from drivers.emulated_serial import EmulatedSerialDevice
    from replay.info import log_info

    out = work / f"{path}-{run}.mcap"
    if path == "serial":
        link = work / f"tty-{run}"
        cfg_path = serial_bench(work, link)
        bench = load_bench(cfg_path)
        rate, frame = bench.serial[0].rate, bench.serial[0].rows
        dev = EmulatedSerialDevice(bench.serial[0], bench.emulation, link=str(link))
        args = []
    else:
        cfg_path = i2c_bench(work)
        rate, frame = I2C_RATE, 1
        dev = contextlib.nullcontext()
        args = ["--clock", "real"]
    with dev, hogs(n_hogs):
        r = subprocess.run([*HIL, "record", str(cfg_path), *args, "--duration", f"{seconds}s",
                            "-o", str(out), "--json"], capture_output=True, text=True, cwd=ROOT,
                           timeout=seconds + 300)
    if r.returncode != 0:
        print(f"  {tag}: hil record exit {r.returncode}: {r.stderr.strip()[-300:]}")
        return False
    summary = json.loads(r.stdout)
    info = log_info(out)
    rows, bad = _increasing(out)
    expected = int(round(seconds * rate))
    ok = bad == 0
    for arr in info["arrays"]:
        lost = summary["losses"][arr["name"]]
        counted = lost.get("rows_lost", 0) + lost.get("rows_lost_at_end", 0)
        agree = arr["recorder_losses"] == lost and arr["drops"] == lost.get("rows_lost", 0)
        n = arr["rows"]
        within = abs(n + counted - expected) <= frame
        extra = ""
        if "missing" in lost:  # I2C: chip-samples with no data, counted again from the log
            in_log = sum(n - c["samples"] for c in arr["channels"] if c["name"].endswith(".x"))
            agree = agree and in_log == lost["missing"]
            extra = f", missing chip-samples {lost['missing']} (in the log: {in_log})"
        ok = ok and agree and within
        print(f"  {tag} {arr['name']}: rows {n}, expected {expected}, counted lost {counted} "
              f"(rows_lost {lost.get('rows_lost', 0)}, at end {lost.get('rows_lost_at_end', 0)}{extra}), "
              f"hil info drops {arr['drops']}, summary = info: {agree}, "
              f"rows + lost = expected ± {frame}: {within}")
    print(f"  {tag}: {rows} rows in all, timestamps strictly increasing: {bad == 0} "
          f"({bad} steps not increasing); load average {os.getloadavg()[0]:.1f}")
    return ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", nargs="?", default="cost", choices=("cost", "load"))
    ap.add_argument("--path", default="both", choices=("serial", "i2c", "both"))
    ap.add_argument("--seconds", type=float, default=None, help="cost: 10 s; load: 60 s")
    ap.add_argument("--hogs", type=int, default=4)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    paths = ("serial", "i2c") if a.path == "both" else (a.path,)
    if a.mode == "cost":
        for p in paths:
            cost(p, a.seconds or 10.0)
        return
    from drivers.warm import warm_decoders, warm_models

    warm_models()
    with tempfile.TemporaryDirectory(prefix="gyrobench-load-") as tmp:
        work = Path(tmp)
        from drivers.config import load_bench

        warm_decoders(load_bench(serial_bench(work, work / "tty")).serial)
        held = []
        for p in paths:
            for i in range(a.runs):
                held.append(load_run(p, a.seconds or 60.0, a.hogs, work, i + 1, a.runs))
    print(f"{sum(held)} of {len(held)} runs hold every figure")


if __name__ == "__main__":
    main()
