"""The cost of fault detection: fusion of 64 channels at 20 kHz with and without FDI, side by side.

The seed scenario's 64 gyros (demodulator output z at 20 kHz, with one stuck
channel so the monitors have something to do) are emulated once; the same
blocks (0.05 s each, as the recorder hands them over) are then fused by a
streaming ``fusion.api.Fuser`` with ``fdi=None`` and ``fdi=True``, for the
seed EKF and for the plain average, with the monitor on sub-block statistics
(the default) and with the per-row one (``fdi_path="row"``). The runs without and with FDI alternate,
each REPEATS times; the printed ratio (the median over the pairs of with /
without − 1) is what FDI adds, over the
whole stream and over the blocks after the first released rows (the monitors'
calibration on the first 4000 rows is a one-time cost, in the first ratio
only). The compiled kernels are loaded before the timing starts. The headline, printed
first: per block in CPU time of this thread, the streaming average's step without FDI and
with the sub-block monitor (what FDI costs once it runs), what the monitor's call takes and
what the fuser adds around it; then the one-time calibration, the per-row monitor, and the
wall times (docs/fdi.md §7). A longer stream (``python benchmarks/bench_fdi.py 10``) shows the
whole-stream figure with the calibration's share smaller.

    python benchmarks/bench_fdi.py [SECONDS] [REPEATS]

On a busy machine the wall times move; the ratio of one process is what counts.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fusion.api import Fuser  # noqa: E402
from hil.emulator import EmulatedArray  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402

N = 64
FS = 20_000.0
BLOCK = 1000


def blocks(seconds: float):
    emu = EmulatedArray(load_scenario("failed-channel"), gyros=N, seed=1)
    return emu, [emu.read(BLOCK)[0] for _ in range(int(round(seconds * FS / BLOCK)))]


def run(emu, bl, method: str, fdi, path: str = "subblock") -> tuple[float, float]:
    """Wall time of the whole stream, and of the blocks after the one that releases the first
    rows (the noise variances and, with FDI, the monitors' calibration: a one-time cost)."""
    f = Fuser(method, emu.channels, sample_rate=FS, units="z", fdi=fdi, fdi_path=path)
    t0 = time.perf_counter()
    rows = 0
    t_ready = None
    for b in bl:
        rows += f.process(b).estimates.n
        if t_ready is None and rows:
            t_ready = time.perf_counter()
    rows += f.flush().estimates.n
    t1 = time.perf_counter()
    assert rows == sum(b.n for b in bl)
    if fdi:
        assert bool(f.fdi.excl[0]) and not f.fdi.excl[1:].any()  # the stuck channel, and only it
    return t1 - t0, t1 - t_ready


def split(emu, bl, repeats: int) -> dict[str, float]:
    """Median CPU times of this thread per block (ms; on a shared machine the wall time also counts
    the waits for a core): the streaming average's step without FDI, with the sub-block monitor (the
    default) and with the per-row one, alternating block by block, with the time spent inside each
    monitor's call counted apart; the calibration; the average alone and the per-row leave-one-out
    median on the same prepared rows."""
    fusers = {}
    inside = {"sub": [0.0], "row": [0.0]}
    for key, fdi, path in (("off", None, "row"), ("sub", True, "subblock"), ("row", True, "row")):
        f = fusers[key] = Fuser("average", emu.channels, sample_rate=FS, units="z", fdi=fdi, fdi_path=path)
        for b in bl[:4]:
            f.process(b)  # released and calibrated
        if fdi:
            name = "process_status" if path == "subblock" else "process"
            plain = getattr(f.fdi, name)

            def timed(*args, _plain=plain, _acc=inside[key]):
                t = time.thread_time()
                r = _plain(*args)
                _acc[0] += time.thread_time() - t
                return r

            setattr(f.fdi, name, timed)  # the fuser's calls are counted; this instance only
    from fusion.fdi_kernel import consensus

    mon, avg = fusers["sub"].fdi, fusers["sub"].avg
    held = [avg.prepare(b.values, b.status) for b in bl[:4]]
    y0, v0 = np.concatenate([h[0] for h in held]), np.concatenate([h[1] for h in held])
    w = avg.var_window
    out = {k: [] for k in ("calibrate", "consensus", "average", "off", "sub", "row", "in_sub", "in_row")}
    prepared = [avg.prepare(b.values, b.status) for b in bl[4:]]
    for _ in range(repeats):
        t0 = time.thread_time()
        mon.calibrate(y0[:w], v0[:w])
        out["calibrate"].append(time.thread_time() - t0)
        steps = {"off": 0.0, "sub": 0.0, "row": 0.0}
        inside["sub"][0] = inside["row"][0] = 0.0
        for b in bl[4:]:
            for key in ("off", "sub", "row"):
                t0 = time.thread_time()
                fusers[key].process(b)
                steps[key] += time.thread_time() - t0
        for key in ("off", "sub", "row"):
            out[key].append(steps[key] / (len(bl) - 4))
        out["in_sub"].append(inside["sub"][0] / (len(bl) - 4))
        out["in_row"].append(inside["row"][0] / (len(bl) - 4))
        for key in ("consensus", "average"):
            t0 = time.thread_time()
            for y, v in prepared:
                if key == "consensus":
                    consensus(y, v, mon.gidx, mon.gstart)
                else:
                    avg.average(y, v)
            out[key].append((time.thread_time() - t0) / len(prepared))
    return {k: statistics.median(v) * 1e3 for k, v in out.items()}


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 2.0
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    emu, bl = blocks(seconds)
    warm_emu, warm = blocks(0.5)
    for method in ("ekf", "average"):
        for fdi, path in ((None, "row"), (True, "subblock"), (True, "row")):
            run(warm_emu, warm, method, fdi, path)  # load the kernels
    print(f"{N} channels × {seconds:g} s at {FS / 1e3:g} kHz, blocks of {BLOCK} rows, median of {repeats} runs")
    p = split(emu, bl, repeats)
    # the headline: what the monitor adds to each block once it runs (CPU time of this thread)
    print(f"  per block (CPU time of this thread): the streaming average {p['off']:.2f} ms without FDI, "
          f"{p['sub']:.2f} ms with the sub-block monitor: FDI adds {(p['sub'] / p['off'] - 1) * 100:.1f} % "
          f"(inside the monitor's call {p['in_sub']:.2f} ms, around it in the fuser "
          f"{p['sub'] - p['off'] - p['in_sub']:.2f} ms; 20 % is {0.2 * p['off']:.2f} ms)")
    print(f"  once per stream: the calibration on the first {fusers_rows(emu)} rows {p['calibrate']:.1f} ms "
          f"({p['calibrate'] / p['off']:.0f} blocks' worth of the average's step), in the whole-stream "
          f"figures below only")
    print(f"  per row (fdi_path=\"row\"): {p['row']:.2f} ms per block (+{(p['row'] / p['off'] - 1) * 100:.0f} %): "
          f"inside it {p['in_row']:.2f} ms, of which the per-row median {p['consensus']:.2f} ms; the average "
          f"alone {p['average']:.2f} ms")
    print("  wall time, the runs without and with FDI alternating (median of the pairs' ratios):")
    for path in ("subblock", "row"):
        for method in ("ekf", "average"):
            # the runs without and with FDI alternate (in turn first), so that both see the same load;
            # what FDI adds is the median of the pairs' ratios
            times = {None: [], True: []}
            for r in range(repeats):
                for fdi in ((None, True) if r % 2 == 0 else (True, None)):
                    times[fdi].append(run(emu, bl, method, fdi, path))
            whole = {fdi: statistics.median(t[0] for t in v) for fdi, v in times.items()}
            steady = {fdi: statistics.median(t[1] for t in v) for fdi, v in times.items()}
            add = [statistics.median(w[i] / o[i] - 1 for w, o in zip(times[True], times[None])) * 100
                   for i in (0, 1)]
            print(f"  {path:8s} {method:8s} whole stream without FDI {whole[None]:7.3f} s ({seconds / whole[None]:5.2f}× "
                  f"real time), with {whole[True]:7.3f} s: FDI adds {add[0]:5.1f} % (the calibration included); "
                  f"after the first rows {steady[None]:6.3f} s against {steady[True]:6.3f} s: adds {add[1]:5.1f} %")


def fusers_rows(emu) -> int:
    """Rows of the calibration (the averager's variance window)."""
    return Fuser("average", emu.channels, sample_rate=FS, units="z").avg.var_window


if __name__ == "__main__":
    main()
