"""Output shaping of a MEMS gyro: digital low-pass, ODR decimation, sample-and-hold,
quantisation (DESIGN.md §4: real parts shape the short-τ end of the Allan curve).

A digital gyro samples its sense channel at an internal rate, filters it with
a configurable digital low-pass (DLPF), keeps every k-th filtered sample as its
output data rate (ODR), rounds to the range's LSB and holds the last value in
its output registers until the next update; a host that polls faster than the
ODR reads the same value again (sample-and-hold).

Where a datasheet gives only the −3 dB bandwidth of a filter (not its
structure), it is modelled as a Butterworth low-pass of the stated order with
that bandwidth, designed by the bilinear transform at the rate it runs at
(docs/chips.md says so per part).

Hot loops are numba kernels over float64[n, C] arrays; the filter state is
kept between calls, so a record shaped in blocks gives the same bits as one
shaped whole.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from hil.errors import BadInput


@functools.cache
def _sos_kernel():
    import numba

    @numba.njit(cache=True)
    def sos_filter(sos, zi, x, out):
        """Cascade of second-order sections (direct form II transposed).

        sos float64[S, 6] (b0 b1 b2 a0 a1 a2, a0 = 1); zi float64[S, C, 2] state,
        updated in place; x, out float64[n, C].
        """
        n, C = x.shape
        S = sos.shape[0]
        for i in range(n):
            for c in range(C):
                v = x[i, c]
                for s in range(S):
                    b0, b1, b2 = sos[s, 0], sos[s, 1], sos[s, 2]
                    a1, a2 = sos[s, 4], sos[s, 5]
                    y = b0 * v + zi[s, c, 0]
                    zi[s, c, 0] = b1 * v - a1 * y + zi[s, c, 1]
                    zi[s, c, 1] = b2 * v - a2 * y
                    v = y
                out[i, c] = v

    return sos_filter


def butterworth_sos(order: int, bandwidth_hz: float, rate_hz: float) -> np.ndarray:
    """Second-order sections of a Butterworth low-pass (−3 dB at ``bandwidth_hz``)
    at ``rate_hz``, by the bilinear transform (scipy.signal.butter)."""
    from scipy.signal import butter

    if not (isinstance(order, int) and order >= 1):
        raise BadInput(f"low-pass order: expected an integer >= 1, got {order!r}")
    if not (0.0 < bandwidth_hz < rate_hz / 2.0):
        raise BadInput(f"low-pass bandwidth {bandwidth_hz!r} Hz: must be between 0 and half "
                       f"the filter's rate ({rate_hz / 2.0:g} Hz)")
    return np.ascontiguousarray(butter(order, bandwidth_hz, fs=rate_hz, output="sos"), np.float64)


@dataclass(frozen=True)
class Shaping:
    """How a part shapes its output.

    rate_hz:      rate the filter runs at (samples in) [Hz]
    bandwidth_hz: −3 dB bandwidth of the low-pass; None = no filter
    order:        Butterworth order of the modelled low-pass
    decimation:   keep every ``decimation``-th filtered sample (ODR = rate/decimation)
    lsb:          quantisation step of the output (same unit as the samples); 0 = none
    """

    rate_hz: float
    bandwidth_hz: float | None = None
    order: int = 1
    decimation: int = 1
    lsb: float = 0.0

    @property
    def odr_hz(self) -> float:
        return self.rate_hz / self.decimation

    def output_arw(self, arw: float) -> float:
        """White-noise density of the output for an input density ``arw``: the
        low-pass H decimated by D without anti-aliasing folds its stop band onto
        0 Hz, N·√(Σ_k |H(e^{j2πk/D})|²), plus the LSB's white noise lsb²/12 per
        output sample (docs/allan.md, "Aliasing")."""
        gain2 = 1.0
        if self.bandwidth_hz is not None:
            from scipy.signal import sosfreqz

            w = 2.0 * np.pi * np.arange(self.decimation) / self.decimation
            _, h = sosfreqz(butterworth_sos(self.order, self.bandwidth_hz, self.rate_hz), worN=w)
            gain2 = float(np.sum(np.abs(h) ** 2))
        return math.sqrt(arw * arw * gain2 + self.lsb ** 2 / 12.0 / self.odr_hz)

    def validate(self, where: str = "shaping") -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise BadInput(f"{where}.rate_hz: must be a positive number of Hz, got {self.rate_hz!r}")
        if not (isinstance(self.decimation, int) and self.decimation >= 1):
            raise BadInput(f"{where}.decimation: expected an integer >= 1, got {self.decimation!r}")
        if not (math.isfinite(self.lsb) and self.lsb >= 0):
            raise BadInput(f"{where}.lsb: must be >= 0, got {self.lsb!r}")
        if self.bandwidth_hz is not None:
            butterworth_sos(self.order, self.bandwidth_hz, self.rate_hz)


class Shaper:
    """Stateful low-pass + decimation + quantisation of ``channels`` channels.

    ``process(x)`` takes float64[n, C] at ``shaping.rate_hz`` and returns the
    output samples at the ODR (those whose index is a multiple of the
    decimation, counted over the whole record).
    """

    def __init__(self, shaping: Shaping, channels: int) -> None:
        shaping.validate()
        self.shaping = shaping
        self.channels = int(channels)
        if shaping.bandwidth_hz is not None:
            self._sos = butterworth_sos(shaping.order, shaping.bandwidth_hz, shaping.rate_hz)
        else:
            self._sos = np.zeros((0, 6))
        self._zi = np.zeros((self._sos.shape[0], self.channels, 2))
        self._primed = False
        self._n_in = 0

    def process(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.channels:
            raise BadInput(f"shaping: expected samples [n, {self.channels}], got shape {x.shape}")
        if x.shape[0] == 0:
            return x.copy()
        if self._sos.shape[0]:
            if not self._primed:
                # Start in the steady state of the first sample (no start-up transient):
                # the state of each section for a constant input u is that of
                # scipy.signal.sosfilt_zi scaled by u.
                from scipy.signal import sosfilt_zi

                self._zi[:] = sosfilt_zi(self._sos)[:, None, :] * x[0][None, :, None]
            y = np.empty_like(x)
            _sos_kernel()(self._sos, self._zi, x, y)
        else:
            y = x
        self._primed = True
        d = self.shaping.decimation
        first = (-self._n_in) % d
        self._n_in += x.shape[0]
        out = y[first::d]
        return quantise(out, self.shaping.lsb)


def quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    """Round to the nearest multiple of ``lsb`` (no rounding when lsb = 0)."""
    if lsb <= 0:
        return np.array(x, dtype=np.float64, copy=True)
    return np.rint(np.asarray(x, dtype=np.float64) / lsb) * lsb


def sample_and_hold(t_update: np.ndarray, values: np.ndarray, t_poll: np.ndarray) -> np.ndarray:
    """What a host reads at ``t_poll``: the last value updated at or before each poll
    instant (output registers hold it until the next update). Polls before the
    first update are BadInput."""
    t_update = np.asarray(t_update)
    t_poll = np.asarray(t_poll)
    idx = np.searchsorted(t_update, t_poll, side="right") - 1
    if idx.size and idx[0] < 0:
        raise BadInput("sample-and-hold: a poll comes before the first output update")
    return np.asarray(values)[idx]


def hold_repeat(values: np.ndarray, factor: int) -> np.ndarray:
    """Sample-and-hold for a host polling an integer ``factor`` times faster than
    the ODR, in phase with it: every output value read ``factor`` times."""
    if not (isinstance(factor, int) and factor >= 1):
        raise BadInput(f"sample-and-hold factor: expected an integer >= 1, got {factor!r}")
    return np.repeat(np.asarray(values), factor, axis=0)


class HeldOutput:
    """A part's output chain as a host polling at ``host_rate_hz`` reads it: the
    low-pass at ``shaping.rate_hz``, decimation to the ODR, quantisation, and the
    output registers holding each ODR update until the next (sample-and-hold).

    The filter's rate must be an integer multiple ``ratio`` of the host rate, and
    the host rate an integer multiple ``hold`` of the ODR. Input sample i is at
    (i + 1)/rate_hz; ODR update j is the filter's output at input sample j·d;
    host sample k (at (k + 1)/host_rate_hz, input sample (k + 1)·ratio − 1)
    reads the last update at or before it: j = ⌊((k + 1)·ratio − 1)/d⌋.
    ``process`` takes the input of ``n·ratio`` samples for the next ``n`` host
    samples; the result does not depend on how the host samples are batched.
    """

    def __init__(self, shaping: Shaping, host_rate_hz: float, channels: int,
                 where: str = "shaping") -> None:
        shaping.validate(where)
        ratio = shaping.rate_hz / host_rate_hz
        hold = host_rate_hz / shaping.odr_hz
        if not (ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise BadInput(f"{where}: the filter's rate ({shaping.rate_hz:g} Hz) must be an integer "
                           f"multiple of the sample rate ({host_rate_hz:g} Hz)")
        if not (hold >= 1 and abs(hold - round(hold)) < 1e-9):
            raise BadInput(f"{where}: the sample rate ({host_rate_hz:g} Hz) must be an integer "
                           f"multiple of the output data rate ({shaping.odr_hz:g} Hz)")
        self.shaping = shaping
        self.ratio = int(round(ratio))
        self.hold = int(round(hold))
        self.channels = int(channels)
        self._shaper = Shaper(shaping, channels)
        self._k = 0                        # host samples read so far
        self._j = 0                        # ODR updates made so far
        self._last = np.zeros(self.channels)   # the latest update (held)

    def process(self, x: np.ndarray) -> np.ndarray:
        """Host samples float64[n, C] from the next n·ratio input samples [n·ratio, C]."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] % self.ratio:
            raise BadInput(f"held output: expected [n·{self.ratio}, {self.channels}] input samples, "
                           f"got shape {x.shape}")
        n = x.shape[0] // self.ratio
        upd = np.vstack([self._last[None, :], self._shaper.process(x)])
        k = np.arange(self._k, self._k + n, dtype=np.int64)
        j = ((k + 1) * self.ratio - 1) // self.shaping.decimation
        out = upd[j - (self._j - 1)]
        self._j += upd.shape[0] - 1
        self._k += n
        self._last = upd[-1].copy()
        return out


def shaped_static(shaping: Shaping, seconds: float, channels: int, *, arw: float,
                  bias_instability: float = 0.0, rrw: float = 0.0, hold: int = 1,
                  seed: int = 0, slow_rate_hz: float = 100.0,
                  bi_tau: tuple[float, float] = (1.0, 1e4)) -> tuple[np.ndarray, float]:
    """A static record of ``channels`` channels as a part with this output chain
    gives it, made directly (no truth model): white rate noise of density ``arw``
    at the filter's rate through the low-pass and the decimation; bias instability
    and rate random walk (hil.errormodel, one Gauss–Markov process per decade over
    ``bi_tau``) made at ``slow_rate_hz`` and read at the ODR by sample-and-hold
    (their correlation times are far beyond the ODR's period); the sum quantised
    to the LSB, then each value read ``hold`` times. Returns (values [n, C] at
    odr·hold, that rate)."""
    from hil.errormodel import ErrorModel, ErrorProcess

    rows = int(round(seconds * shaping.odr_hz))
    rng = np.random.default_rng(seed)
    white = rng.standard_normal((rows * shaping.decimation, channels), dtype=np.float32)
    white = white.astype(np.float64) * (arw * math.sqrt(shaping.rate_hz))
    unquantised = Shaping(shaping.rate_hz, shaping.bandwidth_hz, shaping.order, shaping.decimation)
    y = Shaper(unquantised, channels).process(white)
    if bias_instability > 0 or rrw > 0:
        model = ErrorModel(bias_instability=bias_instability, rrw=rrw, bi_tau=bi_tau, bi_per_decade=1)
        slow = ErrorProcess(model, channels, slow_rate_hz, seed=seed + 1).noise(
            int(math.ceil(seconds * slow_rate_hz)))
        k = np.minimum((np.arange(rows) * (slow_rate_hz / shaping.odr_hz)).astype(np.int64),
                       slow.shape[0] - 1)
        y += slow[k]
    return hold_repeat(quantise(y, shaping.lsb), hold), shaping.odr_hz * hold
