"""Where a long real-time recording's memory goes.

Runs ``hil record`` of a bench config (default examples/emulated-16.toml, the
soak's bench: 16 emulated MPU-6050 at 250 Hz) on the real clock in this
process and, every ``--every`` seconds, prints the resident memory split by
kind of mapping (/proc/self/smaps: the brk heap, anonymous mmaps — glibc's
per-thread arenas, numba/LLVM, large numpy buffers —, file-backed pages) and,
with ``--trace``, the lines of Python code whose allocations grew most since
the first sample (``tracemalloc``; it slows the recording down, so losses in a
traced run say nothing). The figure to read is the growth after the first
minute, as the soak test reads it.

    python benchmarks/bench_record_memory.py [--seconds 300] [--every 30] [--trace]
    MALLOC_ARENA_MAX=2 python benchmarks/bench_record_memory.py ...   # fragmentation?
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def smaps_split() -> dict[str, int]:
    """Resident bytes of this process by kind of mapping: heap, anon, file, other."""
    out = {"heap": 0, "anon": 0, "file": 0, "other": 0}
    kind = "other"
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split(None, 1)[0]
            if "-" in head and not head.endswith(":"):  # a mapping's header line
                parts = line.split()
                name = parts[5] if len(parts) > 5 else ""
                kind = ("heap" if name == "[heap]" else "anon" if name == "" else
                        "file" if name.startswith("/") else "other")
            elif head == "Rss:":
                out[kind] += int(line.split()[1]) * 1024
    return out


def index_bytes_per_chunk(chunks: int = 300) -> float:
    """Bytes the log writer keeps per chunk written (its chunk index, for the summary
    section at the end): two topics, 24 small messages a chunk, traced."""
    from hil.mcap import McapFileWriter

    with tempfile.TemporaryDirectory(prefix="gyrobench-mem-") as tmp:
        w = McapFileWriter(os.path.join(tmp, "index.mcap"), profile="ros2", library="bench")
        sid = w.add_schema("s", "ros2msg", b"")
        cids = [w.add_channel(f"/t{i}", sid, "cdr") for i in range(2)]
        t = 0

        def chunk() -> None:
            nonlocal t
            for _ in range(12):
                for c in cids:
                    w.add_message(c, t, t, b"\0" * 64)
                t += 40_000_000
            w.flush_chunk()

        for _ in range(20):
            chunk()
        tracemalloc.start()
        try:
            a = tracemalloc.get_traced_memory()[0]
            for _ in range(chunks):
                chunk()
            b = tracemalloc.get_traced_memory()[0]
        finally:
            tracemalloc.stop()
        w.finish()
    return (b - a) / chunks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "examples" / "emulated-16.toml"))
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--every", type=float, default=30.0)
    ap.add_argument("--settle", type=float, default=60.0, help="growth is counted from this time")
    ap.add_argument("--trace", action="store_true", help="tracemalloc: the lines that grew most")
    ap.add_argument("--top", type=int, default=12)
    a = ap.parse_args()
    per = index_bytes_per_chunk()
    print(f"log writer: {per:.0f} bytes kept per chunk (the chunk index); at the real-time flush "
          f"of 2 chunks/s {per * 7200 / 2**20:.2f} MB per hour of recording")

    from drivers.record_run import record_bench

    done = threading.Event()
    base: dict = {}

    def watch() -> None:
        t0 = time.monotonic()
        while not done.wait(a.every):
            t = time.monotonic() - t0
            m = smaps_split()
            total = sum(m.values())
            if t >= a.settle and not base:
                base.update(m, total=total)
                if a.trace:
                    base["snap"] = tracemalloc.take_snapshot()
            grow = f", growth since {a.settle:g} s {(total - base['total']) / 2**20:+.2f} MB" if base else ""
            print(f"t={t:6.0f} s  RSS {total / 2**20:7.1f} MB  heap {m['heap'] / 2**20:6.1f}  "
                  f"anon {m['anon'] / 2**20:6.1f}  file {m['file'] / 2**20:6.1f}{grow}", flush=True)
            if a.trace and "snap" in base:
                snap = tracemalloc.take_snapshot()
                for st in snap.compare_to(base["snap"], "lineno")[:a.top]:
                    if st.size_diff:
                        print(f"    {st.size_diff / 1024:+9.1f} KiB {st.count_diff:+7d} blocks  "
                              f"{st.traceback[0].filename}:{st.traceback[0].lineno}", flush=True)

    if a.trace:
        tracemalloc.start(1)
    with tempfile.TemporaryDirectory(prefix="gyrobench-mem-") as tmp:
        th = threading.Thread(target=watch, name="memory watcher (this benchmark)", daemon=True)
        th.start()
        try:
            rec = record_bench(a.config, a.seconds, os.path.join(tmp, "mem.mcap"), clock_kind="real")
        finally:
            done.set()
            th.join()
        for line in rec.lines():
            print(line)
    print(f"MALLOC_ARENA_MAX={os.environ.get('MALLOC_ARENA_MAX', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
