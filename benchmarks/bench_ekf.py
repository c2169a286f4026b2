"""The seed EKF against two filterpy anchors, its real-time factor at 20 kHz, and two cores.

Anchors, both ``filterpy.kalman.ExtendedKalmanFilter`` on the same 9-state
model, data (seed scenario, N = 1) and sub-steps, timed in this one process:

- plain: the EKF a user would write with filterpy: x by 4 RK4 sub-steps per
  sample, P by Φ = ∏ (I + F h + (F h)²/2) over the sub-steps (F at the sub-step's
  start), Q_d = W·Δt; written below, in the seed's variables;
- exact tangent: fusion/ekf_filterpy.py, P by the exact Jacobian of the RK4 map
  (the same algorithm as fusion.ekf, dense numpy).

Every time is the median of 3 runs. The periodic-gain engine ("numba-periodic")
on the real-time series beside the exact one, with its MSE. Then 6 independent
20 kHz streams (3 axes × 2 arrays) through ``fusion.ekf.run_ekf_many`` on 1
thread and on 2, alternating, 5 pairs, for the exact and the periodic engine:
the scaling is the median of the pairs' ratios. The streams are made long enough
for ``--cpu-per-thread`` seconds (0.5) of CPU per thread on 2 threads. Beside it,
the former split (pieces of 4096 samples from one queue: the pieces' own cost is
what kept it below 1.7×, docs/fusion.md "Two cores"), and what the machine gives
two threads at the same moments: pure arithmetic of the same length, latency-bound
(a chain of square roots) and port-bound (12 multiply-add chains: two hyper-threads
of one core would halve it), one after the other and side by side. On a machine
shared with other jobs that is the ceiling of any scaling. The load average is
printed beside each two-core line. Run:

    .venv/bin/python benchmarks/bench_ekf.py [--seconds 2] [--ref-samples 1000] [--streams 6] [--cpu-per-thread 0.5]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time

import numba
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from filterpy.kalman import ExtendedKalmanFilter  # noqa: E402

from fusion_seed_data import FS, SIGMA, truth  # noqa: E402
from fusion.ekf import EKFSettings, SeedEKF, initial_state, run_ekf_many  # noqa: E402
from fusion.ekf_filterpy import SeedEKFReference, f_seed, jacobian_seed, noise_input  # noqa: E402

RUNS = 3
#: 1-thread / 2-thread pairs of the two-core run (alternating; the median of the pairs is the figure)
PAIRS = 5


def median_time(fn, runs: int = RUNS) -> float:
    """Median wall time of ``runs`` calls."""
    return median_times(fn, runs)[0]


def median_times(fn, runs: int = RUNS) -> tuple[float, float]:
    """Median wall time and median CPU time of this thread over RUNS calls.

    On a shared machine the CPU time leaves out the time the process waited for
    a core; for the single-threaded filters it is the better measure of their cost.
    """
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return float(np.median(wall)), float(np.median(cpu))


@numba.njit(cache=True, nogil=True)
def spin(n: int) -> float:
    """n steps of a dependent chain of square roots: arithmetic only, no memory traffic."""
    x = 1.0
    for i in range(n):
        x = math.sqrt(x + i)
    return x


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def spin_fma(n: int) -> float:
    """n steps of 12 independent multiply-add chains: bound by the two FMA ports of a core (4-cycle
    latency, Intel's optimization manual for Skylake), not by latency; no memory traffic. Two
    hyper-threads of one core would share those ports and each run at about half speed."""
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = a10 = a11 = 1.0
    m = 0.999999
    c = 1e-7
    for _ in range(n):
        a0, a1, a2, a3 = a0 * m + c, a1 * m + c, a2 * m + c, a3 * m + c
        a4, a5, a6, a7 = a4 * m + c, a5 * m + c, a6 * m + c, a7 * m + c
        a8, a9, a10, a11 = a8 * m + c, a9 * m + c, a10 * m + c, a11 * m + c
    return a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7 + a8 + a9 + a10 + a11


def spin_threads(fn, n: int, threads: int) -> None:
    """Two runs of fn(n): one after the other (threads = 1) or side by side on two threads."""
    if threads == 1:
        fn(n)
        fn(n)
        return
    pool = [threading.Thread(target=fn, args=(n,)) for _ in range(2)]
    for th in pool:
        th.start()
    for th in pool:
        th.join()


def spin_calibration(fn) -> float:
    """Steps of fn per second on one core (median of RUNS)."""
    fn(10)
    n = 2_000_000
    return n / median_time(lambda: fn(n))


def scaling(*fns, rounds: int = RUNS) -> list[dict]:
    """Each fn(1) and fn(2), ``rounds`` rounds, all alternating within a round (a change of the
    machine's load hits them alike). Per fn: the median wall times, the ratio of each pair
    (1 thread / 2 threads, run one after the other) and their median (the scaling), and the
    median ratio of the process's CPU time on 2 threads to 1 thread (1.00: the second thread
    adds no work; more: each thread runs slower beside the other)."""
    rec = [dict(ones=[], twos=[], c1=[], c2=[]) for _ in fns]
    for _ in range(rounds):
        for fn, r in zip(fns, rec):
            for th, wall, cpu in ((1, r["ones"], r["c1"]), (2, r["twos"], r["c2"])):
                t0, p0 = time.perf_counter(), time.process_time()
                fn(th)
                cpu.append(time.process_time() - p0)
                wall.append(time.perf_counter() - t0)
    res = []
    for r in rec:
        one, two = float(np.median(r["ones"])), float(np.median(r["twos"]))
        res.append(dict(one=one, two=two, ones=r["ones"], twos=r["twos"], c1=r["c1"], c2=r["c2"],
                        ratio=float(np.median(np.array(r["ones"]) / np.array(r["twos"]))),
                        pairs=" ".join(f"{x / y:.2f}" for x, y in zip(r["ones"], r["twos"])),
                        cpu=float(np.median(np.array(r["c2"]) / np.array(r["c1"])))))
    return res


class PlainEKF:
    """The seed EKF as a filterpy user writes it (seed variables, DESIGN.md §3)."""

    def __init__(self, settings: EKFSettings, t0_ns: int, substeps: int = 4) -> None:
        p = self.p = settings.params
        self.m = substeps
        self.dt = 1.0 / FS
        self.kf = ExtendedKalmanFilter(dim_x=9, dim_z=1)
        st = initial_state(settings, t0_ns)
        Ti = np.linalg.inv(np.eye(9) - p.b0 * np.outer(np.eye(9)[6], np.eye(9)[4]))
        self.kf.x = (Ti @ st.x)[:, None]
        self.kf.P = Ti @ st.P @ Ti.T
        G = noise_input(p)
        self.kf.Q = G @ np.diag([settings.q2, settings.q4, settings.q6, settings.q8]) @ G.T * self.dt
        self.kf.predict_x = lambda u=0: None  # x is advanced by RK4 below
        self.t = t0_ns * 1e-9
        self.H = np.zeros((1, 9))
        self.H[0, 7] = 1.0

    def step(self, z: float, R: float) -> float:
        kf, p, h = self.kf, self.p, self.dt / self.m
        x = kf.x[:, 0]
        Phi = np.eye(9)
        for j in range(self.m):
            t = self.t + j * h
            Fh = jacobian_seed(t, x, p) * h
            Phi = (np.eye(9) + Fh + Fh @ Fh / 2.0) @ Phi
            k1 = f_seed(t, x, p)
            k2 = f_seed(t + h / 2, x + h / 2 * k1, p)
            k3 = f_seed(t + h / 2, x + h / 2 * k2, p)
            k4 = f_seed(t + h, x + h * k3, p)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.t += self.dt
        kf.x = x[:, None]
        kf.F = Phi
        kf.predict()
        kf.update(np.array([z]), lambda _: self.H, lambda s: s[7:8], R=np.array([[R]]))
        return float(kf.x[5, 0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds for the real-time factor")
    ap.add_argument("--ref-samples", type=int, default=1000, help="samples for the filterpy anchors")
    ap.add_argument("--streams", type=int, default=6, help="independent 20 kHz streams for the two-core run")
    ap.add_argument("--cpu-per-thread", type=float, default=0.5,
                    help="seconds of CPU per thread on 2 threads that set the streams' length")
    ap.add_argument("--max-stream-s", type=int, default=60, help="longest stream of the two-core run, s")
    a = ap.parse_args()
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
    t1, z1, om1 = truth(1.0)
    reps = max(1, int(round(a.seconds)))
    t_ns = np.concatenate([t1 + r * 1_000_000_000 for r in range(reps)])
    rng = np.random.default_rng(0)
    z = np.tile(z1, reps) + SIGMA * rng.standard_normal(t_ns.size)
    R = SIGMA**2
    SeedEKF(FS).process(t_ns[:10], z[:10], R)  # compile / load the caches
    SeedEKF(FS, dense=True).process(t_ns[:10], z[:10], R)
    n = a.ref_samples
    tn, zn = t_ns[:n], z[:n]

    t_fast, c_fast = np.array(median_times(lambda: SeedEKF(FS).process(tn, zn, R))) / n
    SeedEKF(FS, periodic=True).process(t_ns[:10], z[:10], R)
    t_dense, c_dense = np.array(median_times(lambda: SeedEKF(FS, dense=True).process(tn, zn, R))) / n
    t_exact, c_exact = np.array(median_times(lambda: SeedEKFReference(FS).process(tn, zn, R))) / n

    def plain():
        f = PlainEKF(EKFSettings(), int(tn[0]) - int(round(1e9 / FS)))
        return np.array([f.step(float(v), R) for v in zn])

    t_plain, c_plain = np.array(median_times(plain)) / n
    fast = SeedEKF(FS).process(tn, zn, R).omega_x6
    ref = SeedEKFReference(FS).process(tn, zn, R).omega_x6
    pl = plain()
    sel = tn >= 0.05e9
    mse = lambda e: float(np.mean((e[sel] - om1[:n][sel]) ** 2))  # noqa: E731
    print(f"{n} samples, 4 sub-steps/sample, µs per update (median of {RUNS}), wall / CPU time of the thread:")
    print(f"  SeedEKF (numba, block form)       {t_fast * 1e6:8.2f} / {c_fast * 1e6:8.2f}")
    print(f"  SeedEKF dense kernel (reference) {t_dense * 1e6:8.2f} / {c_dense * 1e6:8.2f}   -> block form "
          f"{t_dense / t_fast:.2f}x / {c_dense / c_fast:.2f}x faster")
    print(f"  filterpy, exact RK4 tangent       {t_exact * 1e6:8.1f} / {c_exact * 1e6:8.1f}   -> ratio "
          f"{t_exact / t_fast:5.0f}x / {c_exact / c_fast:5.0f}x  "
          f"(max rel. difference of Ω̂6 {np.max(np.abs(fast - ref)) / np.max(np.abs(ref)):.1e})")
    print(f"  filterpy, plain (I+Fh+(Fh)²/2)    {t_plain * 1e6:8.1f} / {c_plain * 1e6:8.1f}   -> ratio "
          f"{t_plain / t_fast:5.0f}x / {c_plain / c_fast:5.0f}x  "
          f"(MSE after 50 ms: plain {mse(pl):.3e}, SeedEKF {mse(fast):.3e})")

    el, cpu = median_times(lambda: SeedEKF(FS).process(t_ns, z, R))
    sim = t_ns.size / FS
    print(f"real time: {sim:.1f} s of 20 kHz data filtered in {el:.3f} s wall / {cpu:.3f} s CPU on one core "
          f"(median of {RUNS})  ->  {sim / el:.1f}x / {sim / cpu:.1f}x real time")

    # the periodic steady-state gain (engine "numba-periodic"): the same series, the same process
    el_p, cpu_p = median_times(lambda: SeedEKF(FS, periodic=True).process(t_ns, z, R))
    f = SeedEKF(FS, periodic=True)
    out_p = f.process(t_ns, z, R)
    out_e = SeedEKF(FS).process(t_ns, z, R)
    om = np.tile(om1, reps)
    sel_all = (t_ns % 1_000_000_000) >= 0.05e9
    mse_e = float(np.mean((out_e.omega_x6[sel_all] - om[sel_all]) ** 2))
    mse_p = float(np.mean((out_p.omega_x6[sel_all] - om[sel_all]) ** 2))
    c = f.periodic_counts
    print(f"periodic gain (engine numba-periodic): {el_p / t_ns.size * 1e6:.3f} / {cpu_p / t_ns.size * 1e6:.3f} µs "
          f"per update wall / CPU -> {sim / el_p:.1f}x / {sim / cpu_p:.1f}x real time, "
          f"{el / el_p:.2f}x / {cpu / cpu_p:.2f}x the exact kernel, {t_plain / (el_p / t_ns.size):.0f}x / "
          f"{c_plain / (cpu_p / t_ns.size):.0f}x the plain filterpy EKF; "
          f"{c['table_samples'] / t_ns.size:.1%} of the samples on the gain table; "
          f"MSE of x̂6 {mse_p:.4e} against the exact filter's {mse_e:.4e}")

    k = a.streams
    load = lambda: " ".join(f"{v:.2f}" for v in os.getloadavg())  # noqa: E731
    cal = {f: spin_calibration(f) for f in (spin, spin_fma)}
    for engine in ("numba", "numba-periodic"):
        zs = np.stack([z1 * (1 + 0.1 * i) + SIGMA * rng.standard_normal(z1.size) for i in range(k)])
        run_ekf_many(t1[:10], zs[:, :10], R, FS, threads=2, engine=engine)  # compile / load the cache
        # streams long enough for ≥ 0.5 s of CPU per thread on 2 threads
        t_1s = median_time(lambda: run_ekf_many(t1, zs, R, FS, threads=1, engine=engine), runs=1)
        secs = max(1, min(a.max_stream_s, math.ceil(a.cpu_per_thread * 2 / t_1s)))
        tk = np.concatenate([t1 + r * 1_000_000_000 for r in range(secs)])
        zk = np.stack([np.tile(z1, secs) * (1 + 0.1 * i) + SIGMA * rng.standard_normal(tk.size) for i in range(k)])
        t_serial = median_time(lambda: run_ekf_many(tk, zk, R, FS, threads=1, engine=engine), runs=1)
        # the machine's own two-core figures at the same moments: pure arithmetic of the same duration,
        # latency-bound (a chain of square roots) and port-bound (12 multiply-add chains)
        spins = {f: int(c * t_serial / 2) for f, c in cal.items()}
        before = load()
        # the former split runs on 2 threads only: its 1-thread run is the same code as the default's
        sc, old, sl, sf = scaling(lambda th: run_ekf_many(tk, zk, R, FS, threads=th, engine=engine),
                                  lambda th: th == 2 and run_ekf_many(tk, zk, R, FS, threads=2, engine=engine,
                                                                      block=4096),
                                  lambda th: spin_threads(spin, spins[spin], th),
                                  lambda th: spin_threads(spin_fma, spins[spin_fma], th), rounds=PAIRS)
        print(f"{k} independent 20 kHz streams of {secs} s, engine {engine} (medians of {PAIRS} pairs, 1 and 2 "
              f"threads alternating; load average {before} -> {load()}): 1 thread {sc['one']:.3f} s, "
              f"2 threads {sc['two']:.3f} s  ->  scaling {sc['ratio']:.2f}x on 2 cores, the median of the pairs "
              f"({sc['pairs']}; {k * secs / sc['two']:.1f}x real time for the {k} streams together); "
              f"CPU time of the process, 2 threads / 1 thread: {sc['cpu']:.2f}")
        o_pairs = np.array(sc["ones"]) / np.array(old["twos"])  # against the same round's 1-thread run
        print(f"    the former split, pieces of 4096 samples, against the same rounds' 1-thread runs: scaling "
              f"{np.median(o_pairs):.2f}x (pairs {' '.join(f'{v:.2f}' for v in o_pairs)}), CPU 2 threads / "
              f"1 thread {np.median(np.array(old['c2']) / np.array(sc['c1'])):.2f}")
        print(f"    the machine at the same moments, two threads of pure arithmetic of that length: latency-bound "
              f"{sl['ratio']:.2f}x (pairs {sl['pairs']}; CPU 2 / 1: {sl['cpu']:.2f}), port-bound {sf['ratio']:.2f}x "
              f"(pairs {sf['pairs']}; CPU 2 / 1: {sf['cpu']:.2f}); the EKF gets {sc['ratio'] / sl['ratio']:.0%} "
              f"of the latency-bound figure")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if not math.isfinite(t_fast):
        sys.exit(1)


if __name__ == "__main__":
    main()
