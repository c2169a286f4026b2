"""Fault detection and isolation of the channels of a redundant gyro array (docs/fdi.md).

Every channel of an axis measures the same rate, so the array's consensus — the
median over the channels in use of the calibrated values — is a reference that
one (or up to ⌊(N−1)/2⌋) bad channels cannot move far. Per channel i and row k
the residual against it, normalised by the channel's calibrated residual level,

    s_i[k] = (y_i[k] − med_j y_j[k] − o_i) / σ_i

is white noise of unit variance while the channel is healthy (o_i and σ_i come
from the calibration window: median and 1.4826·MAD of the residual). Five tests
run on it and on the channel's own data, each with a documented false-alarm
probability (docs/fdi.md §3):

- DEAD:    the drivers flag the sample missing or faulty (status MISSING | FAULT,
           NaN) for ``dead_time`` in a row;
- STUCK:   the same value ``L`` times in a row (or status STALE), L from the
           calibrated repeat probability; or a windowed residual variance
           collapsed below the χ² lower quantile;
- SPIKES:  |s| > ``spike_k`` (that sample alone is dropped from the average),
           ``spike_count`` of them within ``spike_window`` exclude the channel;
- STEP:    a two-sided CUSUM on s (Page 1954) tuned to a bias step of
           ``step_min`` × the channel's 1 s Allan deviation, threshold h from the
           in-control average run length 1/``p_step`` (Siegmund's approximation);
           drifts cross it too, after the delay given in docs/fdi.md §4;
- NOISE:   the residual variance over tumbling windows of ``noise_window``
           against the calibrated one: an F test at ``p_noise``.

An alarm excludes the channel at once; it is re-admitted after ``readmit``
seconds with no alarm, no outlier, no invalid sample and both CUSUM sums below
h/2 (hysteresis). The per-row, per-channel mask (0 = in use; otherwise the
reason bits below) is the monitor's output: the averages leave masked samples
out, so every fusion method follows it. The monitor is one numba kernel over a
block with all its state carried in arrays between blocks: the same rows give
the same mask whatever the block boundaries (online recording = replay).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from hil.errors import BadInput

# Mask bits (uint8 per row and channel; 0: the sample is used).
DEAD = 1
STUCK = 2
SPIKES = 4
STEP = 8
NOISE = 16
OUTLIER = 32  # this one sample is an outlier (not a decision: the channel stays in)
MASKED = 64  # left out by the user's static mask
EXCLUDED = 128  # the channel is excluded (the lower bits say why)

REASONS = {DEAD: "dead", STUCK: "stuck", SPIKES: "spikes", STEP: "step", NOISE: "noise"}
#: Method name of the mask's topic: /fused/<array>/fdi_mask (docs/log-format.md).
MASK_METHOD = "fdi_mask"
#: Event kind of FDI decisions on /events.
EVENT_KIND = "fdi"

# Columns of the per-channel statistics counters (FDIMonitor.stats).
ST_ADMITTED, ST_OUTLIERS, ST_WINDOWS = 0, 1, 2
#: Column of the exclusion onsets caused by each test, in REASONS order.
ST_ONSET = {DEAD: 3, STUCK: 4, SPIKES: 5, STEP: 6, NOISE: 7}
#: Column of the rows in which the step test ran on an admitted channel (armed, no outlier).
ST_STEP_ROWS = 8
_N_STATS = 9

#: Residual scale from the median absolute deviation of a normal variable.
_MAD_SCALE = 1.482602218505602
#: Siegmund's correction of the CUSUM threshold for the overshoot of a normal
#: random walk: b = h + 2·0.583 (Siegmund 1985, Sequential Analysis, §X.2).
_OVERSHOOT = 1.166
#: Block length (rows) of the long-run variance factor κ at calibration.
_KAPPA_BLOCK = 32
#: Rows between a consensus and the one that instruments it in the scale-difference fit (≥ the
#: noise's correlation time: a chip's low-pass filter; docs/fdi.md §2).
_LAG = 32
#: Trimming radius (MAD-sigmas) of the calibration's residual spread.
_TRIM = 6.0


@dataclass(frozen=True)
class FDISettings:
    """Thresholds of the monitors (docs/fdi.md §3 gives each false-alarm probability)."""

    spike_k: float = 6.0  # |s| above this: an outlier sample (two-sided P = erfc(k/√2) per sample)
    spike_count: int = 3  # outliers ...
    spike_window: float = 0.01  # ... within this many seconds: SPIKES
    step_min: float = 5.0  # bias step the CUSUM is tuned to, in units of the channel's 1 s Allan deviation
    p_step: float = 1e-11  # CUSUM false alarms per sample and side (in-control ARL 1/p)
    noise_window: float = 0.25  # s, tumbling windows of the variance test
    p_noise: float = 1e-12  # false alarms per window and tail of the variance test
    p_stuck: float = 1e-12  # probability of a healthy run of L repeats
    dead_time: float = 0.005  # s of missing/faulty samples in a row: DEAD
    step_arm: float = 10.0  # s of offset (and scale) learning before the CUSUM runs (offset error ≤ σ(10 s))
    step_ref: float = 30.0  # s, memory of the offset's running mean
    readmit: float = 1.0  # s of healthy rows before a channel comes back

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "fdi") -> "FDISettings":
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise BadInput(f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(sorted(names))})")
        out = {}
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise BadInput(f"{where}.{k}: expected a positive number, got {v!r}")
            out[k] = int(v) if k == "spike_count" else float(v)
        s = cls(**out)
        for k in ("p_step", "p_noise", "p_stuck"):
            if not getattr(s, k) < 0.5:
                raise BadInput(f"{where}.{k}: a false-alarm probability must be < 0.5, got {getattr(s, k)!r}")
        if s.spike_count < 1:
            raise BadInput(f"{where}.spike_count: expected at least 1, got {s.spike_count}")
        return s

    def replace(self, **changes) -> "FDISettings":
        return replace(self, **changes)


def settings_from(fdi) -> FDISettings | None:
    """FDISettings from True/"on" (defaults), False/None/"off" (no FDI), a dict or FDISettings."""
    if fdi is None or fdi is False or fdi == "off":
        return None
    if fdi is True or fdi == "on":
        return FDISettings()
    if isinstance(fdi, FDISettings):
        return fdi
    if isinstance(fdi, dict):
        return FDISettings.from_dict(fdi)
    raise BadInput(f"fdi: expected on, off or a table of settings, got {fdi!r}")


def cli_settings(choice: str, config_text: str | None, where: str) -> FDISettings | None:
    """``--fdi on|off`` with the ``[fdi]`` table of a bench config or scenario (its TOML text) as settings."""
    if choice == "off":
        return None
    if not config_text:
        return FDISettings()
    from hil.config import tomllib

    try:
        table = tomllib.loads(config_text).get("fdi", {})
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"{where}: {e}") from None
    if not isinstance(table, dict):
        raise BadInput(f"{where}: fdi: expected a table [fdi]")
    return FDISettings.from_dict(table, f"{where}: [fdi]")


# -- threshold formulas (docs/fdi.md §3–4) ----------------------------------------------


def cusum_arl(drift: float, h: float) -> float:
    """Siegmund's average run length of g = max(0, g + x − ν) to cross h, x ~ N(μ, 1), drift = μ − ν."""
    b = h + _OVERSHOOT
    if abs(drift) < 1e-12:
        return b * b
    u = 2.0 * drift * b
    if -u > 700.0:  # beyond any run length a float can count
        return math.inf
    return (math.exp(-u) + u - 1.0) / (2.0 * drift * drift)


def cusum_threshold(nu: float, arl0: float) -> float:
    """The h whose in-control run length (x ~ N(0, 1), reference ν) is ``arl0`` samples."""
    lo, hi = 0.0, 1.0
    while cusum_arl(-nu, hi) < arl0:
        lo, hi = hi, hi * 2.0
    for _ in range(200):  # bisection: the run length grows monotonically with h
        mid = 0.5 * (lo + hi)
        if cusum_arl(-nu, mid) < arl0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * hi:
            break
    return 0.5 * (lo + hi)


def f_quantiles(p: float, d1, d2) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower p-quantiles of the F(d1, d2) distribution, through the beta
    distribution of d1·X/(d1·X + d2) (Abramowitz & Stegun 26.6.2)."""
    from scipy.special import betaincinv, betainccinv

    d1, d2 = np.asarray(d1, np.float64), np.asarray(d2, np.float64)
    out = []
    for u in (betainccinv(d1 / 2, d2 / 2, p), betaincinv(d1 / 2, d2 / 2, p)):
        out.append(d2 * u / (d1 * (1.0 - u)))
    return out[0], out[1]


def ramp_delay(slope: float, nu: float, h: float) -> float:
    """Samples from the start of a residual ramp μ[k] = slope·k (σ units) until the CUSUM reaches h:
    g grows as Σ(slope·j − ν) once slope·k > ν, so slope·(k − k0)²/2 = h + overshoot, k0 = ν/slope."""
    return nu / slope + math.sqrt(2.0 * (h + _OVERSHOOT) / slope)


def subblock_rows(sample_rate: float, span: float = 0.005) -> int:
    """Rows per sub-block of the one-pass statistics (docs/fdi.md §7): the largest power of two
    of at most ``span`` seconds of rows (5 ms: 64 rows at 20 kHz, 3.2 ms), at least 1."""
    rows = max(1, int(math.floor(span * sample_rate + 1e-9)))
    return 1 << (rows.bit_length() - 1)


def repeat_run(p_repeat: float, p_fa: float) -> int:
    """Repeats in a row that a healthy channel shows with probability ≤ p_fa (p_repeat per pair)."""
    p = min(max(p_repeat, 1e-300), 0.5)
    return max(2, int(math.ceil(math.log(p_fa) / math.log(p))))


@dataclass(frozen=True)
class Thresholds:
    """Calibrated per-channel levels and the thresholds in samples and σ units."""

    regression: np.ndarray  # float64[5, c] means of r, m_lag, m·m_lag, r·m_lag, m_lag² (σ units)
    offset_rows: np.ndarray  # int64[c] calibration rows behind them
    inv_sigma: np.ndarray  # float64[c] 1/σ of the residual
    kappa: np.ndarray  # float64[c] long-run variance factor (1 for white residuals)
    stuck_run: np.ndarray  # int64[c] repeats in a row that mean STUCK
    nu: float  # CUSUM reference (σ/√κ units)
    h: float  # CUSUM threshold
    noise_hi: np.ndarray  # float64[c] variance ratio above which NOISE
    noise_lo: np.ndarray  # float64[c] variance ratio below which STUCK (collapsed)
    noise_rows: int
    spike_rows: int
    dead_rows: int
    readmit_rows: int
    ref_rows: int
    arm_rows: int
    dof_cal: np.ndarray | None = None  # float64[c] degrees of freedom of the calibrated variance
    excess: np.ndarray | None = None  # float64[c] excess kurtosis of the residual (pooled over the axis, ≥ 0)
    kappa_sub: np.ndarray | None = None  # float64[c] variance factor of sub-block means (§3.5; pooled, ≥ 1/R)

    def as_dict(self, channels) -> dict:
        return {"nu": self.nu, "h": self.h, "noise_rows": self.noise_rows, "spike_rows": self.spike_rows,
                "dead_rows": self.dead_rows, "readmit_rows": self.readmit_rows, "arm_rows": self.arm_rows,
                "ref_rows": self.ref_rows,
                "channels": {c: {"sigma": float(1.0 / s) if s > 0 else None, "offset": float(o / s),
                                 "kappa": float(k), "stuck_run": int(r), "noise_hi": float(hi)}
                             for c, s, o, k, r, hi in zip(channels, self.inv_sigma, self.regression[0],
                                                          self.kappa, self.stuck_run, self.noise_hi)}}


def _group_index(groups, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernels' view of the axes: their channels one after another, where each axis starts
    (and ends), and each channel's axis (−1: none)."""
    gidx = np.concatenate([np.asarray(g, np.int64) for g in groups]) if len(groups) else np.empty(0, np.int64)
    gstart = np.cumsum([0] + [len(g) for g in groups]).astype(np.int64)
    grp = np.full(c, -1, np.int64)
    for i, g in enumerate(groups):
        grp[np.asarray(g, np.int64)] = i
    return gidx, gstart, grp


def consensus_residuals(y: np.ndarray, valid: np.ndarray, groups) -> tuple[np.ndarray, np.ndarray]:
    """Each sample minus its consensus (the median of the other valid channels of its axis),
    and that consensus (both NaN where the sample is invalid or fewer than 3 channels are valid),
    in Fortran order (each channel's rows contiguous, as the calibration reads them)."""
    from fusion.fdi_kernel import consensus_columns

    gidx, gstart, grp = _group_index(groups, y.shape[1])
    # either layout as it comes (the averager's rows are Fortran-ordered): no copy
    r, cons = consensus_columns(np.asarray(y, np.float64), np.asarray(valid, np.bool_), gidx, gstart, grp)
    return r.T, cons.T


def subblock_kappa(r: np.ndarray, groups, sigma: np.ndarray, rows: int) -> np.ndarray:
    """R·var(means of R rows)/σ² of each channel's calibration residuals r (NaN where invalid; the
    mean of a block over its valid rows, blocks without any left out), the median over its axis:
    the variance of a sub-block mean is κ_R·σ²/R. κ (32 rows) is the long-run factor; a chip's
    low-pass filter correlates its samples over more rows than a sub-block at low rates, where
    κ_R < κ (e.g. 2 rows at 500 Hz)."""
    from fusion.fdi_kernel import block_mean_variance

    if rows == 1 or r.shape[0] // rows < 8:
        return np.ones(r.shape[1])  # (not worth the kernel's call)
    return _pooled_kappa_sub(block_mean_variance(np.asarray(r, np.float64), rows), groups, sigma, rows,
                             r.shape[0])


def _pooled_kappa_sub(bvar: np.ndarray, groups, sigma: np.ndarray, rows: int, n: int) -> np.ndarray:
    """κ_R of :func:`subblock_kappa` from each channel's variance of R-row means (NaN: none) over
    n rows (1 for sub-blocks of one row or fewer than 8 of them)."""
    out = np.ones(bvar.shape[0])
    if rows == 1 or n // rows < 8:
        return out
    with np.errstate(invalid="ignore", divide="ignore"):  # a channel with no valid rows: NaN, skipped below
        k = rows * bvar / (sigma * sigma)
    for g in groups:
        kg = k[g][np.isfinite(k[g])]
        if kg.size:
            out[g] = max(float(np.median(kg)), 1.0 / rows)
    return out


def calibrate(y: np.ndarray, valid: np.ndarray, groups, sample_rate: float, settings: FDISettings) -> Thresholds:
    """Thresholds from the calibration rows (robust statistics: a spike or a bad channel in the
    window does not raise the others' levels)."""
    c = y.shape[1]
    from fusion.fdi_kernel import channel_levels, consensus_rows

    gidx, gstart, grp = _group_index(groups, c)
    # either layout as it comes, no copy (the averager's rows are Fortran-ordered: the levels read
    # each channel's column in place); the consensus is kept as each row's order statistics
    y, valid = np.asarray(y, np.float64), np.asarray(valid, np.bool_)
    count, mids = consensus_rows(y, valid, gidx, gstart)
    R = subblock_rows(float(sample_rate))
    rows, sigma, moments, kappa_ch, excess_ch, finite, bvar, reps, pairs = channel_levels(
        y, valid, grp, count, mids, _LAG, _MAD_SCALE, _TRIM, _KAPPA_BLOCK, R)
    good = np.isfinite(sigma) & (sigma > 0)
    fallback = float(np.median(sigma[good])) if good.any() else 1.0
    sigma = np.where(good, sigma, fallback)
    inv = 1.0 / sigma
    regression = moments * np.stack([inv, inv, inv * inv, inv * inv, inv * inv])
    kappa = np.ones(c)
    excess = np.zeros(c)
    for g in groups:
        ex = excess_ch[g][np.isfinite(excess_ch[g])]
        if ex.size:
            excess[g] = max(0.0, float(np.median(ex)))
        kc = kappa_ch[g][np.isfinite(kappa_ch[g])]
        if kc.size:
            # pooled over the axis; only a correlation seen beyond 3 standard errors counts
            k_hat = float(np.median(kc))
            nb = max(1, y.shape[0] // _KAPPA_BLOCK)
            se = math.sqrt(2.0 / nb) / math.sqrt(kc.size)
            kappa[g] = k_hat if k_hat > 1.0 + 3.0 * se else 1.0
    # repeat probability per channel, with one pseudo-count each way
    stuck_run = np.array([repeat_run((int(k) + 1.0) / (int(p) + 2.0), settings.p_stuck) for k, p in zip(reps, pairs)],
                         np.int64)
    fs = float(sample_rate)
    nu = 0.5 * settings.step_min / math.sqrt(fs)
    h = cusum_threshold(nu, 1.0 / settings.p_step)
    W = max(8, int(round(settings.noise_window * fs)))
    # Satterthwaite: the sample variance of W correlated samples of excess kurtosis e
    # has the spread of a χ² with 2/(2κ/(W−1) + e/W) degrees of freedom
    # (the calibrated σ² is such a variance too: the ratio of the two is F-distributed)
    dof = np.maximum(2.0 / (2.0 * kappa / (W - 1) + excess / W), 2.0)
    ncal = max(int(np.median(finite)), 8)
    dof_cal = np.maximum(2.0 / (2.0 * kappa / (ncal - 1) + excess / ncal), 2.0)
    noise_hi, noise_lo = f_quantiles(settings.p_noise, dof, dof_cal)
    return Thresholds(regression, rows, inv, kappa, stuck_run, nu, h, noise_hi, noise_lo, W,
                      max(1, int(round(settings.spike_window * fs))),
                      max(1, int(round(settings.dead_time * fs))),
                      max(1, int(round(settings.readmit * fs))),
                      max(1, int(round(settings.step_ref * fs))),
                      max(0, int(round(settings.step_arm * fs))), dof_cal, excess,
                      _pooled_kappa_sub(bvar, groups, sigma, R, y.shape[0]))


#: Margin (σ) below ``spike_k`` at which a sub-block's extreme residual sends its axis to the
#: per-row tests (beside the consensus' movement over the sub-block; docs/fdi.md §3.5).
SUBBLOCK_MARGIN = 1.0
#: Monitor paths: today's per-row tests, or the tests on sub-block statistics (docs/fdi.md §7).
PATHS = ("row", "subblock")


@dataclass(frozen=True)
class SubblockThresholds:
    """The thresholds of the sub-block path (docs/fdi.md §3.5): the CUSUM on sub-block means in row
    units (Σ(xₖ − ν) over a sub-block's rows, clipped at 0 between sub-blocks), the variance test over
    windows of whole sub-blocks."""

    rows: int  # rows per sub-block
    h: float  # CUSUM threshold, row units: √rows × the h of a unit-variance step per sub-block
    noise_blocks: int  # sub-blocks per variance window
    noise_hi: np.ndarray
    noise_lo: np.ndarray
    offset: np.ndarray  # float64[c] raw offset subtracted in the one pass (precision of the sums)
    inv_sqrt_kappa: np.ndarray  # float64[c] 1/√κ: the CUSUM's scale (long-run)
    inv_sqrt_kappa_sub: np.ndarray  # float64[c] 1/√κ_R: the variance test's scale


def subblock_thresholds(th: Thresholds, sample_rate: float, settings: FDISettings) -> SubblockThresholds:
    """§3.1 for the mean of R rows: x̄·√R ~ N(0, 1) on a healthy channel, reference ν·√R, and an
    in-control run length of 1/(R·p_step) sub-blocks keeps p_step per row and side."""
    R = subblock_rows(sample_rate)
    h = cusum_threshold(th.nu * math.sqrt(R), 1.0 / (R * settings.p_step)) * math.sqrt(R)
    nb = max(4, int(round(th.noise_rows / R)))
    dof_cal = th.dof_cal if th.dof_cal is not None else np.full(th.inv_sigma.shape, 1e6)
    excess = th.excess if th.excess is not None else np.zeros(th.inv_sigma.shape)
    kr = th.kappa_sub if th.kappa_sub is not None else np.ones(th.inv_sigma.shape)
    # Satterthwaite as in §3.2 on the sub-block means √n·x̄/√κ_R (unit variance): their long-run
    # factor is κ/κ_R, and the mean of R samples has the excess kurtosis e/R
    dof = np.maximum(2.0 / (2.0 * np.maximum(th.kappa / kr, 1.0) / (nb - 1) + excess / R / nb), 2.0)
    hi, lo = f_quantiles(settings.p_noise, dof, dof_cal)
    return SubblockThresholds(R, h, nb, hi, lo, th.regression[0] / th.inv_sigma, 1.0 / np.sqrt(th.kappa),
                              1.0 / np.sqrt(kr))


# -- the kernel -------------------------------------------------------------------------


def fdi_kernel():
    """The compiled monitor kernel (loaded from the numba cache, or compiled, on first use)."""
    from fusion.fdi_kernel import fdi_run

    return fdi_run


# -- the streaming monitor -----------------------------------------------------------------


@dataclass(frozen=True)
class Decision:
    """An exclusion or re-admission of one channel (logged on /events)."""

    t_ns: int
    channel: str
    action: str  # "exclude" | "readmit"
    reasons: tuple[str, ...]

    def text(self) -> str:
        why = f" ({', '.join(self.reasons)})" if self.reasons else ""
        return f"{self.action} {self.channel}{why}"


def reason_names(bits: int) -> tuple[str, ...]:
    return tuple(name for bit, name in REASONS.items() if bits & bit)


class FDIMonitor:
    """Per-channel health monitors of one array, block by block (state carried between blocks).

    ``channels``: the channels monitored (the averager's kept channels), ``groups``:
    their column indices per axis. :meth:`calibrate` on the first rows, then
    :meth:`process` each block: a uint8 mask [rows, channels] (0: in use)."""

    def __init__(self, channels, groups, sample_rate: float, settings: FDISettings | None = None,
                 path: str = "row") -> None:
        if path not in PATHS:
            raise BadInput(f"fdi path {path!r}: expected one of {', '.join(PATHS)}")
        self.path = path
        self.sub: SubblockThresholds | None = None
        self.channels = tuple(channels)
        self.settings = settings or FDISettings()
        self.sample_rate = float(sample_rate)
        self.groups = [np.asarray(g, np.int64) for g in groups]
        self.gidx = np.concatenate(self.groups) if self.groups else np.empty(0, np.int64)
        self.gstart = np.cumsum([0] + [len(g) for g in self.groups]).astype(np.int64)
        c = len(self.channels)
        self.thresholds: Thresholds | None = None
        self.thresholds_dict: dict = {}
        self.row = 0
        self.excl = np.zeros(c, np.bool_)
        self.reason = np.zeros(c, np.int64)
        self.healthy = np.zeros(c, np.int64)
        self.cp = np.zeros(c)
        self.cn = np.zeros(c)
        self.reg = np.zeros((5, c))  # running means of r, m_lag, m·m_lag, r·m_lag, m_lag² (σ units)
        self.lagbuf = np.full((c, _LAG), np.nan)  # the consensus of the last _LAG rows (σ units)
        self.offn = np.zeros(c, np.int64)
        self.rep = np.zeros(c, np.int64)
        self.last = np.full(c, np.nan)
        self.dead = np.zeros(c, np.int64)
        self.ring = np.full((c, self.settings.spike_count), -1, np.int64)
        self.ringpos = np.zeros(c, np.int64)
        self.ws = np.zeros(c)
        self.ws2 = np.zeros(c)
        self.wn = np.zeros(c, np.int64)
        self.noise_flag = np.zeros(c, np.int64)
        self.stats = np.zeros((c, _N_STATS), np.int64)
        self.mlag = np.full(c, np.nan)  # the last sub-block's consensus mean (σ units), sub-block path
        self.gprev = np.full((2, len(self.groups)), np.nan)  # each axis' last two sub-block consensus means

    @property
    def subblock(self) -> int:
        """Rows per sub-block the caller must hand over whole (1 on the per-row path): blocks end
        on a multiple of it except at the end of the stream."""
        return subblock_rows(self.sample_rate) if self.path == "subblock" else 1

    @property
    def ready(self) -> bool:
        return self.thresholds is not None

    def calibrate(self, y: np.ndarray, valid: np.ndarray) -> None:
        self.thresholds = th = calibrate(y, valid, self.groups, self.sample_rate, self.settings)
        self.thresholds_dict = th.as_dict(self.channels)  # fixed from here on: built once
        self.reg = th.regression.copy()
        self.offn = th.offset_rows.copy()
        if self.path == "subblock":
            self.sub = subblock_thresholds(th, self.sample_rate, self.settings)

    def process(self, y: np.ndarray, valid: np.ndarray, stale: np.ndarray, t_ns: np.ndarray
                ) -> tuple[np.ndarray, list[Decision]]:
        """The mask of a block's rows and the decisions taken in it."""
        th = self.thresholds
        if th is None:
            raise RuntimeError("FDIMonitor.process before calibrate")
        n, c = y.shape
        mask = np.zeros((n, c), np.uint8)
        if n == 0:
            return mask, []
        before = self.excl.copy()
        if self.path == "subblock":
            # the caller's valid flags stay as they were; the stale flags as a status column of bit 1
            st = np.ascontiguousarray(stale, np.bool_).view(np.uint8)
            mask = self._subblocks(y, np.array(valid, np.bool_, order="F"), st, np.arange(c, dtype=np.int64), 1)
            return mask, (self._decisions(mask, before, t_ns) if self._changes else [])
        changes = fdi_kernel()(np.ascontiguousarray(y, np.float64), np.ascontiguousarray(valid, np.bool_),
                     np.ascontiguousarray(stale, np.bool_), self.gidx, self.gstart, th.inv_sigma,
                     1.0 / np.sqrt(th.kappa), th.stuck_run, th.noise_hi, th.noise_lo, th.nu, th.h,
                     float(self.settings.spike_k), int(self.settings.spike_count), th.spike_rows, th.noise_rows,
                     th.dead_rows, th.readmit_rows, th.ref_rows, th.arm_rows, self.row, self.excl, self.reason,
                     self.healthy, self.cp, self.cn, self.reg, self.offn, self.lagbuf, self.rep, self.last,
                     self.dead,
                     self.ring, self.ringpos, self.ws, self.ws2, self.wn, self.noise_flag, self.stats, mask)
        self.row += n
        return mask, (self._decisions(mask, before, t_ns) if changes else [])

    def process_status(self, y: np.ndarray, valid: np.ndarray, status: np.ndarray, keep: np.ndarray, t_ns: np.ndarray,
                       stale_bit: int) -> tuple[np.ndarray, list[Decision]]:
        """The sub-block path on a block as the fuser holds it: ``y``, ``valid`` in the averager's
        Fortran order, the block's ``status`` (uint8 [rows, all channels]; STALE read from the columns
        ``keep``). ``valid`` is cleared where the mask is set (it is then what the fusion uses):
        no copies of the inputs, no per-block array but the mask."""
        if self.thresholds is None:
            raise RuntimeError("FDIMonitor.process before calibrate")
        if self.path != "subblock":
            raise RuntimeError("FDIMonitor.process_status is the sub-block path's")
        before = self.excl.copy()
        vf = np.asfortranarray(valid, np.bool_)
        mask = self._subblocks(y, vf, status, keep, stale_bit)
        if vf is not valid:
            valid[...] = vf
        return mask, (self._decisions(mask, before, t_ns) if self._changes else [])

    def _subblocks(self, y, valid, status, keep, stale_bit) -> np.ndarray:
        from fusion.fdi_kernel import fdi_run_subblocks

        th, sb = self.thresholds, self.sub
        n, c = y.shape
        mask = np.zeros((n, c), np.uint8)  # C order: the log's and the fuser's (no copy to make)
        if n == 0:
            self._changes = 0
            return mask
        self._changes = fdi_run_subblocks(
            np.asfortranarray(y, np.float64), valid, valid.view(np.uint8), status, keep, int(stale_bit), self.gidx,
            self.gstart, th.inv_sigma, sb.inv_sqrt_kappa, sb.inv_sqrt_kappa_sub, th.stuck_run, sb.noise_hi, sb.noise_lo, th.nu, sb.h,
            float(self.settings.spike_k), SUBBLOCK_MARGIN, int(self.settings.spike_count), th.spike_rows,
            sb.noise_blocks, th.dead_rows, th.readmit_rows, th.ref_rows, th.arm_rows, sb.rows, sb.offset, self.row,
            self.excl, self.reason, self.healthy, self.cp, self.cn, self.reg, self.offn, self.mlag, self.gprev,
            self.rep, self.last, self.dead, self.ring, self.ringpos, self.ws, self.ws2, self.wn, self.noise_flag,
            self.stats, mask)
        self.row += n
        return mask

    def scale_differences(self) -> np.ndarray:
        """Each channel's scale difference ε against the consensus as the step test uses it now
        (0 where it is not seen beyond its standard error; docs/fdi.md §2)."""
        from fusion.fdi_kernel import scale_difference

        r = self.reg
        return np.array([scale_difference(r[3, c] - r[0, c] * r[1, c], r[2, c] - r[1, c] * r[1, c],
                                          r[4, c] - r[1, c] * r[1, c],
                                          min(int(self.offn[c]), self.thresholds.ref_rows if self.thresholds else 1))
                         for c in range(len(self.channels))])

    def _decisions(self, mask: np.ndarray, before: np.ndarray, t_ns: np.ndarray) -> list[Decision]:
        ex = (mask & EXCLUDED) != 0
        prev = np.vstack([before[None, :], ex[:-1]])
        rows, cols = np.nonzero(ex != prev)
        out = []
        for k, j in sorted(zip(rows.tolist(), cols.tolist())):
            if ex[k, j]:
                out.append(Decision(int(t_ns[k]), self.channels[j], "exclude", reason_names(int(mask[k, j]))))
            else:
                out.append(Decision(int(t_ns[k]), self.channels[j], "readmit", ()))
        return out


class FDISummary(dict):
    """A dict built on first use from ``build()`` (the monitor's per-block summary: most blocks'
    summaries are never read)."""

    def __init__(self, build) -> None:
        super().__init__()
        self._build = build

    def _fill(self) -> None:
        if self._build is not None:
            build, self._build = self._build, None
            dict.update(self, build())

    def __getitem__(self, key):
        self._fill()
        return dict.__getitem__(self, key)

    def __iter__(self):
        self._fill()
        return dict.__iter__(self)

    def __len__(self) -> int:
        self._fill()
        return dict.__len__(self)

    def __contains__(self, key) -> bool:
        self._fill()
        return dict.__contains__(self, key)

    def __eq__(self, other) -> bool:
        self._fill()
        return dict.__eq__(self, other)

    __hash__ = None

    def __repr__(self) -> str:
        self._fill()
        return dict.__repr__(self)

    def get(self, key, default=None):
        self._fill()
        return dict.get(self, key, default)

    def keys(self):
        self._fill()
        return dict.keys(self)

    def values(self):
        self._fill()
        return dict.values(self)

    def items(self):
        self._fill()
        return dict.items(self)

    def copy(self) -> dict:
        self._fill()
        return dict(self)


# -- reading the result back: intervals, delays ---------------------------------------------


def excluded_intervals(t_ns: np.ndarray, mask: np.ndarray, channels) -> dict[str, list[dict]]:
    """Per channel: the excluded intervals [start, end) in ns (end None: still excluded) and the reasons."""
    ex = (np.asarray(mask) & EXCLUDED) != 0
    out: dict[str, list[dict]] = {}
    for j, ch in enumerate(channels):
        col = ex[:, j]
        if not col.any():
            continue
        d = np.diff(np.concatenate([[False], col, [False]]).astype(np.int8))
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        items = []
        for a, b in zip(starts, ends):
            bits = int(np.bitwise_or.reduce(mask[a:b, j]))
            items.append({"start_ns": int(t_ns[a]), "end_ns": int(t_ns[b]) if b < len(t_ns) else None,
                          "reasons": list(reason_names(bits))})
        out[ch] = items
    return out


def detection_delays(intervals: dict[str, list[dict]], faults) -> list[dict]:
    """For each injected fault (channel name, onset ns): the first exclusion at or after the onset.

    ``faults``: (channel, onset_ns, kind) triples, e.g. from :func:`scenario_faults`."""
    out = []
    for ch, onset, kind in faults:
        first = next((iv for iv in intervals.get(ch, []) if iv["end_ns"] is None or iv["end_ns"] > onset), None)
        delay = None
        if first is not None:
            delay = max(0, first["start_ns"] - onset) / 1e9
        out.append({"channel": ch, "kind": kind, "onset_s": onset / 1e9, "detected": first is not None,
                    "delay_s": delay, "reasons": first["reasons"] if first else []})
    return out


def config_faults(config_text: str | None, channels) -> list[tuple[str, int, str]]:
    """The injected faults of a log's config attachment as (channel, onset ns, kind): the
    ``[[faults]]`` of a scenario (``channel`` = index or name) or of a bench config (``device``:
    each of its channels). Onsets are seconds of the log's time base; nothing for a config
    without faults or one that does not parse."""
    if not config_text:
        return []
    from hil.config import tomllib

    try:
        faults = tomllib.loads(config_text).get("faults", [])
    except tomllib.TOMLDecodeError:
        return []
    out = []
    for f in faults if isinstance(faults, list) else []:
        if not isinstance(f, dict) or not isinstance(f.get("start", 0.0), (int, float)):
            continue
        onset, kind = int(round(float(f.get("start", 0.0)) * 1e9)), str(f.get("kind", ""))
        ch, dev = f.get("channel"), f.get("device")
        if isinstance(ch, int) and not isinstance(ch, bool) and 0 <= ch < len(channels):
            out.append((channels[ch], onset, kind))
        elif isinstance(ch, str) and ch in channels:
            out.append((ch, onset, kind))
        elif isinstance(dev, str):
            out += [(c, onset, kind) for c in channels if c.startswith(dev + ".")]
    return out


def channel_health(t_ns: np.ndarray, mask: np.ndarray, channels, faults=()) -> dict:
    """What ``hil fuse`` and ``hil report`` show of a mask: per excluded channel its intervals
    (seconds, ``end_s`` None while still excluded) with reasons, rows excluded and, per injected
    fault, the detection delay."""
    iv = excluded_intervals(t_ns, mask, channels)
    ex = (np.asarray(mask) & EXCLUDED) != 0
    per = {}
    for j, ch in enumerate(channels):
        if ch not in iv:
            continue
        per[ch] = {"excluded_rows": int(np.count_nonzero(ex[:, j])),
                   "intervals": [{"start_s": i["start_ns"] / 1e9,
                                  "end_s": None if i["end_ns"] is None else i["end_ns"] / 1e9,
                                  "reasons": i["reasons"]} for i in iv[ch]]}
    return {"rows": int(mask.shape[0]), "excluded": per, "faults": detection_delays(iv, faults)}


def health_lines(health: dict) -> list[str]:
    """The text lines of :func:`channel_health`: one per excluded channel, one per injected fault."""
    out = []
    for ch, e in health["excluded"].items():
        spans = ", ".join(f"{i['start_s']:.4f}–{'end' if i['end_s'] is None else format(i['end_s'], '.4f')} s"
                          f" ({', '.join(i['reasons'])})" for i in e["intervals"])
        out.append(f"FDI excluded {ch}: {spans}")
    for d in health["faults"]:
        found = f"detected after {d['delay_s'] * 1e3:.2f} ms" if d["detected"] else "not detected"
        out.append(f"FDI fault {d['kind']} on {d['channel']} at {d['onset_s']:g} s: {found}")
    if not health["excluded"]:
        out.append(f"FDI: no channel excluded in {health['rows']} rows")
    return out


#: Time bins of the mask plot: a long log is drawn bin by bin (the worst state of each bin).
PLOT_BINS = 2000


def plot_mask(t_ns: np.ndarray, mask: np.ndarray, channels, path, faults=(), title: str = "") -> str:
    """The mask over time: one row per channel, white while used, orange in a bin with an outlier
    dropped, red while excluded; the onsets of injected faults as black ticks."""
    from matplotlib.colors import ListedColormap

    from fusion.plots import pyplot, save

    m = np.asarray(mask)
    state = np.where((m & EXCLUDED) != 0, 2, np.where((m & OUTLIER) != 0, 1, 0)).astype(np.int8)
    n = state.shape[0]
    edges = np.unique(np.linspace(0, n, min(n, PLOT_BINS) + 1).astype(np.int64))[:-1]
    binned = np.maximum.reduceat(state, edges, axis=0) if n else state
    t = (np.asarray(t_ns, np.float64) - float(t_ns[0])) / 1e9 if n else np.zeros(1)
    t0 = float(t_ns[0]) / 1e9 if n else 0.0
    fig, ax = pyplot().subplots(figsize=(9, 0.9 + 0.22 * len(channels)))
    ax.imshow(binned.T, aspect="auto", interpolation="nearest", vmin=0, vmax=2,
              cmap=ListedColormap(["#ffffff", "#ff9f1c", "#d62828"]),
              extent=(t0, t0 + (t[-1] if n else 1.0), len(channels) - 0.5, -0.5))
    for ch, onset, kind in faults:
        if ch in channels:
            j = list(channels).index(ch)
            ax.plot([onset / 1e9] * 2, [j - 0.45, j + 0.45], color="black", lw=1.5)
            ax.annotate(kind, (onset / 1e9, j), xytext=(3, 0), textcoords="offset points", fontsize=7,
                        va="center")
    ax.set_yticks(range(len(channels)))
    ax.set_yticklabels(channels, fontsize=7)
    ax.set_xlabel("time (s)")
    ax.set_title(title or "FDI mask: white used, orange outlier dropped, red excluded; black: fault onset")
    return save(fig, path)


def log_health(reader, array: str, out_dir=None) -> tuple[dict | None, str | None]:
    """The FDI mask of ``array`` in a fused log (``reader``: replay.reader.LogReader): what
    :func:`channel_health` says of it, against the faults of the log's config attachment, and
    its plot ``fdi_mask.png`` in ``out_dir``; (None, None) when the log has no mask."""
    from pathlib import Path

    from hil.block import concat_estimates

    parts = list(reader.estimates(array, MASK_METHOD))
    if not parts:
        return None, None
    m = concat_estimates(parts)
    mask = m.value.astype(np.uint8)
    faults = config_faults(reader.config_toml(), m.axes)
    png = None
    if out_dir is not None:
        png = plot_mask(m.t_ns, mask, m.axes, Path(out_dir) / "fdi_mask.png", faults,
                        f"{array}: FDI mask (white used, orange outlier dropped, red excluded)")
    return channel_health(m.t_ns, mask, m.axes, faults), png


def scenario_faults(scenario, channels) -> list[tuple[str, int, str]]:
    """The fault truth of a scenario (hil.scenario.Scenario) as (channel name, onset ns, kind)."""
    out = []
    for f in scenario.faults:
        name = channels[f.channel] if isinstance(f.channel, int) else f.channel
        out.append((name, int(round(f.start * 1e9)), f.kind))
    return out


__all__ = ["FDISettings", "FDIMonitor", "FDISummary", "Decision", "Thresholds", "calibrate", "settings_from", "cusum_arl",
           "cusum_threshold", "ramp_delay", "repeat_run", "excluded_intervals", "detection_delays",
           "scenario_faults", "config_faults", "channel_health", "health_lines", "plot_mask",
           "log_health", "consensus_residuals", "MASK_METHOD",
           "EVENT_KIND", "DEAD", "STUCK", "SPIKES",
           "STEP", "NOISE", "OUTLIER", "MASKED", "EXCLUDED", "REASONS"]
