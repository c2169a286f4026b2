"""numba kernel of the rate-domain Kalman filter (fusion/ratekf.py has the model and the API).

Imported on first use by fusion.ratekf. One row is three inline steps:
``gap_segments`` (fusion/ekf_kernel.py: one prediction, or round(Δt/period)
across a gap, with its flag and counts), ``predict`` (x, P by Φ and Q_d) and
``update_channel`` per measured column (the scalar update in symmetric form).
"""

from __future__ import annotations

import numba
import numpy as np

from fusion.ekf_common import FLAG_NO_UPDATE
from fusion.ekf_kernel import gap_segments


@numba.njit(cache=True, inline="always")
def matmul_into(A, B, out, rows, cols, inner):
    """out[:rows, :cols] = A[:rows, :inner] · B[:inner, :cols] (sums in index order)."""
    for i in range(rows):
        for j in range(cols):
            v = 0.0
            for l in range(inner):
                v += A[i, l] * B[l, j]
            out[i, j] = v


@numba.njit(cache=True, inline="always")
def predict(x, P, Phi, Qd, qb, tmp, xd):
    """One step of the nominal period: x_d <- Φ x_d, [P_dd P_db] <- Φ [P_dd P_db],
    P_dd <- (Φ P_dd) Φᵀ + Q_d (symmetrised), P_bd = P_dbᵀ; the biases' variances grow by qb."""
    d = Phi.shape[0]
    nx = x.shape[0]
    for i in range(d):
        v = 0.0
        for j in range(d):
            v += Phi[i, j] * x[j]
        xd[i] = v
    for i in range(d):
        x[i] = xd[i]
    matmul_into(Phi, P, tmp, d, nx, d)
    for i in range(d):
        for j in range(nx):
            P[i, j] = tmp[i, j]
    matmul_into(P, Phi.T, tmp, d, d, d)
    for i in range(d):
        for j in range(i, d):
            v = 0.5 * (tmp[i, j] + tmp[j, i]) + Qd[i, j]
            P[i, j] = v
            P[j, i] = v
        for j in range(d, nx):
            P[j, i] = P[i, j]
    for j in range(d, nx):
        P[j, j] += qb


@numba.njit(cache=True, inline="always")
def update_channel(x, P, obs, b, yk, rk, pv):
    """Scalar update with y = x[obs] (+ x[b] when b ≥ 0) + v, E[v²] = rk, P - p pᵀ/s kept
    exactly symmetric; returns the normalised innovation squared."""
    nx = x.shape[0]
    hx = x[obs]
    for i in range(nx):
        pv[i] = P[i, obs]
    if b >= 0:
        hx += x[b]
        for i in range(nx):
            pv[i] += P[i, b]
    s = pv[obs] + rk
    if b >= 0:
        s += pv[b]
    innov = yk - hx
    for i in range(nx):
        x[i] += pv[i] / s * innov
    for i in range(nx):
        for j in range(i, nx):
            v = P[i, j] - pv[i] * pv[j] / s
            P[i, j] = v
            P[j, i] = v
    return innov * innov / s


@numba.njit(cache=True)
def ratekf_run(t_ns, y, R, Phi, Qd, bias_idx, qb, obs, om, x, P, tstate, counts, period_ns, gap_factor, out):
    """Linear KF: dynamic block [0, d) with Φ, Q_d; bias states [d, nx) random walks.

    y[n, m], R[n, m]: measurements and variances; column j measures state
    ``obs`` plus bias state bias_idx[j] (-1: none). out[k] = (Ω̂, var, NIS sum, flag).
    """
    n, mcols = y.shape
    d = Phi.shape[0]
    nx = x.shape[0]
    tmp = np.empty((d, nx))
    xd = np.empty(d)
    pv = np.empty(nx)
    for k in range(n):
        steps, flag = gap_segments(t_ns[k] - tstate[0], period_ns, gap_factor, counts)
        for _ in range(steps):
            predict(x, P, Phi, Qd, qb, tmp, xd)
        tstate[0] = t_ns[k]
        nis = 0.0
        used = 0
        for c in range(mcols):
            yk = y[k, c]
            rk = R[k, c]
            if yk == yk and rk > 0.0 and rk < np.inf:
                nis += update_channel(x, P, obs, bias_idx[c], yk, rk, pv)
                used += 1
        if used == 0:
            flag |= FLAG_NO_UPDATE
            counts[1] += 1
            nis = np.nan
        else:
            counts[0] += used
        out[k, 0] = x[om]
        out[k, 1] = P[om, om]
        out[k, 2] = nis
        out[k, 3] = flag
