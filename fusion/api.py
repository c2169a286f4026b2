"""The fusion API: one batch call and one streaming object per method (issue 6, items 5–6).

    result = fuse(block, method="ekf")               # SampleBlock in
    result = fuse(z, method="ekf", sample_rate=20e3, units="z")   # or a numpy array [n, c]
    result.estimates                                   # hil.block.EstimateBlock (value, var)
    result.flags, result.extra, result.diagnostics

    f = Fuser("ekf", block.channels, sample_rate=20e3, units="z")
    for b in blocks:                                  # online, during recording
        part = f.process(b)
    part = f.flush()

``fuse`` is ``Fuser.process`` on the whole data followed by ``flush``: feeding
the same rows block by block gives the same bits. Methods:

- ``raw``:     the first (unmasked) channel of each axis, calibrated
- ``average``: equal-weight average per axis (fusion/average.py)
- ``ivw``:     inverse-variance weighted average
               (for demodulator data, units "z", these three give Ω̂ = z/S in
               rad/s; S from ``scale_factor`` or measured from the seed model)
- ``ekf``:     the seed EKF (fusion/ekf.py) on the per-axis average of z; the
               estimate is x̂6 (``output="x6"``, default) or the seed's x̂8/S
               (``output="x8"``); the other one is in ``extra``
- ``ratekf``:  the rate-domain Kalman filter (fusion/ratekf.py): ``model``
               defaults to "demod" for z data and "rate" for rad/s data

Every estimate is a rate in rad/s. Settings common to all methods: ``mask``, ``calibration``, ``sigma`` or
``variances``, ``var_window``, ``var_method``, ``exclude_status``,
``weights`` (for ekf/ratekf: the averaging in front of the filter), ``fdi``
(fault detection and isolation, fusion/fdi.py: True / a dict of
``FDISettings`` fields / an ``FDISettings``; off by default in Python, on by
default in the CLI). With FDI the channels it excludes are left out of every
row they are excluded in, for every method (the filters then see the average
of fewer channels with its larger variance σ²/n); ``FusionResult.mask`` holds
the per-row mask and ``FusionResult.decisions`` the exclusions and
re-admissions. The rest go to the method (EKFSettings / RateKFSettings fields,
``engine`` for ekf).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hil.block import EstimateBlock, SampleBlock, Status
from hil.errors import BadInput

from fusion.average import DEFAULT_EXCLUDE, Averager, AverageOutput
from fusion.fdi import (MASKED, REASONS, ST_ADMITTED, ST_ONSET, ST_OUTLIERS, ST_WINDOWS, FDIMonitor, FDISummary,
                        settings_from)

METHODS = ("raw", "average", "ivw", "ekf", "ratekf")

_AVG_KEYS = ("mask", "calibration", "sigma", "variances", "var_window", "var_method", "exclude_status", "weights")
#: Methods whose output is an average of the data: for demodulator data (units
#: "z") it is turned into a rate, Ω̂ = z̄/S (DESIGN.md §3), with variance /S².
_AVERAGING = ("raw", "average", "ivw")


@dataclass(frozen=True)
class FusionResult:
    """estimates: the method's estimate; flags: uint8[n, axes] (FLAG_* bits of fusion.average and
    fusion.ekf); extra: other estimates of the same method (e.g. "ekf_x8");
    diagnostics: per-method numbers (counts, NIS, weights, ...)."""

    estimates: EstimateBlock
    flags: np.ndarray
    extra: dict[str, EstimateBlock] = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    mask: np.ndarray | None = None  # uint8[n, channels] FDI mask (fusion.fdi bits; 0: used), None without FDI
    decisions: tuple = ()  # fusion.fdi.Decision: exclusions and re-admissions in these rows


class Fuser:
    """Streaming fusion of one array by one method: ``process(block)`` in turn, then ``flush()``."""

    def __init__(self, method: str, channels, *, sample_rate: float, array: str = "", units: str = "rad/s",
                 **settings) -> None:
        if method not in METHODS:
            raise BadInput(f"unknown fusion method {method!r} (methods: {', '.join(METHODS)})")
        if not (sample_rate and float(sample_rate) > 0):
            raise BadInput(f"fusion: sample rate must be a positive number of Hz, got {sample_rate!r}")
        self.method = method
        self.array = array
        self.units = units
        self.sample_rate = float(sample_rate)
        avg = {k: settings.pop(k) for k in list(settings) if k in _AVG_KEYS}
        fdi = settings.pop("fdi", None)
        fdi_path = settings.pop("fdi_path", "subblock")
        if method == "ivw":
            avg["weights"] = "ivw"
        elif method in ("average", "raw"):
            avg.setdefault("weights", "equal")
        self.output = settings.pop("output", "x6")
        scale = settings.pop("scale_factor", None)
        if method in _AVERAGING and units == "z":
            if scale is None:
                from hil.model import GyroParams, scale_factor

                scale = scale_factor(GyroParams(), float(sample_rate))
            self._inv_S = 1.0 / float(scale)
        else:
            self._inv_S = 1.0
        if self.output not in ("x6", "x8"):
            raise BadInput(f"ekf output {self.output!r}: expected 'x6' or 'x8'")
        self.avg = Averager(channels, array=array, **avg)
        self.fdi = None
        fdi_settings = settings_from(fdi)
        if fdi_settings is not None:
            self.fdi = FDIMonitor(self.avg.channels, self.avg.groups, self.sample_rate, fdi_settings, fdi_path)
        self._tail: tuple | None = None  # t_ns, values, status of an open sub-block (fusion.fdi: sub-block path)
        self.filters = []
        #: store_states (ekf): the posterior states of every row, per axis, in ``states``
        #: ([n, 9] arrays, one per block) at the times in ``states_t``
        self.store_states = bool(settings.pop("store_states", False)) and method == "ekf"
        self.states_t: list[np.ndarray] = []
        self.states: list[list[np.ndarray]] = [[] for _ in self.avg.axes]
        if method == "ekf":
            if units != "z":
                raise BadInput(f"method 'ekf' filters the demodulator output z; array {array!r} has units {units!r}")
            engine = settings.pop("engine", "numba")
            from fusion.ekf import EKFSettings, make_ekf

            base = EKFSettings().replace(**settings) if settings else EKFSettings()
            self.filters = [make_ekf(self.sample_rate, base, engine=engine, store_states=self.store_states)
                            for _ in self.avg.axes]
        elif method == "ratekf":
            from fusion.ratekf import RateKF

            settings.setdefault("model", "demod" if units == "z" else "rate")
            self.filters = [RateKF(self.sample_rate, channels=len(g), **settings) for g in self.avg.groups]
        elif settings:
            raise BadInput(f"method {method!r}: unknown setting(s) {', '.join(sorted(settings))}")
        self._held: list[SampleBlock] = []
        self._held_rows = 0

    # -- streaming -----------------------------------------------------------------

    def process(self, block: SampleBlock) -> FusionResult:
        """Fuse a block; rows are held back only until the noise variances are estimated."""
        if block.channels != self.avg.all_channels:
            raise BadInput(f"array {self.array!r}: block channels differ from the fuser's")
        if not self.avg.ready:
            self._held.append(block)
            self._held_rows += block.n
            if self._held_rows < self.avg.var_window:
                return self._empty()
            return self._release()
        return self._run(block)

    def flush(self) -> FusionResult:
        """Fuse the rows still held back (fewer than ``var_window`` in all)."""
        parts = [self._release()] if self._held else []
        if self._tail is not None:  # the stream's last sub-block, shorter than the others
            tail, self._tail = self._tail, None
            parts.append(self._monitored(*tail))
        if not parts:
            return self._empty()
        return parts[0] if len(parts) == 1 else concat_results(parts)

    def _release(self) -> FusionResult:
        from hil.block import concat

        block = concat(self._held) if len(self._held) > 1 else self._held[0]
        self._held, self._held_rows = [], 0
        self.avg.estimate(block.values, block.status)
        if self.fdi is not None:
            w = self.avg.var_window  # the averager's variance window: the monitors' calibration rows
            self.fdi.calibrate(*self.avg.prepare(block.values[:w], block.status[:w]))
        return self._run(block)

    # -- one ready block -------------------------------------------------------------

    def _run(self, block: SampleBlock) -> FusionResult:
        if self.fdi is None:
            y, valid = self.avg.prepare(block.values, block.status)
            return self._fuse(block.t_ns, y, valid)
        sub = self.fdi.subblock
        t, values, status = block.t_ns, block.values, block.status
        head = None
        if sub > 1:  # the monitor takes whole sub-blocks: the rows of an open one wait for the next block
            head, self._tail = self._tail, None
            nh = 0 if head is None else head[0].shape[0]
            cut = (self.fdi.row + nh + t.shape[0]) // sub * sub - self.fdi.row - nh  # this block's rows now
            if cut < 0:  # still inside the open sub-block (its rows are fewer than one sub-block's)
                self._tail = tuple(np.concatenate([a, b]) for a, b in zip(head, (t, values, status)))
                return self._empty()
            if cut < t.shape[0]:  # a copy: the caller may reuse its buffers
                self._tail = (t[cut:].copy(), values[cut:].copy(), status[cut:].copy())
                t, values, status = t[:cut], values[:cut], status[:cut]
                if cut == 0 and head is None:
                    return self._empty()
        return self._monitored(t, values, status, head)

    def _monitored(self, t, values, status, head=None) -> FusionResult:
        """The monitor and the fusion on a block's rows; ``head``: the held rows (t, values, status)
        of the open sub-block they complete, joined ahead of them."""
        before = None
        if head is not None:
            t, status = np.concatenate([head[0], t]), np.concatenate([head[2], status])
            before = head[1]
        y, valid = self.avg.prepare(values, status, before)
        if self.fdi.path == "subblock":  # the kernel reads STALE and clears valid where it masks
            m, decisions = self.fdi.process_status(y, valid, status, self.avg.keep, t, int(Status.STALE))
            res = self._fuse(t, y, valid)
        else:
            stale = (status[:, self.avg.keep] & Status.STALE) != 0
            m, decisions = self.fdi.process(y, valid, stale, t)
            res = self._fuse(t, y, valid & (m == 0))
        if len(self.avg.keep) == len(self.avg.all_channels):
            mask = np.ascontiguousarray(m)
        else:
            mask = np.full((t.shape[0], len(self.avg.all_channels)), MASKED, np.uint8)
            mask[:, self.avg.keep] = m
        st, ex = self.fdi.stats.copy(), self.fdi.excl.copy()  # this block's counters, summarised when read
        diag = dict(res.diagnostics, fdi=FDISummary(lambda: self.fdi_summary(st, ex)))
        return FusionResult(res.estimates, res.flags, res.extra, diag, mask, tuple(decisions))

    def fdi_summary(self, stats=None, excl=None) -> dict:
        """The monitor's thresholds and counters (exclusions per test, outliers, rows at risk), now
        or as ``stats`` and ``excl`` held them."""
        f = self.fdi
        if f is None or f.thresholds is None:
            return {}
        per = {}
        onsets = [(name, ST_ONSET[bit]) for bit, name in REASONS.items()]
        stats = f.stats if stats is None else stats
        excl = f.excl if excl is None else excl
        for ch, st, ex in zip(f.channels, stats.tolist(), excl.tolist()):
            per[ch] = {"admitted_rows": st[ST_ADMITTED], "outliers": st[ST_OUTLIERS], "windows": st[ST_WINDOWS],
                       "exclusions": {name: st[col] for name, col in onsets}, "excluded": ex}
        return {"thresholds": f.thresholds_dict, "channels": per}

    def _fuse(self, t, y, valid) -> FusionResult:
        axes = self.avg.axes
        if self.method in ("average", "ivw"):
            a = self.avg.average(y, valid)
            k = self._inv_S
            return FusionResult(self._est(t, a.value * k, a.var * k * k), a.flags, {}, self._avg_diag(a))
        if self.method == "raw":
            first = [int(g[0]) for g in self.avg.groups]
            v = np.where(valid[:, first], y[:, first], np.nan)
            var = np.broadcast_to(self.avg.sigma2[first], v.shape).copy()
            var[np.isnan(v)] = np.nan
            from fusion.average import FLAG_NO_CHANNEL

            flags = np.where(np.isnan(v), FLAG_NO_CHANNEL, 0).astype(np.uint8)
            k = self._inv_S
            return FusionResult(self._est(t, v * k, var * k * k), flags, {}, {"channels": [self.avg.channels[i] for i in first]})
        a = self.avg.average(y, valid)
        n = t.shape[0]
        value = np.empty((n, len(axes)))
        var = np.empty((n, len(axes)))
        flags = a.flags.copy()
        diag: dict = self._avg_diag(a)
        if self.method == "ekf":
            v8 = np.empty_like(value)
            var8 = np.empty_like(value)
            nis = []
            for i, f in enumerate(self.filters):
                o = f.process(t, a.value[:, i], a.var[:, i])
                if self.output == "x6":
                    value[:, i], var[:, i], v8[:, i], var8[:, i] = o.omega_x6, o.var_x6, o.omega_x8, o.var_x8
                else:
                    value[:, i], var[:, i], v8[:, i], var8[:, i] = o.omega_x8, o.var_x8, o.omega_x6, o.var_x6
                flags[:, i] |= o.flags
                nis.append(o.nis)
                if self.store_states:
                    self.states[i].append(o.states)
            if self.store_states:
                self.states_t.append(t)
            other = "ekf_x8" if self.output == "x6" else "ekf_x6"
            diag.update(counts=[f.counts for f in self.filters], nis_sum=[float(np.nansum(x)) for x in nis],
                        nis_n=[int(np.sum(np.isfinite(x))) for x in nis], S=self.filters[0].S)
            return FusionResult(self._est(t, value, var), flags, {other: self._est(t, v8, var8, other)}, diag)
        # ratekf
        nis = []
        for i, (f, g) in enumerate(zip(self.filters, self.avg.groups)):
            if f.settings.measure == "channels":
                yy = np.where(valid[:, g], y[:, g], np.nan)
                o = f.process(t, yy, self.avg.sigma2[g][None, :])
            else:
                o = f.process(t, a.value[:, i], a.var[:, i])
            value[:, i], var[:, i] = o.omega, o.var
            flags[:, i] |= o.flags
            nis.append(o.nis)
        diag.update(counts=[f.count_dict for f in self.filters], nis_sum=[float(np.nansum(x)) for x in nis],
                    nis_n=[int(np.sum(np.isfinite(x))) for x in nis])
        return FusionResult(self._est(t, value, var), flags, {}, diag)

    def _avg_diag(self, a: AverageOutput) -> dict:
        w = self.avg.channel_weights()
        return dict(channels=list(self.avg.channels), sigma2=self.avg.sigma2.tolist(),
                    weights=(w / w.sum()).tolist(), rows_without_channel=int(np.sum(a.flags & 4 != 0)))

    def _est(self, t, value, var, method: str | None = None) -> EstimateBlock:
        return EstimateBlock(self.array, method or self.method, self.avg.axes, np.ascontiguousarray(t, np.int64),
                             np.ascontiguousarray(value, np.float64), np.ascontiguousarray(var, np.float64))

    def _empty(self) -> FusionResult:
        a = len(self.avg.axes)
        e = np.empty((0, a))
        est = self._est(np.empty(0, np.int64), e, e)
        extra = {}
        if self.method == "ekf":
            other = "ekf_x8" if self.output == "x6" else "ekf_x6"
            extra[other] = self._est(np.empty(0, np.int64), e, e, other)
        mask = None if self.fdi is None else np.empty((0, len(self.avg.all_channels)), np.uint8)
        return FusionResult(est, np.empty((0, a), np.uint8), extra, {}, mask)


def concat_results(parts: list[FusionResult]) -> FusionResult:
    """Join the results of consecutive blocks (diagnostics of the last part)."""
    if not parts:
        raise ValueError("concat_results: nothing to join")

    def cat(blocks: list[EstimateBlock]) -> EstimateBlock:
        b0 = blocks[0]
        return EstimateBlock(b0.array, b0.method, b0.axes, np.concatenate([b.t_ns for b in blocks]),
                             np.concatenate([b.value for b in blocks]), np.concatenate([b.var for b in blocks]))

    extra = {k: cat([p.extra[k] for p in parts]) for k in parts[0].extra}
    diag = next((p.diagnostics for p in reversed(parts) if p.diagnostics), {})
    masks = [p.mask for p in parts if p.mask is not None]
    mask = np.concatenate(masks) if masks else None
    return FusionResult(cat([p.estimates for p in parts]), np.concatenate([p.flags for p in parts]), extra, diag,
                        mask, tuple(d for p in parts for d in p.decisions))


def as_block(data, *, sample_rate: float | None = None, t_ns=None, channels=None, array: str = "",
             units: str | None = None) -> tuple[SampleBlock, float]:
    """A SampleBlock and its sample rate from a SampleBlock or a numpy array [n, c] (or [n])."""
    if isinstance(data, SampleBlock):
        block = data
        if units is not None and units != block.units:
            raise BadInput(f"units {units!r} given for a block in {block.units!r}")
    else:
        values = np.asarray(data, np.float64)
        if values.ndim == 1:
            values = values[:, None]
        if values.ndim != 2 or values.shape[1] == 0:
            raise BadInput(f"fusion: expected values [samples, channels] with at least one channel, "
                           f"got {list(values.shape)}")
        if t_ns is None:
            if not sample_rate:
                raise BadInput("fusion: an array needs sample_rate= (or t_ns=)")
            period = 1e9 / float(sample_rate)
            t_ns = np.round((np.arange(values.shape[0]) + 1) * period).astype(np.int64)
        if channels is None:
            channels = [f"c{i:02d}" for i in range(values.shape[1])]
        block = SampleBlock.from_values(array, list(channels), np.asarray(t_ns, np.int64), values,
                                        units=units or "rad/s")
    if not block.channels:
        raise BadInput(f"array {block.array!r} has no channels to fuse")
    if sample_rate is None:
        d = np.diff(block.t_ns)
        if d.size == 0 or np.median(d) <= 0:
            raise BadInput(f"array {block.array!r}: cannot infer the sample rate from the timestamps; "
                           "pass sample_rate=")
        sample_rate = 1e9 / float(np.median(d))
    return block, float(sample_rate)


def fuse(data, method: str = "average", *, sample_rate: float | None = None, t_ns=None, channels=None,
         array: str = "", units: str | None = None, **settings) -> FusionResult:
    """Fuse a whole SampleBlock (or array [n, c]) with one method; see the module doc."""
    block, fs = as_block(data, sample_rate=sample_rate, t_ns=t_ns, channels=channels, array=array, units=units)
    f = Fuser(method, block.channels, sample_rate=fs, array=block.array, units=block.units, **settings)
    return concat_results([f.process(block), f.flush()])


__all__ = ["METHODS", "DEFAULT_EXCLUDE", "FusionResult", "Fuser", "fuse", "concat_results", "as_block"]
