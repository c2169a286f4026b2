"""The truth model of a vibratory MEMS gyro (seed §9–§11, corrected in DESIGN.md §3).

Each axis of each emulated gyro is one *channel*: an instance of the nine-state
model, integrated for many channels at once by one numba kernel.

    x1 = θx, x2 = θ̇x   drive axis
    x3 = θy, x4 = θ̇y   sense axis
    x5 = θz, x6 = θ̇z   platform (input axis)
    x7 = b0·∫Ω          platform spring reference
    x8 = z,  x9 = ż     AM demodulator (corner ω0/10)

    x1' = x2
    x2' = -a0 x1 - a1 x2 - A x4 x6 + T0 sin(w0 t)
    x3' = x4
    x4' = -a0 x3 - a1 x4 + A x2 x6
    x5' = x6
    x6' = x7 - b1 x6 - b0 x5 + b1 Ω(t)
    x7' = b0 Ω(t)
    x8' = x9
    x9' = -c0 x8 - c1 x9 + c0 x4 sin(w0 t)
    output z = x8

For a constant Ω the output settles to ``z = S·Ω``; the scale factor S is
measured from the model itself (:func:`scale_factor`), never typed in, and the
rate estimate is ``Ω̂ = z/S`` (the seed's "Ω = (K/2)·z" has K inverted).

Numerics: classic RK4 at a fixed internal step, an integer number of steps per
output sample. The kernel integrates ``u = x7 − b0·x5`` in place of x7, an exact
change of variables (``u' = b0 (Ω − x6)``, ``x6' = u − b1 x6 + b1 Ω``): x5 and x7
both grow as ∫Ω and their difference would otherwise lose digits on long runs
with a non-zero mean rate. ``x7 = u + b0·x5`` is restored wherever states are
returned.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from hil.errors import BadInput
from hil.stimulus import Constant

#: Names of the nine states, in order (seed §11).
STATE_NAMES = ("x1", "x2", "x3", "x4", "x5", "x6", "x7", "x8", "x9")

#: Default internal step rate: about 80 kHz, ≈27 steps per 3 kHz carrier
#: period; the scale factor converges to ~6e-6 there (tests/test_model.py).
DEFAULT_INTERNAL_RATE = 80_000.0


@dataclass(frozen=True)
class GyroParams:
    """Coefficients of seed §11 ("the design coefficients for the gyroscope")."""

    a1: float = 1.8621e4  # drive/sense damping, 1/s
    a0: float = 3.4483e8  # drive/sense stiffness, 1/s²
    b1: float = 9.3750e1  # platform damping, 1/s
    b0: float = 3.3750e8  # platform stiffness, 1/s²
    c1: float = 1200.0 * math.pi  # demodulator damping (ζ = 1 at 300 Hz)
    c0: float = (600.0 * math.pi) ** 2  # demodulator stiffness
    A: float = 4.5172  # Coriolis coupling
    w0: float = 2.0 * math.pi * 3000.0  # drive frequency, rad/s
    T0: float = 1.5e8  # drive torque amplitude

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **overrides: float) -> "GyroParams":
        """A copy with some coefficients changed; unknown names are BadInput."""
        known = self.names()
        for key, value in overrides.items():
            if key not in known:
                raise BadInput(f"unknown model parameter {key!r} (known: {', '.join(known)})")
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise BadInput(f"model parameter {key!r}: expected a finite number, got {value!r}")
        return dataclasses.replace(self, **{k: float(v) for k, v in overrides.items()})

    def as_array(self) -> np.ndarray:
        """The coefficients as float64[9] in :meth:`names` order."""
        return np.array([getattr(self, n) for n in self.names()], dtype=np.float64)

    def pairs(self) -> dict[str, tuple[float, float]]:
        """Natural frequency (Hz) and damping ratio of the three second-order pairs.

        a: drive and sense (s² + a1 s + a0), b: platform (s² + b1 s + b0),
        c: AM demodulator (s² + c1 s + c0).
        """
        out = {}
        for name, c1, c0 in (("a", self.a1, self.a0), ("b", self.b1, self.b0), ("c", self.c1, self.c0)):
            wn = math.sqrt(c0)
            out[name] = (wn / (2.0 * math.pi), c1 / (2.0 * wn))
        return out


# Column order of the per-channel coefficient matrix used by the kernel.
_P = {name: i for i, name in enumerate(GyroParams.names())}


def param_matrix(params: GyroParams | list[GyroParams], channels: int | None = None) -> np.ndarray:
    """Per-channel coefficients as float64[9, C] (rows in GyroParams order)."""
    if isinstance(params, GyroParams):
        if channels is None:
            raise ValueError("param_matrix: channels is required with a single GyroParams")
        return np.repeat(params.as_array()[:, None], channels, axis=1)
    return np.ascontiguousarray(np.stack([p.as_array() for p in params], axis=1))


def _lazy_numba():
    import numba

    return numba


@functools.cache
def _kernels():
    """(vectorised kernel, scalar kernel): the same RK4 step, two loop orders.

    The vectorised one loops time outside and channels inside, which LLVM turns
    into SIMD across channels; for a handful of channels its per-step set-up
    dominates and the scalar one (channels outside, state in registers) wins.
    """
    numba = _lazy_numba()

    # Contraction to FMA and reassociation speed the channel loop ~1.5×; NaN and
    # infinity semantics are kept (no 'nnan'/'ninf').
    fm = {"contract", "reassoc", "arcp", "nsz"}

    @numba.njit(cache=True, fastmath=fm, inline="always")
    def f(x1, x2, x3, x4, x6, u, x8, x9, s, om, a1, a0, b1, b0, c1, c0, A, T0):
        # DESIGN.md §3 right-hand side, with u = x7 - b0 x5 (u' = b0 (Ω - x6)).
        return (x2, -a0 * x1 - a1 * x2 - A * x4 * x6 + T0 * s, x4, -a0 * x3 - a1 * x4 + A * x2 * x6,
                x6, u - b1 * x6 + b1 * om, b0 * (om - x6), x9, -c0 * x8 - c1 * x9 + c0 * x4 * s)

    @numba.njit(cache=True, fastmath=fm, inline="always")
    def step(x1, x2, x3, x4, x5, x6, u, x8, x9, s0, sm, s1, o0, om, o1, h, a1, a0, b1, b0, c1, c0, A, T0):
        """One classic RK4 step of size h (Ω and sin(w0 t) at t, t + h/2, t + h)."""
        hh = 0.5 * h
        k1, k2, k3, k4, k5, k6, k7, k8, k9 = _rk4_f(x1, x2, x3, x4, x6, u, x8, x9, s0, o0,
                                               a1, a0, b1, b0, c1, c0, A, T0)
        l1, l2, l3, l4, l5, l6, l7, l8, l9 = _rk4_f(x1 + hh * k1, x2 + hh * k2, x3 + hh * k3, x4 + hh * k4,
                                               x6 + hh * k6, u + hh * k7, x8 + hh * k8, x9 + hh * k9,
                                               sm, om, a1, a0, b1, b0, c1, c0, A, T0)
        m1, m2, m3, m4, m5, m6, m7, m8, m9 = _rk4_f(x1 + hh * l1, x2 + hh * l2, x3 + hh * l3, x4 + hh * l4,
                                               x6 + hh * l6, u + hh * l7, x8 + hh * l8, x9 + hh * l9,
                                               sm, om, a1, a0, b1, b0, c1, c0, A, T0)
        n1, n2, n3, n4, n5, n6, n7, n8, n9 = _rk4_f(x1 + h * m1, x2 + h * m2, x3 + h * m3, x4 + h * m4,
                                               x6 + h * m6, u + h * m7, x8 + h * m8, x9 + h * m9,
                                               s1, o1, a1, a0, b1, b0, c1, c0, A, T0)
        h6 = h / 6.0
        return (x1 + h6 * (k1 + 2.0 * (l1 + m1) + n1), x2 + h6 * (k2 + 2.0 * (l2 + m2) + n2),
                x3 + h6 * (k3 + 2.0 * (l3 + m3) + n3), x4 + h6 * (k4 + 2.0 * (l4 + m4) + n4),
                x5 + h6 * (k5 + 2.0 * (l5 + m5) + n5), x6 + h6 * (k6 + 2.0 * (l6 + m6) + n6),
                u + h6 * (k7 + 2.0 * (l7 + m7) + n7), x8 + h6 * (k8 + 2.0 * (l8 + m8) + n8),
                x9 + h6 * (k9 + 2.0 * (l9 + m9) + n9))

    @numba.njit(cache=True, fastmath=fm, inline="always")
    def store(x_out, k, x, c, b0):
        for r in range(9):
            x_out[k, r, c] = x[r, c]
        x_out[k, 6, c] = x[6, c] + b0 * x[4, c]

    # The helpers are module globals, not closure cells: numba keys a cached
    # kernel on the pickled closure, and a dispatcher pickles with a fresh uuid
    # per process, so a closure over them would never load from the cache.
    global _rk4_f, _rk4_step, _rk4_store
    _rk4_f, _rk4_step, _rk4_store = f, step, store

    @numba.njit(cache=True, fastmath=fm)
    def rk4_vector(x, P, sin_row, omega_row, h, nsub, n_out, z_out, x_out, store_states):
        """Advance C channels that share w0 and Ω(t) by ``n_out * nsub`` RK4 steps of size h.

        x         float64[9, C] state (with u = x7 - b0 x5 in row 6), updated in place
        P         float64[9, C] coefficients (GyroParams order)
        sin_row   float64[2*n_out*nsub + 1] sin(w0 t) at every half step
        omega_row float64[2*n_out*nsub + 1] Ω(t) at every half step
        z_out     float64[n_out, C] output z after each nsub steps
        x_out     float64[n_out, 9, C] states after each output step (if store_states)
        """
        C = x.shape[1]
        for k in range(n_out):
            for j in range(nsub):
                i = 2 * (k * nsub + j)
                s0, sm, s1 = sin_row[i], sin_row[i + 1], sin_row[i + 2]
                o0, om, o1 = omega_row[i], omega_row[i + 1], omega_row[i + 2]
                for c in range(C):
                    y = _rk4_step(x[0, c], x[1, c], x[2, c], x[3, c], x[4, c], x[5, c], x[6, c], x[7, c], x[8, c],
                             s0, sm, s1, o0, om, o1, h,
                             P[0, c], P[1, c], P[2, c], P[3, c], P[4, c], P[5, c], P[6, c], P[8, c])
                    x[0, c], x[1, c], x[2, c], x[3, c], x[4, c] = y[0], y[1], y[2], y[3], y[4]
                    x[5, c], x[6, c], x[7, c], x[8, c] = y[5], y[6], y[7], y[8]
            for c in range(C):
                z_out[k, c] = x[7, c]
            if store_states:
                for c in range(C):
                    _rk4_store(x_out, k, x, c, P[3, c])

    @numba.njit(cache=True, fastmath=fm)
    def rk4_scalar(x, P, sin_row, omega_row, h, nsub, n_out, z_out, x_out, store_states):
        """As rk4_vector, channels outside and time inside (state kept in registers)."""
        C = x.shape[1]
        for c in range(C):
            a1, a0, b1, b0, c1, c0, A, T0 = P[0, c], P[1, c], P[2, c], P[3, c], P[4, c], P[5, c], P[6, c], P[8, c]
            y = (x[0, c], x[1, c], x[2, c], x[3, c], x[4, c], x[5, c], x[6, c], x[7, c], x[8, c])
            for k in range(n_out):
                for j in range(nsub):
                    i = 2 * (k * nsub + j)
                    y = _rk4_step(y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8],
                             sin_row[i], sin_row[i + 1], sin_row[i + 2],
                             omega_row[i], omega_row[i + 1], omega_row[i + 2], h,
                             a1, a0, b1, b0, c1, c0, A, T0)
                z_out[k, c] = y[7]
                if store_states:
                    for r in range(9):
                        x_out[k, r, c] = y[r]
                    x_out[k, 6, c] = y[6] + b0 * y[4]
            for r in range(9):
                x[r, c] = y[r]

    return rk4_vector, rk4_scalar


#: Internal steps per chunk when a resting group's drive is integrated late.
CATCH_UP_STEPS = 1 << 20

#: Below this many channels in a group the scalar loop order is faster.
SCALAR_BELOW = 8


def steps_per_sample(sample_rate: float, internal_rate: float = DEFAULT_INTERNAL_RATE) -> int:
    """Internal RK4 steps per output sample: the smallest integer giving ≥ internal_rate."""
    if not (sample_rate > 0 and math.isfinite(sample_rate)):
        raise BadInput(f"sample rate must be a positive number of Hz, got {sample_rate!r}")
    return max(1, math.ceil(internal_rate / sample_rate - 1e-9))


def drive_steady_state(P: np.ndarray, t: float = 0.0) -> np.ndarray:
    """The Ω = 0 periodic steady state at time t, as float64[9, C] (seed §9).

    With Ω = 0 the platform, sense axis and demodulator rest at zero and the
    drive axis follows the forced response of s² + a1 s + a0 to T0 sin(w0 t):
    x1 = T0·Im(H e^{j w0 t}), x2 = T0·Im(j w0 H e^{j w0 t}), H = 1/(a0 − w0² + j a1 w0).
    """
    a1, a0, w0, T0 = P[_P["a1"]], P[_P["a0"]], P[_P["w0"]], P[_P["T0"]]
    H = 1.0 / (a0 - w0**2 + 1j * a1 * w0)
    e = np.exp(1j * w0 * t)
    x = np.zeros((9, P.shape[1]))
    x[0] = T0 * np.imag(H * e)
    x[1] = T0 * np.imag(1j * w0 * H * e)
    return x


class TruthModel:
    """Many channels of the §3 model, advanced sample by sample on a fixed grid.

    Parameters
    ----------
    params:       one GyroParams for every channel, or a list (manufacturing spread).
    channels:     number of channels (when ``params`` is a single GyroParams).
    sample_rate:  output sample rate, Hz; the internal step is an integer
                  fraction of the sample period (:func:`steps_per_sample`).
    axis:         int[C], which row of the stimulus each channel sees (0 = x, 1 = y, 2 = z).
    internal_rate: minimum internal step rate, Hz.

    Time is counted from an integer step index, so splitting a run into chunks
    of any size gives the same bits as one call.
    """

    def __init__(
        self,
        params: GyroParams | list[GyroParams],
        sample_rate: float,
        *,
        channels: int | None = None,
        axis: np.ndarray | None = None,
        internal_rate: float = DEFAULT_INTERNAL_RATE,
        omega0: np.ndarray | float = 0.0,
    ) -> None:
        P = param_matrix(params, channels)
        C = P.shape[1]
        self.sample_rate = float(sample_rate)
        self.nsub = steps_per_sample(sample_rate, internal_rate)
        self.h = 1.0 / (self.sample_rate * self.nsub)
        axis = np.zeros(C, np.int64) if axis is None else np.asarray(axis, np.int64)
        if axis.shape != (C,):
            raise ValueError("TruthModel: axis must have one entry per channel")
        self.axis = axis
        # Channels sharing a drive frequency and an axis form one group, held
        # as contiguous arrays, so that the kernel's channel loop vectorises.
        w0 = P[_P["w0"]]
        order = np.lexsort((axis, w0))
        key = np.stack([w0[order], axis[order].astype(np.float64)], axis=1)
        starts = np.flatnonzero(np.r_[True, np.any(key[1:] != key[:-1], axis=1)])
        self._groups = []  # (channel indices, w0, axis row, P, x)
        for lo, hi in zip(starts, np.r_[starts[1:], C]):
            idx = order[lo:hi]
            Pg = np.ascontiguousarray(P[:, idx])
            xg = drive_steady_state(Pg)
            # Platform at rest relative to a rate already present at t = 0
            # (x6 = Ω(0), x5 = 0, u = 0): for Ω(0) = 0 this is the Ω = 0 steady state.
            xg[5] = np.broadcast_to(np.asarray(omega0, np.float64), (C,))[idx]
            self._groups.append((idx, float(key[lo, 0]), int(axis[idx[0]]), Pg, xg))
        self.P = P
        self.step = 0  # internal steps done
        self._stale_from = {}  # resting group -> the step its drive was last integrated to

    @property
    def channels(self) -> int:
        return self.P.shape[1]

    @property
    def t(self) -> float:
        """Current model time, s."""
        return self.step * self.h

    def half_step_times(self, n_out: int) -> np.ndarray:
        """Times of every half step of the next ``n_out`` output samples (2·n_out·nsub + 1)."""
        idx = np.arange(2 * n_out * self.nsub + 1, dtype=np.float64) + 2.0 * self.step
        return idx * (0.5 * self.h)

    def advance(self, n_out: int, omega, *, states: bool = False):
        """Integrate ``n_out`` output samples.

        ``omega`` is a callable t[s] -> Ω for axis rows (returning float64[X, T]),
        or an array float64[X, 2·n_out·nsub + 1] at :meth:`half_step_times`.
        Returns z float64[n_out, C] (and states float64[n_out, 9, C] if asked).
        """
        C = self.channels
        z = np.empty((n_out, C))
        xs = np.empty((n_out, 9, C)) if states else None
        resting = [] if states else self._resting_groups(omega)
        for g in resting:
            z[:, self._groups[g][0]] = 0.0
        live = [g for g in range(len(self._groups)) if g not in resting]
        if live:
            self._catch_up(live)
            t = self.half_step_times(n_out)
            rows = self._omega_rows(omega, t)
            for g in live:
                zg, xsg = self._integrate(g, t, rows, n_out, states)
                z[:, self._groups[g][0]] = zg
                if states:
                    xs[:, :, self._groups[g][0]] = xsg
        for g in resting:
            self._stale_from.setdefault(g, self.step)
        self.step += n_out * self.nsub
        return (z, xs) if states else z

    def _integrate(self, g: int, t: np.ndarray, rows: dict, n_out: int, states: bool):
        idx, w0, ax, Pg, xg = self._groups[g]
        vector, scalar = _kernels()
        kernel = scalar if idx.size < SCALAR_BELOW else vector
        zg = np.empty((n_out, idx.size))
        xsg = np.empty((n_out if states else 0, 9, idx.size))
        kernel(xg, Pg, np.sin(w0 * t), rows[ax], self.h, self.nsub, n_out, zg, xsg, states)
        return zg, xsg

    def _resting_groups(self, omega) -> list[int]:
        """Groups whose output is exactly zero whatever the drive does: Ω ≡ 0 on their
        axis for all time (a constant-zero profile of a Stimulus) and platform, sense
        and demodulator states exactly zero. Every term of x3' … x9' is then a product
        with a zero state or Ω (DESIGN.md §3), so RK4 keeps them at exactly 0 and z = 0:
        such groups are not integrated. Only the drive (x1, x2) would move; it is
        integrated later, from where it was left, if anything asks for it."""
        if not hasattr(omega, "axis_profile"):
            return []
        out = []
        for g, (_idx, _w0, ax, _Pg, xg) in enumerate(self._groups):
            prof = omega.axis_profile(ax)
            if isinstance(prof, Constant) and prof.value == 0.0 and not xg[2:].any():
                out.append(g)
        return out

    def _catch_up(self, groups) -> None:
        """Integrate the drive of resting groups over the steps they skipped (Ω = 0),
        in the same chunks-independent way, so their state is what it would have been."""
        for g in groups:
            start = self._stale_from.pop(g, None)
            if start is None:
                continue
            now, self.step = self.step, start
            left = (now - start) // self.nsub
            while left:
                n = min(left, max(1, CATCH_UP_STEPS // self.nsub))
                t = self.half_step_times(n)
                self._integrate(g, t, {self._groups[g][2]: np.zeros_like(t)}, n, False)
                self.step += n * self.nsub
                left -= n
            self.step = now

    def set_states(self, x: np.ndarray) -> None:
        """Set the state float64[9, C] in the seed's variables (x7, not u)."""
        x = np.asarray(x, np.float64)
        if x.shape != (9, self.channels):
            raise ValueError(f"TruthModel.set_states: expected shape (9, {self.channels}), got {x.shape}")
        self._stale_from.clear()  # every state is given: nothing left to catch up
        for idx, _w0, _ax, Pg, xg in self._groups:
            xg[:] = x[:, idx]
            xg[6] = x[6, idx] - Pg[_P["b0"]] * x[4, idx]

    def _omega_rows(self, omega, t: np.ndarray) -> dict:
        """Ω at the half-step times for the axes the channels use: {axis row: float64[T]}.

        A :class:`hil.stimulus.Stimulus` is asked for those axes only; another
        callable or an array gives all rows."""
        need = sorted({ax for _idx, _w0, ax, _P, _x in self._groups})
        if hasattr(omega, "axis_profile"):
            return {ax: np.ascontiguousarray(omega.axis_profile(ax)(t), dtype=np.float64) for ax in need}
        tab = omega(t) if callable(omega) else omega
        tab = np.atleast_2d(np.asarray(tab, dtype=np.float64))
        if tab.shape[1] != t.shape[0] or tab.shape[0] <= need[-1]:
            raise ValueError(f"TruthModel.advance: omega table has shape {tab.shape}, "
                             f"needs [{need[-1] + 1}, {t.shape[0]}]")
        return {ax: np.ascontiguousarray(tab[ax]) for ax in need}

    def states(self) -> np.ndarray:
        """Current state as float64[9, C] in the seed's variables (x7 restored)."""
        self._catch_up(list(self._stale_from))
        x = np.empty((9, self.channels))
        for idx, _w0, _ax, Pg, xg in self._groups:
            x[:, idx] = xg
            x[6, idx] = xg[6] + Pg[_P["b0"]] * xg[4]
        return x


def rhs(t: float, x: np.ndarray, p: GyroParams, omega) -> np.ndarray:
    """The right-hand side f(t, x) of DESIGN.md §3 in the seed's variables (scalar Ω(t)).

    Used as the reference for scipy's integrators and by the EKF tests.
    """
    x1, x2, x3, x4, x5, x6, x7, x8, x9 = x
    s = math.sin(p.w0 * t)
    om = float(omega(t))
    return np.array([
        x2,
        -p.a0 * x1 - p.a1 * x2 - p.A * x4 * x6 + p.T0 * s,
        x4,
        -p.a0 * x3 - p.a1 * x4 + p.A * x2 * x6,
        x6,
        x7 - p.b1 * x6 - p.b0 * x5 + p.b1 * om,
        p.b0 * om,
        x9,
        -p.c0 * x8 - p.c1 * x9 + p.c0 * x4 * s,
    ])


#: Rate used to measure S: small enough that the A²Ω² feedback of the sense
#: axis onto the drive is far below 1e-9 relative.
_S_OMEGA = 1e-3
#: Settling before the averaging window: the demodulator (ζ = 1, 300 Hz) and the
#: sense axis decay below 1e-10 within 15 ms; the platform starts in equilibrium.
_S_SETTLE = 0.015
#: Averaging window, a Hann window over ~120 periods of the 6 kHz ripple.
_S_WINDOW = 0.020


def scale_factor(params: GyroParams = GyroParams(), sample_rate: float = 20_000.0,
                 internal_rate: float = DEFAULT_INTERNAL_RATE) -> float:
    """Scale factor S of the model: z settles to S·Ω for a constant Ω.

    Measured by running the kernel at its internal step with a constant small
    rate from the equilibrium state and taking the Hann-weighted mean of z
    (which removes the 2·w0 demodulation ripple), divided by Ω.
    """
    return _scale_factor_cached(params, float(sample_rate), float(internal_rate))


@functools.lru_cache(maxsize=64)
def _scale_factor_cached(params: GyroParams, sample_rate: float, internal_rate: float) -> float:
    # The internal step of a model at this sample rate; S is measured with that
    # step but on an output grid near 20 kHz, whatever the caller's rate.
    h = 1.0 / (sample_rate * steps_per_sample(sample_rate, internal_rate))
    k = max(1, round(1.0 / (h * 20_000.0)))
    rate = 1.0 / (h * k)
    m = TruthModel(params, rate, channels=1, internal_rate=1.0 / h, omega0=_S_OMEGA)
    assert m.nsub == k
    n_settle = int(round(_S_SETTLE * rate))
    n_win = int(round(_S_WINDOW * rate))
    const = lambda t: np.full((1, t.shape[0]), _S_OMEGA)  # noqa: E731
    m.advance(n_settle, const)
    z = m.advance(n_win, const)[:, 0]
    w = np.hanning(n_win + 2)[1:-1]
    return float(np.dot(w, z) / w.sum() / _S_OMEGA)
