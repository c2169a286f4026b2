"""Averaging the channels of one array, per axis (issue 6, item 1).

Channels are grouped by axis: the suffix after the last '.' of the channel name
(``g00.x`` -> ``x``); names without a '.' form one group, reported under the
array's name. Per channel, a calibration is applied first,
``y = (value - bias) / scale`` (from a dict, or estimated with :func:`calibrate`
from segments of known rate, e.g. a static segment), then each row is averaged
over the channels of its axis:

    Ω̂ = Σ wᵢ yᵢ / Σ wᵢ,  var(Ω̂) = Σ wᵢ² σᵢ² / (Σ wᵢ)²   (sums over the valid channels)

with equal weights (``weights="equal"``, the default) or inverse-variance weights
``wᵢ = 1/σᵢ²`` (``weights="ivw"``).

Noise variances σᵢ² are given (``variances=`` per channel, or one ``sigma``) or
estimated from the data: from the first ``var_window`` rows, by the
second-difference estimator ``mean((y[k+1] - 2 y[k] + y[k-1])²) / 6``, which
removes a signal that is slow compared with the sample rate (a 10 Hz rate at
20 kHz leaves a 1e-7 relative bias) — or ``var_method="mad"``, the same with a
median (robust to spikes), or ``var_method="static"``, the plain variance, for
a static calibration segment passed as the window. The estimate is made once
and then frozen, so that streaming and batch filtering give the same bits (the
streaming :class:`fusion.api.Fuser` holds back its first rows until the window
is full, or until it is flushed).

Invalid samples — NaN/inf values, or a status with any bit of ``exclude_status``
(default MISSING | FAULT) — are left out of the average of their row, and the
weights renormalised over the remaining channels (flag PARTIAL). A row of an
axis with no valid channel gives NaN with flag NO_CHANNEL (and a logged
warning); the filters downstream skip such rows (never a silent NaN).
A mask that removes every channel, or an empty array, is BadInput.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from hil.block import Status
from hil.errors import BadInput

log = logging.getLogger("fusion.average")

#: Flag bits of an averaged row.
FLAG_NO_CHANNEL = 4  # no valid channel in this row: value is NaN
FLAG_PARTIAL = 8  # some channels of this axis were invalid in this row

DEFAULT_EXCLUDE = int(Status.MISSING | Status.FAULT)


def axis_of(channel: str) -> str:
    """The axis of a channel name: the suffix after the last '.', or '' if none."""
    return channel.rsplit(".", 1)[1] if "." in channel else ""


def channel_groups(channels: tuple[str, ...] | list[str]) -> dict[str, list[int]]:
    """Column indices per axis, axes in order of first appearance."""
    groups: dict[str, list[int]] = {}
    for i, ch in enumerate(channels):
        groups.setdefault(axis_of(ch), []).append(i)
    return groups


@dataclass(frozen=True)
class Calibration:
    """Per-channel bias and scale: calibrated value = (value - bias) / scale."""

    bias: dict[str, float] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)

    def arrays(self, channels) -> tuple[np.ndarray, np.ndarray]:
        for name, d in (("bias", self.bias), ("scale", self.scale)):
            unknown = [k for k in d if k not in channels]
            if unknown:
                raise BadInput(f"calibration {name}: channel {unknown[0]!r} is not in the array "
                               f"(channels: {', '.join(channels)})")
        b = np.array([float(self.bias.get(c, 0.0)) for c in channels])
        s = np.array([float(self.scale.get(c, 1.0)) for c in channels])
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(s)) and np.all(s != 0)):
            raise BadInput("calibration: bias must be finite and scale finite and non-zero for every channel")
        return b, s


def calibrate(values: np.ndarray, channels, segments: list[tuple[int, int, float]]) -> Calibration:
    """Least-squares bias and scale per channel from row segments of known rate.

    ``segments``: (start_row, stop_row, Ω) triples. One segment (e.g. a static
    one, Ω = 0) gives the bias only (scale 1); two or more with different rates
    give bias and scale (value = scale·Ω + bias). NaN samples are ignored.
    """
    values = np.asarray(values, np.float64)
    if values.ndim != 2 or values.shape[1] != len(channels):
        raise BadInput(f"calibrate: values must be [rows, {len(channels)}], got {values.shape}")
    if not segments:
        raise BadInput("calibrate: no calibration segment")
    rates = {float(s[2]) for s in segments}
    bias, scale = {}, {}
    for j, ch in enumerate(channels):
        ys, om = [], []
        for start, stop, omega in segments:
            if not (0 <= start < stop <= values.shape[0]):
                raise BadInput(f"calibrate: segment rows {start}:{stop} outside the data (0:{values.shape[0]})")
            y = values[start:stop, j]
            y = y[np.isfinite(y)]
            ys.append(y)
            om.append(np.full(y.size, float(omega)))
        y, om = np.concatenate(ys), np.concatenate(om)
        if y.size == 0:
            raise BadInput(f"calibrate: channel {ch!r} has no finite sample in the calibration segments")
        if len(rates) == 1:
            bias[ch] = float(np.mean(y) - om[0])
            scale[ch] = 1.0
        else:
            A = np.stack([om, np.ones_like(om)], axis=1)
            (s, b), *_ = np.linalg.lstsq(A, y, rcond=None)
            bias[ch], scale[ch] = float(b), float(s)
    return Calibration(bias, scale)


def noise_variance(values: np.ndarray, method: str = "diff2") -> np.ndarray:
    """White-noise variance per column of values[n, c] (NaN samples ignored).

    diff2:  mean of squared second differences / 6 (unbiased for white noise,
            insensitive to a slow signal)
    mad:    (median |second difference| / 0.6745)² / 6 (robust to spikes)
    static: plain variance (for a segment with a constant rate)
    """
    v = np.asarray(values, np.float64)
    if v.ndim == 1:
        v = v[:, None]
    out = np.full(v.shape[1], np.nan)
    for j in range(v.shape[1]):
        col = v[:, j]
        if method == "static":
            col = col[np.isfinite(col)]
            if col.size >= 2:
                out[j] = float(np.var(col, ddof=1))
            continue
        d2 = col[2:] - 2.0 * col[1:-1] + col[:-2]
        d2 = d2[np.isfinite(d2)]
        if d2.size == 0:
            continue
        if method == "diff2":
            out[j] = float(np.mean(d2 * d2) / 6.0)
        elif method == "mad":
            out[j] = float((np.median(np.abs(d2)) / 0.6744897501960817) ** 2 / 6.0)
        else:
            raise BadInput(f"noise variance method {method!r}: expected 'diff2', 'mad' or 'static'")
    return out


@dataclass(frozen=True)
class AverageOutput:
    """Averaged rows: one column per axis."""

    axes: tuple[str, ...]
    value: np.ndarray  # float64[n, a]
    var: np.ndarray  # float64[n, a]
    flags: np.ndarray  # uint8[n, a]
    nvalid: np.ndarray  # int16[n, a] channels used per row


class Averager:
    """Per-axis channel average; ``process`` blocks in turn (row by row independent).

    Parameters
    ----------
    channels:     channel names of the array (column order of the values).
    array:        the array's name (axis name of channels without a suffix).
    weights:      "equal" or "ivw".
    mask:         channel names to leave out.
    calibration:  Calibration (bias/scale per channel) or None.
    variances:    per-channel noise variances (dict name -> σ², or a sequence
                  in column order); or ``sigma``: one σ for every channel.
    var_window:   rows used to estimate the variances when not given.
    var_method:   "diff2" | "mad" | "static" (see :func:`noise_variance`).
    exclude_status: status bits that make a sample invalid.
    """

    def __init__(self, channels, *, array: str = "", weights: str = "equal", mask=(), calibration=None,
                 variances=None, sigma: float | None = None, var_window: int = 4000, var_method: str = "diff2",
                 exclude_status: int = DEFAULT_EXCLUDE) -> None:
        channels = tuple(channels)
        if not channels:
            raise BadInput(f"array {array!r} has no channels to fuse")
        if weights not in ("equal", "ivw"):
            raise BadInput(f"average weights {weights!r}: expected 'equal' or 'ivw'")
        mask = tuple(mask or ())
        unknown = [m for m in mask if m not in channels]
        if unknown:
            raise BadInput(f"mask: channel {unknown[0]!r} is not in array {array!r} (channels: {', '.join(channels)})")
        keep = [i for i, c in enumerate(channels) if c not in mask]
        if not keep:
            raise BadInput(f"mask {', '.join(mask)} removes every channel of array {array!r}")
        if var_window < 3:
            raise BadInput(f"var_window: expected at least 3 rows, got {var_window}")
        self.all_channels = channels
        self.keep = np.array(keep, np.int64)
        self.channels = tuple(channels[i] for i in keep)
        self.array = array
        self.weights = weights
        cal = calibration or Calibration()
        self.bias, self.scale = cal.arrays(self.all_channels)
        self.bias, self.scale = self.bias[self.keep], self.scale[self.keep]
        groups = channel_groups(self.channels)
        self.axes = tuple(ax if ax else (array or "rate") for ax in groups)
        self.groups = [np.array(g, np.int64) for g in groups.values()]
        self.var_window = int(var_window)
        self.var_method = var_method
        self.exclude_status = int(exclude_status)
        self.sigma2 = self._given_variances(variances, sigma)

    def _given_variances(self, variances, sigma) -> np.ndarray | None:
        if variances is not None and sigma is not None:
            raise BadInput("give either variances or sigma, not both")
        if sigma is not None:
            if not (math.isfinite(sigma) and sigma > 0):
                raise BadInput(f"sigma: expected a positive number, got {sigma!r}")
            return np.full(len(self.channels), float(sigma) ** 2)
        if variances is None:
            return None
        if isinstance(variances, dict):
            missing = [c for c in self.channels if c not in variances]
            if missing:
                raise BadInput(f"variances: no value for channel {missing[0]!r}")
            v = np.array([float(variances[c]) for c in self.channels])
        else:
            v = np.asarray(variances, np.float64)
            if v.shape == (len(self.all_channels),):
                v = v[self.keep]
            elif v.shape != (len(self.channels),):
                raise BadInput(f"variances: expected {len(self.all_channels)} values, got {v.shape}")
        if not np.all(np.isfinite(v) & (v > 0)):
            raise BadInput("variances: every channel variance must be positive and finite")
        return v

    @property
    def ready(self) -> bool:
        return self.sigma2 is not None

    def prepare(self, values: np.ndarray, status: np.ndarray | None, before: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated values of the kept channels [rows, kept] and whether each sample is valid.

        ``before``: raw rows put ahead of ``values`` (the rows of a sub-block still open at the end
        of the last block; ``status`` then covers both): both calibrated straight into one array
        (no copy of a calibrated block, no join of the raw values); the bits are those of the
        joined rows."""
        values = np.asarray(values, np.float64)
        if values.ndim != 2 or values.shape[1] != len(self.all_channels):
            raise BadInput(f"array {self.array!r}: expected values [rows, {len(self.all_channels)}], "
                           f"got {list(values.shape)}")
        if before is not None and before.shape[0]:  # the same two operations per sample, in place
            nb = before.shape[0]
            y = np.empty((nb + values.shape[0], len(self.keep)), order="F")
            np.subtract(np.asarray(before, np.float64)[:, self.keep], self.bias, out=y[:nb])
            np.subtract(values[:, self.keep], self.bias, out=y[nb:])
            y /= self.scale
        else:
            y = (values[:, self.keep] - self.bias) / self.scale
        valid = np.isfinite(y)
        if status is not None:
            valid &= (np.asarray(status)[:, self.keep] & self.exclude_status) == 0
        return y, valid

    def _estimate(self, y: np.ndarray, valid: np.ndarray) -> None:
        yy = np.where(valid, y, np.nan)[: self.var_window]
        v = noise_variance(yy, self.var_method)
        bad = ~(np.isfinite(v) & (v > 0))
        if np.all(bad):
            raise BadInput(f"array {self.array!r}: cannot estimate channel noise variances from "
                           f"{yy.shape[0]} rows (no valid samples?)")
        if np.any(bad):
            # A channel whose variance cannot be estimated (dead or constant) gets
            # the largest estimate of the others: it never dominates an ivw average.
            names = [self.channels[i] for i in np.flatnonzero(bad)]
            log.warning("array %r: noise variance of %s not estimable; using the largest of the others",
                        self.array, ", ".join(names))
            v[bad] = np.nanmax(v[~bad])
        self.sigma2 = v

    def estimate(self, values: np.ndarray, status: np.ndarray | None = None) -> None:
        """Estimate the channel noise variances from the first ``var_window`` rows given, then freeze them."""
        y, valid = self.prepare(values, status)
        self._estimate(y, valid)

    def process(self, values: np.ndarray, status: np.ndarray | None = None) -> AverageOutput:
        """Average a block of rows (the variances must be known: given, or :meth:`estimate` called)."""
        if self.sigma2 is None:
            raise RuntimeError("Averager.process before the noise variances are known (call estimate first)")
        y, valid = self.prepare(values, status)
        return self.average(y, valid)

    def _empty(self) -> AverageOutput:
        a = len(self.axes)
        return AverageOutput(self.axes, np.empty((0, a)), np.empty((0, a)), np.empty((0, a), np.uint8),
                             np.empty((0, a), np.int16))

    def channel_weights(self) -> np.ndarray:
        """Un-normalised weights per kept channel."""
        if self.weights == "equal":
            return np.ones(len(self.channels))
        return 1.0 / self.sigma2

    def average(self, y: np.ndarray, valid: np.ndarray) -> AverageOutput:
        """Average prepared rows (:meth:`prepare`), leaving out the samples not ``valid``
        (e.g. those a fault monitor masked)."""
        n, a = y.shape[0], len(self.axes)
        value = np.empty((n, a))
        var = np.empty((n, a))
        flags = np.zeros((n, a), np.uint8)
        nvalid = np.zeros((n, a), np.int16)
        w = self.channel_weights()
        for ai, cols in enumerate(self.groups):
            sw = np.zeros(n)
            swy = np.zeros(n)
            sw2v = np.zeros(n)
            cnt = np.zeros(n, np.int16)
            # a fixed order of additions: the same bits whatever the block size
            for c in cols:
                ok = valid[:, c]
                wc = np.where(ok, w[c], 0.0)
                sw += wc
                swy += np.where(ok, wc * y[:, c], 0.0)
                sw2v += wc * wc * self.sigma2[c]
                cnt += ok
            none = cnt == 0
            with np.errstate(invalid="ignore", divide="ignore"):
                value[:, ai] = np.where(none, np.nan, swy / sw)
                var[:, ai] = np.where(none, np.nan, sw2v / (sw * sw))
            flags[:, ai] = np.where(none, FLAG_NO_CHANNEL, np.where(cnt < len(cols), FLAG_PARTIAL, 0))
            nvalid[:, ai] = cnt
            if none.any():
                log.warning("array %r axis %s: %d row(s) with no valid channel (estimate NaN, flagged)",
                            self.array, self.axes[ai], int(none.sum()))
        return AverageOutput(self.axes, value, var, flags, nvalid)
