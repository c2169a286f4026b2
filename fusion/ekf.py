"""The seed's extended Kalman filter (seed §11–§12, as corrected in DESIGN.md §3).

A 9-state continuous–discrete EKF on the averaged demodulator output z:

    x1 = θx, x2 = θ̇x   drive axis
    x3 = θy, x4 = θ̇y   sense axis
    x5 = θz, x6 = θ̇z   platform; the filter's rate model is x6 = Ω + n6
    x7 = b0·∫Ω          platform spring reference
    x8 = z,  x9 = ż     AM demodulator

Filter model (DESIGN.md §3, "EKF model (seed §11 revised)"):

    x1' = x2
    x2' = -a0 x1 - a1 x2 - A x4 x6 + T0 sin(w0 t)      + n2
    x3' = x4
    x4' = -a0 x3 - a1 x4 + A x2 x6                      + n4
    x5' = x6
    x6' = x7 - b0 x5                                    - b1 n6
    x7' = b0 x6                                         - b0 n6
    x8' = x9
    x9' = -c0 x8 - c1 x9 + c0 x4 sin(w0 t)              + n8
    z   = x8 + v,   E[v²] = R = σ²/N

n2, n4, n6, n8 are white with power spectral densities q2, q4, q6, q8
(Q = diag(q2, q4, q6, q8)), entering through G (DESIGN.md §3): row 2 [1,0,0,0],
row 4 [0,1,0,0], row 6 [0,0,-b1,0], row 7 [0,0,-b0,0], row 9 [0,0,0,1].

Change of variables (exact). x5 and x7 both grow as ∫Ω and x6' needs their
difference, which loses digits on long runs with a non-zero mean rate. As in
hil/model.py the filter carries ``u = x7 - b0·x5`` in row 7 instead of x7:
with T = I - b0·e7·e5ᵀ (u = T x), the model becomes

    x6' = u                          - b1 n6
    u'  = x7' - b0 x5' = 0           - b0 n6

so F_u = T F T⁻¹ has the non-zeros of DESIGN.md §3 with (6,5) = -b0 and
(7,6) = b0 cancelled and (6,7) = 1 kept, and G_u = T G = G (row 5 of G is zero).
P is carried as P_u = T P Tᵀ. Everything else (rows 1–4, 8, 9) is unchanged.
States are reported in the seed's variables (x7 = u + b0 x5, P = T⁻¹ P_u T⁻ᵀ).
In these coordinates x5 feeds no other state: it is unobservable and its
variance grows without bound, harmlessly (it is decoupled from the estimate).

Discretisation (continuous–discrete). Between samples the state follows
``x' = f(t, x)``, integrated by classic RK4 in ``m`` equal sub-steps,
``m = round(Δt / h_nom)`` with ``h_nom`` the nominal sub-step (default 4 per
sample at 20 kHz = 80 kHz, the truth model's internal rate: ≈27 sub-steps per
3 kHz carrier period). The covariance is propagated with the exact Jacobian of
that RK4 map, Φ (the RK4 tangent recursion, F of DESIGN.md §3 evaluated at every
RK4 stage state and stage time, so the sub-steps resolve the carrier too):

    P⁻ = Φ P Φᵀ + Q_d,   Q_d = (Δt/2)(Φ W Φᵀ + W),   W = G Q Gᵀ   (trapezoid rule)

A congruence plus a positive semi-definite term: P stays symmetric positive
definite by construction (RK4 applied to the Riccati ODE itself does not: with
the near-deterministic sense states it drifts indefinite within a few samples).
The measurement update is the Joseph form
``P⁺ = (I - K hᵀ) P (I - K hᵀ)ᵀ + K R Kᵀ``, computed on the upper triangle and
mirrored (P stays exactly symmetric).

The hot loop uses the sparsity of F: rows 1, 3, 5, 6, 8 of F·M are rows of M,
row 7 is zero, and only rows 2, 4, 9 take arithmetic (11 non-zeros); W has
rank 4 (columns of Φ times the noise gains). P⁻ is symmetric: only its upper
triangle is computed (fusion/ekf_kernel.py).

Bad input, handled in the kernel and counted (never a silent NaN):
- a NaN measurement or a non-positive R: no update, the state is propagated to
  the sample time and the estimate there is the prediction (flag NO_UPDATE);
- a timestamp gap (Δt > ``gap_factor`` × the nominal period): the filter
  propagates across the gap in nominal sub-steps, updates at the sample after
  it (flag GAP); the samples lost inside it are counted as skipped updates;
- timestamps that do not increase: BadInput (raised before filtering).

Rate estimates: ``Ω̂ = x̂8 / S`` (the seed's output; it carries the demodulator's
lag) and ``Ω̂ = x̂6`` (the platform rate state; no lag).
"""

from __future__ import annotations

import numpy as np

from hil.errors import BadInput

from fusion.ekf_common import (DEFAULT_SUBSTEP_RATE, FLAG_GAP, FLAG_NO_UPDATE, EKFOutput, EKFSettings, EKFState,
                               EKFTiming, carrier_cycle, check_times, empty_output, from_u, initial_state, log_counts,
                               output_from_rows, q6_for_rate_psd, transform_matrix)

__all__ = ["DEFAULT_SUBSTEP_RATE", "ENGINES", "FLAG_GAP", "FLAG_NO_UPDATE", "EKFOutput", "EKFSettings", "EKFState",
           "SeedEKF", "check_times", "from_u", "initial_state", "make_ekf", "q6_for_rate_psd", "run_ekf",
           "run_ekf_many", "transform_matrix", "MANY_BLOCK", "many_block"]


class SeedEKF(EKFTiming):
    """The seed EKF as a streaming filter: ``process`` any number of blocks in turn.

    Filtering blocks one after the other gives the same bits as one call on
    their concatenation (the state, including the time of the state, is carried).

    Parameters
    ----------
    sample_rate: nominal measurement rate, Hz (sets the gap threshold and the sub-step).
    settings:    EKFSettings (or keyword overrides).
    t0_ns:       time of the initial state; default: one nominal period before
                 the first sample seen.
    """

    engine = "numba"

    def __init__(self, sample_rate: float, settings: EKFSettings | None = None, *, t0_ns: int | None = None,
                 store_states: bool = False, check_spd: bool = False, dense: bool = False, periodic: bool = False,
                 **overrides) -> None:
        self.init_timing(sample_rate, settings, overrides)
        settings = self.settings
        #: dense=True runs the dense kernel (the slow exact reference of the fast one)
        self.dense = bool(dense)
        #: periodic=True runs the periodic-gain kernel (engine "numba-periodic", docs/fusion.md)
        self.periodic = bool(periodic) and not self.dense
        if self.periodic:
            L = carrier_cycle(self.sample_rate, settings.params)
            self.cycle = L
            n = max(L, 1)
            self._tables = (np.zeros((n, 9)), np.zeros((n, 9, 9)), np.zeros((n, 9, 9)), np.zeros(n))
            self._mode = np.zeros(8, np.int64)
            self._mode_R = np.full(1, np.nan)
        self.store_states = store_states
        self.check_spd = check_spd
        self.state: EKFState | None = None if t0_ns is None else initial_state(settings, t0_ns)
        self.bad_spd = 0
        self.coef = settings.coef()

    def start(self, t_first: int) -> None:
        """Start at the drive's steady state one nominal period before ``t_first`` (unless started)."""
        if self.state is None:
            self.state = initial_state(self.settings, int(t_first) - int(round(self.period_ns)))

    def kernel_args(self) -> tuple:
        """The kernels' arguments after the per-filter ones (fusion/ekf_kernel.py)."""
        return (self.coef, self.h_nom_ns, self.period_ns, float(self.settings.gap_factor),
                int(self.settings.carrier_t0_ns), 1.0 / self.S)

    def process(self, t_ns: np.ndarray, z: np.ndarray, R: np.ndarray | float) -> EKFOutput:
        """Filter measurements z[n] (averaged demodulator output) with variances R (scalar or [n])."""
        t_ns = np.ascontiguousarray(t_ns, dtype=np.int64)
        z = np.ascontiguousarray(z, dtype=np.float64)
        n = t_ns.shape[0]
        if z.shape != (n,):
            raise BadInput(f"EKF: expected z of shape ({n},), got {z.shape}")
        R = np.ascontiguousarray(np.broadcast_to(np.asarray(R, np.float64), (n,)))
        if n == 0:
            return empty_output(self.store_states)
        out = np.empty((n, 6))
        states = np.empty((n if self.store_states else 0, 9))
        self.filter_rows(t_ns, z, R, out, states)
        return output_from_rows(t_ns, out, states if self.store_states else None)

    def filter_rows(self, t_ns: np.ndarray, z: np.ndarray, R: np.ndarray, out: np.ndarray,
                    states: np.ndarray) -> None:
        """The kernel step of :meth:`process` on contiguous int64 t_ns[n], float64 z[n], R[n] (n ≥ 1):
        fills out[n, 6] with the rows of ``output_from_rows`` (x̂8/S, P88/S², x̂6, P66, NIS, flag)
        and, if ``store_states``, states[n, 9] (else states is float64[0, 9])."""
        from fusion import ekf_kernel

        self.start(int(t_ns[0]))
        st = self.state
        check_times(t_ns, st.t_ns)
        tstate = np.array([st.t_ns], np.int64)
        before = st.counts.copy()
        if self.periodic:
            s = self.settings
            bad = ekf_kernel.ekf_run_periodic(t_ns, z, R, st.x, st.P, tstate, st.counts, *self.kernel_args(), out,
                                              states, self.store_states, self.check_spd, self.cycle,
                                              float(s.periodic_tol), float(s.periodic_nis_max),
                                              int(s.periodic_refresh), *self._tables, self._mode, self._mode_R)
        else:
            kernel = ekf_kernel.ekf_run_dense if self.dense else ekf_kernel.ekf_run
            bad = kernel(t_ns, z, R, st.x, st.P, tstate, st.counts, *self.kernel_args(), out, states,
                         self.store_states, self.check_spd)
        st.t_ns = int(tstate[0])
        self.bad_spd += int(bad)
        log_counts("EKF", before, st.counts)

    @property
    def counts(self) -> dict[str, int]:
        c = self.state.counts if self.state is not None else np.zeros(4, np.int64)
        return dict(updates=int(c[0]), skipped_bad=int(c[1]), gaps=int(c[2]), lost_in_gaps=int(c[3]))

    @property
    def periodic_counts(self) -> dict[str, int]:
        """Periodic-gain engine: samples updated with the table's gain, times the table locked,
        unlocks by a large NIS, and whether it is locked now (all 0 for the other engines)."""
        ps = self._mode if self.periodic else np.zeros(8, np.int64)
        return dict(table_samples=int(ps[4]), locks=int(ps[6]), nis_unlocks=int(ps[5]), locked=int(ps[2]))


#: The EKF engines by name: "numba" (the fast kernel), "numba-dense" (the dense
#: kernel, its exact reference), "numba-periodic" (the fast kernel with the periodic
#: steady-state gain once converged, docs/fusion.md), "filterpy" (fusion/ekf_filterpy.py, slow).
ENGINES = ("numba", "numba-dense", "numba-periodic", "filterpy")


def make_ekf(sample_rate: float, settings: EKFSettings | None = None, *, engine: str = "numba",
             t0_ns: int | None = None, store_states: bool = False, **overrides):
    """A streaming seed EKF of the named engine (:data:`ENGINES`); all have ``process`` and ``counts``."""
    if engine in ("numba", "numba-dense", "numba-periodic"):
        return SeedEKF(sample_rate, settings, t0_ns=t0_ns, store_states=store_states,
                       dense=engine == "numba-dense", periodic=engine == "numba-periodic", **overrides)
    if engine == "filterpy":
        from fusion.ekf_filterpy import SeedEKFReference

        return SeedEKFReference(sample_rate, settings, t0_ns=t0_ns, store_states=store_states, **overrides)
    raise BadInput(f"EKF engine {engine!r}: expected {', '.join(repr(e) for e in ENGINES[:-1])} "
                   f"or {ENGINES[-1]!r}")


def run_ekf(t_ns: np.ndarray, z: np.ndarray, R: np.ndarray | float, sample_rate: float,
            settings: EKFSettings | None = None, *, engine: str = "numba", t0_ns: int | None = None,
            store_states: bool = False, **overrides) -> EKFOutput:
    """Filter a whole series with the seed EKF.

    ``engine``: "numba" (the fast kernel), "numba-dense" (the dense kernel, its
    exact reference), "numba-periodic" (periodic steady-state gain once converged)
    or "filterpy" (the filterpy reference, slow).
    """
    f = make_ekf(sample_rate, settings, engine=engine, t0_ns=t0_ns, store_states=store_states, **overrides)
    return f.process(t_ns, z, R)


#: Pieces of run_ekf_many: by default each series is cut into the fewest equal pieces that share out
#: evenly over the threads (:func:`many_block`). Pieces cost more than their call: 4096-sample pieces
#: with Python between them took 10 % (exact engine) and 22 % (periodic engine) more CPU time per
#: sample than whole series on one thread, the cost rising with the piece (0.12 ms for 64 samples,
#: 0.44 ms for 4096, exact engine), and 12–25 % more with two threads (docs/fusion.md, "Two cores").
MANY_BLOCK = None


def many_block(n_filters: int, n: int, threads: int) -> int:
    """Samples per piece of :func:`run_ekf_many`'s default split of F series of n samples over
    ``threads`` threads: threads / gcd(F, threads) equal pieces per series, so every thread gets
    the same number of pieces of the same length (6 series on 2 threads: whole series; 3 series:
    halves)."""
    import math

    pieces = max(1, int(threads)) // math.gcd(max(1, int(n_filters)), max(1, int(threads)))
    return max(1, -(-int(n) // pieces))


def _writable_rows(a: np.ndarray, nf: int, n: int) -> list[np.ndarray]:
    """nf contiguous, writable float64/int64 rows of a [n] or [nf, n] array, without copying a
    contiguous writable input; a row shared by every series is one array (the kernels only read it)."""
    if a.ndim == 1:
        row = a if a.flags.c_contiguous and a.flags.writeable else np.array(a)
        return [row] * nf
    a = a if a.flags.c_contiguous and a.flags.writeable else np.array(a, order="C")
    return [a[k] for k in range(nf)]


def run_ekf_many(t_ns: np.ndarray, z: np.ndarray, R: np.ndarray | float, sample_rate: float,
                 settings: EKFSettings | None = None, *, threads: int | None = None, engine: str = "numba",
                 block: int | None = MANY_BLOCK, **overrides) -> list[EKFOutput]:
    """Filter F independent series at once, spread over ``threads`` cores.

    t_ns: int64[n] shared by every series, or [F, n]; z: float64[F, n]; R: scalar,
    [F] or [F, n]. Each series gets its own filter of ``engine`` (a numba engine
    of :data:`ENGINES`) started as :func:`run_ekf` starts one (the drive's steady
    state one period before its first sample); the results are the same bits as F
    calls of :func:`run_ekf`.

    The kernels release the GIL and work on copies of the filter state made by
    their own thread (fusion/ekf_kernel.py, ``own_state``). With ``threads`` > 1
    (default: the number of cores) that many OS threads share one queue of work:
    a thread takes a filter, runs its next piece (one kernel call) and puts it back,
    so a thread slowed by other jobs on the machine takes fewer pieces (a filter's
    pieces run in order, never two at once). ``block``: samples per piece; by
    default :func:`many_block` (the fewest equal pieces that share out evenly). A
    thread that finishes a filter also builds its output. One thread runs each
    series in one call.
    """
    import os
    import queue
    import threading

    z = np.atleast_2d(np.asarray(z, np.float64))
    nf, n = z.shape
    z = z if z.flags.c_contiguous and z.flags.writeable else np.array(z, order="C")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if t_ns.shape not in ((n,), (nf, n)):
        raise BadInput(f"EKF: expected t_ns of shape ({n},) or ({nf}, {n}), got {t_ns.shape}")
    R = np.asarray(R, np.float64)
    R = np.broadcast_to(R[:, None] if R.ndim == 1 else R, (nf, n))  # a view: checks the shape
    if engine not in ENGINES[:3]:
        raise BadInput(f"run_ekf_many: engine {engine!r}: expected one of {', '.join(map(repr, ENGINES[:3]))}")
    if block is not None and int(block) < 1:
        raise BadInput(f"run_ekf_many: block: expected a whole number of samples ≥ 1, got {block!r}")
    filters = [make_ekf(sample_rate, settings, engine=engine, **overrides) for _ in range(nf)]
    if n == 0:
        return [empty_output(False) for _ in range(nf)]
    t_rows = _writable_rows(t_ns, nf, n)
    for f, t in zip(filters, t_rows):  # bad timestamps are refused before any thread starts
        f.start(int(t[0]))
        check_times(t, f.state.t_ns)
    # R's rows: the caller's [F, n] rows, or one array per distinct value, filled by the thread
    # that starts the filter (a stride-0 row of the broadcast is not a kernel argument)
    r_full = R.strides[1] != 0
    R_rows: list[np.ndarray | None] = _writable_rows(np.asarray(R), nf, n) if r_full else [None] * nf
    rows = [np.empty((0, 6))] * nf
    results: list[EKFOutput | None] = [None] * nf
    no_states = np.empty((0, 9))
    nt = max(1, min(int(threads) if threads else (os.cpu_count() or 1), nf))

    def piece(k: int, a: int, b: int) -> None:
        """Filter k's samples a:b; its output at its last sample."""
        if a == 0:
            rows[k] = np.empty((n, 6))
            if R_rows[k] is None:
                R_rows[k] = np.full(n, R[k, 0])
        filters[k].filter_rows(t_rows[k][a:b], z[k, a:b], R_rows[k][a:b], rows[k][a:b], no_states)
        if b == n:
            results[k] = output_from_rows(t_rows[k].copy(), rows[k], None)  # its own t_ns, not the caller's
            rows[k] = R_rows[k] = None

    if nt == 1:
        for k in range(nf):
            piece(k, 0, n)
    else:
        step = int(block) if block is not None else many_block(nf, n, nt)
        work: queue.SimpleQueue = queue.SimpleQueue()
        for k in range(nf):
            work.put((k, 0))
        left = [nf]  # filters not yet at their end
        lock = threading.Lock()
        errors: list[BaseException] = []

        def worker() -> None:
            while True:
                item = work.get()
                if item is None:
                    return
                k, a = item
                b = min(a + step, n)
                try:
                    piece(k, a, b)
                except BaseException as e:  # noqa: BLE001 - re-raised in the calling thread
                    errors.append(e)
                    b = n
                if b < n:
                    work.put((k, b))
                    continue
                with lock:
                    left[0] -= 1
                    if left[0] == 0:
                        for _ in range(nt):
                            work.put(None)

        pool = [threading.Thread(target=worker, name=f"ekf-{i}", daemon=True) for i in range(nt)]
        for th in pool:
            th.start()
        for th in pool:
            th.join()
        if errors:
            raise errors[0]
    return results
