"""`hil report` on 6 channels × 1e6 samples (target ≤ 15 s on one core), beside
allantools' OADEV of the same channels, in one process.

The log holds a realistic static record: white rate noise through a first-order
12.5 Hz low-pass at 100 Hz (L3GD20H, BW code 00), quantised at the ±245 °/s LSB,
plus bias instability and rate random walk. The report runs in-process through
the CLI (read, Allan deviations, region read-off, five-term fit, subsets,
plots, files). allantools computes only the six overlapping Allan deviations
(no coefficients, plots or files): the ratio says what the whole report costs
against the one statistic a user would otherwise compute.

    python benchmarks/bench_report.py [--samples 1e6] [--channels 6]

Bounded memory (issue 18): ``--memory 1h,6h`` writes 64 channels of the static
scenario at 100 Hz for each duration with ``hil simulate``, runs ``hil report``
on each in a child process and prints the child's peak RSS (VmHWM of
/proc/self/status, read by the child as it ends), its time, and the ratio of
the two peaks (the bound must not depend on the length):

    python benchmarks/bench_report.py --memory 1h,6h [--channels 64] [--dir DIR]

With ``--dir`` the simulated logs are kept in DIR and reused by later runs.

Two cores (issue 18): ``--cores`` runs ``hil report --workers 1`` and
``--workers 2`` by turns on 64 channels × 10 min of the static scenario at
100 Hz (3.84e6 samples, 255 series with the subsets: the parallel part
dominates as on a real bench array), three times each in this process, and
prints the median wall times, their ratio, the CPU time of this process and of
the pool's processes, that CPU split by phase (the stream, the subsets' fits, the
plots, the rest), the load average, and the host's ceiling: two one-process
reports at once against one alone, the most two cores give this work now (a
busy or hyper-threaded pair of vCPUs gives less than 2); report.json of the two
must be equal:

    python benchmarks/bench_report.py --cores [--dir DIR] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from drivers import chips  # noqa: E402
from fusion.noise import from_deg_per_hour, from_deg_per_hour_sqrt_hour, from_deg_per_sqrt_hour  # noqa: E402
from hil.block import SampleBlock  # noqa: E402
from hil.errormodel import ErrorModel, ErrorProcess  # noqa: E402
from hil.log import LogWriter  # noqa: E402
from hil.shaping import Shaper  # noqa: E402


def write_log(path: Path, n: int, channels: int) -> np.ndarray:
    sh = chips.L3GD20H.output_shaping(100.0, 0, range_dps=245)
    white = ErrorProcess(ErrorModel(arw=from_deg_per_sqrt_hour(0.15)), channels, sh.rate_hz, seed=1)
    colored = ErrorProcess(ErrorModel(bias_instability=from_deg_per_hour(4.0),
                                      rrw=from_deg_per_hour_sqrt_hour(10.0)), channels, sh.odr_hz, seed=2)
    shaper = Shaper(sh, channels)
    names = tuple(f"g{i:02d}.z" for i in range(channels))
    out = []
    step = 100_000
    with LogWriter(path) as w:
        for a in range(0, n, step):
            m = min(step, n - a)
            v = shaper.process(white.noise(m)) + colored.noise(m)
            seq = np.arange(a, a + m, dtype=np.int64)
            w.write_block(SampleBlock(array="bench", channels=names, t_ns=(seq + 1) * 10_000_000, values=v,
                                      raw=np.zeros(v.shape, np.int32), status=np.zeros(v.shape, np.uint8),
                                      seq=seq))
            out.append(v)
    return np.concatenate(out)


CHILD = """
import sys, time
import cli
t0 = time.perf_counter()
cli.cli.main(args=sys.argv[1:], standalone_mode=False)
wall = time.perf_counter() - t0
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1]
print(f"VMHWM_KB {hwm} WALL_S {wall:.2f}", file=sys.stderr)
"""


def memory(durations: str, channels: int, where: str | None) -> None:
    import subprocess

    root = __file__.rsplit("/benchmarks/", 1)[0]
    with tempfile.TemporaryDirectory(dir=where) as d:
        peaks = {}
        for dur in durations.split(","):
            # --dir keeps the simulated logs there and reuses them (a 6 h x 64 ch log takes long)
            log = Path(where or d) / f"static-{channels}ch-{dur}.mcap"
            t0 = time.perf_counter()
            if not (where and log.exists()):
                part = Path(d) / log.name
                subprocess.run([sys.executable, "-c", "import cli; cli.main()", "simulate", "--scenario", "static",
                                "--duration", dur, "--channels", str(channels), "-o", str(part)], check=True,
                               cwd=root, stdout=subprocess.DEVNULL)
                os.replace(part, log)
            t_sim = time.perf_counter() - t0
            r = subprocess.run([sys.executable, "-c", CHILD, "report", str(log), "-o", str(Path(d) / f"rep-{dur}")],
                               cwd=root, capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(r.stderr)
            line = next(x for x in r.stderr.splitlines() if x.startswith("VMHWM_KB"))
            _, kb, _, wall = line.split()
            peaks[dur] = int(kb) / 1024
            print(f"{channels} ch x {dur} at 100 Hz ({os.path.getsize(log) / 1e6:.0f} MB log, simulated in "
                  f"{t_sim:.0f} s): hil report peak RSS {peaks[dur]:.0f} MB (target <= 500), {float(wall):.1f} s wall; "
                  f"load average {os.getloadavg()[0]:.1f}")
            if not where:
                log.unlink()
        vals = list(peaks.values())
        if len(vals) > 1:
            print(f"peak RSS ratio longest/shortest: {vals[-1] / vals[0]:.3f} (target within 10 %)")


#: The report's phases the --cores benchmark times, by the functions that do them
#: (module, function, phase): the stream (reading and the series' accumulators),
#: the subsets' noise identification and fits, the plots.
PHASES = (("fusion.report", "build_report", "stream"), ("fusion.report", "build_shares", "stream"),
          ("fusion.report", "part_improvement", "fits"),
          ("fusion.report", "_draw", "plots"), ("fusion.report", "_draw_png", "plots"))


def phase_clock(path: Path):
    """Wrap the functions of PHASES so that each call appends "pid phase cpu_s" to
    ``path``, its CPU time in its own process less that of the phases it calls; the
    pool's forked processes inherit the wrappers. Returns a function that undoes it."""
    import functools
    import importlib

    stack: list[float] = []   # CPU of nested phases, per open call
    undo = []
    for mod_name, name, phase in PHASES:
        mod = importlib.import_module(mod_name)
        fn = getattr(mod, name)

        def timed(*a, _fn=fn, _phase=phase, **k):
            c0 = time.process_time()
            stack.append(0.0)
            try:
                return _fn(*a, **k)
            finally:
                inner = stack.pop()
                spent = time.process_time() - c0
                if stack:
                    stack[-1] += spent
                with open(path, "a") as f:
                    f.write(f"{os.getpid()} {_phase} {spent - inner:.6f}\n")

        setattr(mod, name, functools.wraps(fn)(timed))
        undo.append((mod, name, fn))

    def restore() -> None:
        for mod, name, fn in undo:
            setattr(mod, name, fn)
    return restore


def phase_split(path: Path, total: float) -> dict:
    """{phase: CPU s} summed over processes from a phase_clock file; "rest" is
    ``total`` (the CPU of every process of the run) less the phases."""
    out = {"stream": 0.0, "fits": 0.0, "plots": 0.0}
    for line in path.read_text().split("\n") if path.exists() else []:
        if line:
            _pid, phase, cpu = line.split()
            out[phase] += float(cpu)
    out["rest"] = total - sum(out.values())
    return out


def host_ceiling(report_once) -> float:
    """What two cores give this work on this host now: the throughput of two
    one-process reports run at once (two forked copies of this process) against one
    alone, 2·t(one) / t(two at once). A shared or hyper-threaded pair of vCPUs gives
    less than 2 even to perfectly parallel work; the --workers 2 ratio cannot exceed it."""
    import contextlib
    import io

    def copies(n: int) -> float:
        t0 = time.perf_counter()
        pids = []
        for i in range(n):
            pid = os.fork()
            if pid == 0:
                code = 0
                try:
                    with contextlib.redirect_stdout(io.StringIO()):
                        report_once(f"ceiling{i}")
                except BaseException:
                    code = 1
                os._exit(code)
            pids.append(pid)
        for pid in pids:
            if os.waitpid(pid, 0)[1] != 0:
                raise SystemExit("a copy of the report failed")
        return time.perf_counter() - t0

    return 2 * copies(1) / copies(2)


def cores(where: str | None, repeat: int) -> None:
    import json
    import resource
    import statistics
    import subprocess

    import cli

    root = __file__.rsplit("/benchmarks/", 1)[0]
    with tempfile.TemporaryDirectory(dir=where) as d:
        log = Path(where or d) / "static-64ch-10m.mcap"
        if not log.exists():
            part = Path(d) / log.name
            subprocess.run([sys.executable, "-c", "import cli; cli.main()", "simulate", "--scenario", "static",
                            "--duration", "10m", "--channels", "64", "-o", str(part)], check=True, cwd=root,
                           stdout=subprocess.DEVNULL)
            os.replace(part, log)

        clock = Path(d) / "phases.txt"
        splits: dict = {1: [], 2: []}

        def run(workers: int, out: str) -> tuple[float, float, float]:
            """Wall time, CPU of this process, CPU of the pool's processes (ended at its close)."""
            clock.unlink(missing_ok=True)
            t0, p0, c0 = time.perf_counter(), time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
            cli.cli.main(args=["report", str(log), "-o", str(Path(d) / out), "--force", "--workers", str(workers),
                               "--json"], standalone_mode=False)
            c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            wall, own = time.perf_counter() - t0, time.process_time() - p0
            pool = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
            splits[workers].append(phase_split(clock, own + pool))
            return wall, own, pool

        def report_alone(out: str) -> None:
            """One report of one process, nothing else measured (the forked copies of host_ceiling)."""
            cli.cli.main(args=["report", str(log), "-o", str(Path(d) / out), "--force", "--workers", "1",
                               "--json"], standalone_mode=False)

        import contextlib
        import io

        # the reports' own lines (the JSON, the note that a gyro-only log gets no Kalibr
        # imu.yaml) would bury the figures; an error still ends the benchmark
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            run(1, "warm")   # kernels loaded, matplotlib imported: the timings are the report itself
            splits[1].clear()
            restore = phase_clock(clock)
            walls = {1: [], 2: []}
            own_cpu = {1: [], 2: []}
            pool_cpu = []
            loads = []
            ceilings = []
            for _ in range(repeat):
                for w in (1, 2):
                    wall, own, child = run(w, f"w{w}")
                    walls[w].append(wall)
                    own_cpu[w].append(own)
                    if w == 2:
                        pool_cpu.append(child)
                    loads.append(os.getloadavg()[0])
                ceilings.append(host_ceiling(report_alone))   # under the same load as the pair above
            restore()
            ceiling = statistics.median(ceilings)
        docs = []
        for w in (1, 2):
            doc = json.loads((Path(d) / f"w{w}" / "report.json").read_text())
            doc.pop("files")
            doc.get("kalibr", {}).pop("files", None)
            docs.append(doc)
    one, two = statistics.median(walls[1]), statistics.median(walls[2])
    print(f"hil report on 64 ch x 10 min at 100 Hz ({log.name}), median of {repeat}:")
    print(f"  --workers 1: {one:.2f} s wall  ({', '.join(f'{x:.2f}' for x in walls[1])})")
    print(f"  --workers 2: {two:.2f} s wall  ({', '.join(f'{x:.2f}' for x in walls[2])}); "
          f"pool processes {statistics.median(pool_cpu):.2f} s CPU")
    print(f"two cores / one: {one / two:.2f}x faster (target >= 1.7); report.json equal: {docs[0] == docs[1]}; "
          f"load average {min(loads):.1f}-{max(loads):.1f} over the runs")
    # CPU seconds do not depend on the load: they say what the split costs, not the speed
    c1, c2p, c2w = (statistics.median(x) for x in (own_cpu[1], own_cpu[2], pool_cpu))
    print(f"CPU: --workers 1 {c1:.2f} s; --workers 2 {c2p:.2f} s in this process + {c2w:.2f} s in the pool = "
          f"{c2p + c2w:.2f} s ({(c2p + c2w) / c1:.2f}x the work of one process)")
    print(f"host ceiling now: two one-process reports at once ran {ceiling:.2f}x the throughput of one "
          f"({', '.join(f'{x:.2f}' for x in ceilings)}: perfectly parallel work gets no more from these two "
          f"cores); --workers 2 reached {one / two / ceiling:.0%} of it")
    for w in (1, 2):   # CPU per phase, all processes, median over the runs
        med = {k: statistics.median(x[k] for x in splits[w]) for k in splits[w][0]}
        print(f"CPU per phase, --workers {w}: " + ", ".join(f"{k} {v:.2f} s" for k, v in med.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=float, default=1e6)
    ap.add_argument("--channels", type=int, default=6)
    ap.add_argument("--memory", default=None, help="durations, e.g. 1h,6h: peak RSS of hil report on 64 ch")
    ap.add_argument("--dir", default=None, help="where the --memory logs are kept and reused (default: a temp folder)")
    ap.add_argument("--cores", action="store_true", help="hil report on one and on two cores (64 ch x 10 min)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each for --cores (the median is printed)")
    args = ap.parse_args()
    if args.cores:
        cores(args.dir, args.repeat)
        return
    if args.memory:
        memory(args.memory, 64 if args.channels == 6 else args.channels, args.dir)
        return
    n, c = int(args.samples), args.channels
    import allantools

    import cli

    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "static.mcap"
        data = write_log(log, n, c)
        # warm the numba caches on a short log, so the timing is the report itself
        write_log(Path(d) / "warm.mcap", 20_000, c)
        cli.cli.main(args=["report", str(Path(d) / "warm.mcap"), "-o", str(Path(d) / "warm")], standalone_mode=False)
        t0, c0 = time.perf_counter(), time.process_time()
        cli.cli.main(args=["report", str(log), "-o", str(Path(d) / "report"), "--workers", "1"],
                     standalone_mode=False)
        t_ours, c_ours = time.perf_counter() - t0, time.process_time() - c0
        t0, c0 = time.perf_counter(), time.process_time()
        cli.cli.main(args=["report", str(log), "-o", str(Path(d) / "report2"), "--workers", "2"],
                     standalone_mode=False)
        t_two, c_two = time.perf_counter() - t0, time.process_time() - c0
        same = all((Path(d) / "report" / f).read_bytes() == (Path(d) / "report2" / f).read_bytes()
                   for f in ("coefficients.csv", "allan.csv", "improvement.csv"))
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(c):
            allantools.oadev(data[:, i], rate=100.0, data_type="freq", taus="octave")
        t_peer, c_peer = time.perf_counter() - t0, time.process_time() - c0
    # CPU time of this process is what one core spends; wall time also holds the
    # waits of a machine shared with other work.
    print(f"hil report --workers 1, {c} channels x {n:.0e} samples: {t_ours:.2f} s wall, {c_ours:.2f} s CPU "
          f"(target <= 15 s on one core)")
    print(f"hil report --workers 2: {t_two:.2f} s wall, {c_two:.2f} s CPU; speed-up on two cores "
          f"{t_ours / t_two:.2f}x (wall), CSVs identical: {same}; load average {os.getloadavg()[0]:.1f}")
    print(f"allantools oadev of the same {c} channels:   {t_peer:.2f} s wall, {c_peer:.2f} s CPU")
    print(f"ratio report / allantools oadev (CPU): {c_ours / c_peer:.2f}")


if __name__ == "__main__":
    main()
