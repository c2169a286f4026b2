"""The characterisation report (``hil report``): Allan deviation, IEEE 952 coefficients,
improvement against N, spec check.

Series: every channel, the array average (equal weights) and, when the log
holds fused estimates (or a method is asked for), the fused output. Each series
is streamed block by block through :class:`fusion.allan.StreamingAllan`, so the
memory does not grow with the record length.

What is analysed: the rate in rad/s (z/S for demodulator channels). When the log
has a reference (the truth Ω of emulated runs), the Allan deviation and the MSE
are taken of the *error* Ω̂ − Ω, so a moving stimulus does not hide the noise;
without one, of the rate itself (a static bench).

Improvement against N: for k = 1 … N, ``draws`` random k-channel subsets are
averaged; for each k the report gives the MSE of the subset average against the
reference (against its own mean without one) and its ARW, beside the 1/k and
1/√k lines of independent noise.

This module holds pure functions and small classes on arrays; reading the log
and writing files are passed in (the CLI composes them with replay).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from hil.errors import BadInput
from hil.paths import write_text

JSON_VERSION = 1
#: Coefficient keys of a report and a spec (NoiseCoefficients.in_units names).
COEFF_KEYS = ("Q_urad", "N_deg_per_sqrt_h", "N_rad_per_s_sqrt_hz", "B_deg_per_h", "K_deg_per_h_sqrt_h",
              "K_rad_per_s2_sqrt_hz", "R_deg_per_h2")
#: Points kept per series for the time-series plot: a minimum and a maximum for
#: each of PLOT_POINTS / 2 columns (more than the plot's ~900 pixel columns).
PLOT_POINTS = 4000
#: Largest averaging factor (samples) whose Allan sums are kept in memory; longer
#: τ are read back from a temporary file of the running phase (docs/allan.md, cost model).
RING_M = 1 << 14


class MinMaxTrace:
    """A time series decimated while it streams: the minimum and maximum of each of
    ``columns`` runs of consecutive rows, so every excursion stays visible in the plot
    and the memory is fixed by ``columns`` (``total_rows``: the most rows expected).

        tr = MinMaxTrace(total_rows=1_000_000)
        tr.add(t_ns, v)              # repeatedly, in time order
        t, v = tr.points()           # 2 points per column: (t, min), (t, max)
    """

    def __init__(self, total_rows: int, columns: int = PLOT_POINTS // 2) -> None:
        self.width = max(1, -(-int(total_rows) // int(columns)))
        n = -(-int(total_rows) // self.width)
        self.t = np.zeros(n, np.int64)
        self.lo = np.full(n, np.inf)
        self.hi = np.full(n, -np.inf)
        self.filled = np.zeros(n, np.bool_)
        self.rows = 0

    def add(self, t_ns: np.ndarray, v: np.ndarray) -> None:
        if v.size == 0:
            return
        col = np.minimum((self.rows + np.arange(v.size)) // self.width, self.t.size - 1)
        starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
        c = col[starts]
        new = ~self.filled[c]
        self.t[c[new]] = t_ns[starts[new]]
        self.filled[c] = True
        self.lo[c] = np.minimum(self.lo[c], np.minimum.reduceat(v, starts))
        self.hi[c] = np.maximum(self.hi[c], np.maximum.reduceat(v, starts))
        self.rows += v.size

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        f = self.filled
        return np.repeat(self.t[f], 2), np.column_stack([self.lo[f], self.hi[f]]).ravel()


@dataclass
class _Series:
    name: str
    kind: str  # "channel" | "average" | "fused" | "subset"
    allan: object
    sq_sum: float = 0.0
    count: int = 0
    total: float = 0.0
    trace: MinMaxTrace | None = None

    def add(self, e: np.ndarray) -> None:
        if e.size == 0:
            return
        self.allan.update(e)
        # numpy's pairwise sum, not BLAS: a threaded dot product rounds by its thread
        # count, which differs between a process pool and a Dask worker
        self.sq_sum += float(np.sum(np.square(e)))
        self.total += float(e.sum())
        self.count += int(e.size)


def subset_plan(n_channels: int, draws: int, seed: int = 0) -> list[tuple[int, np.ndarray]]:
    """(k, channel indices) for k = 1 … N, ``draws`` distinct random subsets per k
    (fewer when there are fewer distinct subsets), reproducible from ``seed``; the
    index arrays are read-only (one drawing serves every share of a parallel report)."""
    return list(_drawn_subsets(int(n_channels), int(draws), int(seed)))


@functools.lru_cache(maxsize=16)
def _drawn_subsets(n_channels: int, draws: int, seed: int) -> tuple:
    rng = np.random.default_rng(seed)
    plan = []
    for k in range(1, n_channels + 1):
        possible = math.comb(n_channels, k)
        seen = set()
        while len(seen) < min(draws, possible):
            seen.add(tuple(sorted(rng.choice(n_channels, size=k, replace=False).tolist())))
        plan += [(k, np.array(s, np.int64)) for s in sorted(seen)]
    for _k, idx in plan:
        idx.setflags(write=False)
    return tuple(plan)


@dataclass(frozen=True)
class ReportPart:
    """The share of one axis's series a builder accumulates (a task of a parallel
    report): channel columns, the array average, the fused output and subsets (indices
    into :func:`subset_plan`). Every series of a part sees exactly the samples, in the
    same pieces, that it sees in the whole report, so a report assembled from parts
    has the same bits whatever the split."""

    channels: tuple[int, ...]
    average: bool = True
    fused: bool = True
    subsets: tuple[int, ...] = ()

    @classmethod
    def whole(cls, n_channels: int, n_subsets: int) -> "ReportPart":
        return cls(tuple(range(n_channels)), True, True, tuple(range(n_subsets)))


@dataclass(frozen=True)
class _Piece:
    """Rows of one axis prepared once for every builder of it (ReportBuilder.piece)."""

    t_first: int               # the first row's time of the whole stream
    uncovered: int             # rows past the settling window the reference does not cover
    t_ns: np.ndarray           # the rows kept
    err: np.ndarray            # float64[rows, channels]: their error against the reference
    err_t: np.ndarray          # the same, C-contiguous [channels, rows]
    fused_err: np.ndarray | None  # the fused output's error at its finite rows, and their times
    fused_t: np.ndarray | None


class ReportBuilder:
    """Accumulates the statistics of one array's report (or of one :class:`ReportPart`
    of it), block by block.

    ``update(values, t_ns, reference, fused)``: values float64[n, C] in rad/s (every
    channel of the axis, whatever the part); reference float64[n] (truth on the
    channels' axis) or None; fused float64[n] estimate rows at the same instants, or None.
    """

    def __init__(self, array: str, channels, rate: float, total_rows: int, *, has_reference: bool,
                 settle_ns: int = 0, draws: int = 3, seed: int = 0, fused_name: str | None = None,
                 part: ReportPart | None = None) -> None:
        from fusion.allan import StreamingAllan

        self.array = array
        self.channels = tuple(channels)
        self.rate = float(rate)
        self.has_reference = has_reference
        self.settle_ns = int(settle_ns)
        self.total_rows = int(total_rows)
        if self.total_rows < 4:
            raise BadInput(f"array {array!r}: {self.total_rows} samples are too few for an Allan deviation")
        max_m = max(1, 1 << int(math.floor(math.log2(max(1, self.total_rows // 4)))))
        # Subset series only need the short-τ part for their ARW: cap their ring.
        sub_m = min(max_m, max(1, 1 << int(math.floor(math.log2(max(1.0, 100.0 * self.rate))))))

        def acc(mm, block_sums=True):
            return StreamingAllan(self.rate, "octave", max_m=mm, samples=self.total_rows, ring_m=RING_M,
                                  block_sums=block_sums)

        self.plan = subset_plan(len(self.channels), draws, seed)
        self.part = part or ReportPart.whole(len(self.channels), len(self.plan))
        #: the part's channel series by column, the average, the fused output (or None)
        self.chan = {i: _Series(self.channels[i], "channel", acc(max_m)) for i in self.part.channels}
        self.average = _Series("average", "average", acc(max_m)) if self.part.average else None
        self.fused = _Series(fused_name, "fused", acc(max_m)) if fused_name and self.part.fused else None
        # A subset average's block sums (noise identification) are the mean of its
        # channels' block sums: the subsets keep none of their own.
        self.subsets = {j: _Series(f"k{k}:{','.join(map(str, idx))}", "subset", acc(sub_m, False))
                        for j, (k, idx) in enumerate(self.plan) if j in set(self.part.subsets)}
        # their channels, one set after another (fusion.allan.mean_row_sets)
        chosen = [self.plan[j][1] for j in self.subsets]
        self._subset_rows = (np.concatenate(chosen) if chosen else np.empty(0, np.int64),
                             np.cumsum([0] + [len(i) for i in chosen]))
        # the time-series plot: the first eight channels, the average and the fused output
        for i, s in self.chan.items():
            if i < 8:
                s.trace = MinMaxTrace(self.total_rows)
        for s in (self.average, self.fused):
            if s is not None:
                s.trace = MinMaxTrace(self.total_rows)
        self.rows = 0
        self.rows_without_reference = 0
        self.t_first: int | None = None
        self.t_last: int | None = None

    def update(self, values: np.ndarray, t_ns: np.ndarray, reference: np.ndarray | None = None,
               fused: np.ndarray | None = None) -> None:
        self.add_piece(self.piece(values, t_ns, reference, fused))

    def piece(self, values: np.ndarray, t_ns: np.ndarray, reference: np.ndarray | None = None,
              fused: np.ndarray | None = None) -> "_Piece | None":
        """The next rows as every builder of this axis takes them (:meth:`add_piece`),
        prepared once for all of them: checked, the settling window and the rows the
        reference does not cover left out, the error against the reference, and each
        channel's errors as one contiguous row. Every builder of an axis has seen the same
        rows, so any of them prepares the piece for all (the parallel report's shares)."""
        if values.shape[0] == 0:
            return None
        if not np.all(np.isfinite(values)):
            bad = np.argwhere(~np.isfinite(values))[0]
            raise BadInput(f"array {self.array!r}: NaN or infinite sample at row {self.rows + int(bad[0])}, "
                           f"channel {self.channels[int(bad[1])]}")
        t_first = int(t_ns[0]) if self.t_first is None else self.t_first
        # The settling window is left out of every statistic, and so are rows the
        # reference does not cover (counted in ``rows_without_reference``).
        keep = t_ns >= t_first + self.settle_ns
        uncovered = 0
        if reference is not None:
            covered = np.isfinite(reference)
            uncovered = int((keep & ~covered).sum())
            keep &= covered
        if not keep.all():
            values, t_ns = values[keep], t_ns[keep]
            reference = None if reference is None else reference[keep]
            fused = None if fused is None else fused[keep]
        # without a reference the error is the value itself (v − 0 has the bits of v)
        err = values - reference[:, None] if reference is not None else values
        f_err = f_t = None
        if fused is not None:
            # The fused series starts when the filter gives estimates (NaN before).
            ok = np.isfinite(fused)
            f_err = (fused - (reference if reference is not None else 0.0))[ok]
            f_t = t_ns[ok]
        return _Piece(t_first, uncovered, t_ns, err, np.ascontiguousarray(err.T), f_err, f_t)

    def add_piece(self, p: "_Piece | None") -> None:
        """Accumulate a piece from :meth:`piece` (of this builder or another of its axis)."""
        if p is None:
            return
        self.t_first = p.t_first
        self.rows_without_reference += p.uncovered
        if p.t_ns.shape[0] == 0:
            return
        for i, s in self.chan.items():
            e = p.err_t[i]
            s.add(e)
            if s.trace is not None:
                s.trace.add(p.t_ns, e)
        if self.average is not None:
            e = p.err.mean(axis=1)
            self.average.add(e)
            self.average.trace.add(p.t_ns, e)
        if self.subsets:
            from fusion.allan import mean_row_sets

            for s, e in zip(self.subsets.values(), mean_row_sets(p.err_t, *self._subset_rows)):
                s.add(e)
        if self.fused is not None and p.fused_err is not None:
            self.fused.add(p.fused_err)
            self.fused.trace.add(p.fused_t, p.fused_err)
        self.rows += p.t_ns.shape[0]
        self.t_last = int(p.t_ns[-1])

    def part_result(self) -> dict:
        """What this part contributes to the report (picklable, small): its series as
        report dicts keyed by their place (channel column, then average, then fused),
        its channels' block sums per τ (the subsets' noise identification) and its
        subsets' accumulators, their rings dropped."""
        n = len(self.channels)
        placed = [(i, s) for i, s in self.chan.items()]
        placed += [(n, self.average)] if self.average is not None else []
        placed += [(n + 1, self.fused)] if self.fused is not None else []
        series = {place: self._series_dict(s) for place, s in placed if s.allan.n_samples > 0}
        sums = {i: {int(m): s.allan.block_sums(int(m)) for m in s.allan.taus_m()} for i, s in self.chan.items()}
        subsets = {}
        for j, s in self.subsets.items():
            s.allan.drop_ring()
            subsets[j] = s
        return {"rows": self.rows, "rows_without_reference": self.rows_without_reference,
                "series": series, "block_sums": sums, "subsets": subsets}

    def result(self, *, method: str = "slope") -> dict:
        """The report as a JSON-ready dict (docs/report-schema.md); the builder holds
        the whole report (no part)."""
        return assemble_parts(self, [self.part_result()], method=method)

    def _series_dict(self, s: _Series) -> dict:
        from fusion.noise import fit_coefficients, slope_coefficients

        res = s.allan.result()
        if not np.any(res.dev > 0):
            raise BadInput(f"array {self.array!r}, series {s.name}: constant data, no noise to characterise")
        fit = fit_coefficients(res)
        slope = slope_coefficients(res)
        mse = s.sq_sum / s.count if s.count else math.nan
        mean = s.total / s.count if s.count else math.nan
        return {
            "name": s.name, "kind": s.kind,
            "tau": res.taus.tolist(), "sigma": res.dev.tolist(),
            "sigma_lo": res.dev_lo.tolist(), "sigma_hi": res.dev_hi.tolist(), "edf": res.edf.tolist(),
            "coefficients": {"fit": _coeff_dict(fit), "slope": _coeff_dict(slope)},
            "mse": mse if self.has_reference else mse - mean**2,
            "mean": mean,
            "_plot": s.trace.points() if s.trace is not None else (np.empty(0, np.int64), np.empty(0)),
        }

    def close(self) -> None:
        """Delete the Allan accumulators' spill files."""
        for s in [*self.chan.values(), self.average, self.fused, *self.subsets.values()]:
            if s is not None:
                s.allan.close()


def assemble_parts(builder: ReportBuilder, parts: list[dict], *, method: str = "slope", tasks=None,
                   fits: bool = True, slots: int | None = None) -> dict:
    """One axis's report from the :meth:`ReportBuilder.part_result` of parts that
    together cover every series once (``builder``: a builder of that axis, for its
    settings; it need not have seen any data). The subsets' noise is identified and
    their ARW fitted here, from the channels' block sums (the fits on ``tasks``, a
    fusion.cluster task map, when given, over ``slots`` of its workers); ``fits``
    False leaves ``improvement`` None, for :func:`part_improvement` to fill in."""
    series = {}
    for p in parts:
        series.update(p["series"])
    head = max(parts, key=lambda p: p["rows"])
    rows = head["rows"]
    b = builder
    return {
        "version": JSON_VERSION,
        "array": b.array,
        "rate_hz": b.rate,
        "samples": rows,
        "duration_s": rows / b.rate,
        "reference": "truth" if b.has_reference else "none",
        "analysed": "error against the reference" if b.has_reference else "rate",
        "settle_s": b.settle_ns / 1e9,
        "rows_without_reference": head["rows_without_reference"],
        "coefficient_method": method,
        "series": [series[k] for k in sorted(series)],
        "improvement": part_improvement(b, parts, tasks, slots) if fits else None,
    }


def part_improvement(builder: ReportBuilder, parts: list[dict], tasks=None, slots: int | None = None,
                     then=None, shared: bool = False) -> dict:
    """One axis's improvement table from its parts' subsets and channels' block sums
    (the fits spread over ``slots`` of ``tasks``' workers, default all of them;
    ``then``, ``shared``: see :func:`_improvement`)."""
    sums, subsets = {}, {}
    for p in parts:
        sums.update(p["block_sums"])
        subsets.update(p["subsets"])
    return _improvement(builder.plan, [subsets[j] for j in sorted(subsets)], sorted(subsets), sums,
                        builder.has_reference, tasks, slots, then, shared)


def stack_block_sums(sums: dict) -> dict:
    """{m: float64[columns, blocks] | None} from the channels' block sums ``sums``
    {column: {m: block sums | None}}: one array per τ, stacked once for every subset
    (a subset's rows ``[idx]`` are the same values in the same layout as stacking its
    channels' sums, so their mean has the same bits)."""
    return {m: _stack_at(sums, m) for m in (sums[0] if sums else ())}


def _stack_at(sums: dict, m: int):
    """The channels' block sums at τ = m stacked (row i is column i; None where they
    are too few or there are no channels): one value of :func:`stack_block_sums`."""
    first = sums[0] if sums else {}
    if first.get(m) is None:
        return None
    return np.stack([sums[c][m] for c in range(len(sums))])


#: Groups the subsets' fits are cut into when a local pool and this process share
#: them (cluster._PoolMap.shared): about 40 ms of work each on 64 channels.
FIT_GROUPS = 32
#: Block sums stacked by stack_block_sums, by the file a shared fit reads them from:
#: this process's own, and the last one a pool process read.
_SUMS_BY_FILE: dict = {}


#: Longest a pool process waits for the block sums' file this process is writing.
SUMS_WAIT_S = 120.0


def _stacked_sums(sums):
    """``sums``, or the block sums in the file it names (read once per process; the file
    is written beside the fits that need it, so this waits until it is there)."""
    if not isinstance(sums, str):
        return sums
    if sums not in _SUMS_BY_FILE:
        import os
        import pickle
        import time

        deadline = time.monotonic() + SUMS_WAIT_S
        while not os.path.exists(sums):
            if os.path.exists(sums + ".failed") or time.monotonic() > deadline:
                raise RuntimeError(f"{sums}: the channels' block sums were not written for the subsets' fits")
            time.sleep(0.002)
        with open(sums, "rb") as f:
            got = pickle.load(f)
        _SUMS_BY_FILE.clear()
        _SUMS_BY_FILE[sums] = got
    return _SUMS_BY_FILE[sums]


def _write_sums(path: str, sums: dict) -> None:
    """The block sums into ``path``, whole or not at all (a partial file, then a rename;
    on an error a ``.failed`` file beside it where it can, which ends the readers' wait)."""
    import os
    import pickle

    try:
        with open(path + ".part", "wb") as f:
            pickle.dump(sums, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(path + ".part", path)
    except OSError as e:
        try:
            with open(path + ".failed", "w") as f:
                f.write(str(e))
        except OSError:
            pass   # the readers give up after SUMS_WAIT_S


def _subset_rows(job, stacked_at=None) -> list:
    """(k, MSE, ARW) of subsets: job = ([(k, channel indices, accumulator)], the channels'
    block sums stacked by :func:`stack_block_sums` or the file holding them, has_reference);
    ``stacked_at(m)``: instead, each τ's stack made when it is needed (the job's sums unused)."""
    from fusion.noise import fit_coefficients, to_deg_per_sqrt_hour

    subsets, sums, has_reference = job
    if stacked_at is None:
        stacked_at = _stacked_sums(sums).get
    alphas = _alphas_tau_by_tau(subsets, stacked_at)
    rows = []
    for i, (k, idx, s) in enumerate(subsets):
        mse = s.sq_sum / s.count
        if not has_reference:
            mse -= (s.total / s.count) ** 2
        try:
            a = alphas[i]
            if a is None:
                raise BadInput("no noise exponents")
            arw = to_deg_per_sqrt_hour(fit_coefficients(s.allan.result(alphas=a), terms="QNBK").N)
        except BadInput:
            arw = math.nan
        rows.append((k, mse, arw))
    return rows


def _alphas_tau_by_tau(subsets: list, stacked_at) -> list:
    """Each subset average's noise exponents per τ, identified from the mean of its
    channels' block sums (``stacked_at(m)``: their stack at τ = m, :func:`_stack_at`, or
    None), one τ for every subset before the next, so that a stack made on demand is
    held one τ at a time: all of them at once grow with the record (docs/allan.md, cost
    model). None for a subset whose identification failed."""
    from fusion.allan import carry_alphas, identify_noise, mean_rows

    taus = [[int(m) for m in s.allan.taus_m()] for _k, _idx, s in subsets]
    ident: list = [dict() for _ in subsets]
    failed = [False] * len(subsets)
    for m in sorted({m for t in taus for m in t}):
        stacked = stacked_at(m)
        for i, (_k, idx, _s) in enumerate(subsets):
            if m not in taus[i] or failed[i]:
                continue
            try:
                ident[i][m] = None if stacked is None else identify_noise(mean_rows(stacked, idx))
            except BadInput:
                failed[i] = True
        del stacked
    return [None if failed[i] else carry_alphas([ident[i][m] for m in taus[i]]) for i in range(len(subsets))]


def _shared_rows(jobs: list, sums: dict, has_reference: bool, tasks, then) -> list:
    """The rows of ``jobs`` from FIT_GROUPS groups shared by ``tasks``' local pool and
    this process (its ``shared``). The block sums reach the pool once, in a file written
    on a thread while this process starts on its groups (the pool's first group comes
    after a figure)."""
    import shutil
    import tempfile
    import threading
    from pathlib import Path

    g = max(1, min(FIT_GROUPS, len(jobs)))
    folder = tempfile.mkdtemp(prefix="gyrobench-fits-")
    path = str(Path(folder) / "block-sums.pickle")
    _SUMS_BY_FILE[path] = sums
    writer = threading.Thread(target=_write_sums, args=(path, sums), name="report-sums", daemon=True)
    writer.start()
    try:
        parts = tasks.shared(_subset_rows, [(jobs[i::g], path, has_reference) for i in range(g)], then=then)
    finally:
        writer.join()
        _SUMS_BY_FILE.pop(path, None)
        shutil.rmtree(folder, ignore_errors=True)
    rows: list = [None] * len(jobs)
    for i, part in enumerate(parts):
        rows[i::g] = part
    return rows


def _improvement(plan, subsets, order, sums, has_reference, tasks=None, slots: int | None = None,
                 then=None, shared: bool = False) -> dict:
    """The improvement table from the subsets' accumulators (``order``: their indices
    into ``plan``) and the channels' block sums; ``tasks``: a fusion.cluster task map
    the subsets' noise identification and fits are spread over, ``slots`` of its
    workers (default all; in order: the same rows for any); ``shared``: instead shared
    by a local pool and this process as each comes free (the task map's ``shared``);
    ``then()``: work to queue behind the fits (called once they are queued)."""
    jobs = [(plan[j][0], plan[j][1], s) for j, s in zip(order, subsets) if s.count]
    w = 1 if tasks is None else max(1, tasks.workers if slots is None else slots)
    if shared and hasattr(tasks, "shared"):
        rows = _shared_rows(jobs, stack_block_sums(sums), has_reference, tasks, then)
    elif w == 1:   # here: one τ's block sums stacked at a time
        if then is not None:
            then()
        rows = _subset_rows((jobs, None, has_reference), stacked_at=lambda m: _stack_at(sums, m))
    else:
        if then is not None:
            then()
        sums = stack_block_sums(sums)   # one array per τ: stacked once, pickled as one buffer
        # dealt out in turn (the cost grows with k), put back in order
        groups = [(jobs[g::w], sums, has_reference) for g in range(w)]
        rows = [None] * len(jobs)
        for g, part in enumerate(tasks.map(_subset_rows, groups)):
            rows[g::w] = part
    ks_a, mse_a, arw_a = (np.array([r[i] for r in rows]) for i in range(3))
    table = []
    for k in sorted({r[0] for r in rows}):
        sel = ks_a == k
        table.append({"k": int(k), "draws": int(sel.sum()), "mse": float(np.mean(mse_a[sel])),
                      "mse_min": float(np.min(mse_a[sel])), "mse_max": float(np.max(mse_a[sel])),
                      "arw_deg_per_sqrt_h": float(np.nanmean(arw_a[sel])) if np.any(np.isfinite(arw_a[sel]))
                      else math.nan})
    if table:
        m1, a1 = table[0]["mse"], table[0]["arw_deg_per_sqrt_h"]
        for row in table:
            row["mse_ratio"] = m1 / row["mse"] if row["mse"] > 0 else math.nan
            row["arw_ratio"] = a1 / row["arw_deg_per_sqrt_h"] if row["arw_deg_per_sqrt_h"] > 0 else math.nan
    return {"measure": "mse against the reference" if has_reference else "variance about the mean",
            "table": table}


def _coeff_dict(c) -> dict:
    d = {k: (None if not math.isfinite(v) else v) for k, v in c.in_units().items()}
    d["tau_B_s"] = None if not math.isfinite(c.tau_B) else c.tau_B
    d["si"] = {k: (None if not math.isfinite(getattr(c, k)) else float(getattr(c, k))) for k in "QNBKR"}
    # 68 % interval [lo, hi] in SI and τ-range [s] per identified term; why a term is not
    d["interval_si"] = {k: [float(lo), float(hi)] for k, (lo, hi) in c.interval.items()}
    if not c.interval and c.sigma:
        d["interval_si"] = {k: [max(float(getattr(c, k)) - e, 0.0), float(getattr(c, k)) + e]
                            for k, e in c.sigma.items()}
    d["tau_range_s"] = {k: [float(a), float(b)] for k, (a, b) in c.tau_range.items()}
    d["notes"] = dict(c.notes)
    return d


# ----------------------------------------------------------------------------- spec


def load_spec(data: dict, where: str) -> dict:
    """Check a spec's structure: ``[limits.<channels|average|fused|"g03.z">]`` tables of
    ``KEY = max`` or ``KEY = {min = .., max = ..}``, and ``[improvement] min_mse_ratio``."""
    allowed_top = {"limits", "improvement", "method"}
    unknown = set(data) - allowed_top
    if unknown:
        raise BadInput(f"{where}: unknown table {sorted(unknown)[0]!r} (known: limits, improvement, method)")
    limits = data.get("limits", {})
    if not isinstance(limits, dict):
        raise BadInput(f"{where}: limits: expected a table")
    for target, table in limits.items():
        if not isinstance(table, dict):
            raise BadInput(f"{where}: limits.{target}: expected a table of coefficient limits")
        for key, lim in table.items():
            if key not in COEFF_KEYS:
                raise BadInput(f"{where}: limits.{target}.{key}: unknown coefficient (known: {', '.join(COEFF_KEYS)})")
            if isinstance(lim, dict):
                bad = set(lim) - {"min", "max"}
                if bad or not lim:
                    raise BadInput(f"{where}: limits.{target}.{key}: expected {{min = .., max = ..}}")
                vals = lim.values()
            else:
                vals = [lim]
            if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in vals):
                raise BadInput(f"{where}: limits.{target}.{key}: expected a number or {{min, max}}, got {lim!r}")
    imp = data.get("improvement", {})
    if not isinstance(imp, dict) or set(imp) - {"min_mse_ratio", "min_arw_ratio"}:
        raise BadInput(f"{where}: improvement: allowed keys are min_mse_ratio, min_arw_ratio")
    method = data.get("method", "slope")
    if method not in ("fit", "slope"):
        raise BadInput(f"{where}: method: expected 'fit' or 'slope', got {method!r}")
    return data


def check_spec(report: dict, spec: dict, where: str) -> list[dict]:
    """Failing rows: {series, key, value, min, max}. A spec naming a channel absent
    from the report is BadInput."""
    method = spec.get("method", report.get("coefficient_method", "slope"))
    channel_names = [s["name"] for s in report["series"] if s["kind"] == "channel"]
    failures = []
    for target, table in spec.get("limits", {}).items():
        if target == "channels":
            series = [s for s in report["series"] if s["kind"] == "channel"]
        elif target in ("average", "fused"):
            # one series of each kind per axis: every axis is checked
            series = [s for s in report["series"] if s["kind"] == target]
            if not series:
                raise BadInput(f"{where}: limits.{target}: the report has no {target} series")
        elif target in channel_names:
            series = [s for s in report["series"] if s["kind"] == "channel" and s["name"] == target]
        else:
            raise BadInput(f"{where}: limits.{target}: no channel {target!r} in array {report['array']!r} "
                           f"(channels: {', '.join(channel_names)})")
        for s in series:
            coeffs = s["coefficients"][method]
            label = s["name"] if s["kind"] == "channel" else f"{s['name']}.{s['axis']}"
            for key, lim in table.items():
                lo, hi = (lim.get("min"), lim.get("max")) if isinstance(lim, dict) else (None, lim)
                v = coeffs.get(key)
                ok = v is not None and (lo is None or v >= lo) and (hi is None or v <= hi)
                if not ok:
                    failures.append({"series": label, "key": key, "value": v, "min": lo, "max": hi})
    imp = spec.get("improvement", {})
    for axis, improvement in report["improvement"].items():
        table = improvement["table"]
        if not (imp and table):
            continue
        last = table[-1]
        for key, col in (("min_mse_ratio", "mse_ratio"), ("min_arw_ratio", "arw_ratio")):
            if key in imp and not (last[col] >= imp[key]):
                failures.append({"series": f"improvement {axis} k={last['k']}", "key": col, "value": last[col],
                                 "min": imp[key], "max": None})
    return failures


# ----------------------------------------------------------------------------- files


def merge(groups: list[dict], log_path: str) -> dict:
    """One report from the per-axis builders' results."""
    if not groups:
        raise BadInput(f"{log_path}: no array to report on")
    head = groups[0]
    return {
        "version": JSON_VERSION,
        "log": str(log_path),
        "array": head["array"],
        "rate_hz": head["rate_hz"],
        "samples": head["samples"],
        "duration_s": head["duration_s"],
        "reference": head["reference"],
        "analysed": head["analysed"],
        "settle_s": head["settle_s"],
        "rows_without_reference": sum(g["rows_without_reference"] for g in groups),
        "coefficient_method": head["coefficient_method"],
        "axes": [g["axis"] for g in groups],
        "series": [dict(s, axis=g["axis"]) for g in groups for s in g["series"]],
        "improvement": {g["axis"]: g["improvement"] for g in groups},
        "spec": None,
        "files": {},
    }


def plot_allan(report: dict, path) -> str:
    """Allan deviation of every series, CI band for the average and fused, fitted terms drawn."""
    from fusion.noise import NoiseCoefficients, model_deviation

    from fusion.plots import label_log_axes, pyplot, save

    plt = pyplot()
    axes = report["axes"]
    fig, axs = plt.subplots(1, len(axes), figsize=(8 * len(axes), 5.5), squeeze=False)
    for ax, axis in zip(axs[0], axes):
        for s in (s for s in report["series"] if s["axis"] == axis):
            tau, sig = np.array(s["tau"]), np.array(s["sigma"])
            if s["kind"] == "channel":
                ax.loglog(tau, sig, color="0.65", lw=0.7)
                continue
            line, = ax.loglog(tau, sig, lw=2, marker="o", ms=3, label=f"{s['name']}")
            ax.fill_between(tau, s["sigma_lo"], s["sigma_hi"], color=line.get_color(), alpha=0.2, lw=0)
            si = s["coefficients"]["fit"]["si"]
            c = NoiseCoefficients(**{k: (si[k] or 0.0) for k in "QNBKR"}, method="fit")
            ax.loglog(tau, model_deviation(c, tau), ls=":", color=line.get_color(), lw=1,
                      label=f"{s['name']} five-term fit")
            _draw_regions(ax, s["coefficients"]["slope"], line.get_color(), s["name"])
        ax.plot([], [], color="0.65", lw=0.7, label="channels")
        # lower left: below the short-τ end of every curve (white noise falls from there);
        # a "best" place searched among 64 or more curves took a quarter of the figure
        label_log_axes(ax, "τ, s", "Allan deviation, rad/s",
                       f"{report['array']} axis {axis}: overlapping Allan deviation ({report['analysed']})",
                       legend_loc="lower left")
    return save(fig, path, 100)


def _draw_regions(ax, coeffs: dict, color, name: str) -> None:
    """The region read-off's lines (IEEE 952 slope through each term's value at its
    reference τ) over the τ-range each used, that range shaded."""
    from fusion.noise import B_FLOOR, SLOPES

    for term, (lo, hi) in coeffs.get("tau_range_s", {}).items():
        value = coeffs["si"].get(term)
        if value is None:
            continue
        mu, tau_ref = SLOPES[term]
        t = np.geomspace(lo, hi, 16)
        sig = np.full(t.shape, value * B_FLOOR) if term == "B" else value * (t / tau_ref) ** mu
        ax.loglog(t, sig, ls="--", lw=1.5, color=color)
        ax.axvspan(lo, hi, color=color, alpha=0.06, lw=0)
        ax.annotate(term, (math.sqrt(lo * hi), float(np.sqrt(sig[0] * sig[-1]))), color=color, fontsize=8,
                    textcoords="offset points", xytext=(0, 6))
    ax.plot([], [], ls="--", lw=1.5, color=color, label=f"{name} regions (N {coeffs['N_deg_per_sqrt_h'] or 0:.3g} °/√h)")


def plot_improvement(report: dict, path) -> str:
    """MSE and ARW of k-channel subset averages against k, with 1/k and 1/√k lines."""
    from fusion.plots import pyplot, save

    plt = pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5))
    for axis, imp in report["improvement"].items():
        tab = imp["table"]
        if not tab:
            continue
        k = np.array([r["k"] for r in tab], float)
        mse = np.array([r["mse"] for r in tab])
        arw = np.array([r["arw_deg_per_sqrt_h"] for r in tab])
        a1.loglog(k, mse, "o-", ms=3, label=f"axis {axis}")
        a1.fill_between(k, [r["mse_min"] for r in tab], [r["mse_max"] for r in tab], alpha=0.2, lw=0)
        a1.loglog(k, mse[0] / k, "k:", lw=1)
        a2.loglog(k, arw, "o-", ms=3, label=f"axis {axis}")
        a2.loglog(k, arw[0] / np.sqrt(k), "k:", lw=1)
    a1.plot([], [], "k:", label="1/k")
    a2.plot([], [], "k:", label="1/√k")
    a1.set_xlabel("channels averaged, k")
    a1.set_ylabel(f"{next(iter(report['improvement'].values()))['measure']}, (rad/s)²")
    a2.set_xlabel("channels averaged, k")
    a2.set_ylabel("ARW, °/√h")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"{report['array']}: improvement against the number of channels (random subsets)")
    return save(fig, path, 100)


def plot_series(report: dict, path) -> str:
    """Time series of a few channels, the average and the fused output (decimated)."""
    from fusion.plots import pyplot, save

    plt = pyplot()
    axes = report["axes"]
    fig, axs = plt.subplots(len(axes), 1, figsize=(11, 3.5 * len(axes)), squeeze=False)
    for ax, axis in zip(axs[:, 0], axes):
        for s in (s for s in report["series"] if s["axis"] == axis):
            t, v = s["_plot"]
            if t.size == 0:
                continue
            tt = (t - t[0]) / 1e9
            if s["kind"] == "channel":
                ax.plot(tt, v, lw=0.4, alpha=0.5, color="0.6")
            else:
                ax.plot(tt, v, lw=0.9, label=s["name"])
        ax.plot([], [], lw=0.4, color="0.6", label="channels")
        ax.set_ylabel(f"{'error' if report['reference'] != 'none' else 'rate'} {axis}, rad/s")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axs[-1, 0].set_xlabel("time, s")
    fig.suptitle(f"{report['array']}: {report['analysed']}")
    return save(fig, path, 100)


_TABLE_KEYS = (("N_deg_per_sqrt_h", "N °/√h"), ("B_deg_per_h", "B °/h"), ("K_deg_per_h_sqrt_h", "K °/h/√h"),
               ("Q_urad", "Q µrad"), ("R_deg_per_h2", "R °/h²"), ("N_rad_per_s_sqrt_hz", "N rad/s/√Hz"))


def csv_cell(v) -> str:
    """One CSV cell: a plain number (shortest round-trip form; numpy scalars too) or
    empty for a missing / non-finite value."""
    if v is None or isinstance(v, bool):
        return ""
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    x = float(v)
    return repr(x) if math.isfinite(x) else ""


def _fmt(v) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4g}"


_PLOTS = {"allan_png": ("allan.png", "plot_allan"), "improvement_png": ("improvement.png", "plot_improvement"),
          "timeseries_png": ("timeseries.png", "plot_series")}


def _draw(job) -> str:
    """One of the report's plots: job = (function name in this module, report, path)."""
    name, report, path = job
    return globals()[name](report, path)


def _draw_png(job) -> bytes:
    """One of the report's plots drawn wherever this runs (a pool process, a Dask
    worker on another host): the PNG's bytes, for the caller to write at its path."""
    import os
    import tempfile

    name, report, _path = job
    fd, tmp = tempfile.mkstemp(suffix=".png", prefix="hil-plot-")
    os.close(fd)
    try:
        globals()[name](report, tmp)
        with open(tmp, "rb") as f:
            return f.read()
    finally:
        os.unlink(tmp)


#: The plots drawn from the series alone (no improvement table): they can start
#: while the subsets are still being fitted.
SERIES_PLOTS = ("allan_png", "timeseries_png")
#: What a plot function reads of the report.
_PLOT_KEYS = ("array", "axes", "series", "analysed", "reference", "improvement")


def start_plots(report: dict, tasks, keys=SERIES_PLOTS) -> dict:
    """{key: future of the PNG bytes} of the plots ``keys`` (of ``_PLOTS``), each drawn
    on one of ``tasks``' workers from what it reads of ``report`` (a copy taken now:
    the report may still change here), for :func:`write_report` (``drawn=``)."""
    view = {k: report[k] for k in _PLOT_KEYS if k in report}
    return {key: tasks.submit(_draw_png, (_PLOTS[key][1], view, _PLOTS[key][0])) for key in keys}


def _write_png(path: str, data: bytes) -> str:
    from hil.paths import writing

    with writing(path):
        with open(path, "wb") as f:
            f.write(data)
    return path


def write_report(report: dict, out_dir, *, kalibr: bool = True, accel: dict | None = None, tasks=None,
                 drawn: dict | None = None) -> dict:
    """report.json, report.html (self-contained), coefficients.csv, allan.csv, improvement.csv,
    allan.png, improvement.png, timeseries.png and the Kalibr imu.yaml files (fusion.kalibr;
    ``accel``: its accelerometer keyword arguments) into ``out_dir``; ``tasks``: a
    fusion.cluster task map the three plots are drawn on side by side; ``drawn``: plots
    already being drawn ({key: future of PNG bytes}, :func:`start_plots`), written
    once the other files are."""
    import base64
    import html
    import json
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    drawn = dict(drawn or {})
    jobs = [(fn, report, str(out / name)) for key, (name, fn) in _PLOTS.items() if key not in drawn]
    if drawn or tasks is None or tasks.workers < 2:
        here = list(map(_draw, jobs))
    else:  # drawn side by side; written here, so the plots land beside the other files
        here = [_write_png(path, png) for (_fn, _r, path), png in zip(jobs, tasks.map(_draw_png, jobs))]
    here = iter(here)
    files = {key: str(out / name) if key in drawn else next(here) for key, (name, _fn) in _PLOTS.items()}
    method = report["coefficient_method"]
    rows = ["series,axis,kind,method," + ",".join(k for k, _ in _TABLE_KEYS) + ",mse"]
    for s in report["series"]:
        for m in ("fit", "slope"):
            c = s["coefficients"][m]
            rows.append(",".join([s["name"], s["axis"], s["kind"], m] +
                                 [csv_cell(c.get(k)) for k, _ in _TABLE_KEYS] + [csv_cell(s["mse"])]))
    write_text(out / "coefficients.csv", "\n".join(rows) + "\n")
    files["coefficients_csv"] = str(out / "coefficients.csv")
    lines = ["series,axis,tau_s,sigma,sigma_lo,sigma_hi,edf"]
    for s in report["series"]:
        lines += [",".join([s["name"], s["axis"]] + [csv_cell(x) for x in (t, v, lo, hi, e)])
                  for t, v, lo, hi, e in zip(s["tau"], s["sigma"], s["sigma_lo"], s["sigma_hi"], s["edf"])]
    write_text(out / "allan.csv", "\n".join(lines) + "\n")
    files["allan_csv"] = str(out / "allan.csv")
    lines = ["axis,k,draws,mse,mse_min,mse_max,mse_ratio,arw_deg_per_sqrt_h,arw_ratio"]
    for axis, imp in report["improvement"].items():
        lines += [",".join([axis] + [csv_cell(r[c]) for c in ("k", "draws", "mse", "mse_min", "mse_max", "mse_ratio",
                                                          "arw_deg_per_sqrt_h", "arw_ratio")])
                  for r in imp["table"]]
    write_text(out / "improvement.csv", "\n".join(lines) + "\n")
    files["improvement_csv"] = str(out / "improvement.csv")
    if kalibr:
        from fusion.kalibr import write_kalibr_files

        written, messages = write_kalibr_files(report, out, **(accel or {}))
        files["imu_yaml"] = written.get("imu.yaml")
        report["kalibr"] = {"files": sorted(written.values()), "messages": messages}
    files["json"] = str(out / "report.json")
    files["html"] = str(out / "report.html")
    report["files"] = files
    public = {k: v for k, v in report.items()}
    public["series"] = [{k: v for k, v in s.items() if not k.startswith("_")} for s in report["series"]]
    write_text(out / "report.json", json.dumps(_clean(public), indent=1) + "\n")
    for key, future in drawn.items():   # the plots drawn elsewhere meanwhile
        _write_png(files[key], future.result())

    def img(key):
        data = base64.b64encode(Path(files[key]).read_bytes()).decode()
        return f'<img alt="{key}" src="data:image/png;base64,{data}" style="max-width:100%">'

    head = "".join(f"<th>{h}</th>" for _, h in _TABLE_KEYS)
    body = "".join(
        f"<tr class='{s['kind']}'><td>{html.escape(s['name'])}</td><td>{s['axis']}</td><td>{s['kind']}</td>"
        + "".join(f"<td>{_fmt(s['coefficients'][method].get(k))}</td>" for k, _ in _TABLE_KEYS)
        + f"<td>{_fmt(s['mse'])}</td></tr>" for s in report["series"])
    imp_rows = "".join(
        f"<tr><td>{axis}</td><td>{r['k']}</td><td>{r['draws']}</td><td>{_fmt(r['mse'])}</td>"
        f"<td>{_fmt(r['mse_ratio'])}</td><td>{_fmt(r['arw_deg_per_sqrt_h'])}</td><td>{_fmt(r['arw_ratio'])}</td></tr>"
        for axis, imp in report["improvement"].items() for r in imp["table"])
    spec = report.get("spec")
    spec_html = ""
    if spec:
        verdict = "PASS" if spec["passed"] else "FAIL"
        fails = "".join(f"<tr><td>{html.escape(str(f['series']))}</td><td>{f['key']}</td><td>{_fmt(f['value'])}</td>"
                        f"<td>{_fmt(f['min'])}</td><td>{_fmt(f['max'])}</td></tr>" for f in spec["failures"])
        spec_html = (f"<h2>Spec {html.escape(spec['file'])}: {verdict}</h2>"
                     + (f"<table><tr><th>series</th><th>key</th><th>value</th><th>min</th><th>max</th></tr>{fails}</table>"
                        if fails else ""))
    write_text(out / "report.html", f"""<!doctype html><html><head><meta charset="utf-8">
<title>gyrobench report: {html.escape(report['array'])}</title>
<style>body{{font-family:sans-serif;max-width:75em;margin:2em auto}}td,th{{padding:2px 8px;text-align:right}}
table{{border-collapse:collapse}}tr:nth-child(even){{background:#f4f4f4}}tr.average,tr.fused{{font-weight:bold}}</style>
</head><body>
<h1>Characterisation of array {html.escape(report['array'])}</h1>
<p>Log {html.escape(report['log'])}: {report['samples']} samples per channel at {report['rate_hz']:g} Hz
({report['duration_s']:.1f} s after a settling window of {report['settle_s']:g} s). Analysed: {report['analysed']}.
Coefficients by {method} (IEEE Std 952); overlapping Allan deviation with 68 % confidence bands.</p>
{spec_html}
{_kalibr_html(report)}
<h2>Noise coefficients</h2>
<table><tr><th>series</th><th>axis</th><th>kind</th>{head}<th>MSE (rad/s)²</th></tr>{body}</table>
<h2>Allan deviation</h2>{img('allan_png')}
<h2>Improvement against the number of channels</h2>{img('improvement_png')}
<table><tr><th>axis</th><th>k</th><th>draws</th><th>MSE</th><th>MSE(1)/MSE(k)</th><th>ARW °/√h</th>
<th>ARW(1)/ARW(k)</th></tr>{imp_rows}</table>
<h2>Time series</h2>{img('timeseries_png')}
</body></html>
""")
    return files


def _kalibr_html(report: dict) -> str:
    """The Kalibr files written and what was bounded or missing (fusion.kalibr)."""
    import html
    from pathlib import Path

    k = report.get("kalibr") or {}
    files, msgs = k.get("files", []), k.get("messages", [])
    if not files and not msgs:
        return ""
    names = ", ".join(html.escape(Path(p).name) for p in files) or "none"
    return (f"<h2>Kalibr imu.yaml</h2><p>Written: {names}.</p>"
            + "".join(f"<p>{html.escape(m)}</p>" for m in msgs))


def _best(report: dict, kind: str):
    cands = [s for s in report["series"] if s["kind"] == kind]
    return cands[0] if cands else None


def _clean(obj):
    """NaN/inf to None, numpy scalars to Python: strict JSON."""
    from hil.paths import strict_json

    return strict_json(obj)


def summary_lines(report: dict, axis: str | None = None) -> list[str]:
    """Five lines for one axis (the first by default): best single channel ARW, average
    ARW, fused ARW, improvement factors."""
    method = report["coefficient_method"]
    axis = axis or report["axes"][0]
    tag = f" (axis {axis})" if len(report["axes"]) > 1 else ""

    def arw(s):
        return s["coefficients"][method]["N_deg_per_sqrt_h"]

    on_axis = [s for s in report["series"] if s["axis"] == axis]
    chans = [s for s in on_axis if s["kind"] == "channel" and arw(s)]
    best = min(chans, key=arw) if chans else None
    avg = next((s for s in on_axis if s["kind"] == "average"), None)
    fused = next((s for s in on_axis if s["kind"] == "fused"), None)
    lines = [f"best single channel ARW{tag}: {arw(best):.4g} °/√h ({best['name']})" if best else
             f"best single channel ARW{tag}: —",
             f"array average ARW{tag}:       {_fmt(arw(avg) or None)} °/√h" if avg else f"array average ARW{tag}: —",
             f"fused ARW{tag}:               {_fmt(arw(fused) or None)} °/√h ({fused['name']})" if fused else
             f"fused ARW{tag}:               — (no fused series)"]
    if best and avg and arw(avg):
        mean_ch = float(np.mean([arw(s) for s in chans]))
        lines.append(f"improvement of the average{tag}: ARW ×{mean_ch / arw(avg):.2f} better than the mean "
                     f"channel, ×{arw(best) / arw(avg):.2f} than the best")
    else:
        lines.append(f"improvement of the average{tag}: —")
    if fused and avg and fused["mse"] and avg["mse"]:
        lines.append(f"improvement of the fused output{tag}: MSE ×{avg['mse'] / fused['mse']:.2f} below the average")
    else:
        lines.append(f"improvement of the fused output{tag}: —")
    return lines


#: Rows handed to the builders at a time: low-rate logs come in blocks of one
#: row (10 ms messages), which would otherwise cost Python calls per sample;
#: at most CHUNK_CELLS channel-samples (64 Ki rows up to 4 channels), which
#: bounds the temporaries of wide arrays.
CHUNK_ROWS = 1 << 16
CHUNK_CELLS = 1 << 18


def _rechunk(stream, chunk_rows: int = CHUNK_ROWS):
    """Join consecutive (block, truth, fused) items into pieces of ≥ chunk_rows rows."""
    from hil.block import concat

    pend, rows = [], 0

    def joined():
        blocks = [p[0] for p in pend]
        tr = None if pend[0][1] is None else np.concatenate([p[1] for p in pend])
        fu = None if pend[0][2] is None else np.concatenate([p[2] for p in pend])
        return (concat(blocks) if len(blocks) > 1 else blocks[0]), tr, fu

    for item in stream:
        pend.append(item)
        rows += item[0].n
        if rows >= chunk_rows:
            yield joined()
            pend, rows = [], 0
    if pend:
        yield joined()


def axis_builders(*, array: str, channels, rate: float, total_rows: int, has_reference: bool = False,
                  settle_ns: int = 0, fused_method: str | None = None, fused_axes=None, draws: int = 3,
                  seed: int = 0, parts: dict | None = None) -> dict:
    """{axis: (column indices, ReportBuilder)} for the axes of ``channels``; ``parts``:
    {axis: ReportPart} to build only those parts (an axis not named gets a builder of
    no series: its settings, for :func:`assemble_parts`)."""
    from fusion.average import channel_groups

    fused_axes = list(fused_axes or [])
    out = {}
    for axis, idx in channel_groups(list(channels)).items():
        part = None if parts is None else parts.get(axis, ReportPart((), average=False, fused=False))
        out[axis] = (idx, ReportBuilder(array, [channels[i] for i in idx], rate, total_rows,
                                        has_reference=has_reference, settle_ns=settle_ns, draws=draws, seed=seed,
                                        fused_name=fused_method if fused_method and axis in fused_axes else None,
                                        part=part))
    return out


def build_report(stream, *, log_path: str, array: str, channels, rate: float, total_rows: int, units: str,
                 scale_factor: float | None = None, has_reference: bool = False, settle_ns: int = 0,
                 fused_method: str | None = None, fused_axes=None, draws: int = 3, seed: int = 0,
                 method: str = "slope", progress: bool | None = None, parts: dict | None = None):
    """A report from ``stream`` = iterable of (SampleBlock, truth[n, 3] | None, fused[n, a] | None)
    (``replay.align.aligned`` gives exactly that). ``parts``: {axis: ReportPart}: only
    those series are accumulated and {axis: part result} is returned (a task of
    fusion.report_tasks) instead of the report."""
    settings = dict(log_path=log_path, array=array, channels=channels, rate=rate, total_rows=total_rows,
                    units=units, scale_factor=scale_factor, has_reference=has_reference, settle_ns=settle_ns,
                    fused_method=fused_method, fused_axes=fused_axes, draws=draws, seed=seed, progress=progress)
    if parts is not None:
        return build_shares(stream, [parts], **settings)[0]
    return build_shares(stream, None, method=method, **settings)


def build_shares(stream, shares: list | None, *, threads: int = 1, log_path: str, array: str, channels,
                 rate: float, total_rows: int, units: str, scale_factor: float | None = None,
                 has_reference: bool = False, settle_ns: int = 0, fused_method: str | None = None,
                 fused_axes=None, draws: int = 3, seed: int = 0, method: str = "slope",
                 progress: bool | None = None, sink=None):
    """The parts ``shares`` (a list of {axis: ReportPart}) of one report, accumulated
    from one pass over ``stream`` (as :func:`build_report`): [{axis: part result}], one
    per share. With ``threads`` > 1 the shares' builders are updated side by side on
    that many threads (their kernels release the GIL) while the next piece is read
    and decoded here; every builder still sees the same pieces in the same order, so
    the bits do not depend on ``threads``. ``shares`` None: the whole report.
    ``sink(feed)``: called with every piece as the builders take it ({axis: piece},
    for :func:`fed_shares` in other processes), and with None after the last."""
    from hil.progress import Progress

    if units == "z" and not scale_factor:
        raise BadInput(f"{log_path}: array {array!r} holds demodulator output z; a scale factor is needed")
    k = 1.0 / scale_factor if units == "z" else 1.0
    fused_axes = list(fused_axes or [])
    meta = dict(array=array, channels=channels, rate=rate, total_rows=total_rows, has_reference=has_reference,
                settle_ns=settle_ns, fused_method=fused_method, fused_axes=fused_axes, draws=draws, seed=seed)
    groups, active = _share_builders(shares, meta)
    # a builder of no series per axis prepares each piece once for every share (ReportBuilder.piece)
    prep = axis_builders(**meta, parts={})
    bar = Progress(total_rows, f"report {array}", " samples", enabled=progress)
    pieces = _rechunk(stream, max(1024, min(CHUNK_ROWS, CHUNK_CELLS // max(1, len(channels)))))
    pool = None
    if threads > 1 and len(active) > 1:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(min(threads, len(active)), thread_name_prefix="report")
    try:
        pending: list = []
        for block, truth, fused in pieces:
            v = block.values * k
            feed = {}
            for axis, (idx, b) in prep.items():
                ref = None
                if has_reference and truth is not None:
                    ref = truth[:, "xyz".index(axis)] if axis in "xyz" else truth[:, 2]
                f = fused[:, fused_axes.index(axis)] if fused is not None and axis in fused_axes else None
                feed[axis] = b.piece(v[:, idx], block.t_ns, ref, f)
                b.add_piece(feed[axis])
            if sink is not None:
                sink(feed)
            if pool is None:
                for g in active:
                    _update_group(g, feed)
            else:   # the previous piece's updates end before this one's start: each builder in order
                for fut in pending:
                    fut.result()
                pending = [pool.submit(_update_group, g, feed) for g in active]
            bar.update(block.n)
        if sink is not None:
            sink(None)
        for fut in pending:
            fut.result()
        bar.close()
        if shares is not None:   # each share's finished series (their fits) side by side too
            done = map(_group_result, active) if pool is None else pool.map(_group_result, active)
            return list(done)
        return assemble_report(groups[0], {axis: [b.part_result()] for axis, (_idx, b) in groups[0].items()},
                               log_path, method=method)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        pieces.close()  # on an error too: the log's reader is released before the log is closed
        _close_groups(groups)


def fed_shares(feeds, shares: list, *, array: str, channels, rate: float, total_rows: int,
               has_reference: bool = False, settle_ns: int = 0, fused_method: str | None = None,
               fused_axes=None, draws: int = 3, seed: int = 0) -> list:
    """The parts ``shares`` from pieces another :func:`build_shares` prepared and handed
    to its ``sink`` (``feeds``: those {axis: piece} in order): [{axis: part result}],
    the same bits as from reading the stream here."""
    meta = dict(array=array, channels=channels, rate=rate, total_rows=total_rows, has_reference=has_reference,
                settle_ns=settle_ns, fused_method=fused_method, fused_axes=list(fused_axes or []), draws=draws,
                seed=seed)
    groups, active = _share_builders(shares, meta)
    try:
        for feed in feeds:
            for g in active:
                _update_group(g, feed)
        return [_group_result(g) for g in active]
    finally:
        _close_groups(groups)


def _share_builders(shares: list | None, meta: dict) -> tuple[list, list]:
    """Each share's {axis: (columns, builder)} (``shares`` None: the whole report), and
    the same restricted to the axes the share names."""
    groups = [axis_builders(**meta, parts=p) for p in (shares if shares is not None else [None])]
    active = [{axis: ib for axis, ib in g.items() if p is None or axis in p}
              for g, p in zip(groups, shares if shares is not None else [None])]
    return groups, active


def _close_groups(groups: list) -> None:
    for g in groups:
        for _idx, b in g.values():
            b.close()


def _group_result(group: dict) -> dict:
    """{axis: part result} of a share's builders."""
    return {axis: b.part_result() for axis, (_idx, b) in group.items()}


def _update_group(group: dict, feed: dict) -> None:
    """One piece into a share's builders ({axis: (columns, builder)}); ``feed``
    {axis: the piece prepared by ReportBuilder.piece}, read only."""
    for axis, (_idx, b) in group.items():
        b.add_piece(feed[axis])


def assemble_report(builders: dict, parts: dict, log_path: str, *, method: str = "slope", tasks=None,
                    before_fits=None) -> dict:
    """The report from :func:`axis_builders`' builders and {axis: [part results]}.
    ``before_fits(report)``: called with the report before its improvement tables are
    filled in (they are None until then), e.g. to start drawing the plots that need
    none; it returns how many of ``tasks``' workers it keeps busy (the fits take the
    rest), and work to queue behind the first axis's fits, which a local pool then
    shares with this process (or None: the fits on the free workers; :func:`_improvement`)."""
    results = []
    for axis, (_idx, b) in builders.items():
        r = assemble_parts(b, parts[axis], method=method, tasks=tasks, fits=before_fits is None)
        r["axis"] = axis
        results.append(r)
    report = merge(results, log_path)
    if before_fits is not None:
        busy, then = before_fits(report)
        slots = None if tasks is None else max(1, tasks.workers - int(busy or 0))
        shared = then is not None
        for axis, (_idx, b) in builders.items():
            report["improvement"][axis] = part_improvement(b, parts[axis], tasks, slots, then, shared)
            then = None
    return report
