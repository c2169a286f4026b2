"""Emulated chips fed by the truth model + sensor error model (``hil.emulator``).

An :class:`~drivers.emulated.EmulatedGyro` asks its source for
``rates(t0_ns, n, odr_hz)``: ``n`` rows of rad/s at ``t0_ns + floor(i·1e9/odr)``.
:class:`ModelHub` answers these for a whole bench: chips of one ODR form a
group served by one :class:`hil.emulator.EmulatedArray` (the scenario with
``output = "rate"``, axes x, y, z, one gyro per chip, sampled at that ODR), so
the chips of a group share one truth integration where their coefficients
are equal, and one seed draws every error of the bench.

Emulator sample ``k`` of a group is the value at ``origin_ns + (k + 1)/odr``
of the bus clock; a chip sample at ``t`` gets the emulator row nearest ``t``.  Rows are
made in numpy batches and buffered, so chips read at different times get the
same stream: rows are kept from the oldest row a live chip still reads (a
chip that has not asked for ``history_s`` is no longer waited for).  The true
Ω of the fastest group is kept for the log (:meth:`ModelHub.take_truth`).
"""

from __future__ import annotations

import numpy as np

from hil.emulator import EmulatedArray, Truth
from hil.scenario import Scenario

__all__ = ["ModelHub", "ChipFeed"]


class _Group:
    def __init__(self, scenario: Scenario, odr: float, names: list[str], seed: int,
                 history_s: float, keep_truth: bool, origin_ns: int):
        sc = scenario.with_changes(gyros=len(names), axes=("x", "y", "z"), sample_rate=float(odr),
                                   output="rate", faults=())
        self.emu = EmulatedArray(sc, seed=seed, array="model")
        self.origin = int(origin_ns)  # bus time of the emulator's t = 0
        self.odr = float(odr)
        self.names = list(names)
        self.base = 0  # emulator index of buf[0]
        self.buf = np.zeros((0, 3 * len(names)))
        self.history = max(1, int(history_s * odr))
        self.cursors: dict[int, int] = {}
        self.keep_truth = keep_truth
        self._truth: list[Truth] = []
        self.min_batch = max(1, int(round(0.25 * odr)))
        self.max_batch = max(1, int(round(odr)))  # at most 1 s of rows per truth-model call

    @property
    def end(self) -> int:
        return self.base + self.buf.shape[0]

    def _generate(self, k_end: int, keep: int) -> None:
        """Rows up to ``k_end``, at most ``max_batch`` at a time: a chip read after a
        long stall of the host (its FIFO overflowed) asks for rows far ahead, and the
        truth model's temporaries grow with the batch (80 kHz internal steps: about
        1 GB for 200 s at once), so rows below ``keep`` that no live chip reads are
        dropped between batches."""
        while self.end < k_end:
            block, truth = self.emu.read(min(max(k_end - self.end, self.min_batch), self.max_batch))
            self.buf = np.concatenate([self.buf, block.values]) if self.buf.shape[0] else block.values
            if self.keep_truth:
                self._truth.append(Truth(truth.t_ns + self.origin, truth.omega))
            if self.end < k_end:
                self._trim(keep)

    def _trim(self, keep: int | None = None) -> None:
        live = [k for k in self.cursors.values() if k >= self.end - self.history]
        # a margin below the oldest cursor: a chip may look one sample back (stuck data);
        # never past the rows made so far, nor past ``keep`` (the rows being asked for)
        low = min(min(live) if live else self.end, self.end, self.end if keep is None else keep) - self.min_batch
        self.cursors = {f: k for f, k in self.cursors.items() if k >= self.end - self.history}
        drop = low - self.base
        if drop > 0 and drop * 2 >= self.buf.shape[0]:
            self.buf = self.buf[drop:].copy()
            self.base = low

    def rows(self, k: np.ndarray, col: int) -> np.ndarray:
        """Rows ``k`` (emulator indices, ascending) of chip ``col``: float64[n, 3]."""
        if k.size == 0:
            return np.zeros((0, 3))
        self._generate(int(k[-1]) + 1, int(k[0]))
        idx = np.clip(k - self.base, 0, None)  # rows no longer kept: the oldest kept row
        return self.buf[idx, 3 * col:3 * col + 3]

    def take_truth(self, until_ns: int) -> list[Truth]:
        out, keep = [], []
        for tr in self._truth:
            n = int(np.searchsorted(tr.t_ns, until_ns, side="right"))
            if n == tr.t_ns.shape[0]:
                out.append(tr)
            elif n > 0:
                out.append(Truth(tr.t_ns[:n], tr.omega[:n]))
                keep.append(Truth(tr.t_ns[n:], tr.omega[n:]))
            else:
                keep.append(tr)
        self._truth = keep
        return out


class ChipFeed:
    """The source of one emulated chip: ``rates(t0_ns, n, odr_hz)`` from its group."""

    def __init__(self, group: _Group, col: int, name: str):
        self.group = group
        self.col = col
        self.name = name
        self._next_t = None  # (t0 of the request that would continue the last one, its k)

    def rates(self, t0_ns: int, n: int, odr_hz: float) -> np.ndarray:
        g = self.group
        if n <= 0:
            return np.zeros((0, 3))
        period = 1e9 / odr_hz
        if abs(odr_hz - g.odr) > 1e-9 * g.odr:
            # not the configured ODR (a chip sampling at its reset rate before it is
            # configured): the nearest rows of the group's stream, no bookkeeping
            t = t0_ns - g.origin + np.floor(np.arange(n) * period)
            k = np.maximum(np.rint(t * (g.odr / 1e9)).astype(np.int64) - 1, g.base)
            return g.rows(k, self.col).copy()
        nt = self._next_t
        if nt is not None and abs(t0_ns - nt[0]) <= 2:
            k0 = nt[1]  # continues the previous request: no rounding at the seam
        else:
            k0 = max(int(round((t0_ns - g.origin) * g.odr / 1e9)) - 1, 0)
        self._next_t = (t0_ns + int(np.floor(n * period)), k0 + n)
        g.cursors[id(self)] = k0
        out = g.rows(np.arange(k0, k0 + n, dtype=np.int64), self.col).copy()
        g._trim()
        return out


class ModelHub:
    """Every emulated chip's source for a bench: one model group per ODR.

    ``chips``: ``[(name, odr_hz), ...]`` in bench order; ``scenario`` gives the
    stimulus, error model, coefficients and spread; ``seed`` every draw.  The
    same chips, scenario and seed give the same rows, whatever the polling.
    """

    def __init__(self, scenario: Scenario, chips: list[tuple[str, float]], *, seed: int = 0,
                 history_s: float = 10.0, origin_ns: int = 0):
        odrs = sorted({float(o) for _, o in chips})
        self.scenario = scenario
        self.seed = int(seed)
        self.groups: dict[float, _Group] = {}
        self.feeds: dict[str, ChipFeed] = {}
        for gi, odr in enumerate(odrs):
            names = [n for n, o in chips if float(o) == odr]
            gseed = int(np.random.SeedSequence([self.seed, gi]).generate_state(1, np.uint64)[0])
            grp = _Group(scenario, odr, names, gseed, history_s, keep_truth=(odr == odrs[-1]),
                         origin_ns=origin_ns)
            self.groups[odr] = grp
            for col, n in enumerate(names):
                self.feeds[n] = ChipFeed(grp, col, n)

    def feed(self, name: str) -> ChipFeed:
        return self.feeds[name]

    def table(self, name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The first ``n`` rows of chip ``name``'s stream: (bus times int64[n], rad/s float64[n, 3]).

        For checks against a recording: call it on a fresh hub (one that fed
        no chips), since rows a hub has dropped are not kept."""
        f = self.feeds[name]
        g = f.group
        k = np.arange(n, dtype=np.int64)
        t = g.origin + np.round((k + 1) * (1e9 / g.odr)).astype(np.int64)
        return t, g.rows(k, f.col).copy()

    def take_truth(self, until_ns: int) -> list[Truth]:
        """True Ω (x, y, z) at the fastest group's instants up to ``until_ns``."""
        out = []
        for g in self.groups.values():
            if g.keep_truth:
                out += g.take_truth(until_ns)
        return out

    def describe(self) -> dict:
        sc = self.scenario
        spread = ",".join(f"{k}={v:g}" for k, v in sc.spread) or "none"
        return {"scenario": sc.name or "inline", "seed": str(self.seed), "spread": spread,
                "groups": ",".join(f"{o:g}Hz:{len(g.names)}" for o, g in self.groups.items())}
