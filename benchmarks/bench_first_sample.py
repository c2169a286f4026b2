"""Time to first sample of `hil record` on a serial array: cold and warm numba cache.

An emulated 16-channel, 20 kHz serial device (examples/serial-16.toml) serves
a pty in this process; `hil record` runs as a child with NUMBA_CACHE_DIR set
to a new empty directory (cold: the first run after an install, which
compiles every kernel it needs) and then again with the same directory (warm:
the kernels load from the cache). Time to first sample = from launching the
command until the device sees the host open its port (the recorder compiles
before it opens devices) plus the recording time of the first logged row.

    python benchmarks/bench_first_sample.py [--runs N]

Prints both figures and their ratio; timings on a shared machine vary with
its load, the ratio measured in one process is what compares.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.config import load_bench  # noqa: E402
from drivers.emulated_serial import EmulatedSerialDevice  # noqa: E402
from hil.numbacache import COMPILING  # noqa: E402
from replay.reader import LogReader  # noqa: E402


def first_sample(cache_dir: str, work: Path, tag: str) -> tuple[float, float, bool]:
    """(seconds to the port being opened, seconds to the first row, said 'compiling')."""
    bench_path = ROOT / "examples" / "serial-16.toml"
    bench = load_bench(bench_path)
    link = work / f"tty-{tag}"
    dev = EmulatedSerialDevice(bench.serial[0], bench.emulation, link=str(link))
    out = work / f"first-{tag}.mcap"
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    with dev:
        t0 = time.monotonic()
        p = subprocess.Popen([sys.executable, "-c", "import cli; cli.main()", "record",
                              str(bench_path), "--port", str(link), "--duration", "1s",
                              "-o", str(out)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
        t_open = None
        while p.poll() is None:
            if t_open is None and dev.counters["connects"]:
                t_open = time.monotonic() - t0
            time.sleep(0.001)
        err = p.stderr.read()
    if p.returncode != 0 or t_open is None:
        raise SystemExit(f"hil record failed ({p.returncode}): {err.strip()}")
    with LogReader(out) as r:
        first = next(b for b, _ in r.stored_blocks())
    return t_open, t_open + int(first.t_ns[0]) / 1e9, COMPILING in err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1, help="cold/warm pairs (default 1)")
    args = ap.parse_args()
    cold, warm = [], []
    with tempfile.TemporaryDirectory(prefix="gyrobench-first-") as tmp:
        work = Path(tmp)
        for i in range(args.runs):
            cache = str(work / f"numba-{i}")  # a new, empty cache: a fresh install
            c_open, c_first, c_said = first_sample(cache, work, f"cold{i}")
            w_open, w_first, w_said = first_sample(cache, work, f"warm{i}")
            print(f"run {i + 1}: cold {c_first:.2f} s (port opened at {c_open:.2f} s, "
                  f"said compiling: {c_said}); warm {w_first:.2f} s (port opened at "
                  f"{w_open:.2f} s, said compiling: {w_said})")
            cold.append(c_first)
            warm.append(w_first)
    c, w = statistics.median(cold), statistics.median(warm)
    print(f"time to first sample: cold {c:.2f} s, warm {w:.2f} s, cold/warm {c / w:.1f}x "
          f"(median of {args.runs}; load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
