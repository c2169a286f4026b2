"""The cost of fault detection: fusion of 64 channels at 20 kHz with and without FDI, side by side.

The seed scenario's 64 gyros (demodulator output z at 20 kHz, with one stuck
channel so the monitors have something to do) are emulated once; the same
blocks (0.05 s each, as the recorder hands them over) are then fused by a
streaming ``fusion.api.Fuser`` with ``fdi=None`` and ``fdi=True``, for the
seed EKF and for the plain average. The runs without and with FDI alternate,
each REPEATS times; the printed ratio (the median over the pairs of with /
without − 1) is what FDI adds, over the
whole stream and over the blocks after the first released rows (the monitors'
calibration on the first 4000 rows is a one-time cost, in the first ratio
only). The compiled kernels are loaded before the timing starts. Then, per block in CPU
time of this thread: the monitors' parts, the streaming average's step without and with FDI
(and what it costs around the kernel), and the one-pass sub-block statistics of docs/fdi.md §7
against that step.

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
from fusion.fdi import subblock_rows  # noqa: E402
from hil.emulator import EmulatedArray  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402

N = 64
FS = 20_000.0
BLOCK = 1000


def blocks(seconds: float):
    emu = EmulatedArray(load_scenario("failed-channel"), gyros=N, seed=1)
    return emu, [emu.read(BLOCK)[0] for _ in range(int(round(seconds * FS / BLOCK)))]


def run(emu, bl, method: str, fdi) -> tuple[float, float]:
    """Wall time of the whole stream, and of the blocks after the one that releases the first
    rows (the noise variances and, with FDI, the monitors' calibration: a one-time cost)."""
    f = Fuser(method, emu.channels, sample_rate=FS, units="z", fdi=fdi)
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
    """Median CPU times of this thread (ms; on a shared machine the wall time also counts the
    waits for a core) of the monitors' parts: calibration, and per block the per-row consensus,
    the whole kernel, the average alone, the one-pass sub-block statistics (docs/fdi.md §7) and
    the streaming average's step without and with FDI, alternating block by block, with the time
    spent inside the monitor's ``process`` (the kernel and its input copies) counted apart."""
    f = Fuser("average", emu.channels, sample_rate=FS, units="z", fdi=True)
    for b in bl[:4]:
        f.process(b)  # released and calibrated
    f_off = Fuser("average", emu.channels, sample_rate=FS, units="z", fdi=None)
    for b in bl[:4]:
        f_off.process(b)
    mon, avg = f.fdi, f.avg
    plain = mon.process
    inside = [0.0]

    def timed(*args):
        t = time.thread_time()
        r = plain(*args)
        inside[0] += time.thread_time() - t
        return r

    mon.process = timed  # the fuser's calls are counted; this instance only
    from fusion.fdi_kernel import consensus, subblock_sums

    rows = subblock_rows(FS)
    c = len(mon.channels)
    offset = mon.reg[0] / mon.thresholds.inv_sigma  # each channel's offset against the consensus
    acc_n, acc = np.zeros(c, np.int64), np.zeros((4, c))
    out_n = np.zeros((BLOCK // rows + 2, c), np.int64)
    out_s = np.zeros((4, out_n.shape[0], c))

    held = [avg.prepare(b.values, b.status) for b in bl[:4]]
    y0, v0 = np.concatenate([h[0] for h in held]), np.concatenate([h[1] for h in held])
    w = avg.var_window
    out = {k: [] for k in ("calibrate", "consensus", "kernel", "average", "subblock", "fuse_off", "fuse_on",
                                 "monitor")}
    prepared = [(avg.prepare(b.values, b.status), b) for b in bl[4:]]
    for _ in range(repeats):
        t0 = time.thread_time()
        mon.calibrate(y0[:w], v0[:w])
        out["calibrate"].append(time.thread_time() - t0)
        on = off = 0.0
        inside[0] = 0.0
        for (y, v), b in prepared:
            t0 = time.thread_time()
            f_off.process(b)
            t1 = time.thread_time()
            f.process(b)
            off += t1 - t0
            on += time.thread_time() - t1
        for key, t in (("fuse_off", off), ("fuse_on", on), ("monitor", inside[0])):
            out[key].append(t / len(prepared))
        for key in ("consensus", "kernel", "average", "subblock"):
            acc_n[:], acc[:2], acc[2], acc[3] = 0, 0.0, np.inf, -np.inf
            row = 0
            t0 = time.thread_time()
            for (y, v), b in prepared:
                if key == "subblock":
                    subblock_sums(y, v, offset, row, rows, acc_n, acc, out_n, out_s)
                    row += y.shape[0]
                elif key == "consensus":
                    consensus(y, v, mon.gidx, mon.gstart)
                elif key == "kernel":
                    plain(y, v, np.zeros_like(v), b.t_ns)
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
        for fdi in (None, True):
            run(warm_emu, warm, method, fdi)  # load the kernels
    print(f"{N} channels × {seconds:g} s at {FS / 1e3:g} kHz, blocks of {BLOCK} rows, median of {repeats}")
    for method in ("ekf", "average"):
        # the runs without and with FDI alternate (in turn first), so that both see the same load;
        # what FDI adds is the median of the pairs' ratios
        times = {None: [], True: []}
        for r in range(repeats):
            for fdi in ((None, True) if r % 2 == 0 else (True, None)):
                times[fdi].append(run(emu, bl, method, fdi))
        whole = {fdi: statistics.median(t[0] for t in v) for fdi, v in times.items()}
        steady = {fdi: statistics.median(t[1] for t in v) for fdi, v in times.items()}
        add = [statistics.median(w[i] / o[i] - 1 for w, o in zip(times[True], times[None])) * 100 for i in (0, 1)]
        print(f"  {method:8s} without FDI {whole[None]:7.3f} s ({seconds / whole[None]:5.2f}× real time), "
              f"with {whole[True]:7.3f} s: FDI adds {add[0]:5.1f} %; "
              f"after the first rows (calibration done) {steady[None]:6.3f} s against {steady[True]:6.3f} s: "
              f"adds {add[1]:5.1f} %")
    p = split(emu, bl, repeats)
    print(f"  monitors (CPU time): calibration {p['calibrate']:.1f} ms once; per block of {BLOCK} rows the kernel "
          f"{p['kernel']:.2f} ms, of which the per-row median {p['consensus']:.2f} ms, the tests "
          f"{p['kernel'] - p['consensus']:.2f} ms; the average alone {p['average']:.2f} ms")
    rest = p["fuse_on"] - p["fuse_off"] - p["monitor"]
    print(f"  per block, the streaming average without FDI {p['fuse_off']:.2f} ms, with {p['fuse_on']:.2f} ms "
          f"(+{(p['fuse_on'] / p['fuse_off'] - 1) * 100:.0f} %): the monitor's process {p['monitor']:.2f} ms "
          f"(the kernel and its input copies) and {rest:.2f} ms around it in the fuser (STALE flags, mask, "
          f"masked valid flags, summary)")
    print(f"  one pass of sub-block statistics ({subblock_rows(FS)} rows; docs/fdi.md §7) {p['subblock']:.3f} ms "
          f"per block: {p['subblock'] / p['fuse_off'] * 100:.1f} % of the streaming average, "
          f"{p['subblock'] / p['kernel'] * 100:.1f} % of the per-row kernel")


if __name__ == "__main__":
    main()
