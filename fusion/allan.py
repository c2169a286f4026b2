"""Allan deviation family from rate samples (IEEE Std 952-1997 Annex C, NIST SP 1065).

Input is a 1-D float64 array of rate samples ``y`` (rad/s or any unit) taken at
``rate`` Hz: frequency-like data in the sense of NIST SP 1065 §1.5. The phase
(angle) record is its running integral with the mean removed,

    x_0 = 0,   x_j = τ0 · Σ_{i<j} (y_i − ȳ),   j = 0 … N   (N + 1 points),

and every statistic below is the usual phase-domain estimator on those N + 1
points (NIST SP 1065 eqs. 7, 11, 14), so the values equal those of tools that
integrate frequency data the same way (allantools with ``data_type="freq"``).
The phase is never stored: the second difference of phase over m samples is a
difference of two m-sample window sums of ``y``,

    x_{j+2m} − 2 x_{j+m} + x_j = τ0 (W_{j+m} − W_j),   W_j = Σ_{i=j}^{j+m−1} y_i,

which the kernels compute from ``y`` directly (the mean cancels), either from a
block-local running sum that all short τ share, or, for long τ, by updating
W_{j+m} − W_j one sample at a time. Memory beyond the input is O(τ count + one
block), not O(N).

Public API (one signature per statistic, one result type):

    oadev(y, rate, taus="octave", *, m=None, ci=ONE_SIGMA, noise="auto", edf="greenhall")
    adev(...), mdev(...)                      same signature
    StreamingAllan(rate, taus="octave", *, max_m=2**20, ...)   chunked oadev
    edf_greenhall(alpha, d, m, n_phase, overlapping, modified)
    edf_simple(n_phase, m, alpha)
    confidence_interval(dev, edf, ci=ONE_SIGMA)
    identify_noise(z)                         lag-1 ACF power-law exponent
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Iterable

import numba
import numpy as np

from hil.errors import BadInput

# Coverage of ±1 standard deviation of a normal law, erf(1/√2) (NIST SP 1065 §5.3).
ONE_SIGMA = 0.6826894921370859

GRIDS = ("octave", "decade", "dense", "all")

# "dense" grid: log-spaced averaging factors, this many per decade (rounded, unique).
DENSE_PER_DECADE = 20

# Power-law exponents α of the rate PSD S_y(f) ∝ f^α (NIST SP 1065 Table 2) and the
# IEEE Std 952 gyro terms that produce them (Annex C, Table C.1).
NOISE_ALPHA = {
    "wpm": 2, "white-pm": 2, "quantization": 2,      # angle (phase) white: Q
    "fpm": 1, "flicker-pm": 1,
    "wfm": 0, "white-fm": 0, "arw": 0,               # rate white: N
    "ffm": -1, "flicker-fm": -1, "bias": -1,         # rate flicker: B
    "rwfm": -2, "random-walk-fm": -2, "rrw": -2,     # rate random walk: K
}

# Lag-1 autocorrelation noise identification (Riley & Greenhall 2004, "Power law
# noise identification using the lag 1 autocorrelation"): at least this many
# averaged points, at most d_max = 2 differences for the Allan family.
_ID_MIN_POINTS = 30
_ID_MAX_POINTS = 1 << 14
_ID_DMAX = 2

# Kernel tuning (no effect on values beyond rounding).
_BLOCK = 1 << 17          # d-indices per block of the short-τ kernel
_SHORT_M = 1 << 15        # m up to this use the block-local running sum


@dataclass(frozen=True)
class AllanResult:
    """One deviation curve: arrays indexed by τ, all the same length."""

    taus: np.ndarray      # averaging time τ = m / rate  [s]
    m: np.ndarray         # averaging factor (samples), int64
    dev: np.ndarray       # deviation, unit of the input
    dev_lo: np.ndarray    # lower confidence bound
    dev_hi: np.ndarray    # upper confidence bound
    n: np.ndarray         # number of terms in the estimator sum, int64
    edf: np.ndarray       # equivalent degrees of freedom
    alpha: np.ndarray     # power-law noise exponent used for edf, int64
    kind: str = "oadev"   # "oadev" | "adev" | "mdev"
    rate: float = 1.0     # sample rate [Hz]
    ci: float = ONE_SIGMA  # coverage of [dev_lo, dev_hi]
    n_samples: int = 0    # rate samples in the record

    def __len__(self) -> int:
        return int(self.taus.shape[0])


# --------------------------------------------------------------------------- input


_SCAN_CHUNK = 1 << 20


def _first_non_finite(y: np.ndarray) -> int:
    """Index of the first NaN/inf sample or -1 (chunked: small temporaries)."""
    for a in range(0, y.shape[0], _SCAN_CHUNK):
        ok = np.isfinite(y[a:a + _SCAN_CHUNK])
        if not ok.all():
            return a + int(np.argmin(ok))
    return -1


def _as_rate_samples(y, where: str = "rate samples") -> np.ndarray:
    arr = np.asarray(y)
    if arr.ndim != 1:
        raise BadInput(f"{where}: expected a 1-D array, got shape {arr.shape}")
    if arr.dtype != np.float64:
        if not np.issubdtype(arr.dtype, np.number):
            raise BadInput(f"{where}: expected numbers, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
    arr = np.ascontiguousarray(arr)
    if arr.shape[0] == 0:
        raise BadInput(f"{where}: empty record")
    bad = _first_non_finite(arr)
    if bad >= 0:
        raise BadInput(f"{where}: non-finite value {float(arr[bad])} at sample {bad} "
                       f"(of {arr.shape[0]})")
    return arr


def _check_rate(rate) -> float:
    try:
        r = float(rate)
    except (TypeError, ValueError):
        raise BadInput(f"sample rate: expected a number in Hz, got {rate!r}") from None
    if not math.isfinite(r) or r <= 0:
        raise BadInput(f"sample rate: must be a positive number of Hz, got {rate!r}")
    return r


# --------------------------------------------------------------------------- τ grids


def terms(kind: str, n_samples: int, m):
    """Number of terms of each estimator for averaging factors m (NIST SP 1065):
    oadev N+1−2m (eq. 11), adev ⌊N/m⌋−1 (eq. 7), mdev N+2−3m (eq. 14), with
    N rate samples, i.e. N+1 phase points."""
    m = np.asarray(m, dtype=np.int64)
    if kind == "oadev":
        return n_samples + 1 - 2 * m
    if kind == "adev":
        return n_samples // m - 1
    if kind == "mdev":
        return n_samples + 2 - 3 * m
    raise BadInput(f"unknown statistic {kind!r}")


def _max_m(kind: str, n_samples: int) -> int:
    """Largest m whose estimator still has two terms (one term has no spread)."""
    if kind == "oadev":
        return (n_samples - 1) // 2
    if kind == "adev":
        return n_samples // 3
    return n_samples // 3


def grid_m(grid: str, m_max: int) -> np.ndarray:
    """Averaging factors of a named grid up to m_max (ascending, unique)."""
    if m_max < 1:
        return np.zeros(0, dtype=np.int64)
    if grid == "octave":
        m = 2 ** np.arange(int(math.log2(m_max)) + 1)
    elif grid == "decade":   # 1, 2, 4, 10, 20, 40, ... as Stable32 does
        k = int(math.log10(m_max)) + 1
        m = (np.array([1, 2, 4])[None, :] * 10 ** np.arange(k)[:, None]).ravel()
    elif grid == "dense":
        top = math.log10(m_max)
        exps = np.arange(int(top * DENSE_PER_DECADE) + 1) / DENSE_PER_DECADE
        m = np.concatenate([np.round(10.0 ** exps), [m_max]])
    elif grid == "all":
        m = np.arange(1, m_max + 1)
    else:
        raise BadInput(f"τ grid: unknown name {grid!r} (use one of {', '.join(GRIDS)}, "
                       "or an array of τ in seconds)")
    m = np.unique(m.astype(np.int64))
    return m[(m >= 1) & (m <= m_max)]


def _select_m(kind, n_samples, rate, taus, m) -> np.ndarray:
    m_max = _max_m(kind, n_samples)
    if m is not None:
        ms = np.unique(np.asarray(m, dtype=np.int64).ravel())
    elif isinstance(taus, str):
        ms = grid_m(taus, m_max)
    else:
        t = np.asarray(taus, dtype=np.float64).ravel()
        if t.size == 0 or not np.all(np.isfinite(t)):
            raise BadInput(f"τ list: expected finite values in seconds, got {taus!r}")
        # τ → m by rounding to the nearest sample (half to even, as numpy rounds).
        ms = np.unique(np.round(t * rate).astype(np.int64))
    ms = ms[(ms >= 1) & (ms <= m_max)]
    if ms.size == 0:
        raise BadInput(f"record too short for any τ: {n_samples} samples at {rate:g} Hz "
                       f"({kind} needs at least 3 samples "
                       "and a τ that leaves two terms)")
    return ms


# --------------------------------------------------------------------------- kernels


@numba.njit(cache=True)
def _window_diff(y, j, m):
    """W_{j+m} − W_j = Σ_{k<m} (y[j+m+k] − y[j+k]) from 2m samples."""
    s = 0.0
    for k in range(m):
        s += y[j + m + k] - y[j + k]
    return s


@numba.njit(cache=True)
def _step(y, i, m):
    """(W_{i+1+m} − W_{i+1}) − (W_{i+m} − W_i), as differences of neighbours."""
    return (y[i + 2 * m] - y[i + m]) - (y[i + m] - y[i])


@numba.njit(cache=True)
def _oavar_sums_long(y, ms, ns):
    """Σ_{j<n} (W_{j+m} − W_j)² for long τ, all advanced in one pass over the
    samples: each difference is updated by its neighbours' step, so the τ share
    the streams y[j], y[j+m], y[j+2m] (octave τ: 2m of one is m of the next) and
    their add chains run side by side. Rounding grows as eps·√N, ~1e-13 here."""
    K = ms.shape[0]
    d = np.empty(K)
    s = np.zeros(K)
    for k in range(K):
        d[k] = _window_diff(y, 0, ms[k])
    i = 0
    active = K                    # ms ascending → ns descending
    while active > 0:
        stop = ns[active - 1]
        while i < stop:
            for k in range(active):
                dk = d[k]
                s[k] += dk * dk
                if i + 1 < ns[k]:
                    d[k] = dk + _step(y, i, ms[k])
            i += 1
        active -= 1
    return s


@numba.njit(cache=True)
def _local_phase(y, a, length, out):
    """out[q] = Σ_{p<q} (y[a+p] − y[a]) for q ≤ length: block-local phase. Four
    interleaved partial sums, then joined (the offset y[a] cancels in every
    second difference)."""
    c = y[a]
    quarter = (length + 3) // 4
    out[0] = 0.0
    b1 = quarter
    b2 = 2 * quarter
    b3 = 3 * quarter
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    for q in range(quarter):
        s0 += y[a + q] - c
        out[q + 1] = s0
        if b1 + q < length:
            s1 += y[a + b1 + q] - c
            out[b1 + q + 1] = s1
        if b2 + q < length:
            s2 += y[a + b2 + q] - c
            out[b2 + q + 1] = s2
        if b3 + q < length:
            s3 += y[a + b3 + q] - c
            out[b3 + q + 1] = s3
    for b in (b1, b2, b3):
        if b < length:
            off = out[b]
            hi = min(b + quarter, length)
            for q in range(b + 1, hi + 1):
                out[q] += off


@numba.njit(cache=True, fastmath=True)
def _sq_second_diff(row, m, count):
    """Σ_{t<count} (row[t+2m] − 2 row[t+m] + row[t])² on a finite local row."""
    r0 = row[:count]
    r1 = row[m:m + count]
    r2 = row[2 * m:2 * m + count]
    s = 0.0
    for t in range(count):
        v = (r2[t] - r1[t]) - (r1[t] - r0[t])
        s += v * v
    return s


@numba.njit(cache=True)
def _oavar_sums_short(y, ms, ns, block):
    """Σ (W_{j+m} − W_j)² for every short m at once, block by block: each block
    builds one local phase row that all these τ share."""
    K = ms.shape[0]
    out = np.zeros(K)
    if K == 0:
        return out
    N = y.shape[0]
    span = 2 * ms[K - 1]
    row = np.empty(block + span + 1)
    n_top = ns[0]
    a = 0
    while a < n_top:
        length = min(block + span, N - a)
        _local_phase(y, a, length, row)
        for k in range(K):
            count = min(block, ns[k] - a)
            if count > 0:
                out[k] += _sq_second_diff(row, ms[k], count)
        a += block
    return out


@numba.njit(cache=True)
def _oavar_sums(y, ms, ns, short_m, block):
    """Σ_{j<n} (W_{j+m} − W_j)² for each m (overlapping, NIST SP 1065 eq. 11)."""
    K = ms.shape[0]
    out = np.zeros(K)
    n_short = 0
    while n_short < K and ms[n_short] <= short_m:
        n_short += 1
    out[:n_short] = _oavar_sums_short(y, ms[:n_short], ns[:n_short], block)
    out[n_short:] = _oavar_sums_long(y, ms[n_short:], ns[n_short:])
    return out


@numba.njit(cache=True)
def _avar_sums(y, ms, ns):
    """Σ_k (W_{(k+1)m} − W_{km})² over non-overlapping windows (NIST SP 1065 eq. 7)."""
    K = ms.shape[0]
    out = np.zeros(K)
    for k in range(K):
        m = ms[k]
        s = 0.0
        for j in range(ns[k]):
            d = _window_diff(y, j * m, m)
            s += d * d
        out[k] = s
    return out


@numba.njit(cache=True)
def _mvar_sum(y, m, n):
    """Σ_{j<n} v_j², v_j = Σ_{i=j}^{j+m−1} (W_{i+m} − W_i) (NIST SP 1065 eq. 14).

    v advances by e_j = (W_{j+2m} − W_{j+m}) − (W_{j+m} − W_j), and e by the third
    difference of neighbours; both restart from direct sums every `seg` terms,
    which keeps the double accumulation's rounding at the 1e-13 level."""
    seg = max(1024, 64 * m)
    total = 0.0
    a = 0
    while a < n:
        b = min(a + seg, n)
        d = _window_diff(y, a, m)
        v = 0.0
        for i in range(a, a + m - 1):
            v += d
            d += _step(y, i, m)
        v += d                       # v_a; d is now W_{a+2m−1} − W_{a+m−1}
        s = v * v
        if b - a > 1:
            e = (d + _step(y, a + m - 1, m)) - _window_diff(y, a, m)
            for j in range(a, b - 2):
                v += e
                s += v * v
                e += ((y[j + 3 * m] - y[j + 2 * m]) - 2.0 * (y[j + 2 * m] - y[j + m])
                      + (y[j + m] - y[j]))
            v += e
            s += v * v
        total += s
        a = b
    return total


@numba.njit(cache=True)
def _mvar_sums(y, ms, ns):
    out = np.zeros(ms.shape[0])
    for k in range(ms.shape[0]):
        out[k] = _mvar_sum(y, ms[k], ns[k])
    return out


@numba.njit(cache=True)
def _block_sums(y, m, count):
    """Sums of the first `count` consecutive m-sample blocks of y."""
    z = np.empty(count)
    for k in range(count):
        s = 0.0
        base = k * m
        for i in range(m):
            s += y[base + i]
        z[k] = s
    return z


# --------------------------------------------------------------------------- noise ID


@numba.njit(cache=True)
def _lag1_acf(x):
    """Lag-1 autocorrelation Σ(x_k − x̄)(x_{k+1} − x̄) / Σ(x_k − x̄)² (Riley &
    Greenhall 2004, eq. 2); 0 for a constant series."""
    n = x.shape[0]
    mean = 0.0
    for v in x:
        mean += v
    mean /= n
    num = 0.0
    den = 0.0
    prev = x[0] - mean
    den = prev * prev
    for k in range(1, n):
        c = x[k] - mean
        num += prev * c
        den += c * c
        prev = c
    return num / den if den > 0.0 else 0.0


@numba.njit(cache=True)
def _detrend(z):
    """z minus its least-squares line."""
    n = z.shape[0]
    kc = 0.5 * (n - 1)
    zm = 0.0
    for v in z:
        zm += v
    zm /= n
    skz = 0.0
    skk = 0.0
    for k in range(n):
        skz += (k - kc) * (z[k] - zm)
        skk += (k - kc) * (k - kc)
    b = skz / skk if skk > 0.0 else 0.0
    out = np.empty(n)
    for k in range(n):
        out[k] = z[k] - zm - b * (k - kc)
    return out


@numba.njit(cache=True, nogil=True)
def _mean_row_sets(a, idx, starts, out):
    """out[s] = the mean of the rows idx[starts[s]:starts[s + 1]] of ``a``, summed in their
    given order (the GIL is released: the report's threads run it side by side)."""
    for s in range(starts.shape[0] - 1):
        o = out[s]
        first = a[idx[starts[s]]]
        for j in range(o.shape[0]):
            o[j] = first[j]
        for r in range(starts[s] + 1, starts[s + 1]):
            row = a[idx[r]]
            for j in range(o.shape[0]):
                o[j] += row[j]
        k = starts[s + 1] - starts[s]
        for j in range(o.shape[0]):
            o[j] /= k


def mean_row_sets(a: np.ndarray, idx: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """float64[sets, columns]: row s is the mean of the rows ``idx[starts[s]:starts[s + 1]]``
    of the 2-D float64 array ``a`` (every set non-empty), with the bits of
    ``a[rows].mean(axis=0)`` (numpy sums such a column in row order, as this does), without
    copying the rows out first. Of a report's piece (``a``: the channels' errors, one row
    per channel) these are its subsets' averages, and so are the bits of numpy's
    ``err[:, rows].mean(axis=1)``, whose gathered columns numpy lays out column by column."""
    starts = np.asarray(starts, np.int64)
    out = np.empty((starts.size - 1, a.shape[1]))
    _mean_row_sets(np.ascontiguousarray(a, np.float64), np.asarray(idx, np.int64), starts, out)
    return out


def mean_rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The mean of rows ``idx`` of the 2-D float64 array ``a``: the bits of
    ``a[idx].mean(axis=0)`` (see :func:`mean_row_sets`). A subset average's block sums
    are the mean of its channels' (fusion.report)."""
    idx = np.asarray(idx, np.int64)
    if idx.size == 0 or a.ndim != 2:
        return a[idx].mean(axis=0)
    return mean_row_sets(a, idx, np.array([0, idx.size]))[0]


def identify_noise(z: np.ndarray, dmax: int = _ID_DMAX) -> int:
    """Power-law exponent α (S_y ∝ f^α) of frequency-like data z (already averaged
    over the τ of interest) by the lag-1 autocorrelation method (Riley & Greenhall
    2004, §3): remove a linear trend, difference until δ = r1/(1+r1) < 0.25 or d
    reaches dmax, then α = −2(δ + d) rounded. Clamped to [−2, 2], where Greenhall's
    edf is defined for the Allan family (α + 2·2 > 1)."""
    x = _detrend(np.ascontiguousarray(z, dtype=np.float64))
    d = 0
    while True:
        r1 = _lag1_acf(x)
        delta = r1 / (1.0 + r1) if r1 > -1.0 else -1.0
        if delta < 0.25 or d >= dmax:
            alpha = int(-np.round(2.0 * delta)) - 2 * d
            return int(min(2, max(-2, alpha)))
        x = np.diff(x)
        d += 1


def _noise_alphas(ms, z_of_m, noise) -> np.ndarray:
    """α per m: given (name or int) or identified per τ; τ with too few averaged
    points take the last identified α (the next shorter τ), else white rate (0)."""
    if noise is None or (isinstance(noise, str) and noise == "auto"):
        return carry_alphas([identify_noise(z) if z is not None and z.shape[0] >= _ID_MIN_POINTS else None
                             for z in (z_of_m(int(m)) for m in ms)])
    alpha = _noise_alpha(noise)
    return np.full(len(ms), alpha, dtype=np.int64)


def carry_alphas(identified) -> np.ndarray:
    """α per τ from the identified ones (None where too few averaged points): a τ
    without one takes the last identified α (the next shorter τ), else white rate (0)."""
    out = np.zeros(len(identified), dtype=np.int64)
    last = 0
    for i, a in enumerate(identified):
        if a is not None:
            last = int(a)
        out[i] = last
    return out


def _noise_alpha(noise) -> int:
    if isinstance(noise, str):
        key = noise.strip().lower()
        if key not in NOISE_ALPHA:
            raise BadInput(f"noise type: unknown {noise!r} (use 'auto', an exponent "
                           f"-2..2 or one of {', '.join(sorted(NOISE_ALPHA))})")
        return NOISE_ALPHA[key]
    if isinstance(noise, (int, np.integer)) and -2 <= int(noise) <= 2:
        return int(noise)
    raise BadInput(f"noise type: expected 'auto', a name or an integer -2..2, got {noise!r}")


def _batch_blocks(y: np.ndarray):
    """z_of_m for batch data: the first ≤ _ID_MAX_POINTS block sums of m samples.
    For m a multiple of a power-of-two base b, from one coarse series of b-sample
    sums (one pass over y for all long τ)."""
    N = y.shape[0]
    b = 1 << max(0, math.ceil(math.log2(max(1.0, N / _ID_MAX_POINTS))))
    coarse = []

    def z_of_m(m):
        count = min(N // m, _ID_MAX_POINTS)
        if count < _ID_MIN_POINTS:
            return None
        if b > 1 and m % b == 0:
            if not coarse:
                coarse.append(_block_sums(y, b, N // b))
            k = m // b
            return coarse[0][:count * k].reshape(count, k).sum(axis=1)
        return _block_sums(y, m, count)
    return z_of_m


# --------------------------------------------------------------------------- edf / CI

# Greenhall & Riley 2003, "Uncertainty of stability variances based on finite
# differences" (PTTI 35), Tables 1–3: coefficients (a0, a1) of 1/edf ≈ (a0 − a1/r)/r
# for long records, indexed [α][d−1]; None where α + 2d ≤ 1 (variance undefined).
_GR_TABLE1 = {   # modified variances (F = 1)
    2: ((2 / 3, 1 / 3), (7 / 9, 1 / 2), (22 / 25, 2 / 3)),
    1: ((0.840, 0.345), (0.997, 0.616), (1.141, 0.843)),
    0: ((1.079, 0.368), (1.033, 0.607), (1.184, 0.848)),
    -1: (None, (1.048, 0.534), (1.180, 0.816)),
    -2: (None, (1.302, 0.535), (1.175, 0.777)),
    -3: (None, None, (1.194, 0.703)),
    -4: (None, None, (1.489, 0.702)),
}
_GR_TABLE2 = {   # unmodified variances (F = m)
    2: ((3 / 2, 1 / 2), (35 / 18, 1.0), (231 / 100, 3 / 2)),
    1: ((78.6, 25.2), (790.0, 410.0), (9950.0, 6520.0)),
    0: ((2 / 3, 1 / 6), (2 / 3, 1 / 3), (7 / 9, 1 / 2)),
    -1: (None, (0.852, 0.375), (0.997, 0.617)),
    -2: (None, (1.079, 0.368), (1.033, 0.607)),
    -3: (None, None, (1.053, 0.553)),
    -4: (None, None, (1.302, 0.535)),
}
_GR_TABLE3 = ((6.0, 4.0), (15.23, 12.0), (47.8, 40.0))   # α = 1: (b0, b1), by d
_GR_JMAX = 100   # Greenhall & Riley 2003 §4: exact sums up to J_max = 100 terms


def _gr_sw(t: float, alpha: int) -> float:
    """Greenhall & Riley 2003 eq. (7): |t|^(3−α) for even α, t^(3−α) ln|t| for odd
    α (the constant sign per α cancels in the edf ratio)."""
    p = 3 - alpha
    if alpha % 2 == 0:
        return abs(t) ** p
    return 0.0 if t == 0 else t ** p * math.log(abs(t))


def _gr_sx(t: float, F: float, alpha: int) -> float:
    """Eq. (8): filter of the phase samples (F = ∞ is the limit sw with α + 2)."""
    if math.isinf(F):
        return _gr_sw(t, alpha + 2)
    return F * F * (2 * _gr_sw(t, alpha) - _gr_sw(t - 1 / F, alpha) - _gr_sw(t + 1 / F, alpha))


def _gr_sz(t: float, F: float, alpha: int, d: int) -> float:
    """Eq. (9): the d-th central difference, binomial weights (−1)^k C(2d, d+k)."""
    return sum((-1) ** abs(k) * math.comb(2 * d, d + k) * _gr_sx(t + k, F, alpha)
               for k in range(-d, d + 1))


def _gr_basic_sum(J, M, S, F, alpha, d) -> float:
    """Eq. (10)."""
    total = _gr_sz(0, F, alpha, d) ** 2 + (1 - J / M) * _gr_sz(J / S, F, alpha, d) ** 2
    for j in range(1, int(J)):
        total += 2 * (1 - j / M) * _gr_sz(j / S, F, alpha, d) ** 2
    return total


def edf_greenhall(alpha: int, d: int, m: int, n_phase: int,
                  overlapping: bool = True, modified: bool = False) -> float:
    """Equivalent degrees of freedom by Greenhall & Riley 2003 (§3–4) for a
    variance of d-th differences (d = 2: Allan) at averaging factor m over
    n_phase phase points; S = m for overlapping estimators, F = 1 for modified.

    A pure function of its integer arguments, remembered: the curves of one
    report (every channel, the average, the subsets) share their (α, m, N)."""
    return _edf_greenhall(int(alpha), int(d), int(m), int(n_phase), bool(overlapping), bool(modified))


@functools.lru_cache(maxsize=4096)
def _edf_greenhall(alpha: int, d: int, m: int, n_phase: int, overlapping: bool, modified: bool) -> float:
    if alpha + 2 * d <= 1:
        raise BadInput(f"edf: noise exponent α={alpha} is not defined for d={d} "
                       "(needs α + 2d > 1)")
    F = 1 if modified else int(m)
    S = int(m) if overlapping else 1
    L = m / F + m * d                          # filter length in phase samples
    M = 1 + math.floor(S * (n_phase - L) / m)  # number of summands
    J = min(M, (d + 1) * S)
    r = M / S
    if M < 1:
        raise BadInput(f"edf: record of {n_phase} phase points too short for m={m}")

    def exact(F_, J_=J, M_=M, S_=S):
        return _gr_sz(0, F_, alpha, d) ** 2 * M_ / _gr_basic_sum(J_, M_, S_, F_, alpha, d)

    def scaled(F_, norm):
        mp = _GR_JMAX / r
        return norm * _GR_JMAX / _gr_basic_sum(_GR_JMAX, _GR_JMAX, mp, F_(mp), alpha, d)

    if modified:                                             # case 1
        if J <= _GR_JMAX:
            return exact(1)
        if r > d + 1:
            a0, a1 = _GR_TABLE1[alpha][d - 1]
            return 1.0 / ((a0 - a1 / r) / r)
        return scaled(lambda mp: 1, _gr_sz(0, 1, alpha, d) ** 2)
    if alpha <= 0:                                           # case 2
        if J <= _GR_JMAX:
            return exact(m if m * (d + 1) <= _GR_JMAX else math.inf)
        if r > d + 1:
            a0, a1 = _GR_TABLE2[alpha][d - 1]
            return 1.0 / ((a0 - a1 / r) / r)
        return scaled(lambda mp: math.inf, _gr_sz(0, math.inf, alpha, d) ** 2)
    if alpha == 1:                                           # case 3
        if J <= _GR_JMAX:
            return exact(m)
        b0, b1 = _GR_TABLE3[d - 1]
        if r > d + 1:
            a0, a1 = _GR_TABLE2[alpha][d - 1]
            return 1.0 / ((a0 - a1 / r) / ((b0 + b1 * math.log(m)) ** 2 * r))
        return scaled(lambda mp: mp, (b0 + b1 * math.log(m)) ** 2)
    # case 4, α = 2: 1/edf = (a0 − a1/r)/M for r > d (Greenhall & Riley 2003 §4).
    # For r ≤ d (only the last τ or two) the exact sum of eq. (10) when it has at
    # most J_max summands; else the closed form floored at 1/edf = 1/M, which
    # tracks the exact sum within 4 % for d = 2 (equal to it for r ≤ 1).
    a0 = math.comb(4 * d, 2 * d) / math.comb(2 * d, d) ** 2
    if math.ceil(r) <= d:
        if J <= _GR_JMAX:
            return exact(m)
        return M / max(a0 - (d / 2) / r, 1.0)
    return M / (a0 - (d / 2) / r)


def edf_simple(n_phase: int, m: int, alpha: int) -> float:
    """NIST SP 1065 Table 5 approximations for the overlapping Allan variance
    (n_phase phase points, averaging factor m)."""
    N, m, alpha = float(n_phase), float(m), int(alpha)
    if alpha == 2:
        return (N + 1) * (N - 2 * m) / (2 * (N - m))
    if alpha == 1:
        return math.exp(math.sqrt(math.log((N - 1) / (2 * m)) * math.log((2 * m + 1) * (N - 1) / 4)))
    if alpha == 0:
        return (3 * (N - 1) / (2 * m) - 2 * (N - 2) / N) * 4 * m * m / (4 * m * m + 5)
    if alpha == -1:
        return 2 * (N - 2) / (2.3 * N - 4.9) if m == 1 else 5 * N * N / (4 * m * (N + 3 * m))
    if alpha == -2:
        return (N - 2) / (m * (N - 3) ** 2) * ((N - 1) ** 2 - 3 * m * (N - 1) + 4 * m * m)
    raise BadInput(f"edf_simple: no NIST SP 1065 Table 5 entry for α={alpha}")


def confidence_interval(dev, edf, ci: float = ONE_SIGMA):
    """(lo, hi) bounds of a deviation with `edf` degrees of freedom: the variance
    is χ²(edf)-distributed, σ²_lo = edf σ²/χ²_{1−p}, σ²_hi = edf σ²/χ²_p with
    p = (1 − ci)/2 (NIST SP 1065 §5.3, eqs. 43–45). χ² quantiles as
    2·P⁻¹(edf/2, p), P the regularized lower incomplete gamma function (the same
    numbers as scipy.stats.chi2.ppf, without importing scipy.stats)."""
    from scipy.special import gammaincinv

    if not 0.0 < ci < 1.0:
        raise BadInput(f"confidence level: must be between 0 and 1, got {ci!r}")
    dev = np.asarray(dev, dtype=np.float64)
    edf = np.asarray(edf, dtype=np.float64)
    p = (1.0 - ci) / 2.0
    lo = dev * np.sqrt(edf / (2.0 * gammaincinv(edf / 2.0, 1.0 - p)))
    hi = dev * np.sqrt(edf / (2.0 * gammaincinv(edf / 2.0, p)))
    return lo, hi


def _edf_array(kind, method, alphas, ms, n_samples) -> np.ndarray:
    n_phase = n_samples + 1
    if method == "greenhall":
        flags = {"oadev": (True, False), "adev": (False, False), "mdev": (True, True)}[kind]
        return np.array([edf_greenhall(a, 2, int(m), n_phase, *flags)
                         for a, m in zip(alphas, ms)])
    if method == "simple":
        if kind != "oadev":
            raise BadInput("edf='simple' (NIST SP 1065 Table 5) is defined for the "
                           "overlapping Allan deviation only; use edf='greenhall'")
        return np.array([edf_simple(n_phase, int(m), a) for a, m in zip(alphas, ms)])
    raise BadInput(f"edf method: unknown {method!r} (use 'greenhall' or 'simple')")


def _result(kind, rate, ms, ns, sums, n_samples, ci, noise, edf, z_of_m, alphas=None) -> AllanResult:
    power = 4 if kind == "mdev" else 2
    dev = np.sqrt(sums / (2.0 * ms.astype(np.float64) ** power * ns))
    alphas = _noise_alphas(ms, z_of_m, noise) if alphas is None else np.asarray(alphas, dtype=np.int64)
    edfs = _edf_array(kind, edf, alphas, ms, n_samples)
    lo, hi = confidence_interval(dev, edfs, ci)
    return AllanResult(taus=ms / rate, m=ms, dev=dev, dev_lo=lo, dev_hi=hi,
                       n=ns.astype(np.int64), edf=edfs, alpha=alphas, kind=kind,
                       rate=rate, ci=ci, n_samples=n_samples)


# --------------------------------------------------------------------------- public


def _deviation(kind, sums_of, y, rate, taus, m, ci, noise, edf) -> AllanResult:
    rate = _check_rate(rate)
    y = _as_rate_samples(y)
    ms = _select_m(kind, y.shape[0], rate, taus, m)
    ns = terms(kind, y.shape[0], ms)
    sums = sums_of(y, ms, ns)
    return _result(kind, rate, ms, ns, sums, y.shape[0], ci, noise, edf, _batch_blocks(y))


def oadev(y, rate=1.0, taus="octave", *, m=None, ci=ONE_SIGMA, noise="auto",
          edf="greenhall") -> AllanResult:
    """Overlapping Allan deviation of rate samples (NIST SP 1065 eq. 11).

    taus: "octave" | "decade" | "dense" | "all" or an array of τ [s] (rounded to
    whole samples); m: an array of averaging factors instead. τ that leave fewer
    than two terms are dropped. ci: coverage of [dev_lo, dev_hi]; noise: "auto"
    (lag-1 ACF per τ), a name from NOISE_ALPHA or α; edf: "greenhall" | "simple".
    """
    return _deviation("oadev", lambda y, ms, ns: _oavar_sums(y, ms, ns, _SHORT_M, _BLOCK),
                      y, rate, taus, m, ci, noise, edf)


def adev(y, rate=1.0, taus="octave", *, m=None, ci=ONE_SIGMA, noise="auto",
         edf="greenhall") -> AllanResult:
    """Non-overlapping Allan deviation (NIST SP 1065 eq. 7); arguments as oadev."""
    return _deviation("adev", _avar_sums, y, rate, taus, m, ci, noise, edf)


def mdev(y, rate=1.0, taus="octave", *, m=None, ci=ONE_SIGMA, noise="auto",
         edf="greenhall") -> AllanResult:
    """Modified Allan deviation (NIST SP 1065 eq. 14); arguments as oadev."""
    return _deviation("mdev", _mvar_sums, y, rate, taus, m, ci, noise, edf)


# --------------------------------------------------------------------------- streaming

_PIECE = 1 << 16   # samples handed to the streaming kernel at a time
_SPILL_ROWS = 1 << 16   # phase points read back at a time for the long τ of a spill


@numba.njit(cache=True, nogil=True)
def _ring_window_diff(ring, mask, j, m):
    s = 0.0
    for k in range(m):
        s += ring[(j + m + k) & mask] - ring[(j + k) & mask]
    return s


@numba.njit(cache=True, nogil=True)
def _stream_piece(ring, mask, total, piece, ms, n_ring, next_j, d, sums, zbuf, zoff, zcap, zcount, zacc,
                  zfill):
    """Append `piece` to the ring (samples total … total+len−1) and advance the first
    `n_ring` τ: the same update of W_{j+m} − W_j as the batch kernel, restarted from a
    direct window sum every `seg` terms; for every τ, the first `zcap[k]` block sums
    (noise identification) into zbuf[zoff[k]:]."""
    L = piece.shape[0]
    for i in range(L):
        ring[(total + i) & mask] = piece[i]
    end = total + L
    for k in range(ms.shape[0]):
        m = ms[k]
        if k < n_ring:
            seg = max(4096, 16 * m)
            j = next_j[k]
            dk = d[k]
            s = 0.0
            while j <= end - 2 * m:
                if j % seg == 0:
                    dk = _ring_window_diff(ring, mask, j, m)
                else:
                    i = j - 1
                    dk += ((ring[(i + 2 * m) & mask] - ring[(i + m) & mask])
                           - (ring[(i + m) & mask] - ring[i & mask]))
                s += dk * dk
                j += 1
            sums[k] += s
            next_j[k] = j
            d[k] = dk
        i = 0
        while zcount[k] < zcap[k] and i < L:
            zacc[k] += piece[i]
            zfill[k] += 1
            i += 1
            if zfill[k] == m:
                zbuf[zoff[k] + zcount[k]] = zacc[k]
                zcount[k] += 1
                zacc[k] = 0.0
                zfill[k] = 0


@numba.njit(cache=True, nogil=True)
def _phase_sums(chunks, lag_index, ms, j0, ns, sums):
    """Add Σ_j (P_{j+2m} − 2 P_{j+m} + P_j)² over the phase rows j0 … j0+C−1 for each m:
    chunks[l] holds P from j0 + lags[l] on (NaN past the end), lag_index[k] = (l of 0,
    l of m, l of 2m)."""
    C = chunks.shape[1]
    for k in range(ms.shape[0]):
        a, b, c = lag_index[k, 0], lag_index[k, 1], lag_index[k, 2]
        stop = min(C, ns[k] - j0)
        s = 0.0
        for j in range(stop):
            v = chunks[c, j] - 2.0 * chunks[b, j] + chunks[a, j]
            s += v * v
        sums[k] += s


class StreamingAllan:
    """Overlapping Allan deviation of a rate record that arrives in chunks.

    Memory is fixed by the largest averaging factor held in memory, not by the
    record length: a ring of 2·min(max m, ``ring_m``) samples plus one piece,
    and the first ≤ 16 Ki block sums per τ for noise identification (fewer when
    ``samples``, the expected record length, says the record has fewer).
    Averaging factors above ``ring_m`` are computed in :meth:`result` from the
    running phase P_j = Σ_{i<j} (y_i − c), which :meth:`update` appends to a
    temporary file in ``spill_dir`` (8 bytes per sample, deleted on close): the
    second difference P_{j+2m} − 2P_{j+m} + P_j is the same W_{j+m} − W_j.
    `result()` equals `oadev` on the concatenated record (to rounding, ~1e-12
    relative) for the same τ.

        acc = StreamingAllan(rate=200.0, max_m=2**20)
        acc.consume(chunks)          # or acc.update(chunk) repeatedly
        res = acc.result()           # AllanResult, kind "oadev"

    ``block_sums=False`` keeps no block sums: the caller passes ``z_of_m`` to
    :meth:`result` (the report derives a subset average's from its channels').
    """

    def __init__(self, rate, taus="octave", *, m=None, max_m: int = 1 << 20,
                 ci: float = ONE_SIGMA, noise="auto", edf="greenhall", samples: int | None = None,
                 ring_m: int | None = None, spill_dir=None, block_sums: bool = True):
        self.rate = _check_rate(rate)
        if m is not None:
            ms = np.unique(np.asarray(m, dtype=np.int64).ravel())
        elif isinstance(taus, str):
            ms = grid_m(taus, int(max_m))
        else:
            ms = np.unique(np.round(np.asarray(taus, dtype=np.float64).ravel() * self.rate)
                           .astype(np.int64))
        ms = ms[ms >= 1]
        if ms.size == 0:
            raise BadInput(f"streaming Allan: no τ of at least one sample in {taus!r}")
        self.m = ms
        self.ci, self.noise, self.edf = ci, noise, edf
        if not (noise is None or noise == "auto"):
            _noise_alpha(noise)
        self._n_ring = int(ms.size if ring_m is None else np.searchsorted(ms, int(ring_m), side="right"))
        ring_max = int(ms[self._n_ring - 1]) if self._n_ring else 1
        # pieces no longer than the ring's history: the ring then needs 2 m + piece ≤ 4 m
        self._piece = max(1024, min(_PIECE, 1 << int(math.ceil(math.log2(2 * ring_max)))))
        # before a piece is written the oldest sample still needed is total − 2m + 1
        size = 1 << int(math.ceil(math.log2(2 * ring_max + self._piece)))
        # not zeroed: the kernel reads only ring places it has written (samples of the
        # last 2 m + piece), and zeroing hundreds of rings at once was most of a wide
        # report's set-up (their pages are touched by the first piece instead, on
        # whichever thread updates the series)
        self._ring = np.empty(size)
        self._mask = size - 1
        self._total = 0
        self._next_j = np.zeros(ms.size, dtype=np.int64)
        self._d = np.zeros(ms.size)
        self._sums = np.zeros(ms.size)
        cap = np.full(ms.size, _ID_MAX_POINTS, dtype=np.int64)
        if samples is not None:
            cap = np.minimum(cap, int(samples) // ms + 1)
        if not block_sums:
            cap[:] = 0
        self._zcap = cap
        self._zoff = np.concatenate([[0], np.cumsum(cap)[:-1]]).astype(np.int64)
        self._zbuf = np.empty(int(cap.sum()))   # block sums, read only up to their count
        self._zcount = np.zeros(ms.size, dtype=np.int64)
        self._zacc = np.zeros(ms.size)
        self._zfill = np.zeros(ms.size, dtype=np.int64)
        self._spill = None
        if self._n_ring < ms.size:
            import tempfile

            self._spill = tempfile.TemporaryFile(dir=spill_dir, prefix="allan-phase-")
            self._phase = 0.0
            self._offset = None
            self._spill.write(np.zeros(1).tobytes())  # P_0 = 0

    @property
    def n_samples(self) -> int:
        return self._total

    def update(self, chunk) -> None:
        """Add the next rate samples (1-D array) of the record."""
        if self._mask < 0:
            raise ValueError("streaming Allan: update after drop_ring()")
        y = _as_rate_samples(chunk, where=f"rate samples from {self._total}")
        if self._spill is not None:
            if self._offset is None:  # keeps the phase small: c = mean of the first chunk
                self._offset = float(y[:_PIECE].mean())
            p = np.cumsum(y - self._offset)
            p += self._phase
            self._phase = float(p[-1])
            self._spill.write(p.tobytes())
        for a in range(0, y.shape[0], self._piece):
            piece = y[a:a + self._piece]
            _stream_piece(self._ring, self._mask, self._total, piece, self.m, self._n_ring, self._next_j,
                          self._d, self._sums, self._zbuf, self._zoff, self._zcap, self._zcount,
                          self._zacc, self._zfill)
            self._total += piece.shape[0]

    def consume(self, chunks: Iterable) -> "StreamingAllan":
        """Add every chunk of an iterator (e.g. a log replay); returns self."""
        for chunk in chunks:
            self.update(chunk)
        return self

    def block_sums(self, mm: int):
        """The first block sums of ``mm`` samples kept for noise identification
        (None when fewer than the identification needs)."""
        k = int(np.searchsorted(self.m, mm))
        c = int(self._zcount[k])
        return self._zbuf[self._zoff[k]:self._zoff[k] + c] if c >= _ID_MIN_POINTS else None

    def _long_sums(self, long_k) -> None:
        """Sums of the τ above the ring from the spilled phase (once, at the end)."""
        ms = self.m[long_k]
        ns = terms("oadev", self._total, ms)
        lags = sorted({0, *ms.tolist(), *(2 * ms).tolist()})
        where = {lag: i for i, lag in enumerate(lags)}
        lag_index = np.array([[where[0], where[int(mm)], where[2 * int(mm)]] for mm in ms], dtype=np.int64)
        sums = np.zeros(ms.size)
        points = self._total + 1
        chunks = np.empty((len(lags), _SPILL_ROWS))
        self._spill.flush()
        for j0 in range(0, int(ns.max()), _SPILL_ROWS):
            chunks.fill(np.nan)
            for li, lag in enumerate(lags):
                a = j0 + lag
                count = min(_SPILL_ROWS, points - a)
                if count > 0:
                    self._spill.seek(8 * a)
                    chunks[li, :count] = np.frombuffer(self._spill.read(8 * count), dtype=np.float64)
            _phase_sums(chunks, lag_index, ms, j0, ns, sums)
        self._sums[long_k] = sums
        self._spill.seek(0, 2)

    def result(self, z_of_m=None, alphas=None) -> AllanResult:
        """Deviation over everything consumed so far (τ with ≥ 2 terms); ``z_of_m``:
        block sums for noise identification instead of the kept ones; ``alphas``: the
        noise exponents per τ of the result, already identified (see carry_alphas)."""
        ns = terms("oadev", self._total, self.m)
        keep = ns >= 2
        if not keep.any():
            raise BadInput(f"record too short for any τ: {self._total} samples at "
                           f"{self.rate:g} Hz")
        long_k = np.flatnonzero(keep & (np.arange(self.m.size) >= self._n_ring))
        if long_k.size and self._mask >= 0:  # after drop_ring the long sums are already in
            self._long_sums(long_k)
        return _result("oadev", self.rate, self.m[keep], ns[keep], self._sums[keep],
                       self._total, self.ci, self.noise, self.edf, z_of_m or self.block_sums, alphas)

    def drop_ring(self) -> None:
        """Finish after the last update: the sums of the τ above the ring are taken
        from the spilled phase now and the spill file and the ring are freed, so the
        accumulator is small to keep, picklable to send to another process, and
        ``result`` still gives the whole deviation; a later update is refused."""
        if self._mask < 0:
            return
        keep = terms("oadev", self._total, self.m) >= 2
        long_k = np.flatnonzero(keep & (np.arange(self.m.size) >= self._n_ring))
        if long_k.size:
            self._long_sums(long_k)
        self.close()
        self._ring = np.zeros(0)
        self._mask = -1

    def taus_m(self) -> np.ndarray:
        """The averaging factors `result()` gives now (those with ≥ 2 terms)."""
        return self.m[terms("oadev", self._total, self.m) >= 2]

    def close(self) -> None:
        """Delete the spill file (also done when the object is collected)."""
        if self._spill is not None:
            self._spill.close()
            self._spill = None
