"""Reference implementation of the seed EKF on ``filterpy.kalman.ExtendedKalmanFilter``.

Slow and written to be read: dense numpy matrices, the model and the Jacobian
exactly as DESIGN.md §3 lists them in the seed's variables x1..x9, and the change
of variables u = x7 - b0·x5 applied as matrices (f_u = T f(T⁻¹y), F_u = T F T⁻¹,
G_u = T G). The propagation is the same continuous–discrete scheme as
fusion/ekf.py: x by RK4 in the same sub-steps (``predict_x``), and filterpy's
own ``predict`` with ``F`` = the Jacobian of that RK4 map (tangent recursion,
dense) and ``Q`` = (Δt/2)(F W Fᵀ + W); the measurement update is filterpy's own
``update`` (Joseph form). The tests use
it to check the numba engine (``engine="filterpy"`` in :func:`fusion.ekf.run_ekf`).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from hil.errors import BadInput
from hil.model import GyroParams, rhs

from fusion.ekf_common import (FLAG_GAP, FLAG_NO_UPDATE, EKFOutput, EKFSettings, EKFTiming, check_times,
                               empty_output, initial_state, output_from_rows, transform_matrix)


def f_seed(t: float, x: np.ndarray, p: GyroParams) -> np.ndarray:
    """Drift of the EKF model (DESIGN.md §3, seed §11 revised), seed variables, noise-free.

    The truth model's right-hand side with the unknown rate taken as the state
    x6 (Ω = x6): x6' = x7 - b1 x6 - b0 x5 + b1 x6 = x7 - b0 x5 and x7' = b0 x6.
    """
    return rhs(t, x, p, lambda _t: x[5])


def jacobian_seed(t: float, x: np.ndarray, p: GyroParams) -> np.ndarray:
    """∂f/∂x of the EKF model: the non-zeros listed in DESIGN.md §3 (1-based there)."""
    x2, x4, x6 = x[1], x[3], x[5]
    F = np.zeros((9, 9))
    F[0, 1] = 1.0
    F[1, 0] = -p.a0
    F[1, 1] = -p.a1
    F[1, 3] = -p.A * x6
    F[1, 5] = -p.A * x4
    F[2, 3] = 1.0
    F[3, 1] = p.A * x6
    F[3, 2] = -p.a0
    F[3, 3] = -p.a1
    F[3, 5] = p.A * x2
    F[4, 5] = 1.0
    F[5, 4] = -p.b0
    F[5, 6] = 1.0
    F[6, 5] = p.b0
    F[7, 8] = 1.0
    F[8, 3] = p.c0 * math.sin(p.w0 * t)
    F[8, 7] = -p.c0
    F[8, 8] = -p.c1
    return F


def noise_input(p: GyroParams) -> np.ndarray:
    """G of DESIGN.md §3: columns n2, n4, n6, n8."""
    G = np.zeros((9, 4))
    G[1, 0] = 1.0
    G[3, 1] = 1.0
    G[5, 2] = -p.b1
    G[6, 2] = -p.b0
    G[8, 3] = 1.0
    return G


class _ContinuousDiscreteEKF(ExtendedKalmanFilter):
    """filterpy's EKF; ``predict_x`` integrates x by RK4 sub-steps, and ``F``/``Q`` are set
    before each ``predict`` to the Jacobian of that RK4 map and the trapezoid Q_d."""

    def setup(self, p: GyroParams, q: np.ndarray) -> None:
        self.p = p
        self.T = transform_matrix(p.b0)
        self.Ti = np.linalg.inv(self.T)
        G = self.T @ noise_input(p)
        self.W = G @ np.diag(q) @ G.T

    def _f(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.T @ f_seed(t, self.Ti @ y, self.p)

    def _F(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.T @ jacobian_seed(t, self.Ti @ y, self.p) @ self.Ti

    def rk4_with_jacobian(self, tau0: float, h: float, m: int):
        """RK4 map of x over m sub-steps and its Jacobian (tangent recursion), dense."""
        y = self.x[:, 0].copy()
        M = np.eye(9)
        for j in range(m):
            t0, tm, t1 = tau0 + j * h, tau0 + (j + 0.5) * h, tau0 + (j + 1) * h
            k1, K1 = self._f(t0, y), self._F(t0, y) @ M
            y2, M2 = y + 0.5 * h * k1, M + 0.5 * h * K1
            k2, K2 = self._f(tm, y2), self._F(tm, y2) @ M2
            y3, M3 = y + 0.5 * h * k2, M + 0.5 * h * K2
            k3, K3 = self._f(tm, y3), self._F(tm, y3) @ M3
            y4, M4 = y + h * k3, M + h * K3
            k4, K4 = self._f(t1, y4), self._F(t1, y4) @ M4
            y = y + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            M = M + h / 6.0 * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
        return y, M

    def propagate(self, tau0: float, seg: float, m: int) -> None:
        y, M = self.rk4_with_jacobian(tau0, seg / m, m)
        self._x_next = y
        self.F = M
        self.Q = 0.5 * seg * (M @ self.W @ M.T + self.W)
        self.predict()  # filterpy: predict_x(), then P = F P Fᵀ + Q

    def predict_x(self, u=0):
        self.x = self._x_next[:, None]


class SeedEKFReference(EKFTiming):
    """Same interface and results as :class:`fusion.ekf.SeedEKF`, built on filterpy (slow)."""

    engine = "filterpy"

    def __init__(self, sample_rate: float, settings: EKFSettings | None = None, *, t0_ns: int | None = None,
                 store_states: bool = False, **overrides) -> None:
        self.init_timing(sample_rate, settings, overrides)
        settings = self.settings
        self.store_states = store_states
        self.kf = _ContinuousDiscreteEKF(dim_x=9, dim_z=1)
        self.kf.setup(settings.params, np.array([settings.q2, settings.q4, settings.q6, settings.q8]))
        self.t_ns: int | None = None
        if t0_ns is not None:
            self._init(t0_ns)
        self.counts = dict(updates=0, skipped_bad=0, gaps=0, lost_in_gaps=0)

    def _init(self, t0_ns: int) -> None:
        st = initial_state(self.settings, t0_ns)
        self.kf.x = st.x[:, None].copy()
        self.kf.P = st.P.copy()
        self.t_ns = int(t0_ns)

    def process(self, t_ns: np.ndarray, z: np.ndarray, R) -> EKFOutput:
        t_ns = np.asarray(t_ns, dtype=np.int64)
        z = np.asarray(z, dtype=np.float64)
        n = t_ns.shape[0]
        if z.shape != (n,):
            raise BadInput(f"EKF: expected z of shape ({n},), got {z.shape}")
        R = np.broadcast_to(np.asarray(R, np.float64), (n,))
        if n == 0:
            return empty_output(self.store_states)
        if self.t_ns is None:
            self._init(int(t_ns[0]) - int(round(self.period_ns)))
        check_times(t_ns, self.t_ns)
        kf, b0, S = self.kf, self.settings.params.b0, self.S
        H = np.zeros((1, 9))
        H[0, 7] = 1.0
        out = np.empty((n, 6))
        states = np.empty((n if self.store_states else 0, 9))
        for k in range(n):
            flag = 0
            dt_ns = int(t_ns[k]) - self.t_ns
            if dt_ns > self.settings.gap_factor * self.period_ns:
                flag |= FLAG_GAP
                self.counts["gaps"] += 1
                self.counts["lost_in_gaps"] += int(round(dt_ns / self.period_ns)) - 1
            nseg = int(round(dt_ns / self.period_ns)) if flag & FLAG_GAP else 1
            seg = dt_ns * 1e-9 / nseg
            m = max(1, int(round(dt_ns / nseg / self.h_nom_ns)))
            for g in range(nseg):
                kf.propagate((self.t_ns - int(self.settings.carrier_t0_ns)) * 1e-9 + g * seg, seg, m)
            self.t_ns = int(t_ns[k])
            nis = math.nan
            if math.isfinite(z[k]) and 0.0 < R[k] < math.inf:
                kf.update(np.array([z[k]]), lambda x: H, lambda x: x[7:8], R=np.array([[R[k]]]))
                nis = float(kf.y[0, 0] ** 2 / kf.S[0, 0])
                self.counts["updates"] += 1
            else:
                flag |= FLAG_NO_UPDATE
                self.counts["skipped_bad"] += 1
            x, P = kf.x[:, 0], kf.P
            out[k] = (x[7] / S, P[7, 7] / S**2, x[5], P[5, 5], nis, flag)
            if self.store_states:
                states[k] = x
                states[k, 6] = x[6] + b0 * x[4]
        return output_from_rows(t_ns, out, states if self.store_states else None)
