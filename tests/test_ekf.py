"""The seed EKF (fusion/ekf.py) against independent references.

- the Jacobian against a sympy derivation of f and central finite differences;
- the numba engine against the filterpy reference (fusion/ekf_filterpy.py);
- the fast kernel against the dense one (the algorithm before its block form);
- independent filters over threads (run_ekf_many) == one by one, bit for bit;
- block-by-block == one call, bit for bit;
- consistency: NIS over 1e5 updates on data drawn from the filter's own model;
- P symmetric positive definite over 1e7 updates;
- bad input handling.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
import sympy as sp
from scipy import stats

from fusion_seed_data import FS, SIGMA, truth
from fusion.ekf import EKFSettings, SeedEKF, initial_state, many_block, run_ekf, run_ekf_many, transform_matrix
from fusion.ekf_filterpy import f_seed, jacobian_seed, noise_input
from hil.errors import BadInput
from hil.model import GyroParams

P = GyroParams()


# -- the Jacobian --------------------------------------------------------------


def _sympy_model():
    """f of DESIGN.md §3 (EKF model, noise-free) and its Jacobian, derived symbolically."""
    X = sp.symbols("x1:10")
    t = sp.Symbol("t")
    a0, a1, b0, b1, c0, c1, A, w0, T0 = (sp.Float(getattr(P, k), 17) for k in
                                          ("a0", "a1", "b0", "b1", "c0", "c1", "A", "w0", "T0"))
    x1, x2, x3, x4, x5, x6, x7, x8, x9 = X
    f = sp.Matrix([
        x2,
        -a0 * x1 - a1 * x2 - A * x4 * x6 + T0 * sp.sin(w0 * t),
        x4,
        -a0 * x3 - a1 * x4 + A * x2 * x6,
        x6,
        x7 - b0 * x5,
        b0 * x6,
        x9,
        -c0 * x8 - c1 * x9 + c0 * x4 * sp.sin(w0 * t),
    ])
    J = f.jacobian(sp.Matrix(X))
    return sp.lambdify((t, X), f, "numpy"), sp.lambdify((t, X), J, "numpy"), J


def _states(rng, k=20):
    scale = np.array([0.4, 8e3, 1e-5, 0.2, 3e-3, 0.1, 1e6, 0.1, 60.0])
    return [(float(rng.uniform(0, 1)), scale * rng.standard_normal(9)) for _ in range(k)]


def test_jacobian_matches_sympy_and_finite_differences():
    f_sym, J_sym, J_expr = _sympy_model()
    # the structure: exactly the non-zeros listed in DESIGN.md §3 (1-based)
    listed = {(1, 2), (2, 1), (2, 2), (2, 4), (2, 6), (3, 4), (4, 2), (4, 3), (4, 4), (4, 6), (5, 6),
              (6, 5), (6, 7), (7, 6), (8, 9), (9, 4), (9, 8), (9, 9)}
    nonzero = {(i + 1, j + 1) for i in range(9) for j in range(9) if J_expr[i, j] != 0}
    assert nonzero == listed
    rng = np.random.default_rng(4)
    worst_sym = worst_fd = worst_f = 0.0
    for t, x in _states(rng):
        F = jacobian_seed(t, x, P)
        Js = np.array(J_sym(t, x), dtype=float)
        worst_sym = max(worst_sym, np.max(np.abs(F - Js)) / np.max(np.abs(Js)))
        fs = np.array(f_sym(t, x), dtype=float).ravel()
        fx = f_seed(t, x, P)
        worst_f = max(worst_f, np.max(np.abs(fx - fs) / (np.abs(fs) + 1e-300)))
        # central differences, step relative to each state's size
        Jfd = np.empty((9, 9))
        for j in range(9):
            hj = 1e-6 * max(abs(x[j]), 1e-3)
            e = np.zeros(9)
            e[j] = hj
            Jfd[:, j] = (f_seed(t, x + e, P) - f_seed(t, x - e, P)) / (2 * hj)
        # compare column by column, relative to the column's size
        for j in range(9):
            ref = np.max(np.abs(F[:, j]))
            if ref > 0:
                worst_fd = max(worst_fd, np.max(np.abs(Jfd[:, j] - F[:, j])) / ref)
            else:
                assert np.max(np.abs(Jfd[:, j])) < 1e-6
    print(f"Jacobian vs sympy: {worst_sym:.2e} relative; vs central differences: {worst_fd:.2e}; f vs sympy {worst_f:.1e}")
    assert worst_sym < 1e-14
    assert worst_f < 1e-12
    assert worst_fd < 1e-6


def test_change_of_variables_is_exact():
    """F_u = T F T⁻¹ has the u-variable non-zeros the kernel uses; f_u = T f(T⁻¹ y) matches the kernel's rows."""
    T = transform_matrix(P.b0)
    Ti = np.linalg.inv(T)
    rng = np.random.default_rng(5)
    for t, x in _states(rng, 5):
        Fu = T @ jacobian_seed(t, x, P) @ Ti
        nz = {(i + 1, j + 1) for i in range(9) for j in range(9) if Fu[i, j] != 0}
        assert nz == {(1, 2), (2, 1), (2, 2), (2, 4), (2, 6), (3, 4), (4, 2), (4, 3), (4, 4), (4, 6), (5, 6),
                      (6, 7), (8, 9), (9, 4), (9, 8), (9, 9)}
        y = T @ x
        fu = T @ f_seed(t, x, P)
        assert fu[5] == pytest.approx(y[6], rel=1e-9)  # x6' = u
        assert abs(fu[6]) <= 1e-9 * P.b0 * abs(x[5])  # u' = 0
    Gu = T @ noise_input(P)
    assert np.array_equal(Gu, noise_input(P))


# -- numba engine vs filterpy ----------------------------------------------------------------


def _noisy_seed(n, seed=1, n_gyros=1):
    t_ns, z, _ = truth(1.0)
    rng = np.random.default_rng(seed)
    return t_ns[:n].copy(), z[:n] + SIGMA * rng.standard_normal(n) / math.sqrt(n_gyros)


def _rel(a, b):
    scale = np.max(np.abs(b[np.isfinite(b)]))
    ok = np.isfinite(b)
    assert np.array_equal(ok, np.isfinite(a))
    return float(np.max(np.abs(a[ok] - b[ok])) / scale)


def test_numba_engine_matches_filterpy_reference():
    n = 1200
    t_ns, z = _noisy_seed(n)
    z[100] = np.nan  # one skipped update
    t_ns = np.concatenate([t_ns[:700], t_ns[703:]]) + 0  # a gap of three samples
    z = np.concatenate([z[:700], z[703:]])
    R = np.full(z.size, SIGMA**2)
    a = run_ekf(t_ns, z, R, FS, store_states=True)
    b = run_ekf(t_ns, z, R, FS, engine="filterpy", store_states=True)
    errs = {k: _rel(getattr(a, k), getattr(b, k)) for k in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis")}
    state_err = np.max(np.abs(a.states - b.states) / np.max(np.abs(b.states), axis=0))
    print("numba vs filterpy, max relative difference:", {k: f"{v:.1e}" for k, v in errs.items()},
          f"states {state_err:.1e}")
    assert max(errs.values()) < 1e-9
    assert state_err < 1e-9
    assert np.array_equal(a.flags, b.flags)
    assert a.flags[100] == 1 and a.flags[700] == 2


def test_fast_kernel_matches_the_dense_kernel():
    """The block-structured kernel against the dense one (full 9×9 tangent recursion and M P Mᵀ),
    over 1 s of the seed scenario with a NaN, a gap and sample-time jitter: 1e-9 relative."""
    t_ns, z = _noisy_seed(20_000, seed=7)
    z[5000:5003] = np.nan
    keep = np.ones(z.size, bool)
    keep[9000:9010] = False  # a gap of ten samples
    jitter = np.random.default_rng(8).integers(-2000, 2000, z.size)  # ±2 µs on 50 µs periods
    t_ns = (t_ns + jitter)[keep]
    z = z[keep]
    R = np.full(z.size, SIGMA**2)
    R[12000] = 0.0  # a bad variance: no update
    fast = run_ekf(t_ns, z, R, FS, store_states=True)
    dense = run_ekf(t_ns, z, R, FS, engine="numba-dense", store_states=True)
    errs = {k: _rel(getattr(fast, k), getattr(dense, k)) for k in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis")}
    state_err = np.max(np.abs(fast.states - dense.states) / np.max(np.abs(dense.states), axis=0))
    print("fast vs dense kernel, max relative difference:", {k: f"{v:.1e}" for k, v in errs.items()},
          f"states {state_err:.1e}")
    assert max(errs.values()) < 1e-9
    assert state_err < 1e-9
    assert np.array_equal(fast.flags, dense.flags)
    assert np.count_nonzero(fast.flags == 1) == 4 and np.count_nonzero(fast.flags == 2) == 1
    # and the covariance it carries: the same to rounding, symmetric
    f, g = SeedEKF(FS), SeedEKF(FS, dense=True)
    f.process(t_ns, z, R)
    g.process(t_ns, z, R)
    d = np.sqrt(np.diag(g.state.P))
    assert np.max(np.abs(f.state.P - g.state.P) / np.outer(d, d)) < 1e-9
    assert np.array_equal(f.state.P, f.state.P.T)


def test_many_filters_over_threads_equal_one_by_one():
    """run_ekf_many (OS threads taking pieces of the series from one queue) gives the bits of
    run_ekf per series: whole series per piece, and pieces of 500 samples that move between threads."""
    t_ns, _ = _noisy_seed(3000)
    rng = np.random.default_rng(9)
    _, z0, _ = truth(1.0)
    scale = np.array([1.0, -0.5, 2.0, 0.0, 1.0])[:, None]  # rates of other sizes and signs
    z = scale * z0[None, :3000] + SIGMA * rng.standard_normal((5, 3000)) / np.array([1, 2, 4, 1, 8])[:, None]
    z[2, 100] = np.nan
    R = SIGMA**2 / np.array([1.0, 4.0, 16.0, 1.0, 64.0])
    many = run_ekf_many(t_ns, z, R, FS, threads=2)
    pieces = run_ekf_many(t_ns, z, R, FS, threads=2, block=500)
    serial = run_ekf_many(t_ns, z, R, FS, threads=1)
    single = [run_ekf(t_ns, z[k], R[k], FS) for k in range(5)]
    for res in (many, pieces, serial):
        for a, b in zip(res, single):
            assert np.array_equal(a.t_ns, b.t_ns)
            for k in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis", "flags"):
                assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True), k
    assert many[2].flags[100] == 1
    assert not np.array_equal(many[0].omega_x6, many[3].omega_x6)
    with pytest.raises(BadInput, match="t_ns of shape"):
        run_ekf_many(t_ns[:10], z, R, FS)
    with pytest.raises(BadInput, match="block"):
        run_ekf_many(t_ns, z, R, FS, block=0)
    bad = np.array(t_ns)
    bad[1500] = bad[1499]  # refused before any thread starts, naming the sample
    with pytest.raises(BadInput, match="sample 1500"):
        run_ekf_many(bad, z, R, FS, threads=2)


def test_many_filters_are_cut_into_the_fewest_even_pieces(monkeypatch):
    """The default split of run_ekf_many: 6 series on 2 threads are 6 kernel calls (whole series,
    no pieces: 4096-sample pieces cost 10–25 % more CPU, docs/fusion.md "Two cores"); 3 series on
    2 threads are halves (3 pieces per thread), 4 on 3 thirds; an explicit block still cuts pieces."""
    assert many_block(6, 20000, 2) == 20000
    assert many_block(3, 20000, 2) == 10000
    assert many_block(5, 1001, 2) == 501
    assert many_block(4, 900, 3) == 300
    assert many_block(1, 7, 1) == 7
    calls = []
    real = SeedEKF.filter_rows

    def counted(self, t_ns, z, R, out, states):
        calls.append(t_ns.size)
        return real(self, t_ns, z, R, out, states)

    monkeypatch.setattr(SeedEKF, "filter_rows", counted)
    t_ns, _ = _noisy_seed(2000)
    z = np.stack([_noisy_seed(2000, seed=s)[1] for s in range(6)])
    out = run_ekf_many(t_ns, z, SIGMA**2, FS, threads=2)
    assert sorted(calls) == [2000] * 6
    calls.clear()
    three = run_ekf_many(t_ns, z[:3], SIGMA**2, FS, threads=2)
    assert sorted(calls) == [1000] * 6
    calls.clear()
    run_ekf_many(t_ns, z[:3], SIGMA**2, FS, threads=2, block=300)
    assert sorted(calls) == sorted([300] * 18 + [200] * 3)
    for k in range(3):  # halves give the bits of whole series
        assert np.array_equal(three[k].omega_x6, out[k].omega_x6)
        assert np.array_equal(three[k].var_x8, out[k].var_x8)
    # t_ns [F, n], R [F, n] and read-only inputs: the same bits; the caller's arrays are not written
    t2 = np.broadcast_to(t_ns, (3, t_ns.size))  # read-only view
    R2 = np.full((3, t_ns.size), SIGMA**2)
    R2[1, 500:] *= 4.0
    z3 = z[:3].copy()
    z3.setflags(write=False)
    full = run_ekf_many(t2, z3, R2, FS, threads=2)
    assert np.array_equal(full[0].omega_x6, out[0].omega_x6) and np.array_equal(full[2].nis, out[2].nis)
    assert np.array_equal(full[1].omega_x6, run_ekf(t_ns, z[1], R2[1], FS).omega_x6)
    assert not np.array_equal(full[1].omega_x6, out[1].omega_x6)
    assert np.all(R2[1, 500:] == 4.0 * SIGMA**2) and np.array_equal(z3, z[:3])


def test_block_by_block_is_bit_identical():
    n = 6000
    t_ns, z = _noisy_seed(n, seed=2)
    z[1234] = np.nan
    R = SIGMA**2
    whole = run_ekf(t_ns, z, R, FS, store_states=True)
    f = SeedEKF(FS, store_states=True)
    cuts = [0, 1, 2, 77, 1000, 1234, 1235, 4999, n]
    parts = [f.process(t_ns[i:j], z[i:j], R) for i, j in zip(cuts[:-1], cuts[1:])]
    for k in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis", "flags", "states"):
        joined = np.concatenate([getattr(p, k) for p in parts])
        assert np.array_equal(joined, getattr(whole, k), equal_nan=True), k


# -- consistency ------------------------------------------------------------------------------


@numba.njit(cache=True)
def _simulate_model(x, n, nsub, h, cf, R, rng_seed):
    """Data drawn from the filter's own discrete model (see fusion/ekf.py, u-variables).

    x_{k+1} = Φ_RK4(x_k) + w_k, w_k ~ N(0, (Δt/2)(J W Jᵀ + W)), z = x8 + N(0, R):
    the RK4 map over nsub sub-steps, J its Jacobian at the true state, W = G Q Gᵀ.
    w_k is drawn as J·a + b with a, b ~ N(0, (Δt/2) W) independent; J·a is the
    tangent (directional derivative) of the RK4 map, written here from the
    Jacobian of DESIGN.md §3 independently of the filter.
    """
    np.random.seed(rng_seed)
    a0, a1, b1, b0, c1, c0, A, w0, T0, q2, q4, q6, q8 = cf
    z = np.empty(n)
    dt = h * nsub

    def f(t, x, v, out, dv):
        s = math.sin(w0 * t)
        out[0] = x[1]
        out[1] = -a0 * x[0] - a1 * x[1] - A * x[3] * x[5] + T0 * s
        out[2] = x[3]
        out[3] = -a0 * x[2] - a1 * x[3] + A * x[1] * x[5]
        out[4] = x[5]
        out[5] = x[6]
        out[6] = 0.0
        out[7] = x[8]
        out[8] = -c0 * x[7] - c1 * x[8] + c0 * x[3] * s
        jac = np.zeros((9, 9))
        jac[0, 1] = 1.0
        jac[1, 0] = -a0
        jac[1, 1] = -a1
        jac[1, 3] = -A * x[5]
        jac[1, 5] = -A * x[3]
        jac[2, 3] = 1.0
        jac[3, 1] = A * x[5]
        jac[3, 2] = -a0
        jac[3, 3] = -a1
        jac[3, 5] = A * x[1]
        jac[4, 5] = 1.0
        jac[5, 6] = 1.0
        jac[7, 8] = 1.0
        jac[8, 3] = c0 * s
        jac[8, 7] = -c0
        jac[8, 8] = -c1
        dv[:] = jac @ v

    def noise(scale, out):
        out[:] = 0.0
        out[1] = scale * math.sqrt(q2) * np.random.standard_normal()
        out[3] = scale * math.sqrt(q4) * np.random.standard_normal()
        n6 = scale * math.sqrt(q6) * np.random.standard_normal()
        out[5] = -b1 * n6
        out[6] = -b0 * n6
        out[8] = scale * math.sqrt(q8) * np.random.standard_normal()

    k = [np.empty(9) for _ in range(4)]
    kv = [np.empty(9) for _ in range(4)]
    v = np.empty(9)
    bb = np.empty(9)
    sc = math.sqrt(0.5 * dt)
    for i in range(n):
        noise(sc, v)
        noise(sc, bb)
        tau0 = i * dt
        for j in range(nsub):
            t0 = tau0 + j * h
            f(t0, x, v, k[0], kv[0])
            f(t0 + 0.5 * h, x + 0.5 * h * k[0], v + 0.5 * h * kv[0], k[1], kv[1])
            f(t0 + 0.5 * h, x + 0.5 * h * k[1], v + 0.5 * h * kv[1], k[2], kv[2])
            f(t0 + h, x + h * k[2], v + h * kv[2], k[3], kv[3])
            x += h / 6.0 * (k[0] + 2.0 * k[1] + 2.0 * k[2] + k[3])
            v += h / 6.0 * (kv[0] + 2.0 * kv[1] + 2.0 * kv[2] + kv[3])
        x += v + bb
        z[i] = x[7] + math.sqrt(R) * np.random.standard_normal()
    return z


def _consistency_data(settings, n, R, seed):
    period_ns = int(round(1e9 / FS))
    t0 = 0
    st = initial_state(settings, t0)
    rng = np.random.default_rng(seed)
    # the truth starts from a draw of the filter's prior
    x = st.x + np.sqrt(np.diag(st.P)) * rng.standard_normal(9)
    nsub = 4
    z = _simulate_model(x, n, nsub, 1.0 / FS / nsub, settings.coef(), R, seed)
    t_ns = (np.arange(n, dtype=np.int64) + 1) * period_ns
    return t_ns, z, t0


def test_nis_inside_chi2_interval_on_the_filters_own_model():
    """Mean NIS over 1e5 updates in the 95 % interval of χ²(1e5)/1e5.

    Valid because the data come from the filter's own assumptions: the same
    discrete model (the RK4 map of f, x6 an integrated random walk through u,
    the seed's G, process noise of covariance Q_d as the filter defines it,
    measurement noise of variance R) and an initial state drawn from the
    filter's prior; then the innovations are (up to the linearisation, second
    order in the small estimation error) independent N(0, S_k). The process noises are large enough
    that the predicted state variance is a large share of the innovation
    variance (checked), so the test exercises P, not only R.
    """
    n = 100_000
    R = SIGMA**2
    s = EKFSettings(q2=1e2, q4=1e3, q_omega=1e5, q8=1e7)
    t_ns, z, t0 = _consistency_data(s, n, R, seed=11)
    out = run_ekf(t_ns, z, R, FS, s, t0_ns=t0)
    nis = out.nis
    lo, hi = stats.chi2.ppf([0.025, 0.975], n) / n
    pred_share = _predicted_share(s, t_ns, z, R, t0)
    print(f"mean NIS {nis.mean():.4f}, 95 % interval [{lo:.4f}, {hi:.4f}]; "
          f"P88⁻/(P88⁻+R) ≈ {pred_share:.2f}")
    assert pred_share > 0.2
    assert lo < nis.mean() < hi
    # the test has power: a filter that assumes 5 % too much measurement noise fails it
    wrong = run_ekf(t_ns, z, 1.05 * R, FS, s, t0_ns=t0).nis.mean()
    assert not (lo < wrong < hi)


def _predicted_share(s, t_ns, z, R, t0):
    """P88⁻/(P88⁻ + R) at steady state: filter 5000 samples, then predict one more without update."""
    f = SeedEKF(FS, s, t0_ns=t0)
    f.process(t_ns[:5000], z[:5000], R)
    P88_prior = _predict_only_P88(f, int(t_ns[5000]))
    return P88_prior / (P88_prior + R)


def _predict_only_P88(f: SeedEKF, t_next: int) -> float:
    g = SeedEKF(FS, f.settings)
    g.state = f.state.copy()
    g.process(np.array([t_next], np.int64), np.array([np.nan]), R=1.0)  # propagate, no update
    return float(g.state.P[7, 7])


def test_covariance_stays_spd_over_1e7_updates():
    """1e7 updates (500 s at 20 kHz) of the seed scenario; Cholesky of P after every update.

    The noise-free truth of 1 s is periodic in 1 s (10 Hz rate, 3 kHz drive), so
    the 500 s input is that z repeated, with fresh measurement noise each second.
    """
    t_ns, z, _ = truth(1.0)
    n = z.size
    f = SeedEKF(FS, check_spd=True)
    rng = np.random.default_rng(3)
    R = SIGMA**2
    for rep in range(500):
        out = f.process(t_ns + rep * 1_000_000_000, z + SIGMA * rng.standard_normal(n), R)
    P_ = f.state.P
    d = np.sqrt(np.diag(P_))
    print(f"after {f.counts['updates']} updates: non-SPD steps {f.bad_spd}, "
          f"min eigenvalue of the correlation matrix {np.linalg.eigvalsh(P_ / np.outer(d, d)).min():.3e}")
    assert f.counts["updates"] == 10_000_000
    assert f.bad_spd == 0
    assert np.array_equal(P_, P_.T)
    np.linalg.cholesky(P_)
    assert np.all(np.isfinite(out.omega_x6))


# -- bad input ------------------------------------------------------------------------------


def test_nan_and_gap_are_flagged_and_counted(caplog):
    t_ns, z = _noisy_seed(2000, seed=5)
    z[10:15] = np.nan
    t_ns = np.concatenate([t_ns[:1000], t_ns[1100:]])
    z = np.concatenate([z[:1000], z[1100:]])
    f = SeedEKF(FS)
    with caplog.at_level("WARNING", logger="fusion.ekf"):
        out = f.process(t_ns, z, SIGMA**2)
    assert np.all(np.isfinite(out.omega_x6)) and np.all(np.isfinite(out.omega_x8))
    assert np.all(out.flags[10:15] == 1) and out.flags[1000] == 2
    assert f.counts == dict(updates=z.size - 5, skipped_bad=5, gaps=1, lost_in_gaps=100)
    assert "update skipped" in caplog.text and "gap" in caplog.text
    # after the gap the filter still tracks: error small again 50 ms later
    _, _, om = truth(1.0)
    om = np.concatenate([om[:1000], om[1100:2000]])
    assert np.sqrt(np.mean((out.omega_x6[-100:] - om[-100:]) ** 2)) < 0.02


def test_bad_timestamps_and_settings():
    t_ns, z = _noisy_seed(100)
    with pytest.raises(BadInput, match="timestamps must increase"):
        run_ekf(t_ns[::-1].copy(), z, SIGMA**2, FS)
    f = SeedEKF(FS)
    f.process(t_ns[:50], z[:50], SIGMA**2)
    with pytest.raises(BadInput, match="timestamps must increase"):
        f.process(t_ns[:50], z[:50], SIGMA**2)  # the same block again
    with pytest.raises(BadInput, match="unknown EKF setting"):
        SeedEKF(FS, q9=1.0)
    with pytest.raises(BadInput, match="PSD"):
        SeedEKF(FS, q2=-1.0)
    with pytest.raises(BadInput, match="engine"):
        run_ekf(t_ns, z, SIGMA**2, FS, engine="nope")


# -- the engine registry -----------------------------------------------------------------------


def test_engine_registry_builds_each_engine_and_the_modules_form_no_cycle():
    """make_ekf is the one place engines are chosen: each named engine filters the same data to
    the same estimates; an unknown name is BadInput naming the known ones. fusion.ekf_common and
    fusion.ekf_filterpy import nothing of fusion.ekf (ekf imports them, not the other way)."""
    import ast
    from pathlib import Path

    from fusion import ekf
    from fusion.ekf import ENGINES, make_ekf

    t_ns, z = _noisy_seed(300, seed=12)
    outs = {e: make_ekf(FS, engine=e).process(t_ns, z, SIGMA**2) for e in ENGINES}
    assert set(ENGINES) == {"numba", "numba-dense", "numba-periodic", "filterpy"}
    assert [type(make_ekf(FS, engine=e)).engine for e in ENGINES] == ["numba", "numba", "numba", "filterpy"]
    assert [make_ekf(FS, engine=e).periodic for e in ENGINES[:3]] == [False, False, True]
    for e in ENGINES[1:]:  # 300 samples: the periodic engine has not locked yet, it is the exact filter
        assert _rel(outs[e].omega_x6, outs["numba"].omega_x6) < 1e-9, e
        assert _rel(outs[e].var_x8, outs["numba"].var_x8) < 1e-9, e
    with pytest.raises(BadInput, match="'numba', 'numba-dense', 'numba-periodic' or 'filterpy'"):
        make_ekf(FS, engine="scipy")
    here = Path(ekf.__file__).parent
    for name in ("ekf_common.py", "ekf_filterpy.py", "ekf_kernel.py", "ratekf_kernel.py"):
        tree = ast.parse((here / name).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert "fusion.ekf" not in imported, name
