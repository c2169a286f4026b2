"""Sample blocks of one array with the truth and fused estimates at the same instants.

The log keeps samples, truth and estimates on separate topics (each re-blocked
on the same grid, estimates possibly starting later). :func:`aligned` streams
them together: for every sample block it yields the truth rows and estimate
rows whose timestamps equal the block's, NaN where a stream has no row.
Memory is bounded by a few blocks.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from hil.block import SampleBlock


class _Follower:
    """Rows of a secondary stream, pulled as far as the primary stream has gone.

    ``interpolate``: rows at other instants are interpolated linearly (the truth
    of an I2C recording is on the model's grid, the samples on the times the
    driver reconstructs from FIFO counts); otherwise only equal times match.
    """

    def __init__(self, blocks, width: int, interpolate: bool = False) -> None:
        self._it = iter(blocks)
        self.width = width
        self.interpolate = interpolate
        self._t = np.empty(0, np.int64)
        self._v = np.empty((0, width))
        self._done = False

    def rows_at(self, t: np.ndarray) -> np.ndarray:
        # the blocks pulled are joined once: a long sample block spans many
        # secondary blocks, and joining them one by one copied the rows again each time
        ts, vs = [self._t], [self._v]
        last = self._t[-1] if self._t.size else None
        while not self._done and (last is None or last < t[-1]):
            try:
                b = next(self._it)
            except StopIteration:
                self._done = True
                break
            ts.append(b[0])
            vs.append(b[1])
            if len(b[0]):
                last = b[0][-1]
        if len(ts) > 1:
            self._t = np.concatenate(ts)
            self._v = np.concatenate(vs)
        out = np.full((t.size, self.width), np.nan)
        if self._t.size and self.interpolate:
            inside = (t >= self._t[0]) & (t <= self._t[-1])
            for k in range(self.width):
                out[inside, k] = np.interp(t[inside], self._t, self._v[:, k])
            # Keep the last row at or before t[-1]: later rows interpolate from it.
            cut = max(0, int(np.searchsorted(self._t, t[-1], side="right")) - 1)
            self._t, self._v = self._t[cut:], self._v[cut:]
        elif self._t.size:
            i = np.searchsorted(self._t, t)
            ok = i < self._t.size
            ok[ok] = self._t[i[ok]] == t[ok]
            out[ok] = self._v[i[ok]]
            cut = np.searchsorted(self._t, t[-1], side="right")
            self._t, self._v = self._t[cut:], self._v[cut:]
        return out


def follow(blocks, width: int, interpolate: bool = False) -> _Follower:
    """A stream of ``(t_ns, rows[n, width])`` blocks, read as far as asked:
    ``.rows_at(t)`` gives the rows at the times ``t`` (increasing over calls),
    NaN where the stream has none (linear interpolation when ``interpolate``)."""
    return _Follower(blocks, width, interpolate)


def aligned(reader, array: str, *, truth: bool = True, method: str | None = None
            ) -> Iterator[tuple[SampleBlock, np.ndarray | None, np.ndarray | None]]:
    """(block, truth[n, 3] in x/y/z order or None, estimates[n, axes] or None) per sample block.

    Truth rows are interpolated to the sample times (NaN outside the truth's
    span); estimate rows match by equal time (NaN where there is none). The sample
    blocks are the reader's ``row_blocks`` (many messages' rows joined)."""
    tr = None
    if truth:
        first = next(iter(reader.truth()), None)
        if first is not None:
            order = [first.axes.index(a) if a in first.axes else None for a in "xyz"]

            def xyz(values, order=order):
                out = np.full((values.shape[0], 3), np.nan)
                for k, j in enumerate(order):
                    if j is not None:
                        out[:, k] = values[:, j]
                return out

            tr = _Follower(((b.t_ns, xyz(b.values)) for b in reader.truth()), 3, interpolate=True)
    est = None
    if method is not None:
        blocks = reader.estimates(array, method)
        first = next(blocks, None)
        if first is not None:
            def chain(first=first, rest=blocks):
                yield first.t_ns, first.value
                for b in rest:
                    yield b.t_ns, b.value

            est = _Follower(chain(), len(first.axes))
    for block in reader.row_blocks(array):
        yield (block,
               tr.rows_at(block.t_ns) if tr is not None else None,
               est.rows_at(block.t_ns) if est is not None else None)
