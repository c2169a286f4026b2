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
``P⁺ = (I - K hᵀ) P (I - K hᵀ)ᵀ + K R Kᵀ``, then P is symmetrised.

The hot loop uses the sparsity of F: rows 1, 3, 5, 6, 8 of F·M are rows of M,
row 7 is zero, and only rows 2, 4, 9 take arithmetic (11 non-zeros); W has
rank 4 (columns of Φ times the noise gains).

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

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from hil.errors import BadInput
from hil.model import GyroParams, drive_steady_state, param_matrix, scale_factor

log = logging.getLogger("fusion.ekf")

#: Flag bits of a filtered row (also used by the other filters).
FLAG_NO_UPDATE = 1  # no measurement update at this row (NaN sample or bad R)
FLAG_GAP = 2  # a timestamp gap was bridged just before this row

#: Order of the coefficient vector handed to the kernel.
_COEF = ("a0", "a1", "b1", "b0", "c1", "c0", "A", "w0", "T0", "q2", "q4", "q6", "q8")

#: Default nominal sub-step rate of the propagation, Hz (= hil.model's internal rate).
DEFAULT_SUBSTEP_RATE = 80_000.0


def q6_for_rate_psd(q_omega: float, params: GyroParams = GyroParams()) -> float:
    """q6 that gives the filter's Ω model a second-derivative PSD of ``q_omega``.

    In the filter model x6 ≈ ∫u and u' = -b0 n6, so Ω̈ is white with PSD b0²·q6:
    an integrated random walk. ``q_omega`` is in (rad/s³)²/Hz.
    """
    return q_omega / params.b0**2


@dataclass(frozen=True)
class EKFSettings:
    """Tuning of the seed EKF (PSDs of the process noises, continuous time).

    q2, q4:   PSD of n2, n4 (model error of drive and sense accelerations), (rad/s²)²/Hz
    q_omega:  PSD of Ω̈ in the filter's rate model (sets q6 = q_omega / b0²),
              (rad/s³)²/Hz; the main bandwidth knob (see docs/fusion.md)
    q8:       PSD of n8 (demodulator model error)
    p0:       initial standard deviations of x1..x9 (seed variables; the x7 entry
              is taken as the standard deviation of u = x7 - b0 x5)
    substep_rate: nominal sub-step rate, Hz
    gap_factor:   Δt above gap_factor × nominal period is a gap
    carrier_t0_ns: time at which the drive phase w0·t is zero (the truth model's t = 0)
    params:   the model coefficients (seed §11)
    """

    q2: float = 1e-2
    q4: float = 1e-8
    q_omega: float = 500.0
    q8: float = 1e-6
    p0: tuple[float, ...] = (1e-6, 1e-2, 1e-6, 1e-3, 1e-3, 0.05, 10.0, 1e-3, 0.1)
    substep_rate: float = DEFAULT_SUBSTEP_RATE
    gap_factor: float = 1.5
    carrier_t0_ns: int = 0
    params: GyroParams = GyroParams()

    @property
    def q6(self) -> float:
        return q6_for_rate_psd(self.q_omega, self.params)

    def coef(self) -> np.ndarray:
        p = self.params
        vals = dict(a0=p.a0, a1=p.a1, b1=p.b1, b0=p.b0, c1=p.c1, c0=p.c0, A=p.A, w0=p.w0, T0=p.T0,
                    q2=self.q2, q4=self.q4, q6=self.q6, q8=self.q8)
        return np.array([vals[k] for k in _COEF], dtype=np.float64)

    def replace(self, **kw) -> "EKFSettings":
        names = {f.name for f in dataclasses.fields(self)}
        for k in kw:
            if k not in names:
                raise BadInput(f"unknown EKF setting {k!r} (known: {', '.join(sorted(names))})")
        return dataclasses.replace(self, **kw)

    def check(self) -> None:
        for k in ("q2", "q4", "q_omega", "q8"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise BadInput(f"EKF setting {k}: expected a finite PSD ≥ 0, got {v!r}")
        if len(self.p0) != 9 or not all(math.isfinite(v) and v > 0 for v in self.p0):
            raise BadInput(f"EKF setting p0: expected 9 positive standard deviations, got {self.p0!r}")
        if not (self.gap_factor > 1.0):
            raise BadInput(f"EKF setting gap_factor: expected > 1, got {self.gap_factor!r}")
        if not (self.substep_rate > 0 and math.isfinite(self.substep_rate)):
            raise BadInput(f"EKF setting substep_rate: expected a positive rate, got {self.substep_rate!r}")


def to_u(x: np.ndarray, b0: float) -> np.ndarray:
    """Seed variables -> filter variables (row 7: u = x7 - b0 x5)."""
    y = np.array(x, dtype=np.float64, copy=True)
    y[6] = x[6] - b0 * x[4]
    return y


def from_u(y: np.ndarray, b0: float) -> np.ndarray:
    """Filter variables -> seed variables (x7 = u + b0 x5); works on [..., 9] rows too."""
    x = np.array(y, dtype=np.float64, copy=True)
    x[..., 6] = y[..., 6] + b0 * y[..., 4]
    return x


def transform_matrix(b0: float) -> np.ndarray:
    """T with u-variables = T · seed variables."""
    T = np.eye(9)
    T[6, 4] = -b0
    return T


@dataclass
class EKFState:
    """Everything the filter carries from one call to the next (filter variables).

    x:      float64[9] state estimate, row 7 is u = x7 - b0 x5
    P:      float64[9, 9] covariance of x (in the same variables)
    t_ns:   time of the state, ns
    counts: int64[4]: updates, NaN/bad-R skips, gaps, samples lost in gaps
    """

    x: np.ndarray
    P: np.ndarray
    t_ns: int
    counts: np.ndarray = field(default_factory=lambda: np.zeros(4, np.int64))

    def copy(self) -> "EKFState":
        return EKFState(self.x.copy(), self.P.copy(), int(self.t_ns), self.counts.copy())

    def seed_states(self, b0: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) in the seed's variables x1..x9."""
        Ti = np.linalg.inv(transform_matrix(b0))
        return from_u(self.x, b0), Ti @ self.P @ Ti.T


def initial_state(settings: EKFSettings, t_ns: int) -> EKFState:
    """Drive at its Ω = 0 periodic steady state at ``t_ns`` (seed §9), the rest at zero."""
    p = settings.params
    t = (int(t_ns) - int(settings.carrier_t0_ns)) * 1e-9
    x = drive_steady_state(param_matrix(p, 1), t)[:, 0]
    P = np.diag(np.asarray(settings.p0, dtype=np.float64) ** 2)
    return EKFState(np.ascontiguousarray(x), np.ascontiguousarray(P), int(t_ns))


@dataclass(frozen=True)
class EKFOutput:
    """Per-sample outputs of the seed EKF.

    omega_x8, var_x8: x̂8/S and P88/S² (the seed's rate estimate)
    omega_x6, var_x6: x̂6 and P66
    nis:    innovation² / innovation variance (NaN where no update)
    flags:  uint8 FLAG_* bits
    states: float64[n, 9] posterior states in seed variables (if requested)
    """

    t_ns: np.ndarray
    omega_x8: np.ndarray
    var_x8: np.ndarray
    omega_x6: np.ndarray
    var_x6: np.ndarray
    nis: np.ndarray
    flags: np.ndarray
    states: np.ndarray | None = None


def check_times(t_ns: np.ndarray, t_state_ns: int, where: str = "EKF") -> None:
    """Timestamps must increase strictly, also across calls."""
    if t_ns.size == 0:
        return
    if int(t_ns[0]) <= int(t_state_ns) or (t_ns.size > 1 and np.any(np.diff(t_ns) <= 0)):
        bad = 0 if int(t_ns[0]) <= int(t_state_ns) else int(np.flatnonzero(np.diff(t_ns) <= 0)[0]) + 1
        raise BadInput(f"{where}: timestamps must increase; sample {bad} has t_ns={int(t_ns[bad])} "
                       f"after {int(t_state_ns) if bad == 0 else int(t_ns[bad - 1])}")


# ---------------------------------------------------------------------------
# numba kernel (compiled on first use; `import fusion` stays light)


@functools.cache
def _kernel():
    import numba

    @numba.njit(cache=True, inline="always")
    def fx(x, s, cf, dx):
        """dx = f(t, x) in the u-variables (DESIGN.md §3, noise-free)."""
        a0 = cf[0]
        a1 = cf[1]
        c1 = cf[4]
        c0 = cf[5]
        A = cf[6]
        T0 = cf[8]
        dx[0] = x[1]
        dx[1] = -a0 * x[0] - a1 * x[1] - A * x[3] * x[5] + T0 * s
        dx[2] = x[3]
        dx[3] = -a0 * x[2] - a1 * x[3] + A * x[1] * x[5]
        dx[4] = x[5]
        dx[5] = x[6]  # x6' = x7 - b0 x5 = u
        dx[6] = 0.0  # u' = x7' - b0 x5' = 0 (noise only)
        dx[7] = x[8]
        dx[8] = -c0 * x[7] - c1 * x[8] + c0 * x[3] * s

    @numba.njit(cache=True, inline="always")
    def fm(x, s, cf, M, out):
        """out = F(t, x) · M with the sparse Jacobian (DESIGN.md §3, u-variables)."""
        a0 = cf[0]
        a1 = cf[1]
        c1 = cf[4]
        c0 = cf[5]
        A = cf[6]
        f24 = -A * x[5]
        f26 = -A * x[3]
        f42 = A * x[5]
        f46 = A * x[1]
        f94 = c0 * s
        for j in range(9):
            out[0, j] = M[1, j]
            out[1, j] = -a0 * M[0, j] - a1 * M[1, j] + f24 * M[3, j] + f26 * M[5, j]
            out[2, j] = M[3, j]
            out[3, j] = f42 * M[1, j] - a0 * M[2, j] - a1 * M[3, j] + f46 * M[5, j]
            out[4, j] = M[5, j]
            out[5, j] = M[6, j]
            out[6, j] = 0.0
            out[7, j] = M[8, j]
            out[8, j] = f94 * M[3, j] - c0 * M[7, j] - c1 * M[8, j]

    @numba.njit(cache=True, inline="always")
    def spd(P, L):
        """True if P is positive definite (Cholesky succeeds)."""
        n = P.shape[0]
        for j in range(n):
            d = P[j, j]
            for k in range(j):
                d -= L[j, k] * L[j, k]
            if not d > 0.0:
                return False
            d = math.sqrt(d)
            L[j, j] = d
            for i in range(j + 1, n):
                v = P[i, j]
                for k in range(j):
                    v -= L[i, k] * L[j, k]
                L[i, j] = v / d
        return True

    # Module globals, not closure cells: numba keys a cached kernel on the pickled
    # closure, and a dispatcher pickles with a fresh uuid per process, so a closure
    # over these helpers would be compiled again by every process.
    global _ekf_fx, _ekf_fm, _ekf_spd
    _ekf_fx, _ekf_fm, _ekf_spd = fx, fm, spd

    @numba.njit(cache=True)
    def ekf_run(t_ns, z, R, x, P, tstate, counts, cf, h_nom_ns, period_ns, gap_factor, carrier_t0_ns,
                inv_S, out, states_out, store_states, check_spd):
        """Filter one block of samples; x, P, tstate[0], counts carry the state in place.

        out[k] = (x̂8/S, P88/S², x̂6, P66, NIS, flag); returns the number of
        non-SPD covariances seen (only when check_spd).
        """
        w0 = cf[7]
        b1 = cf[2]
        b0 = cf[3]
        q2 = cf[9]
        q4 = cf[10]
        q6 = cf[11]
        q8 = cf[12]
        n = t_ns.shape[0]
        xs = np.empty(9)
        xa = np.empty(9)
        dx = np.empty(9)
        M = np.empty((9, 9))
        Ms = np.empty((9, 9))
        Ma = np.empty((9, 9))
        Km = np.empty((9, 9))
        Ps = np.empty((9, 9))
        Pa = np.empty((9, 9))
        L = np.zeros((9, 9))
        p = np.empty(9)
        K = np.empty(9)
        g6 = np.empty(9)
        bad_spd = 0
        for k in range(n):
            flag = 0
            dt_ns = t_ns[k] - tstate[0]
            nseg = 1
            if dt_ns > gap_factor * period_ns:
                flag |= 2
                nseg = int(round(dt_ns / period_ns))
                counts[2] += 1
                counts[3] += nseg - 1
            seg = dt_ns * 1e-9 / nseg
            m = int(round(dt_ns / nseg / h_nom_ns))
            if m < 1:
                m = 1
            h = seg / m
            hh = 0.5 * h
            h6 = h / 6.0
            for g in range(nseg):
                tau0 = (tstate[0] - carrier_t0_ns) * 1e-9 + g * seg
                # M: Jacobian of the RK4 map over this segment (tangent recursion)
                for i in range(9):
                    for jj in range(9):
                        M[i, jj] = 0.0
                    M[i, i] = 1.0
                s0 = math.sin(w0 * tau0)
                for j in range(m):
                    sm = math.sin(w0 * (tau0 + (j + 0.5) * h))
                    s1 = math.sin(w0 * (tau0 + (j + 1) * h))
                    # stage 1
                    _ekf_fx(x, s0, cf, dx)
                    _ekf_fm(x, s0, cf, M, Km)
                    for i in range(9):
                        xa[i] = dx[i]
                        xs[i] = x[i] + hh * dx[i]
                        for jj in range(9):
                            Ma[i, jj] = Km[i, jj]
                            Ms[i, jj] = M[i, jj] + hh * Km[i, jj]
                    # stage 2
                    _ekf_fx(xs, sm, cf, dx)
                    _ekf_fm(xs, sm, cf, Ms, Km)
                    for i in range(9):
                        xa[i] += 2.0 * dx[i]
                        xs[i] = x[i] + hh * dx[i]
                        for jj in range(9):
                            Ma[i, jj] += 2.0 * Km[i, jj]
                            Ms[i, jj] = M[i, jj] + hh * Km[i, jj]
                    # stage 3
                    _ekf_fx(xs, sm, cf, dx)
                    _ekf_fm(xs, sm, cf, Ms, Km)
                    for i in range(9):
                        xa[i] += 2.0 * dx[i]
                        xs[i] = x[i] + h * dx[i]
                        for jj in range(9):
                            Ma[i, jj] += 2.0 * Km[i, jj]
                            Ms[i, jj] = M[i, jj] + h * Km[i, jj]
                    # stage 4
                    _ekf_fx(xs, s1, cf, dx)
                    _ekf_fm(xs, s1, cf, Ms, Km)
                    for i in range(9):
                        x[i] += h6 * (xa[i] + dx[i])
                        for jj in range(9):
                            M[i, jj] += h6 * (Ma[i, jj] + Km[i, jj])
                    s0 = s1
                # P <- M P Mᵀ + (seg/2)(M W Mᵀ + W), W = G Q Gᵀ
                for i in range(9):
                    for jj in range(9):
                        v = 0.0
                        for l in range(9):
                            v += M[i, l] * P[l, jj]
                        Ps[i, jj] = v
                for i in range(9):
                    g6[i] = -(b1 * M[i, 5] + b0 * M[i, 6])
                hs = 0.5 * seg
                for i in range(9):
                    for jj in range(i, 9):
                        v = 0.0
                        for l in range(9):
                            v += Ps[i, l] * M[jj, l]
                        w = q2 * M[i, 1] * M[jj, 1] + q4 * M[i, 3] * M[jj, 3] + q6 * g6[i] * g6[jj] \
                            + q8 * M[i, 8] * M[jj, 8]
                        v += hs * w
                        P[i, jj] = v
                        P[jj, i] = v
                P[1, 1] += hs * q2
                P[3, 3] += hs * q4
                P[5, 5] += hs * b1 * b1 * q6
                P[5, 6] += hs * b1 * b0 * q6
                P[6, 5] += hs * b1 * b0 * q6
                P[6, 6] += hs * b0 * b0 * q6
                P[8, 8] += hs * q8
            tstate[0] = t_ns[k]
            # measurement update, z = x8 + v (Joseph form)
            zk = z[k]
            Rk = R[k]
            nis = np.nan
            if zk == zk and Rk > 0.0 and Rk < np.inf:
                for i in range(9):
                    p[i] = P[i, 7]
                Sv = p[7] + Rk
                innov = zk - x[7]
                nis = innov * innov / Sv
                for i in range(9):
                    K[i] = p[i] / Sv
                    x[i] += K[i] * innov
                # A = (I - K hᵀ) P  (into Ps), B = A (I - K hᵀ)ᵀ + K R Kᵀ (into Pa)
                for i in range(9):
                    for jj in range(9):
                        Ps[i, jj] = P[i, jj] - K[i] * P[7, jj]
                for i in range(9):
                    for jj in range(9):
                        Pa[i, jj] = Ps[i, jj] - Ps[i, 7] * K[jj] + K[i] * Rk * K[jj]
                for i in range(9):
                    for jj in range(i, 9):
                        v = 0.5 * (Pa[i, jj] + Pa[jj, i])
                        P[i, jj] = v
                        P[jj, i] = v
                counts[0] += 1
            else:
                flag |= 1
                counts[1] += 1
            if check_spd:
                if not _ekf_spd(P, L):
                    bad_spd += 1
            out[k, 0] = x[7] * inv_S
            out[k, 1] = P[7, 7] * inv_S * inv_S
            out[k, 2] = x[5]
            out[k, 3] = P[5, 5]
            out[k, 4] = nis
            out[k, 5] = flag
            if store_states:
                for i in range(9):
                    states_out[k, i] = x[i]
                states_out[k, 6] = x[6] + b0 * x[4]
        return bad_spd

    return ekf_run


class _Timing:
    """Settings, sub-step and scale factor shared by both EKF engines."""

    def _setup(self, sample_rate: float, settings: EKFSettings | None, overrides: dict) -> None:
        if not (sample_rate and sample_rate > 0 and math.isfinite(sample_rate)):
            raise BadInput(f"EKF: sample rate must be a positive number of Hz, got {sample_rate!r}")
        settings = (settings or EKFSettings()).replace(**overrides) if overrides else (settings or EKFSettings())
        settings.check()
        self.settings = settings
        self.sample_rate = float(sample_rate)
        self.period_ns = 1e9 / self.sample_rate
        self.nsub = max(1, math.ceil(settings.substep_rate / self.sample_rate - 1e-9))
        self.h_nom_ns = self.period_ns / self.nsub
        self.S = scale_factor(settings.params, self.sample_rate)


class SeedEKF(_Timing):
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
                 store_states: bool = False, check_spd: bool = False, **overrides) -> None:
        self._setup(sample_rate, settings, overrides)
        settings = self.settings
        self.store_states = store_states
        self.check_spd = check_spd
        self.state: EKFState | None = None if t0_ns is None else initial_state(settings, t0_ns)
        self.bad_spd = 0
        self._coef = settings.coef()

    def _start(self, t_first: int) -> None:
        if self.state is None:
            self.state = initial_state(self.settings, int(t_first) - int(round(self.period_ns)))

    def process(self, t_ns: np.ndarray, z: np.ndarray, R: np.ndarray | float) -> EKFOutput:
        """Filter measurements z[n] (averaged demodulator output) with variances R (scalar or [n])."""
        t_ns = np.ascontiguousarray(t_ns, dtype=np.int64)
        z = np.ascontiguousarray(z, dtype=np.float64)
        n = t_ns.shape[0]
        if z.shape != (n,):
            raise BadInput(f"EKF: expected z of shape ({n},), got {z.shape}")
        R = np.ascontiguousarray(np.broadcast_to(np.asarray(R, np.float64), (n,)))
        if n and self.state is None:
            self._start(int(t_ns[0]))
        if n == 0:
            return _empty_output(self.store_states)
        st = self.state
        check_times(t_ns, st.t_ns)
        out = np.empty((n, 6))
        states = np.empty((n if self.store_states else 0, 9))
        tstate = np.array([st.t_ns], np.int64)
        before = st.counts.copy()
        bad = _kernel()(t_ns, z, R, st.x, st.P, tstate, st.counts, self._coef, self.h_nom_ns, self.period_ns,
                        float(self.settings.gap_factor), int(self.settings.carrier_t0_ns), 1.0 / self.S,
                        out, states, self.store_states, self.check_spd)
        st.t_ns = int(tstate[0])
        self.bad_spd += int(bad)
        _log_counts("EKF", before, st.counts)
        return EKFOutput(t_ns, out[:, 0].copy(), out[:, 1].copy(), out[:, 2].copy(), out[:, 3].copy(),
                         out[:, 4].copy(), out[:, 5].astype(np.uint8),
                         states if self.store_states else None)

    @property
    def counts(self) -> dict[str, int]:
        c = self.state.counts if self.state is not None else np.zeros(4, np.int64)
        return dict(updates=int(c[0]), skipped_bad=int(c[1]), gaps=int(c[2]), lost_in_gaps=int(c[3]))


def _empty_output(store_states: bool) -> EKFOutput:
    e = np.empty(0)
    return EKFOutput(np.empty(0, np.int64), e, e, e, e, e, np.empty(0, np.uint8),
                     np.empty((0, 9)) if store_states else None)


def _log_counts(name: str, before: np.ndarray, after: np.ndarray) -> None:
    d = after - before
    if d[1]:
        log.warning("%s: %d sample(s) NaN or with bad variance: update skipped, state propagated", name, int(d[1]))
    if d[2]:
        log.warning("%s: %d timestamp gap(s) (%d sample(s) lost): propagated across without updates",
                    name, int(d[2]), int(d[3]))


def run_ekf(t_ns: np.ndarray, z: np.ndarray, R: np.ndarray | float, sample_rate: float,
            settings: EKFSettings | None = None, *, engine: str = "numba", t0_ns: int | None = None,
            store_states: bool = False, **overrides) -> EKFOutput:
    """Filter a whole series with the seed EKF; ``engine`` "numba" (fast) or "filterpy" (reference)."""
    if engine == "numba":
        f = SeedEKF(sample_rate, settings, t0_ns=t0_ns, store_states=store_states, **overrides)
    elif engine == "filterpy":
        from fusion.ekf_filterpy import SeedEKFReference

        f = SeedEKFReference(sample_rate, settings, t0_ns=t0_ns, store_states=store_states, **overrides)
    else:
        raise BadInput(f"EKF engine {engine!r}: expected 'numba' or 'filterpy'")
    return f.process(t_ns, z, R)
