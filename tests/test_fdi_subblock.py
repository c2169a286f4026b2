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
