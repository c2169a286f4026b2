"""numba kernels of the seed EKF (fusion/ekf.py has the model, the settings and the API).

Imported on first use by fusion.ekf; every kernel is a module-level function
with ``cache=True`` (closures over other kernels are not cached by numba: their
cache key pickles the closure, which differs from one process to the next).

One sample is three steps, each a small inline function shared by the kernels:
``gap_segments`` (how many nominal segments the interval since the state spans,
gap handling and counts), a propagation per segment (x by RK4, P by the
Jacobian of that RK4 map) and ``measure`` (the Joseph update, or none, with
its flag and counts); ``store_row`` writes the row.

- ``ekf_run_dense``: the propagation as first written: the 9×9 tangent
  recursion of the RK4 map and a dense M P Mᵀ (``propagate_dense``); kept as
  the exact reference of the fast one;
- ``ekf_run``: the same filter with the propagation in block form
  (``propagate_block``, below), the one SeedEKF runs;
- ``ekf_run_periodic``: ``ekf_run`` with the periodic steady-state gain once
  converged (engine "numba-periodic", below).

The three release the GIL (``nogil=True``): fusion.ekf.run_ekf_many filters
independent series on several OS threads side by side.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fusion.ekf_common import FLAG_GAP, FLAG_NO_UPDATE


@numba.njit(cache=True, inline="always")
def jacobian_entries(x, s, cf):
    """(a0, a1, c1, c0, f24, f26, f42, f46, f94): the constant coefficients of F and its five
    state- and time-dependent entries at (x, s = sin(w0 t)) (DESIGN.md §3, 1-based (2,4), …)."""
    A = cf[6]
    c0 = cf[5]
    return cf[0], cf[1], cf[4], c0, -A * x[5], -A * x[3], A * x[5], A * x[1], c0 * s


@numba.njit(cache=True, inline="always")
def fx(x, s, cf, dx):
    """dx = f(t, x) in the u-variables (DESIGN.md §3, noise-free)."""
    a0, a1, c1, c0 = cf[0], cf[1], cf[4], cf[5]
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
def dense_fm(x, s, cf, M, out):
    """out = F(t, x) · M with the sparse Jacobian (DESIGN.md §3, u-variables)."""
    a0, a1, c1, c0, f24, f26, f42, f46, f94 = jacobian_entries(x, s, cf)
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

@numba.njit(cache=True, inline="always")
def joseph_update(x, P, zk, Rk, p, K, a):
    """Update x, P with z = x8 + v, E[v²] = Rk, in Joseph form; returns the NIS.

    P⁺ = (I - K hᵀ) P (I - K hᵀ)ᵀ + K R Kᵀ, its upper triangle computed and
    mirrored (P⁺ exactly symmetric). Row i of (I - K hᵀ) P is P[i, :] - K_i p with p = P hᵀ = P[:, 7] (P symmetric),
    its column 8 is a_i = p_i - K_i p_8, so the Joseph form entry by entry is
    P⁺_ij = (P_ij - K_i p_j) - a_i K_j + K_i R K_j: the same congruence plus a
    positive semi-definite term, written for j ≥ i only (45 entries, not 2 × 81).
    A NaN zk or an Rk outside (0, ∞) leaves x and P as they are and returns NaN.
    """
    if not (zk == zk and Rk > 0.0 and Rk < np.inf):
        return np.nan
    for i in range(9):
        p[i] = P[i, 7]
    Sv = p[7] + Rk
    innov = zk - x[7]
    for i in range(9):
        K[i] = p[i] / Sv
        x[i] += K[i] * innov
    for i in range(9):
        a[i] = p[i] - K[i] * p[7]
    for i in range(9):
        ki = K[i]
        ai = a[i]
        kr = ki * Rk
        for jj in range(i, 9):
            v = P[i, jj] - ki * p[jj] - ai * K[jj] + kr * K[jj]
            P[i, jj] = v
            P[jj, i] = v
    return innov * innov / Sv


@numba.njit(cache=True, inline="always")
def store_row(out, states_out, k, x, P, inv_S, nis, flag, b0, store_states):
    """out[k] = (x̂8/S, P88/S², x̂6, P66, NIS, flag); the states in seed variables if asked."""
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


@numba.njit(cache=True, inline="always")
def gap_segments(dt_ns, period_ns, gap_factor, counts):
    """(nseg, flag) for an interval of dt_ns since the state.

    Up to ``gap_factor`` nominal periods: one segment, no flag. Longer: a gap,
    bridged by round(dt/period) nominal segments (propagated without updates);
    counts[2] counts the gap, counts[3] the samples lost in it.
    """
    if dt_ns > gap_factor * period_ns:
        nseg = int(round(dt_ns / period_ns))
        counts[2] += 1
        counts[3] += nseg - 1
        return nseg, FLAG_GAP
    return 1, 0


@numba.njit(cache=True, inline="always")
def substeps(dt_ns, nseg, h_nom_ns):
    """RK4 sub-steps per segment: the nominal sub-step rounded to a whole number (≥ 1)."""
    m = int(round(dt_ns / nseg / h_nom_ns))
    if m < 1:
        m = 1
    return m


@numba.njit(cache=True, inline="always")
def interval(tk, tstate, period_ns, gap_factor, h_nom_ns, counts):
    """(nseg, flag, seg, m) of the interval from the state's time to the sample at tk:
    segments and gap flag (:func:`gap_segments`), the segment length in s and its sub-steps."""
    dt_ns = tk - tstate[0]
    nseg, flag = gap_segments(dt_ns, period_ns, gap_factor, counts)
    return nseg, flag, dt_ns * 1e-9 / nseg, substeps(dt_ns, nseg, h_nom_ns)


@numba.njit(cache=True, inline="always")
def finish_row(k, t_ns, z, R, x, P, tstate, counts, flag, w9, L, inv_S, b0, out, states_out, store_states,
               check_spd):
    """The state reaches the sample's time; measurement step; row k written. Returns 1 if
    check_spd and P is not positive definite, else 0."""
    tstate[0] = t_ns[k]
    nis, fl = measure(x, P, z[k], R[k], w9, counts)
    store_row(out, states_out, k, x, P, inv_S, nis, flag | fl, b0, store_states)
    if check_spd and not spd(P, L):
        return 1
    return 0


@numba.njit(cache=True, inline="always")
def add_half_w(P, hs, cf):
    """P += hs·W, W = G Q Gᵀ (rows and columns 2, 4, 6, 7, 9; DESIGN.md §3)."""
    b1, b0 = cf[2], cf[3]
    q2, q4, q6, q8 = cf[9], cf[10], cf[11], cf[12]
    P[1, 1] += hs * q2
    P[3, 3] += hs * q4
    P[5, 5] += hs * b1 * b1 * q6
    P[5, 6] += hs * b1 * b0 * q6
    P[6, 5] += hs * b1 * b0 * q6
    P[6, 6] += hs * b0 * b0 * q6
    P[8, 8] += hs * q8


@numba.njit(cache=True, inline="always")
def measure(x, P, zk, Rk, w9, counts):
    """(nis, flag) of the measurement step z = x8 + v: the Joseph update (counts[0]),
    or none for a NaN sample or a bad variance (FLAG_NO_UPDATE, counts[1]); w9: float64[3, 9] scratch."""
    nis = joseph_update(x, P, zk, Rk, w9[0], w9[1], w9[2])
    if nis == nis:
        counts[0] += 1
        return nis, 0
    counts[1] += 1
    return nis, FLAG_NO_UPDATE


@numba.njit(cache=True, inline="always")
def own_state(x, P, tstate, counts):
    """Copies of the carried state made by the calling thread, for the loop to work on.

    The loop writes x, P, the state's time and the counts at every sample. The caller's
    arrays are small and allocated side by side with other filters' (by the thread that
    made the filters); two threads writing neighbours on one cache line would pass that
    line back and forth at every sample. A copy allocated here comes from this thread's
    own heap; :func:`give_back` stores it at the end of the block (same bits).
    """
    return x.copy(), P.copy(), tstate.copy(), counts.copy()


@numba.njit(cache=True, inline="always")
def give_back(x, P, tstate, counts, xo, Po, to, co):
    """Store the thread's copies (:func:`own_state`) into the caller's state arrays."""
    x[:] = xo
    P[:, :] = Po
    tstate[0] = to[0]
    counts[:] = co


@numba.njit(cache=True, inline="always")
def propagate_dense(x, P, tau0, seg, m, cf, w9, W):
    """x, P over one segment of m RK4 sub-steps from the carrier time tau0: the full 9×9
    tangent recursion M of the RK4 map, then P <- M P Mᵀ + (seg/2)(M W Mᵀ + W).

    w9: float64[4, 9] and W: float64[5, 9, 9] scratch.
    """
    w0, b1, b0 = cf[7], cf[2], cf[3]
    q2, q4, q6, q8 = cf[9], cf[10], cf[11], cf[12]
    xs, xa, dx, g6 = w9[0], w9[1], w9[2], w9[3]
    M, Ms, Ma, Km, Ps = W[0], W[1], W[2], W[3], W[4]
    h = seg / m
    hh = 0.5 * h
    h6 = h / 6.0
    for i in range(9):
        for jj in range(9):
            M[i, jj] = 0.0
        M[i, i] = 1.0
    s0 = math.sin(w0 * tau0)
    for j in range(m):
        sm = math.sin(w0 * (tau0 + (j + 0.5) * h))
        s1 = math.sin(w0 * (tau0 + (j + 1) * h))
        # the four stages: at (x, M), then at xs = x + c·k, Ms = M + c·K with c = h/2, h/2, h;
        # xa, Ma accumulate k1 + 2 k2 + 2 k3 (and K likewise)
        for st in range(4):
            ts = s0 if st == 0 else (sm if st < 3 else s1)
            xi = x if st == 0 else xs
            Mi = M if st == 0 else Ms
            fx(xi, ts, cf, dx)
            dense_fm(xi, ts, cf, Mi, Km)
            if st == 3:
                for i in range(9):
                    x[i] += h6 * (xa[i] + dx[i])
                    for jj in range(9):
                        M[i, jj] += h6 * (Ma[i, jj] + Km[i, jj])
                break
            c = h if st == 2 else hh
            for i in range(9):
                if st == 0:
                    xa[i] = dx[i]
                else:
                    xa[i] += 2.0 * dx[i]
                xs[i] = x[i] + c * dx[i]
                for jj in range(9):
                    if st == 0:
                        Ma[i, jj] = Km[i, jj]
                    else:
                        Ma[i, jj] += 2.0 * Km[i, jj]
                    Ms[i, jj] = M[i, jj] + c * Km[i, jj]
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
    add_half_w(P, hs, cf)


@numba.njit(cache=True, nogil=True)
def ekf_run_dense(t_ns, z, R, x, P, tstate, counts, cf, h_nom_ns, period_ns, gap_factor, carrier_t0_ns,
                  inv_S, out, states_out, store_states, check_spd):
    """Filter one block of samples; x, P, tstate[0], counts carry the state in place.

    out[k] = (x̂8/S, P88/S², x̂6, P66, NIS, flag); returns the number of
    non-SPD covariances seen (only when check_spd).
    """
    b0 = cf[3]
    w9 = np.empty((4, 9))
    W = np.empty((5, 9, 9))
    L = np.zeros((9, 9))
    x_in, P_in, tstate_in, counts_in = x, P, tstate, counts
    x, P, tstate, counts = own_state(x_in, P_in, tstate_in, counts_in)
    bad_spd = 0
    for k in range(t_ns.shape[0]):
        nseg, flag, seg, m = interval(t_ns[k], tstate, period_ns, gap_factor, h_nom_ns, counts)
        for g in range(nseg):
            propagate_dense(x, P, (tstate[0] - carrier_t0_ns) * 1e-9 + g * seg, seg, m, cf, w9, W)
        bad_spd += finish_row(k, t_ns, z, R, x, P, tstate, counts, flag, w9, L, inv_S, b0, out, states_out,
                              store_states, check_spd)
    give_back(x_in, P_in, tstate_in, counts_in, x, P, tstate, counts)
    return bad_spd


# ---------------------------------------------------------------------------
# The fast kernel: the same filter with the block structure of M written out.
#
# In the u-variables (module doc) the Jacobian M = Φ of the RK4 map over one
# segment has this pattern (1-based states):
#
#   rows 1–4, 8, 9: columns 1, 2, 3, 4, 6, 7, 8, 9 (rows 1–4: zero in 8, 9)  -> the block B[6, 8]
#   row 5 (x5' = x6):  e5 + seg·e6 + (seg²/2)·e7     (RK4 is exact on this chain)
#   row 6 (x6' = u):   e6 + seg·e7
#   row 7 (u' = 0):    e7
#
# Column 5 of M is e5 (x5 feeds no state), so only B takes the tangent
# recursion; it runs on B's 8 columns at once (vector lanes), fused with the
# four RK4 stages of x (each stage state sets the five state-dependent entries
# of F) and one accumulator: B ← B + h/6·K1 + h/3·K2 + h/3·K3 + h/6·K4.
# The covariance propagation is written
#
#   P⁻ = M (P + (seg/2) W) Mᵀ + (seg/2) W,
#
# algebraically the same as M P Mᵀ + (seg/2)(M W Mᵀ + W): Y = M·P' row by row
# from the non-zeros of M, then only the upper triangle of Y·Mᵀ (P⁻ is
# symmetric; 45 dot products of at most 8 terms). The measurement update is
# the Joseph form on the upper triangle (joseph_update). The carrier
# sin(w0·t) at the 2m + 1 half-sub-step times comes from one sin/cos per segment
# and a rotation by w0·h/2. Nothing is allocated per sample. The results agree
# with the dense kernel above to rounding (tests/test_ekf.py asserts 1e-9).

# B holds the rows x1, x2, x3, x4, x8, x9 of M (0-based 0, 1, 2, 3, 7, 8) over the
# columns x1, x2, x3, x4, x6, u, x8, x9 (0-based 0, 1, 2, 3, 5, 6, 7, 8).
#
# The columns x8, x9 of B do not depend on the state (x8, x9 feed no other state and
# their rows of F are constant): they could be computed once per sub-step length.
# Measured in one process (CPU time, median of 7, load average 8): the recursion on
# the six other columns with the two columns computed apart took 2.48 µs per update
# against 1.81 µs with all eight; eight columns fill two 4-wide vector registers, six
# do not. So all eight run in the lanes.

#: Floating-point flags of the fast kernel: fused multiply-add only (no reassociation,
#: NaN and infinity keep their meaning: the NaN-sample test relies on it).
FMA = {"contract"}
#: Row 6 of M at a stage over the block's columns is E6 + m56·E7.
E6 = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
E7 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0])

@numba.njit(cache=True, inline="always", fastmath=FMA)
def stage(Bi, B, N, O, mode, m56, xs, s, cf, wacc, wout):
    """One RK4 stage of the tangent recursion on the block: K = F(xs, s)·Bi, then
    mode 0: N = B + wacc·K, O = B + wout·K   (Bi is B)
    mode 1: N += wacc·K,    O = B + wout·K
    mode 2: O = N + wacc·K                   (O is B: the sub-step's result)
    """
    a0, a1, c1, c0, f24, f26, f42, f46, f94 = jacobian_entries(xs, s, cf)
    # The six rows are written out, not looped over: the mode branches below repeat
    # one shape on purpose, so that each column's values stay in registers.
    for j in range(8):
        r6 = E6[j] + m56 * E7[j]
        i0 = Bi[0, j]
        i1 = Bi[1, j]
        i2 = Bi[2, j]
        i3 = Bi[3, j]
        i4 = Bi[4, j]
        i5 = Bi[5, j]
        k0 = i1
        k1 = -a0 * i0 - a1 * i1 + f24 * i3 + f26 * r6
        k2 = i3
        k3 = f42 * i1 - a0 * i2 - a1 * i3 + f46 * r6
        k4 = i5
        k5 = f94 * i3 - c0 * i4 - c1 * i5
        if mode == 2:
            O[0, j] = N[0, j] + wacc * k0
            O[1, j] = N[1, j] + wacc * k1
            O[2, j] = N[2, j] + wacc * k2
            O[3, j] = N[3, j] + wacc * k3
            O[4, j] = N[4, j] + wacc * k4
            O[5, j] = N[5, j] + wacc * k5
        else:
            b0_ = B[0, j]
            b1_ = B[1, j]
            b2_ = B[2, j]
            b3_ = B[3, j]
            b4_ = B[4, j]
            b5_ = B[5, j]
            if mode == 0:
                N[0, j] = b0_ + wacc * k0
                N[1, j] = b1_ + wacc * k1
                N[2, j] = b2_ + wacc * k2
                N[3, j] = b3_ + wacc * k3
                N[4, j] = b4_ + wacc * k4
                N[5, j] = b5_ + wacc * k5
            else:
                N[0, j] += wacc * k0
                N[1, j] += wacc * k1
                N[2, j] += wacc * k2
                N[3, j] += wacc * k3
                N[4, j] += wacc * k4
                N[5, j] += wacc * k5
            O[0, j] = b0_ + wout * k0
            O[1, j] = b1_ + wout * k1
            O[2, j] = b2_ + wout * k2
            O[3, j] = b3_ + wout * k3
            O[4, j] = b4_ + wout * k4
            O[5, j] = b5_ + wout * k5

@numba.njit(cache=True, inline="always", fastmath=FMA)
def cov_block(P, B, seg, cf, Y):
    """P <- M (P + hs W) Mᵀ + hs W for the sparse M of one segment (block B plus the rows
    5, 6, 7 above), hs = seg/2: Y = M·P' by rows, then the upper triangle of Y·Mᵀ."""
    hs = 0.5 * seg
    seg2h = 0.5 * seg * seg
    add_half_w(P, hs, cf)
    for col in range(9):
        p0 = P[0, col]
        p1 = P[1, col]
        p2 = P[2, col]
        p3 = P[3, col]
        p4 = P[4, col]
        p5 = P[5, col]
        p6 = P[6, col]
        p7 = P[7, col]
        p8 = P[8, col]
        for r in range(4):
            Y[r, col] = B[r, 0] * p0 + B[r, 1] * p1 + B[r, 2] * p2 + B[r, 3] * p3 + B[r, 4] * p5 + B[r, 5] * p6
        for r in range(4, 6):
            Y[r + 3, col] = (B[r, 0] * p0 + B[r, 1] * p1 + B[r, 2] * p2 + B[r, 3] * p3 + B[r, 4] * p5
                             + B[r, 5] * p6 + B[r, 6] * p7 + B[r, 7] * p8)
        Y[4, col] = p4 + seg * p5 + seg2h * p6
        Y[5, col] = p5 + seg * p6
        Y[6, col] = p6
    for i in range(9):
        y0 = Y[i, 0]
        y1 = Y[i, 1]
        y2 = Y[i, 2]
        y3 = Y[i, 3]
        y4 = Y[i, 4]
        y5 = Y[i, 5]
        y6 = Y[i, 6]
        y7 = Y[i, 7]
        y8 = Y[i, 8]
        for jj in range(i, 4):
            v = B[jj, 0] * y0 + B[jj, 1] * y1 + B[jj, 2] * y2 + B[jj, 3] * y3 + B[jj, 4] * y5 + B[jj, 5] * y6
            P[i, jj] = v
            P[jj, i] = v
        if i <= 4:
            v = y4 + seg * y5 + seg2h * y6
            P[i, 4] = v
            P[4, i] = v
        if i <= 5:
            v = y5 + seg * y6
            P[i, 5] = v
            P[5, i] = v
        if i <= 6:
            P[i, 6] = y6
            P[6, i] = y6
        for jj in range(max(i, 7), 9):
            r = jj - 3
            v = (B[r, 0] * y0 + B[r, 1] * y1 + B[r, 2] * y2 + B[r, 3] * y3 + B[r, 4] * y5 + B[r, 5] * y6
                 + B[r, 6] * y7 + B[r, 7] * y8)
            P[i, jj] = v
            P[jj, i] = v
    add_half_w(P, hs, cf)


@numba.njit(cache=True, inline="always")
def block_scratch():
    """The block kernels' scratch, allocated once per call: w9[3, 9], Bw[4, 6, 8], Y[9, 9], L[9, 9]."""
    return np.empty((3, 9)), np.empty((4, 6, 8)), np.empty((9, 9)), np.zeros((9, 9))


@numba.njit(cache=True, inline="always")
def half_step_rotation(seg, m, w0, hh_last, sd, cd):
    """(sd, cd, hh): sin and cos of w0·h/2 for the sub-step h = seg/m, computed again only when h/2
    differs from hh_last (the last one's, whose sin and cos are sd, cd)."""
    hh = 0.5 * (seg / m)
    if hh != hh_last:
        return math.sin(w0 * hh), math.cos(w0 * hh), hh
    return sd, cd, hh_last


@numba.njit(cache=True, inline="always", fastmath=FMA)
def rotate(sn, cs, sd, cd):
    """(sin, cos) of a carrier phase (sn, cs) advanced by the angle of sin sd, cos cd."""
    return sn * cd + cs * sd, cs * cd - sn * sd


@numba.njit(cache=True, inline="always", fastmath=FMA)
def substep_carrier(sn, cs, sd, cd):
    """(s0, sm, s1, sn, cs): the carrier sin(w0 t) at the start, the middle and the end of a
    sub-step whose start phase has sin sn, cos cs, and (sin, cos) at its end; sd, cd rotate
    the phase by half a sub-step (:func:`rotate`)."""
    s0 = sn
    sn, cs = rotate(sn, cs, sd, cd)
    sm = sn
    sn, cs = rotate(sn, cs, sd, cd)
    return s0, sm, sn, sn, cs


@numba.njit(cache=True, inline="always", fastmath=FMA)
def x_stage(x, xs, xa, dx, first, c):
    """After an RK4 stage's slope dx = f(xs): the accumulator xa (k1, then += 2·k2, += 2·k3)
    and the next stage's state xs = x + c·dx."""
    for i in range(9):
        if first:
            xa[i] = dx[i]
        else:
            xa[i] += 2.0 * dx[i]
        xs[i] = x[i] + c * dx[i]


@numba.njit(cache=True, inline="always", fastmath=FMA)
def x_finish(x, xa, dx, h6):
    """The RK4 sub-step's result: x += h/6·(k1 + 2 k2 + 2 k3 + k4), dx = k4."""
    for i in range(9):
        x[i] += h6 * (xa[i] + dx[i])


@numba.njit(cache=True, inline="always", fastmath=FMA)
def propagate_block(x, P, tau0, seg, m, cf, sd, cd, w9, Bw, Y):
    """x, P over one segment of m RK4 sub-steps from the carrier time tau0, in block form:
    the tangent recursion on B fused with the RK4 stages of x, then
    P <- M (P + hs W) Mᵀ + hs W with hs = seg/2.

    sd, cd: sin and cos of w0·h/2 (the rotation of the carrier by half a sub-step);
    w9: float64[3, 9], Bw: float64[4, 6, 8], Y: float64[9, 9] scratch.
    """
    w0 = cf[7]
    xs, xa, dx = w9[0], w9[1], w9[2]
    B, Sb, Sc, Nb = Bw[0], Bw[1], Bw[2], Bw[3]  # two stage buffers: no call reads and writes the same array
    h = seg / m
    hh = 0.5 * h
    h6 = h / 6.0
    h3 = h / 3.0
    ph = w0 * tau0
    sn = math.sin(ph)
    cs = math.cos(ph)
    # B = identity restricted to the block
    for r in range(6):
        for c in range(8):
            B[r, c] = 0.0
    B[0, 0] = 1.0
    B[1, 1] = 1.0
    B[2, 2] = 1.0
    B[3, 3] = 1.0
    B[4, 6] = 1.0
    B[5, 7] = 1.0
    for j in range(m):
        m56 = j * h
        s0, sm, s1, sn, cs = substep_carrier(sn, cs, sd, cd)
        # stage 1 (at x)
        fx(x, s0, cf, dx)
        stage(B, B, Nb, Sb, 0, m56, x, s0, cf, h6, hh)
        x_stage(x, xs, xa, dx, True, hh)
        # stage 2
        fx(xs, sm, cf, dx)
        stage(Sb, B, Nb, Sc, 1, m56 + hh, xs, sm, cf, h3, hh)
        x_stage(x, xs, xa, dx, False, hh)
        # stage 3
        fx(xs, sm, cf, dx)
        stage(Sc, B, Nb, Sb, 1, m56 + hh, xs, sm, cf, h3, h)
        x_stage(x, xs, xa, dx, False, h)
        # stage 4
        fx(xs, s1, cf, dx)
        stage(Sb, B, Nb, B, 2, m56 + h, xs, s1, cf, h6, 0.0)
        x_finish(x, xa, dx, h6)
    # P <- M (P + hs W) Mᵀ + hs W,  W = G Q Gᵀ
    cov_block(P, B, seg, cf, Y)


@numba.njit(cache=True, nogil=True, fastmath=FMA)
def ekf_run(t_ns, z, R, x, P, tstate, counts, cf, h_nom_ns, period_ns, gap_factor, carrier_t0_ns,
            inv_S, out, states_out, store_states, check_spd):
    """Filter one block of samples; x, P, tstate[0], counts carry the state in place.

    Same arguments and results as the dense kernel: out[k] = (x̂8/S, P88/S²,
    x̂6, P66, NIS, flag); returns the number of non-SPD covariances seen
    (only when check_spd).
    """
    w0 = cf[7]
    b0 = cf[3]
    w9, Bw, Y, L = block_scratch()
    x_in, P_in, tstate_in, counts_in = x, P, tstate, counts
    x, P, tstate, counts = own_state(x_in, P_in, tstate_in, counts_in)
    bad_spd = 0
    hh_last = -1.0
    sd = 0.0
    cd = 1.0
    for k in range(t_ns.shape[0]):
        nseg, flag, seg, m = interval(t_ns[k], tstate, period_ns, gap_factor, h_nom_ns, counts)
        sd, cd, hh_last = half_step_rotation(seg, m, w0, hh_last, sd, cd)
        for g in range(nseg):
            propagate_block(x, P, (tstate[0] - carrier_t0_ns) * 1e-9 + g * seg, seg, m, cf, sd, cd, w9, Bw, Y)
        bad_spd += finish_row(k, t_ns, z, R, x, P, tstate, counts, flag, w9, L, inv_S, b0, out, states_out,
                              store_states, check_spd)
    give_back(x_in, P_in, tstate_in, counts_in, x, P, tstate, counts)
    return bad_spd


# ---------------------------------------------------------------------------
# The periodic-gain kernel (engine "numba-periodic"; docs/fusion.md says when it applies).
#
# On a nominal sample grid whose carrier phase repeats every L samples (L·f0/fs
# an integer: L = 20 at 20 kHz for the 3 kHz drive), the covariance of the
# converged filter repeats with the carrier: P⁻, K and the innovation variance at
# sample k equal those at k - L to the size of the Jacobian's dependence on the
# slowly varying Ω. The kernel runs the full filter (ekf_run's steps) and keeps,
# per phase of the cycle, the gain K, the prior P⁻, the posterior P⁺ and the
# innovation variance. When L consecutive gains agree with those of the cycle
# before to ``tol`` (each entry normalised by its Cauchy–Schwarz bound
# sqrt(P_ii P_88)/S_innov; x5, which feeds nothing, left out), the filter locks:
# x is propagated by RK4 alone and updated with the table's gain, the variances
# and the NIS come from the table. It unlocks, and runs the full filter again
# from the table's covariance, at
#   - an interval that is not exactly one nominal period (gap, jitter): the table
#     is then rebuilt from scratch;
#   - a NaN sample, or a variance R other than the one the table was built with;
#   - an innovation whose NIS against the table exceeds ``nis_max``;
#   - every ``refresh`` locked samples: the next L full-filter gains must again
#     agree with the table to ``tol`` before it locks again (the check that the
#     linearisation along the current trajectory still gives the table's gain).
# ps (int64[8]): phase, consecutive agreeing phases, locked, locked samples since
# the lock, locked samples in all, unlocks by NIS, locks, spare; pf[0]: the R of the table.


@numba.njit(cache=True, inline="always", fastmath=FMA)
def propagate_state(x, tau0, seg, m, cf, sd, cd, w9):
    """x over one segment of m RK4 sub-steps from the carrier time tau0 (no covariance): the
    x-stages (x_stage, x_finish) and carrier values (substep_carrier) of propagate_block, without
    the tangent recursion. w9: float64[3, 9] scratch."""
    w0 = cf[7]
    xs, xa, dx = w9[0], w9[1], w9[2]
    h = seg / m
    hh = 0.5 * h
    h6 = h / 6.0
    ph = w0 * tau0
    sn = math.sin(ph)
    cs = math.cos(ph)
    for j in range(m):
        s0, sm, s1, sn, cs = substep_carrier(sn, cs, sd, cd)
        fx(x, s0, cf, dx)
        x_stage(x, xs, xa, dx, True, hh)
        fx(xs, sm, cf, dx)
        x_stage(x, xs, xa, dx, False, hh)
        fx(xs, sm, cf, dx)
        x_stage(x, xs, xa, dx, False, h)
        fx(xs, s1, cf, dx)
        x_finish(x, xa, dx, h6)


@numba.njit(cache=True, inline="always")
def gain_change(P, Sv, Kt):
    """max over i ≠ 5 (1-based) of |P_i8/Sv - Kt_i| / (sqrt(P_ii P_88)/Sv): the change of the gain
    against the table's, each entry relative to its Cauchy–Schwarz bound."""
    d = 0.0
    for i in range(9):
        if i == 4:
            continue
        sc = math.sqrt(P[i, i] * P[7, 7]) / Sv
        if sc > 0.0:
            e = abs(P[i, 7] / Sv - Kt[i]) / sc
            if not e <= d:
                d = e
    return d


@numba.njit(cache=True, nogil=True, fastmath=FMA)
def ekf_run_periodic(t_ns, z, R, x, P, tstate, counts, cf, h_nom_ns, period_ns, gap_factor, carrier_t0_ns,
                     inv_S, out, states_out, store_states, check_spd, L, tol, nis_max, refresh,
                     Kt, Pm, Pp, Sv, ps, pf):
    """ekf_run with the periodic steady-state gain (above); the same arguments, then the cycle
    length L (0: never lock), tol, nis_max, refresh, the tables Kt[L, 9], Pm[L, 9, 9],
    Pp[L, 9, 9], Sv[L] and the mode ps, pf, all carried in place from one block to the next."""
    # the locals of ekf_run, set up the same way (a numba kernel shares no set-up code with another)
    w0 = cf[7]
    b0 = cf[3]
    w9, Bw, Y, L_ = block_scratch()
    x_in, P_in, tstate_in, counts_in = x, P, tstate, counts
    x, P, tstate, counts = own_state(x_in, P_in, tstate_in, counts_in)
    tables_in = (Kt, Pm, Pp, Sv, ps, pf)  # written at every sample too: this thread's copies (own_state)
    Kt, Pm, Pp, Sv, ps, pf = Kt.copy(), Pm.copy(), Pp.copy(), Sv.copy(), ps.copy(), pf.copy()
    bad_spd = 0
    hh_last = -1.0
    sd = 0.0
    cd = 1.0
    period_i = np.int64(round(period_ns))
    if period_i != period_ns or L < 1:
        period_i = np.int64(-1)  # a period of no whole ns, or no cycle: never nominal
    for k in range(t_ns.shape[0]):
        dt_ns = t_ns[k] - tstate[0]
        nseg, flag, seg, m = interval(t_ns[k], tstate, period_ns, gap_factor, h_nom_ns, counts)
        sd, cd, hh_last = half_step_rotation(seg, m, w0, hh_last, sd, cd)
        tau0 = (tstate[0] - carrier_t0_ns) * 1e-9
        zk = z[k]
        Rk = R[k]
        nominal = nseg == 1 and dt_ns == period_i
        ph = ps[0]
        propagated = False
        if ps[2] == 1:
            if nominal and zk == zk and Rk == pf[0] and ps[3] < refresh:
                propagate_state(x, tau0, seg, m, cf, sd, cd, w9)
                innov = zk - x[7]
                nis = innov * innov / Sv[ph]
                if nis <= nis_max:
                    for i in range(9):
                        x[i] += Kt[ph, i] * innov
                    tstate[0] = t_ns[k]
                    counts[0] += 1
                    store_row(out, states_out, k, x, Pp[ph], inv_S, nis, 0, b0, store_states)
                    ps[0] = ph + 1 if ph + 1 < L else 0
                    ps[3] += 1
                    ps[4] += 1
                    continue
                # an innovation the table's gain does not explain: the full filter from its prior
                P[:, :] = Pm[ph]
                propagated = True
                ps[5] += 1
            else:
                P[:, :] = Pp[ph - 1 if ph > 0 else L - 1]
            ps[2] = 0
            ps[1] = 0
        if not propagated:
            for g in range(nseg):
                propagate_block(x, P, tau0 + g * seg, seg, m, cf, sd, cd, w9, Bw, Y)
        record = nominal and zk == zk and Rk > 0.0 and Rk < np.inf
        if record:
            if Rk != pf[0]:
                pf[0] = Rk
                ps[1] = 0
            sv = P[7, 7] + Rk
            if gain_change(P, sv, Kt[ph]) <= tol:
                ps[1] += 1
            else:
                ps[1] = 0
            for i in range(9):
                Kt[ph, i] = P[i, 7] / sv
            Pm[ph, :, :] = P
            Sv[ph] = sv
        else:
            ps[1] = 0
        bad_spd += finish_row(k, t_ns, z, R, x, P, tstate, counts, flag, w9, L_, inv_S, b0, out, states_out,
                              store_states, check_spd)
        if record:
            Pp[ph, :, :] = P
            if ps[1] >= L:
                ps[2] = 1
                ps[3] = 0
                ps[6] += 1
        if nominal:
            ps[0] = ph + 1 if ph + 1 < L else 0
        else:
            ps[0] = 1 if L > 1 else 0  # the cycle restarts at this sample
    give_back(x_in, P_in, tstate_in, counts_in, x, P, tstate, counts)
    tables_in[0][:, :] = Kt
    tables_in[1][:, :, :] = Pm
    tables_in[2][:, :, :] = Pp
    tables_in[3][:] = Sv
    tables_in[4][:] = ps
    tables_in[5][:] = pf
    return bad_spd
