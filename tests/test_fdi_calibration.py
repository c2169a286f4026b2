"""The monitors' calibration (fusion/fdi.py ``calibrate``, docs/fdi.md §2–§3.5) against a plain numpy
reference written here from the documented definitions: np.median for the consensus and the MAD,
np.mean for the line, σ, κ, the excess kurtosis and κ_R, on a small array with invalid samples, rows
without a consensus, spikes, a stuck channel and correlated noise."""

import math

import numpy as np
import pytest

from fusion.fdi import FDISettings, calibrate, repeat_run, subblock_rows

LAG = 32  # rows between a consensus and its instrument (§2)
TRIM = 6.0  # MAD-sigmas of the σ window (§2)
MAD = 1.482602218505602  # σ of a normal variable per MAD
KBLOCK = 32  # rows per block of κ (§2)


def reference_consensus(y, valid, groups):
    """mᵢ[k]: the median of the other valid channels of the axis, NaN without 3 valid or where yᵢ[k]
    is invalid."""
    cons = np.full(y.shape, np.nan)
    for g in groups:
        for k in range(y.shape[0]):
            ok = g[valid[k, g]]
            if ok.size < 3:
                continue
            others = ~np.eye(ok.size, dtype=bool)  # row i: every valid channel but the i-th
            cons[k, ok] = np.median(np.broadcast_to(y[k, ok], others.shape)[others].reshape(ok.size, -1), axis=1)
    return cons


def reference_line(r, m, ml, sel):
    """(a, ε, mean m_lag, cov(m, m_lag), var(m_lag)) of §2 over the rows sel (r of unit spread), ε
    kept only with a strong instrument and beyond 3 standard errors."""
    a = np.mean(r[sel])
    pair = sel & np.isfinite(ml)
    n = int(pair.sum())
    if n < 8:
        return a, 0.0, np.mean(m[sel]), 0.0, 0.0
    mm = np.mean(ml[pair])
    lc = ml[pair] - mm
    cm = np.mean((m[pair] - np.mean(m[pair])) * lc)
    vl = np.mean(lc * lc)
    crl = np.mean((r[pair] - np.mean(r[pair])) * lc)
    eps = 0.0
    if vl > 0 and cm >= 0.5 * vl:
        eps = crl / cm
        if eps * eps * n * cm * cm < 9.0 * vl:
            eps = 0.0
    return a, eps, mm, cm, vl


def reference_channel(r, cons, j):
    """σ, the five running means (raw units), κ and the excess kurtosis of channel j."""
    lagged = np.full(r.shape[0], np.nan)
    lagged[LAG:] = cons[:-LAG, j]
    fin = np.isfinite(r[:, j])
    col, m, ml = r[fin, j], cons[fin, j], lagged[fin]
    s = MAD * np.median(np.abs(col - np.median(col)))  # the line in units of the residual's spread
    line = reference_line(col / s, m / s, ml / s, np.ones(col.size, bool))
    dev = col - s * (line[0] + line[1] * (m / s - line[2]))
    md = np.median(dev)
    s0 = MAD * np.median(np.abs(dev - md))
    keep = np.abs(dev - md) <= TRIM * s0
    if keep.sum() >= 8:
        line = reference_line(col / s, m / s, ml / s, keep)
    a, eps, mm, cm, vl = line
    dev = col - s * (a + eps * (m / s - mm))
    a, mm, cm, vl = a * s, mm * s, cm * s * s, vl * s * s
    sigma = math.sqrt(np.mean(dev[keep] ** 2))
    clipped = np.clip(dev, -TRIM * s0, TRIM * s0)
    b = min(KBLOCK, col.size // 20)
    nb = col.size // b
    kappa = b * np.mean(clipped[: nb * b].reshape(nb, b).mean(axis=1) ** 2) / sigma ** 2
    excess = np.mean((dev[keep] / sigma) ** 4) - 3.0
    return sigma, np.array([a, mm, cm + mm * mm, a * mm + eps * cm, vl + mm * mm]), kappa, excess


def test_calibration_gives_the_statistics_of_a_plain_numpy_reference():
    rng = np.random.default_rng(21)
    n, fs = 800, 1000.0
    groups = [np.arange(0, 7), np.arange(7, 12)]
    common = 0.3 * np.sin(2 * np.pi * 3.0 * np.arange(n) / fs)
    e = rng.standard_normal((n, 12))
    noise = np.empty_like(e)
    noise[0] = e[0]
    for k in range(1, n):  # a low-pass chip: correlated samples, κ and κ_R above 1
        noise[k] = 0.5 * noise[k - 1] + e[k]
    level = rng.uniform(0.5, 2.0, 12) * 0.01
    y = 5.0 + common[:, None] * (1 + rng.uniform(-0.01, 0.01, 12)) + noise * level
    y[:, 9] = 5.02  # stuck channel of the second axis
    y[rng.integers(0, n, 6), 3] += 40 * level[3]  # spikes
    y[:, 5] = np.round(y[:, 5] / 0.004) * 0.004  # a coarse ADC: repeats and ties
    valid = rng.random((n, 12)) > 0.04
    valid[100:140, 8:11] = False  # rows of the second axis with fewer than 3 valid channels
    valid[:, 11] &= np.arange(n) % 7 != 0
    y[~valid] = np.nan

    th = calibrate(y, valid, groups, fs, FDISettings())

    cons = reference_consensus(y, valid, groups)
    r = y - cons
    ref = [reference_channel(r, cons, j) for j in range(12)]
    sigma = np.array([s for s, *_ in ref])
    # (to the rounding of sums taken in another order)
    assert np.allclose(1.0 / th.inv_sigma, sigma, rtol=1e-10, atol=0)
    inv = 1.0 / sigma
    moments = np.stack([mo for _, mo, _, _ in ref], axis=1) * np.stack([inv, inv, inv ** 2, inv ** 2, inv ** 2])
    assert np.allclose(th.regression, moments, rtol=1e-9, atol=1e-9)
    kappa_ch = np.array([k for *_, k, _ in ref])
    excess_ch = np.array([x for *_, x in ref])
    R = subblock_rows(fs)
    means = np.array([[np.mean(v[np.isfinite(v)]) if np.isfinite(v).any() else np.nan for v in
                       r[q * R:(q + 1) * R].T] for q in range(n // R)])
    kr_ch = np.array([R * np.var(c[np.isfinite(c)], ddof=1) for c in means.T]) / sigma ** 2
    for g in groups:
        k_hat = np.median(kappa_ch[g])
        se = math.sqrt(2.0 / (n // KBLOCK)) / math.sqrt(len(g))
        assert k_hat > 1.0 + 3.0 * se  # the correlation is seen, so κ is the pooled median
        assert th.kappa[g] == pytest.approx(np.full(len(g), k_hat), rel=1e-10)
        assert th.excess[g] == pytest.approx(np.full(len(g), max(0.0, np.median(excess_ch[g]))), rel=1e-9, abs=1e-12)
        assert th.kappa_sub[g] == pytest.approx(np.full(len(g), max(np.median(kr_ch[g]), 1.0 / R)), rel=1e-10)
    runs = []
    for j in range(12):
        v = y[valid[:, j], j]
        runs.append(repeat_run((np.sum(v[1:] == v[:-1]) + 1.0) / (v.size - 1 + 2.0), FDISettings().p_stuck))
    assert list(th.stuck_run) == runs
    assert th.stuck_run[9] == 40 and th.stuck_run[5] > th.stuck_run[4]  # (p_rep capped at ½ on the stuck one)
    assert th.offset_rows.tolist() == [int(np.isfinite(r[:, j]).sum()) for j in range(12)]
