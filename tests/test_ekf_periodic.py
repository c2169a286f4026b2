"""The periodic-gain engine of the seed EKF ("numba-periodic", fusion/ekf_kernel.py) against the
exact filter ("numba", itself checked against the dense kernel and filterpy in tests/test_ekf.py).

- the cycle of the carrier phase at the samples (L·f0/fs whole);
- before the gain table locks, the rows are the exact filter's;
- on the seed scenario (N = 1, 4, 16, 64) the table locks within the first
  50 ms, and the MSE after 50 ms is not worse than the exact filter's;
- gaps, jitter, NaN samples, a change of R and an outlier fall back to the full
  filter (counted), and it locks again;
- block-by-block gives the same bits as one call, and run_ekf_many over two
  threads the bits of one filter at a time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion_seed_data import FS, SETTLE_S, SIGMA, gyros, truth
from fusion.ekf import SeedEKF, make_ekf, run_ekf, run_ekf_many
from fusion.ekf_common import carrier_cycle
from hil.errors import BadInput
from hil.model import GyroParams


def _seed_mean(n_gyros, seed, duration=1.0):
    t_ns, _, om = truth(duration)
    return t_ns, gyros(n_gyros, seed, duration).mean(axis=1), om


def test_carrier_cycle_is_the_period_of_the_sampled_carrier_phase():
    p = GyroParams()
    assert carrier_cycle(20_000.0, p) == 20  # 3 kHz / 20 kHz = 3/20
    assert carrier_cycle(1_000.0, p) == 1
    assert carrier_cycle(8_000.0, p) == 8  # 3/8
    assert carrier_cycle(7_919.0, p) == 0  # 3000/7919: no cycle of ≤ 1000 samples
    # the definition, checked on the phases themselves
    L = carrier_cycle(20_000.0, p)
    ph = np.mod(p.w0 * np.arange(3 * L) / 20_000.0, 2 * np.pi)
    assert np.allclose(np.mod(ph[L:] - ph[:-L] + 1, 2 * np.pi) - 1, 0.0, atol=1e-9)
    assert not np.allclose(np.mod(ph[L - 1:-1] - ph[:-L] + 1, 2 * np.pi) - 1, 0.0, atol=1e-3)


@pytest.mark.parametrize("n_gyros", [1, 4, 16, 64])
def test_mse_on_the_seed_scenario_not_worse_than_the_exact_filter(n_gyros):
    """Seed scenario (DESIGN.md §3), R = σ²/N, 1 s, MSE after 50 ms for x̂6 and x̂8/S: the periodic
    engine locks early, runs most samples on the table, and its MSE is within 0.1 % of the exact
    filter's (or below it); the estimates themselves stay within 1e-3 of the rate amplitude."""
    t_ns, zbar, om = _seed_mean(n_gyros, seed=100 + n_gyros)
    R = SIGMA**2 / n_gyros
    exact = run_ekf(t_ns, zbar, R, FS)
    f = make_ekf(FS, engine="numba-periodic")
    per = f.process(t_ns, zbar, R)
    c = f.periodic_counts
    sel = t_ns > SETTLE_S * 1e9
    inv_S = 1.0  # omega_x8 is already x̂8/S
    res = {}
    for k in ("omega_x6", "omega_x8"):
        me = float(np.mean((getattr(exact, k)[sel] * inv_S - om[sel]) ** 2))
        mp = float(np.mean((getattr(per, k)[sel] * inv_S - om[sel]) ** 2))
        res[k] = (me, mp)
        assert mp <= me * (1 + 1e-3), (k, me, mp)
    dev = np.max(np.abs(per.omega_x6 - exact.omega_x6)) / 0.1
    print(f"N={n_gyros}: MSE x6 exact {res['omega_x6'][0]:.4e} periodic {res['omega_x6'][1]:.4e}; "
          f"x8 exact {res['omega_x8'][0]:.4e} periodic {res['omega_x8'][1]:.4e}; max |Δx̂6|/0.1 {dev:.1e}; {c}")
    assert dev < 1e-3
    assert c["table_samples"] > 0.9 * t_ns.size
    assert c["locks"] >= 1 and c["nis_unlocks"] <= 2
    assert np.all(np.isfinite(per.nis)) and np.all(per.var_x6 > 0)
    # the variances reported from the table are the exact filter's to its tolerance's order
    assert np.max(np.abs(per.var_x6[sel] / exact.var_x6[sel] - 1)) < 1e-3


def test_before_the_lock_the_rows_are_the_exact_filters():
    t_ns, zbar, _ = _seed_mean(4, seed=3, duration=0.1)
    R = SIGMA**2 / 4
    exact = run_ekf(t_ns, zbar, R, FS, store_states=True)
    f = SeedEKF(FS, periodic=True, store_states=True)
    first = f.process(t_ns[:200], zbar[:200], R)  # 10 ms: not yet converged to 1e-4
    assert f.periodic_counts["locks"] == 0
    for k in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis", "states"):
        a, b = getattr(first, k), getattr(exact, k)[:200]
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b)), k


def test_fallbacks_to_the_full_filter_are_counted_and_it_locks_again():
    t_ns, zbar, om = _seed_mean(16, seed=5)
    R = np.full(t_ns.size, SIGMA**2 / 16)
    zbar = zbar.copy()
    zbar[6000] = np.nan  # a NaN sample
    zbar[9000] += 40 * math.sqrt(R[0])  # an outlier: NIS ≈ 1600 against the table
    R[12000:] *= 2.0  # the variance changes: the table is rebuilt
    keep = np.ones(t_ns.size, bool)
    keep[15000:15003] = False  # a gap of three samples
    t = t_ns.copy()
    t[17000] += 700  # one sample 0.7 µs late (jitter): not on the grid
    t, zk, Rk, omk = t[keep], zbar[keep], R[keep], om[keep]
    exact = run_ekf(t, zk, Rk, FS)
    f = SeedEKF(FS, periodic=True)
    per = f.process(t, zk, Rk)
    c = f.periodic_counts
    print(c)
    assert c["nis_unlocks"] == 1
    assert c["locks"] >= 5  # the first, and again after each of the events above and the refreshes
    assert c["locked"] == 1
    assert per.flags[6000] == 1 and per.flags[15000] == 2
    assert f.counts == dict(updates=t.size - 1, skipped_bad=1, gaps=1, lost_in_gaps=3)
    # every event is handled by the full filter: the rows stay near the exact filter's
    assert np.max(np.abs(per.omega_x6 - exact.omega_x6)) < 1e-4
    sel = t > SETTLE_S * 1e9
    me = np.mean((exact.omega_x6[sel] - omk[sel]) ** 2)
    mp = np.mean((per.omega_x6[sel] - omk[sel]) ** 2)
    assert mp <= me * (1 + 1e-3)
    # without a cycle of the carrier at the sample rate, the engine is the exact filter
    g = SeedEKF(7_919.0, periodic=True)
    tt = np.round((np.arange(2000) + 1) * (1e9 / 7_919.0)).astype(np.int64)
    zz = np.random.default_rng(1).standard_normal(2000) * SIGMA
    a = g.process(tt, zz, SIGMA**2)
    b = run_ekf(tt, zz, SIGMA**2, 7_919.0)
    assert g.periodic_counts["table_samples"] == 0
    assert np.max(np.abs(a.omega_x6 - b.omega_x6)) <= 1e-12 * np.max(np.abs(b.omega_x6))


def test_periodic_block_by_block_is_bit_identical():
    t_ns, zbar, _ = _seed_mean(4, seed=8, duration=0.5)
    zbar = zbar.copy()
    zbar[4321] = np.nan
    R = SIGMA**2 / 4
    whole = SeedEKF(FS, periodic=True, store_states=True).process(t_ns, zbar, R)
    f = SeedEKF(FS, periodic=True, store_states=True)
    cuts = [0, 1, 77, 1000, 3001, 4321, 4322, 7777, t_ns.size]
    parts = [f.process(t_ns[i:j], zbar[i:j], R) for i, j in zip(cuts[:-1], cuts[1:])]
    assert f.periodic_counts["table_samples"] > 5000
    for k in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis", "flags", "states"):
        joined = np.concatenate([getattr(p, k) for p in parts])
        assert np.array_equal(joined, getattr(whole, k), equal_nan=True), k


def test_periodic_settings_are_checked():
    with pytest.raises(BadInput, match="periodic_tol"):
        SeedEKF(FS, periodic=True, periodic_tol=-1.0)
    with pytest.raises(BadInput, match="periodic_refresh"):
        SeedEKF(FS, periodic=True, periodic_refresh=0)


def test_periodic_filters_over_threads_equal_one_by_one():
    t_ns, z0, _ = truth(0.3)
    rng = np.random.default_rng(6)
    n_gyros = np.array([1.0, 16.0, 4.0])  # R = σ²/N as the noise added
    z = np.array([1.0, -0.5, 2.0])[:, None] * z0[None] + SIGMA * rng.standard_normal((3, z0.size)) / np.sqrt(
        n_gyros)[:, None]
    R = SIGMA**2 / n_gyros
    many = run_ekf_many(t_ns, z, R, FS, threads=2, engine="numba-periodic")
    # pieces of 97 samples: the gain table and the lock cross the pieces in mid-cycle, on either thread
    pieces = run_ekf_many(t_ns, z, R, FS, threads=2, engine="numba-periodic", block=97)
    for k in range(3):
        f = SeedEKF(FS, periodic=True)
        one = f.process(t_ns, z[k], R[k])
        assert f.periodic_counts["table_samples"] > 1000
        for res in (many, pieces):
            for name in ("omega_x8", "var_x8", "omega_x6", "var_x6", "nis", "flags"):
                assert np.array_equal(getattr(res[k], name), getattr(one, name), equal_nan=True), name
    with pytest.raises(BadInput, match="engine 'filterpy'"):
        run_ekf_many(t_ns, z, R, FS, engine="filterpy")
