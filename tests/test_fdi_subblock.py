"""The one-pass sub-block statistics of the channel monitors (fusion/fdi_kernel.py
``subblock_sums``, docs/fdi.md §7): against numpy's reductions over the same rows, sub-blocks
aligned on the absolute row index, and the same bits whatever the block boundaries."""

import numpy as np
import pytest

from fusion.fdi import subblock_rows


def reference(y, valid, offset, row0, rows):
    """numpy per completed sub-block (absolute alignment from row ``row0``; the first one holds only
    the rows from ``row0`` on): count, sum, sum of squares, min, max of y − offset over the valid
    samples; and the first boundary."""
    n, c = y.shape
    starts = [k for k in range(n) if (row0 + k) % rows == 0]
    first = starts[0] if starts else n
    out = []
    for s in ([first - rows] if first > 0 else []) + starts:
        if s + rows > n:
            break
        d = y[max(s, 0):s + rows] - offset
        v = valid[max(s, 0):s + rows]
        dz = np.where(v, d, 0.0)
        out.append((v.sum(0), dz.sum(0), (dz * dz).sum(0), np.where(v, d, np.inf).min(0),
                    np.where(v, d, -np.inf).max(0)))
    return out, first


def data(n=5000, c=7, seed=3):
    rng = np.random.default_rng(seed)
    y = 0.5 + 0.02 * rng.standard_normal((n, c)) + np.linspace(0, 0.1, n)[:, None]
    valid = rng.random((n, c)) > 0.05
    valid[1000:1200, 2] = False  # a column with whole sub-blocks of nothing valid
    # invalid samples may hold anything: neither NaN nor a far value may leak into the statistics
    y[~valid] = np.where(rng.random(int((~valid).sum())) < 0.5, np.nan, rng.choice([-1e3, 1e3], int((~valid).sum())))
    return np.asfortranarray(y), np.asfortranarray(valid), np.full(c, 0.5) + 0.001 * np.arange(c)


def run(kernel, y, valid, offset, row0, rows, cuts):
    """Feed the rows in pieces ending at ``cuts``: every completed sub-block, stacked."""
    c = y.shape[1]
    acc_n = np.zeros(c, np.int64)
    acc = np.zeros((4, c))
    acc[2], acc[3] = np.inf, -np.inf
    got_n, got = [], []
    a = 0
    for e in list(cuts) + [y.shape[0]]:
        out_n = np.zeros((y.shape[0] // rows + 2, c), np.int64)
        out = np.zeros((4, out_n.shape[0], c))
        done = kernel(np.asfortranarray(y[a:e]), np.asfortranarray(valid[a:e]), offset, row0 + a, rows,
                      acc_n, acc, out_n, out)
        got_n.append(out_n[:done])
        got.append(out[:, :done])
        a = e
    return np.concatenate(got_n), np.concatenate(got, axis=1), acc_n, acc


@pytest.mark.parametrize("row0, rows", [(0, 64), (37, 64), (5, 1), (1000, 16)])
def test_subblock_sums_match_numpy_and_any_block_split(row0, rows):
    from fusion.fdi_kernel import subblock_sums

    y, valid, offset = data()
    ref, first = reference(y, valid, offset, row0, rows)
    whole_n, whole, acc_n, acc = run(subblock_sums, y, valid, offset, row0, rows, [])
    assert whole_n.shape[0] == len(ref) > 0
    for b, (cnt, s1, s2, lo, hi) in enumerate(ref):
        np.testing.assert_array_equal(whole_n[b], cnt)
        np.testing.assert_allclose(whole[0, b], s1, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(whole[1, b], s2, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(whole[2, b], lo)
        np.testing.assert_array_equal(whole[3, b], hi)
    # the column with nothing valid in rows 1000..1199: its whole sub-blocks there are empty
    lead = 1 if first > 0 else 0  # the short sub-block before the first boundary
    inside = [b for b in range(len(ref)) if 1000 <= first + (b - lead) * rows and first + (b - lead + 1) * rows <= 1200]
    assert inside and all(whole_n[b, 2] == 0 and whole[2, b, 2] == np.inf and whole[3, b, 2] == -np.inf
                          for b in inside)
    # the open sub-block at the end is carried: its rows are the last ones after the last boundary
    tail = (y.shape[0] - first) % rows if first < y.shape[0] else y.shape[0]
    np.testing.assert_array_equal(acc_n, valid[y.shape[0] - tail:].sum(0))
    # any split of the rows into blocks gives the same bits
    rng = np.random.default_rng(row0 + rows)
    for cuts in ([1, 2, 3], sorted(rng.choice(np.arange(1, y.shape[0]), 40, replace=False)), [777, 1554, 2331]):
        part_n, part, pacc_n, pacc = run(subblock_sums, y, valid, offset, row0, rows, cuts)
        np.testing.assert_array_equal(part_n, whole_n)
        assert part.tobytes() == whole.tobytes()
        np.testing.assert_array_equal(pacc_n, acc_n)
        assert pacc.tobytes() == acc.tobytes()


def test_subblock_rows_is_the_largest_power_of_two_within_5_ms():
    assert subblock_rows(20_000.0) == 64  # 100 rows in 5 ms → 64 (3.2 ms)
    assert subblock_rows(12_800.0) == 64  # exactly 64 rows in 5 ms
    assert subblock_rows(1_000.0) == 4
    assert subblock_rows(200.0) == 1
    assert subblock_rows(100.0) == 1  # half a row in 5 ms: at least 1
    for fs in (50.0, 333.0, 8000.0, 26_667.0):
        s = subblock_rows(fs)
        assert s & (s - 1) == 0 and (s == 1 or s / fs <= 0.005 < 2 * s / fs)


def test_the_monitors_pass_matches_plain_python_row_by_row():
    """fusion.fdi_kernel._subblock_pass on 13 columns (its last group of columns narrower than the
    eight it runs at once) and sub-blocks of several lengths: each column's sum taken row after row
    (the same bits), the exact extremes of the deviations from the axis' trend (NaN slope: none),
    the invalid or STALE samples and the repeats, against plain Python over the same rows."""
    from fusion.fdi_kernel import _subblock_pass

    rng = np.random.default_rng(5)
    n, c = 300, 13
    y = np.asfortranarray(np.round(rng.normal(0.0, 1.0, (n, c)), 1))  # coarse: ties and repeats
    y[10:40, 3] = 0.0
    y[12:18, 3] = -0.0
    y[:, 6] = -np.abs(y[:, 6])  # a column all negative
    valid = np.asfortranarray(rng.random((n, c)) > 0.02)
    keep = np.arange(1, c + 1, dtype=np.int64)
    status = np.zeros((n, c + 2), np.uint8)
    status[150, keep[4]] = 8
    status[151, 0] = 8  # a column not monitored: never counted
    offset = rng.normal(0.0, 0.1, c)
    slope = np.array([0.003, np.nan])
    grp = (np.arange(c) % 2).astype(np.int64)
    out = [np.empty(c, np.int64), np.empty(c), np.empty(c), np.empty(c), np.empty(c, np.int64)]
    for a, e in ((0, 100), (100, 164), (164, 300)):
        last = y[a - 1].copy() if a else np.full(c, np.nan)
        _subblock_pass(y, valid.view(np.uint8), status, keep, 8, a, e, offset, slope, grp, last, *out)
        bad, t1, lo, hi, nrep = out
        m = e - a
        cen = 0.5 * (m - 1)
        for j in range(c):
            sl = 0.0 if np.isnan(slope[grp[j]]) else float(slope[grp[j]])
            col = [float(v) for v in y[a:e, j]]
            s = 0.0
            for v in col:
                s += v - float(offset[j])
            dev = [(v - float(offset[j])) - sl * (i - cen) for i, v in enumerate(col)]
            stale = sum(int(status[k, keep[j]] & 8 != 0) for k in range(a, e))
            reps = sum(col[i] == col[i - 1] for i in range(1, m)) + int(col[0] == last[j])
            assert t1[j] == s and lo[j] == min(dev) and hi[j] == max(dev), (a, j)
            assert bad[j] == m - int(valid[a:e, j].sum()) + stale and nrep[j] == reps, (a, j)
