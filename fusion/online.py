"""Fusion as a stream of blocks: the one code path for recording and replay.

:class:`FusionSink` is a recorder sink (hil.recorder): ``process(block)`` gives
the estimates of every block as it arrives, ``flush()`` the rows held back at
the end. ``hil record --fuse M`` hands it the blocks the devices deliver;
``hil fuse RUN.mcap`` hands it the blocks read back from the log. A Fuser gives
the same bits whatever the block boundaries, so both give the same estimates.

With fault detection (``fdi=``, fusion/fdi.py) the sink also returns the
per-row channel mask as an EstimateBlock of method ``fdi_mask`` (one column per
channel, the mask bits as numbers; variance 0), logged on
``/fused/<array>/fdi_mask`` after the estimates, and keeps the exclusions and
re-admissions for :meth:`FusionSink.take_events` (logged on ``/events``).
"""

from __future__ import annotations

import numpy as np

from hil.block import STATES_SUFFIX, EstimateBlock, SampleBlock
from hil.errors import BadInput
from hil.events import Event
from hil.protocols import Sink

from fusion.fdi import EVENT_KIND, MASK_METHOD


def block_rate(block: SampleBlock) -> float | None:
    """Sample rate from the median spacing of a block's timestamps (None if < 2 rows)."""
    if block.n < 2:
        return None
    d = np.diff(block.t_ns)
    d = d[d > 0]
    return 1e9 / float(np.median(d)) if d.size else None


class FusionSink(Sink):
    """Fuse every array (or those named in ``arrays``) with one method, block by block.

    Arrays of truth-model states (``STATES_SUFFIX``) are left alone unless named."""

    def __init__(self, method: str, *, arrays=None, rates: dict | None = None, **settings) -> None:
        from fusion.api import METHODS

        if method not in METHODS:
            raise BadInput(f"unknown fusion method {method!r} (methods: {', '.join(METHODS)})")
        self.method = method
        self.arrays = None if arrays is None else set(arrays)
        self.rates = dict(rates or {})
        self.settings = settings
        self._fusers = {}
        self._waiting: dict[str, list[SampleBlock]] = {}
        self.diagnostics: dict[str, dict] = {}
        self.estimates = 0
        self._events: list = []
        self.decisions: dict[str, list] = {}  # array -> every fusion.fdi.Decision so far

    def _fuser(self, block: SampleBlock):
        f = self._fusers.get(block.array)
        if f is not None:
            return f
        rate = self.rates.get(block.array) or block_rate(block)
        if rate is None:
            return None
        from fusion.api import Fuser

        f = self._fusers[block.array] = Fuser(self.method, block.channels, sample_rate=rate,
                                              array=block.array, units=block.units, **self.settings)
        return f

    def fuser(self, array: str):
        """The :class:`fusion.api.Fuser` of an array (None before its first rows)."""
        return self._fusers.get(array)

    def process(self, block: SampleBlock) -> list[EstimateBlock]:
        if (block.array not in self.arrays) if self.arrays is not None else block.array.endswith(STATES_SUFFIX):
            return []
        if block.array not in self._fusers:
            # The rate comes from the first rows; a one-row first block waits for the next.
            from hil.block import concat

            pending = self._waiting.pop(block.array, []) + [block]
            block = concat(pending) if len(pending) > 1 else block
            if self._fuser(block) is None:
                self._waiting[block.array] = [block]
                return []
        return self._out(block.array, self._fusers[block.array].process(block))

    def flush(self) -> list[EstimateBlock]:
        out = []
        for array, blocks in list(self._waiting.items()):
            raise BadInput(f"array {array!r}: a single sample cannot be fused (no sample rate)")
        for array, f in self._fusers.items():
            out += self._out(array, f.flush())
        return out

    def take_events(self) -> list[Event]:
        """The FDI decisions since the last call, as /events entries (source: the array)."""
        out, self._events = self._events, []
        return out

    def _out(self, array: str, res) -> list[EstimateBlock]:
        if res.diagnostics:
            self.diagnostics[array] = res.diagnostics
        blocks = [b for b in (res.estimates, *res.extra.values()) if b.n]
        self.estimates += sum(b.n for b in blocks)
        if res.mask is not None and res.mask.shape[0]:
            est = res.estimates
            channels = self._fusers[array].avg.all_channels
            blocks.append(EstimateBlock(array, MASK_METHOD, channels, est.t_ns, res.mask.astype(np.float64),
                                        np.zeros(res.mask.shape)))
        if res.decisions:
            self.decisions.setdefault(array, []).extend(res.decisions)
            self._events += [Event(d.t_ns, EVENT_KIND, d.text(), "warn" if d.action == "exclude" else "info",
                                   array) for d in res.decisions]
        return blocks
