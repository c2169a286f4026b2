"""Bounded memory of the streaming report (issue 18): the plot trace is a min/max per
column, and the per-block updates keep nothing of the blocks they were given."""

import tracemalloc

import numpy as np
import pytest

from fusion.report import MinMaxTrace, ReportBuilder


@pytest.mark.parametrize("total, columns, piece", [(10_000, 100, 333), (10_007, 64, 1), (50, 200, 7)])
def test_min_max_trace_equals_the_extremes_of_each_column(total, columns, piece):
    rng = np.random.default_rng(1)
    v = rng.normal(size=total)
    v[4321 % total] = 40.0   # one spike: a min/max trace keeps it, every-d-th-row decimation would not
    t = np.arange(total, dtype=np.int64) * 10_000_000 + 5
    tr = MinMaxTrace(total, columns)
    for a in range(0, total, piece):
        tr.add(t[a:a + piece], v[a:a + piece])
    got_t, got_v = tr.points()
    w = -(-total // columns)   # rows per column
    starts = np.arange(0, total, w)
    ref_lo = np.array([v[a:a + w].min() for a in starts])
    ref_hi = np.array([v[a:a + w].max() for a in starts])
    assert np.array_equal(got_t, np.repeat(t[starts], 2))
    assert np.array_equal(got_v[0::2], ref_lo) and np.array_equal(got_v[1::2], ref_hi)
    assert got_v.max() == 40.0
    assert got_t.size <= 2 * columns


def _grown_by_updates(rows: int, chunk: int = 1024, channels: int = 4) -> int:
    """Bytes still held after streaming ``rows`` rows, beyond what the builder
    allocated when it was made."""
    rng = np.random.default_rng(2)
    tracemalloc.start()
    try:
        b = ReportBuilder("a", [f"g{i}.z" for i in range(channels)], 100.0, rows, has_reference=True, draws=1,
                          fused_name="ekf")
        base = tracemalloc.get_traced_memory()[0]
        for a in range(0, rows, chunk):
            n = min(chunk, rows - a)
            t = (np.arange(a, a + n, dtype=np.int64) + 1) * 10_000_000
            b.update(rng.normal(0, 1e-3, (n, channels)), t, rng.normal(0, 1e-4, n), rng.normal(0, 1e-3, n))
        grown = tracemalloc.get_traced_memory()[0] - base
        b.close()
    finally:
        tracemalloc.stop()
    return grown


def test_updates_hold_nothing_per_block():
    # 100 and 400 blocks: a reference kept per block (a view of a block's array in a
    # plot buffer, say) would hold 32 KB+ per block, 3+ MB more for the longer record.
    _grown_by_updates(8 * 1024)   # compiles the kernels (numba) outside the measurement
    short, long = _grown_by_updates(100 * 1024), _grown_by_updates(400 * 1024)
    assert long < 256 * 1024, long
    assert abs(long - short) < 64 * 1024, (short, long)
