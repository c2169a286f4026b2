"""Gyro noise coefficients from an Allan deviation (IEEE Std 952-1997, Annex C).

Five terms, each with its own log-log slope of σ(τ) (IEEE Std 952 Annex C,
C.1–C.5; DESIGN.md §4), all in SI units of the rate input (rad/s):

    term                      σ²(τ)              slope  read-off
    Q  angle quantization     3 Q² / τ²          −1     σ at τ = √3 s     [rad]
    N  angle random walk      N² / τ             −½     σ at τ = 1 s      [rad/√s = rad/s/√Hz]
    B  bias instability       (2 ln 2 / π) B²     0     σ_min / 0.6643    [rad/s]
    K  rate random walk       K² τ / 3           +½     σ at τ = 3 s      [rad/s/√s = rad/s²/√Hz]
    R  rate ramp              R² τ² / 2          +1     σ at τ = √2 s     [rad/s²]

`slope_coefficients` reads each term off a line of the nominal slope fitted
where the local slope of the curve is near that value; `fit_coefficients` fits
the sum of the five terms by weighted non-negative least squares. Converters
give °/√h, °/h, °/h/√h; fusion.kalibr writes Kalibr's imu.yaml from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hil.errors import BadInput

if TYPE_CHECKING:    # fusion.allan loads numba; this module does not need it
    from .allan import AllanResult

# Bias instability floor factor √(2 ln 2 / π) = 0.6643 (IEEE Std 952 Annex C, C.3).
B_FLOOR = math.sqrt(2.0 * math.log(2.0) / math.pi)

# Nominal log-log slope of σ(τ) and the τ [s] where the slope line equals the
# coefficient (IEEE Std 952 Annex C, C.1–C.5).
SLOPES = {"Q": (-1.0, math.sqrt(3.0)), "N": (-0.5, 1.0), "B": (0.0, None),
          "K": (0.5, 3.0), "R": (1.0, math.sqrt(2.0))}

_DEG = 180.0 / math.pi
_HOUR = 3600.0


@dataclass(frozen=True)
class NoiseCoefficients:
    """IEEE Std 952 coefficients in SI; NaN where a term was not identified."""

    Q: float   # rad
    N: float   # rad/√s  (= rad/s/√Hz)
    B: float   # rad/s
    K: float   # rad/s/√s (= rad/s²/√Hz)
    R: float   # rad/s²
    method: str                       # "slope" | "fit"
    tau_B: float = math.nan           # τ of the Allan minimum [s]
    sigma: dict = field(default_factory=dict)   # 1-σ uncertainty per term (fit), SI
    interval: dict = field(default_factory=dict)   # term -> (lo, hi), 68 % interval, SI
    tau_range: dict = field(default_factory=dict)  # term -> (τ first, τ last) used [s]
    notes: dict = field(default_factory=dict)      # term -> why it is not identified

    def in_units(self) -> dict:
        """Report units: N °/√h, B °/h, K °/h/√h, Q µrad... and N in rad/s/√Hz."""
        return {
            "Q_urad": self.Q * 1e6,
            "N_deg_per_sqrt_h": to_deg_per_sqrt_hour(self.N),
            "N_rad_per_s_sqrt_hz": to_rad_per_s_sqrt_hz(self.N),
            "B_deg_per_h": to_deg_per_hour(self.B),
            "K_deg_per_h_sqrt_h": to_deg_per_hour_sqrt_hour(self.K),
            "K_rad_per_s2_sqrt_hz": self.K,
            "R_deg_per_h2": self.R * _DEG * _HOUR * _HOUR,
        }


# --------------------------------------------------------------------------- units


def to_deg_per_sqrt_hour(n_si: float) -> float:
    """ARW rad/√s → °/√h (×180/π ×√3600)."""
    return n_si * _DEG * math.sqrt(_HOUR)


def from_deg_per_sqrt_hour(n: float) -> float:
    return n / (_DEG * math.sqrt(_HOUR))


def to_deg_per_hour(b_si: float) -> float:
    """Bias instability rad/s → °/h."""
    return b_si * _DEG * _HOUR


def from_deg_per_hour(b: float) -> float:
    return b / (_DEG * _HOUR)


def to_deg_per_hour_sqrt_hour(k_si: float) -> float:
    """RRW rad/s/√s → °/h/√h (×180/π ×3600 ×√3600)."""
    return k_si * _DEG * _HOUR * math.sqrt(_HOUR)


def from_deg_per_hour_sqrt_hour(k: float) -> float:
    return k / (_DEG * _HOUR * math.sqrt(_HOUR))


def to_rad_per_s_sqrt_hz(n_si: float) -> float:
    """ARW rad/√s → rad/s/√Hz: the same number (1/√Hz = √s)."""
    return float(n_si)


# --------------------------------------------------------------------------- helpers


def _usable(res: AllanResult):
    if len(res) == 0:
        raise BadInput("noise coefficients: empty Allan deviation")
    if not np.any(res.dev > 0):
        raise BadInput("noise coefficients: constant data (Allan deviation is zero "
                       "at every τ), nothing to fit")
    ok = res.dev > 0
    return res.taus[ok], res.dev[ok], res.edf[ok]


#: Model tolerance on a log-log slope: a term's region may hold this much of a
#: neighbouring term's slope (mixtures at the region's ends), beyond the
#: statistical interval of the slope itself.
SLOPE_TOL = 0.1
#: A run of local slopes must span at least this many τ steps to be a region
#: (a single −1 step from a 2× sample-and-hold is no quantization region).
MIN_STEPS = 2
#: A region's end-to-end slope must be known to ±0.4 at 68 % (a little less than
#: the spacing of the nominal slopes), or it cannot tell its term from a neighbour.
SLOPE_RESOLUTION = 0.4


def _log_var(edf):
    """Variance of ln σ̂ for σ̂² ~ σ² χ²(edf)/edf (NIST SP 1065 §5.3): ψ′(edf/2)/4,
    ψ′ the trigamma function (Var ln χ²_ν = ψ′(ν/2)); ≈ 1/(2 edf) for large edf."""
    from scipy.special import polygamma

    return polygamma(1, np.maximum(edf, 0.5) / 2.0) / 4.0


def _diff_var(v_a, v_b):
    """Variance of ln σ̂_b − ln σ̂_a for two τ of one record.

    Overlapping estimates at τ_a < τ_b share data; they are modelled as nested
    (the longer-τ estimate holds the information of the shorter one plus an
    independent part), Cov = min(v_a, v_b), so Var = |v_b − v_a|, floored at a
    quarter of v_a + v_b for two nearly equal τ."""
    return np.maximum(np.abs(v_b - v_a), 0.25 * (v_a + v_b))


def _end_slope(log_t, log_s, v, a, b):
    """Slope of ln σ against ln τ from point a to point b and its standard error."""
    span = log_t[b] - log_t[a]
    return (log_s[b] - log_s[a]) / span, math.sqrt(float(_diff_var(v[a], v[b]))) / span


def local_slopes(res: AllanResult):
    """Log-log slopes between neighbouring τ and their standard errors:
    (τ_left, τ_right, slope, se), arrays of length len(res) − 1."""
    taus, dev, edf = _usable(res)
    lt, ls, v = np.log(taus), np.log(dev), _log_var(edf)
    d = np.diff(lt)
    return taus[:-1], taus[1:], np.diff(ls) / d, np.sqrt(_diff_var(v[:-1], v[1:])) / d


def _runs(mask):
    """(start, stop) of contiguous True runs."""
    runs, start = [], None
    for i, v in enumerate(np.append(mask, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            runs.append((start, i))
            start = None
    return runs


#: Columns of σ²(τ) fitted with a term over its region: the term first, then
#: the shape of its leading neighbour (IEEE Std 952 C.1–C.5 forms).
_CORRECTED = {"N": ("N", "shaping")}


def _gls(taus, s2, v, names, iterations: int = 3):
    """Generalised least squares of σ̂²(τ) on the columns ``names`` (see _design;
    "shaping" is 1/τ² of either sign). Cov(σ̂²_k, σ̂²_l) = 4 m_k m_l min(v_k, v_l):
    the nested model of _diff_var in the variance domain, m the model σ²."""
    cols = {"shaping": 1.0 / taus ** 2}
    X = np.column_stack([cols[k] if k in cols else _design(taus, k)[:, 0] for k in names])
    model = s2.copy()
    nested = 4.0 * np.minimum(v[:, None], v[None, :])
    for _ in range(iterations):
        C = nested * np.outer(model, model)
        L = np.linalg.cholesky(C)
        Xw = np.linalg.solve(L, X)
        yw = np.linalg.solve(L, s2)
        beta, *_ = np.linalg.lstsq(Xw, yw, rcond=None)
        new = X @ beta
        model = np.where(new > 0, new, s2)
    cov = np.linalg.pinv(Xw.T @ Xw)
    return beta, cov


def _level(log_t, log_s, v, mu, sl, z):
    """Fixed-slope line through points ``sl``: edf-weighted mean level of
    ln σ − μ ln τ and its standard error under the nested covariance model."""
    w = 1.0 / v[sl]
    level = float(np.sum(w * (log_s[sl] - mu * log_t[sl])) / w.sum())
    vv = v[sl]
    cov = np.minimum(vv[:, None], vv[None, :])
    se = math.sqrt(float(w @ cov @ w)) / float(w.sum())
    return level, se


_SLOPE_NAMES = {"Q": "−1", "N": "−½", "K": "+½", "R": "+1"}


def slope_coefficients(res: AllanResult, tol: float = SLOPE_TOL, z: float = 1.0) -> NoiseCoefficients:
    """Region read-off (IEEE Std 952 Annex C; DESIGN.md §4), the default method.

    The local log-log slope between neighbouring τ and its standard error (from
    the edf of each point) decide where each term dominates: a step belongs to a
    term of nominal slope μ when |slope − μ| ≤ z·se + tol. A region is a run of
    at least MIN_STEPS such steps whose end-to-end slope is resolved to
    ±SLOPE_RESOLUTION; of several, the one with the most information (Σ edf).

    - Q, N, R: a line of the nominal slope fitted (weights edf) over the
      region, read at τ = √3, 1, √2 s (N with the 1/τ² decay of shaping, _gls).
      N without a −½ region: n_joint (N, the shaping's tail and the floor
      fitted after the roll-off).
    - K: the +½ line at τ = 3 s with the floor's share taken out (k_readoff),
      from the minimum on.
    - B: σ_min / 0.6643 at the minimum of the curve, when the minimum is interior
      and a resolved flat region surrounds it (_flat_around); a last, low-edf τ
      below a floor the curve has risen from does not count as the minimum.

    Each term has a 68 % interval (``interval``), the τ-range used
    (``tau_range``), or NaN and a reason (``notes``). Short-τ shaping (filter
    roll-off, sample-and-hold, decimation) has slopes of none of the terms, so it
    never sets one."""
    taus, dev, edf = _usable(res)
    log_t, log_s, v = np.log(taus), np.log(dev), _log_var(edf)
    values, interval, tau_range, notes = {}, {}, {}, {}
    if taus.size < 3:
        for name in "QNBKR":
            values[name] = math.nan
            notes[name] = f"only {taus.size} τ with a non-zero deviation"
        return NoiseCoefficients(method="slope", notes=notes, **values)
    _, _, slope, se = local_slopes(res)
    zscale = z
    regions = {}
    for name, (mu, tau_ref) in SLOPES.items():
        if name == "B":
            continue
        ok = np.abs(slope - mu) <= zscale * se + tol
        best, why = None, None
        for a, b in _runs(ok):               # steps a..b-1 join points a..b
            if b - a < MIN_STEPS:
                why = why or (f"slope {_SLOPE_NAMES[name]} seen over {b - a} τ step only "
                              f"(τ {taus[a]:.3g}–{taus[b]:.3g} s)")
                continue
            s_end, se_end = _end_slope(log_t, log_s, v, a, b)
            if zscale * se_end > SLOPE_RESOLUTION or abs(s_end - mu) > zscale * se_end + tol:
                why = why or (f"τ {taus[a]:.3g}–{taus[b]:.3g} s: end-to-end slope {s_end:.2f} ± "
                              f"{se_end:.2f} does not resolve {_SLOPE_NAMES[name]}")
                continue
            # The end points of a run border another regime (a filter roll-off,
            # the next term): only points with the slope on both sides are used.
            a, b = a + (a > 0), b - (b < taus.size - 1)
            if b - a < 1:
                why = why or (f"slope {_SLOPE_NAMES[name]} seen at τ {taus[a]:.3g} s only, between "
                              "other regimes")
                continue
            info = float(edf[a:b + 1].sum())
            if best is None or info > best[0]:
                best = (info, a, b)
        if best is None:
            values[name] = math.nan
            notes[name] = why or f"no τ-region with slope {_SLOPE_NAMES[name]}"
            continue
        regions[name] = best[1:]
    if "N" not in regions:
        # No clean −½ run (a slow low-pass squeezes it against the floor): N, the
        # shaping's 1/τ² tail and the floor fitted jointly after the roll-off
        # (n_joint; docs/allan.md, "N beside a slow low-pass").
        got = n_joint(taus, dev, edf, slope, z=z)
        if got is not None:
            values["N"], interval["N"], tau_range["N"] = got
            notes.pop("N", None)
    # B: the flat minimum.
    i = int(np.argmin(dev))
    tau_b = math.nan
    if i == 0:
        values["B"], notes["B"] = math.nan, "the curve rises from the shortest τ: no minimum"
    else:
        flat = np.append(np.abs(slope) <= zscale * se + tol, False)
        if i == dev.size - 1 and not flat[i - 1]:
            # The last τ (edf ~2) may fall below a floor the curve has already
            # risen from: the minimum is then the interior one.
            j = int(np.argmin(dev[:-1]))
            if 0 < j and _rise(log_t, log_s, v, j, dev.size - 2, zscale) is not None:
                i = j
        a, b = _flat_around(log_t, log_s, v, flat, i, z, tol)
        if i == dev.size - 1 and not flat[i - 1]:
            values["B"], notes["B"] = math.nan, (f"the curve still falls at the longest τ ({taus[i]:.3g} s): "
                                                 "record too short to show the bias-instability floor")
        elif a is None:
            values["B"], notes["B"] = math.nan, (f"minimum at τ {taus[i]:.3g} s: no flat region around it "
                                                 f"over {MIN_STEPS} or more τ steps, resolved from the "
                                                 "neighbouring slopes")
        else:
            values["B"] = float(dev[i]) / B_FLOOR
            interval["B"] = (a, b)            # the floor's points; the interval is set below
            tau_range["B"] = (float(taus[a]), float(taus[b]))
            tau_b = float(taus[i])
    if "K" not in regions and 0 < i < taus.size - 1:
        # A rise from the minimum that has not yet reached a clean +½ run: K is seen
        # when the curve rises from the minimum to its highest point after it
        # beyond the interval of that slope (read below with the floor's share
        # taken out); the last, low-edf points of a record may fall again.
        a = i
        b = a + int(np.argmax(dev[a:]))
        s_end, se_end = _end_slope(log_t, log_s, v, a, b) if b - a >= MIN_STEPS else (0.0, 1.0)
        if s_end - zscale * se_end <= 0:
            # the highest point may be the last, low-edf one: the best resolved rise
            b = _rise(log_t, log_s, v, a, dev.size - 1, zscale)
        if b is not None:
            regions["K"] = (a, b)
            notes.pop("K", None)
    for name, (mu, tau_ref) in SLOPES.items():
        if name not in regions:
            continue
        a, b = regions[name]
        sl = slice(a, b + 1)
        cols = _CORRECTED.get(name, ())
        if name == "K":
            # the floor's share taken out of the +½ line (k_readoff); from the
            # minimum on when the curve rises from a floor
            floor2, n2 = 0.0, values.get("N", math.nan) ** 2
            if math.isfinite(tau_b):
                a = min(a, int(np.searchsorted(taus, tau_b)))
                # the floor is σ_min² less N's share at τ_min (docs/allan.md)
                floor2 = max(float(dev[i]) ** 2 - (n2 / tau_b if math.isfinite(n2) else 0.0), 0.0)
            got = k_readoff(taus[a:b + 1], dev[a:b + 1], edf[a:b + 1], floor2,
                            n2 if math.isfinite(n2) else 0.0, z=z)
            if got is not None:
                values[name], interval[name], used = got
                tau_range[name] = (float(used[0]), float(used[-1]))
            else:
                values[name], notes[name] = math.nan, (f"τ {taus[a]:.3g}–{taus[b]:.3g} s: the curve does "
                                                       "not rise above the bias-instability floor")
            continue
        if cols and b - a + 1 > len(cols):
            # The term with its leading neighbour (docs/allan.md): N with the 1/τ²
            # decay of output shaping, so a filter or sample-and-hold at the start
            # of the region does not bend the line.
            beta, cov = _gls(taus[sl], dev[sl] ** 2, v[sl], cols)
            c2, sd2 = beta[0], math.sqrt(max(cov[0, 0], 0.0))
            if c2 > 0:
                values[name] = math.sqrt(c2)
                interval[name] = (math.sqrt(max(c2 - z * sd2, 0.0)), math.sqrt(c2 + z * sd2))
                tau_range[name] = (float(taus[a]), float(taus[b]))
                continue
        level, lse = _level(log_t, log_s, v, mu, sl, z)
        ref = level + mu * math.log(tau_ref)
        values[name] = math.exp(ref)
        interval[name] = (math.exp(ref - z * lse), math.exp(ref + z * lse))
        tau_range[name] = (float(taus[a]), float(taus[b]))
    if "B" in interval:
        a, b = interval["B"]
        interval["B"] = minimum_interval(taus[a:b + 1], v[a:b + 1], float(dev[i]), values, z)
    return NoiseCoefficients(method="slope", tau_B=tau_b, interval=interval, tau_range=tau_range,
                             notes=notes, **values)


#: The roll-off of output shaping has ended where the local slope changes by less
#: than this from one τ step to the next (a first-order low-pass: −0.40, −0.25,
#: −0.13 per octave, then < 0.05).
SHAPING_END = 0.15
#: Fewest points of the joint N fit beyond its three columns.
JOINT_SPARE = 2
#: At the first point of the joint fit N's share of σ̂² is at least this, and the
#: shaping tail's at most this part of N's (the 1/τ² term is the tail of the
#: roll-off, not the roll-off itself).
JOINT_N_SHARE, JOINT_TAIL = 0.5, 0.5


def n_joint(taus, dev, edf, slope, z: float = 1.0):
    """N where the curve shows no −½ run: σ̂²(τ) = N²/τ + a/τ² + c fitted by
    generalised least squares (_gls, nested covariance) from the end of the
    short-τ roll-off to the minimum of the curve (docs/allan.md, "N beside a slow
    low-pass"). The roll-off has ended at the first step whose slope differs from
    the previous one by less than SHAPING_END, after the slope has turned
    negative; the fit starts at that step's right point. a/τ² is the tail of the
    shaping (either sign), c the floor, both nuisance terms. N is identified
    when, at the first point, N²/τ is at least JOINT_N_SHARE of the fitted σ² and
    |a|/τ² at most JOINT_TAIL of N²/τ. Returns (N, (lo, hi), (τ first, τ last))
    or None."""
    i_min = int(np.argmin(dev))
    start = None
    for j in range(1, slope.size):
        if slope[j - 1] < 0 and abs(slope[j] - slope[j - 1]) < SHAPING_END:
            start = j
            break
    if start is None or i_min - start + 1 < 3 + JOINT_SPARE:
        return None
    sl = slice(start, i_min + 1)
    t = taus[sl]
    beta, cov = _gls(t, dev[sl] ** 2, _log_var(edf[sl]), ("N", "shaping", "B"))
    n2, a, c = beta
    if not (n2 > 0 and c >= 0):
        return None
    first = n2 / t[0] + a / t[0] ** 2 + c * B_FLOOR ** 2
    if n2 / t[0] < JOINT_N_SHARE * first or abs(a) / t[0] ** 2 > JOINT_TAIL * n2 / t[0]:
        return None
    sd2 = math.sqrt(max(cov[0, 0], 0.0))
    return (math.sqrt(n2), (math.sqrt(max(n2 - z * sd2, 0.0)), math.sqrt(n2 + z * sd2)),
            (float(t[0]), float(t[-1])))


#: Share of σ̂² the rise above the floor must have at a τ for it to read K there.
K_SHARE = 0.5


def k_readoff(taus, dev, edf, floor2: float = 0.0, n2: float = 0.0, z: float = 1.0):
    """K on the +½ line at τ = 3 s, with the floor's share taken out (IEEE Std 952
    Annex C.5; docs/allan.md, "Reading K").

    Over the region's points, σ_K²(τ) = σ̂²(τ) − floor2 − n2/τ (floor2 the floor's
    σ², 0 without a floor; n2 = N², N's share); points where the rise is less than K_SHARE of σ̂² are left
    out (near the floor the difference is mostly the floor's noise), and each point
    gives ln K_i = ½ ln(3 σ_K²/τ). ln K is their mean weighted by 1/Var ln K_i,
    Var ln K_i = g_i² · ψ′(edf_i/2)/4 with g_i = σ̂²/σ_K² (the χ² spread of σ̂²
    magnified by the subtraction). The interval is ±z standard errors of that mean
    under the nested covariance Cov = min(Var_i, Var_j) (as _level). Returns
    (K, (lo, hi), τ of the points used) or None when no point rises above the floor."""
    taus = np.asarray(taus, dtype=np.float64)
    s2 = np.asarray(dev, dtype=np.float64) ** 2
    rise = s2 - floor2 - n2 / taus
    ok = rise >= K_SHARE * s2
    if not ok.any():
        return None
    t, s2, rise = taus[ok], s2[ok], rise[ok]
    var = (s2 / rise) ** 2 * _log_var(np.asarray(edf, dtype=np.float64)[ok])
    w = 1.0 / var
    ln_k = 0.5 * np.log(3.0 * rise / t)
    level = float(np.sum(w * ln_k) / w.sum())
    se = math.sqrt(float(w @ np.minimum(var[:, None], var[None, :]) @ w)) / float(w.sum())
    return math.exp(level), (math.exp(level - z * se), math.exp(level + z * se)), t


def _rise(log_t, log_s, v, a, last, z):
    """The point b in a + MIN_STEPS … last to which the curve rises from point a
    most clearly (largest end-to-end slope over its standard error), when that
    slope is positive beyond z standard errors; else None."""
    best, best_t = None, 0.0
    for b in range(a + MIN_STEPS, last + 1):
        s_end, se_end = _end_slope(log_t, log_s, v, a, b)
        if s_end - z * se_end > 0 and s_end / se_end > best_t:
            best, best_t = b, s_end / se_end
    return best


def _flat_around(log_t, log_s, v, flat, i, z, tol):
    """The floor's points around the minimum i: the run of flat steps through i,
    or, when that run's end-to-end slope does not resolve 0 (it reaches into a
    rise whose last points have a wide interval), the widest part of it around
    i that does. (None, None) when no part does."""
    a, b = i, i
    while a > 0 and flat[a - 1]:
        a -= 1
    while b < flat.size - 1 and flat[b]:
        b += 1
    parts = sorted(((aa, bb) for aa in range(a, i + 1) for bb in range(i, b + 1)),
                   key=lambda p: (p[0] - p[1], p[0]))
    for aa, bb in parts:
        if _resolved_flat(log_t, log_s, v, aa, bb, z, tol):
            return aa, bb
    return None, None


def _resolved_flat(log_t, log_s, v, a, b, z, tol) -> bool:
    """Points a..b make a floor: MIN_STEPS or more steps whose end-to-end slope is
    resolved as 0 (to ±SLOPE_RESOLUTION at 68 %)."""
    if b - a < MIN_STEPS:
        return False
    s_end, se_end = _end_slope(log_t, log_s, v, a, b)
    # nearer 0 than the ±½ of the neighbouring terms, and 0 within its interval
    return z * se_end <= SLOPE_RESOLUTION and abs(s_end) < 0.25 and abs(s_end) <= z * se_end + tol


#: Draws of the minimum of a floor's log-deviations (minimum_interval): the
#: 16 % and 84 % quantiles are then known to about ±0.01 in ln σ.
MIN_DRAWS = 4000


def minimum_interval(taus, v, sigma_min: float, values: dict, z: float = 1.0,
                     iterations: int = 3) -> tuple[float, float]:
    """68 % interval of B = floor/0.6643 from the read-off σ_min over a floor's
    points ``taus`` with log-variances ``v`` (docs/allan.md, "Interval of B").

    σ_min is the lowest of correlated estimates of a curve that is not exactly
    flat: the neighbours' share N²/τ + K²τ/3 lifts it, the pick of the lowest
    of several noisy points lowers it. Both are taken into account by a
    parametric bootstrap: ln σ̂_i = ln σ_i + e_i with σ_i² = floor² + the
    identified N and K shares at τ_i, e ~ N(0, C), C_ij = min(v_i, v_j) (the
    nested model of _diff_var); the quantiles of ln(min_i σ̂_i / floor) give
    the interval of ln floor. The floor the model uses is iterated from
    σ_min. A fixed seed: the same curve gives the same interval."""
    taus = np.asarray(taus, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    share = np.zeros_like(taus)
    for k, f in (("N", 1.0 / taus), ("K", taus / 3.0)):
        if math.isfinite(values.get(k, math.nan)):
            share += values[k] ** 2 * f
    order = np.argsort(v, kind="stable")
    steps = np.sqrt(np.maximum(np.diff(np.concatenate([[0.0], v[order]])), 0.0))
    rng = np.random.default_rng(952)
    # nested: e sorted by v is a sum of independent increments of variance Δv
    e = np.empty((MIN_DRAWS, v.size))
    e[:, order] = np.cumsum(rng.standard_normal((MIN_DRAWS, v.size)) * steps, axis=1)
    p = 0.5 * math.erfc(z / math.sqrt(2.0))
    floor = sigma_min
    for _ in range(iterations):
        ln_min = np.min(0.5 * np.log(floor ** 2 + share) + e, axis=1) - math.log(floor)
        floor = sigma_min * math.exp(-float(np.median(ln_min)))
    q_lo, q_hi = np.quantile(ln_min, (p, 1.0 - p))
    return (sigma_min * math.exp(-q_hi) / B_FLOOR, sigma_min * math.exp(-q_lo) / B_FLOOR)


def _design(taus, names):
    """Columns of σ²(τ) = Σ c_k f_k(τ) with c = coefficient² (IEEE Std 952 C.1–C.5)."""
    cols = {"Q": 3.0 / taus ** 2, "N": 1.0 / taus, "B": np.full(taus.shape, B_FLOOR ** 2),
            "K": taus / 3.0, "R": taus ** 2 / 2.0}
    return np.column_stack([cols[k] for k in names])


def fit_coefficients(res: AllanResult, terms: str = "QNBKR",
                     iterations: int = 4) -> NoiseCoefficients:
    """Weighted least-squares fit of σ²(τ) = 3Q²/τ² + N²/τ + (2 ln 2/π)B² +
    K²τ/3 + R²τ²/2 with non-negative squared coefficients (scipy nnls).

    σ̂² has a χ²(edf) spread, sd(σ̂²) = σ²·√(2/edf) (NIST SP 1065 §5.3), so each τ
    is weighted by √(edf/2)/σ²_model, iterating from σ²_model = σ̂². Terms left
    out of `terms` are fixed at 0. `sigma` holds 1-σ uncertainties from the
    weighted normal equations (ignores the correlation between overlapping τ)."""
    from scipy.optimize import nnls

    names = [k for k in "QNBKR" if k in terms.upper()]
    if not names:
        raise BadInput(f"noise fit: no terms selected in {terms!r} (use letters of QNBKR)")
    taus, dev, edf = _usable(res)
    A = _design(taus, names)
    s2 = dev ** 2
    model = s2.copy()
    for _ in range(max(1, iterations)):
        w = np.sqrt(edf / 2.0) / model
        Aw = A * w[:, None]
        scale = np.linalg.norm(Aw, axis=0)
        c_scaled, _ = nnls(Aw / scale, s2 * w)
        c = c_scaled / scale
        new_model = A @ c
        model = np.where(new_model > 0, new_model, s2)
    coeff = dict.fromkeys("QNBKR", 0.0)
    sigma = {}
    active = [i for i, v in enumerate(c) if v > 0]
    if active:
        Aa = Aw[:, active]
        cov = np.linalg.pinv(Aa.T @ Aa)
        for j, i in enumerate(active):
            sigma[names[i]] = math.sqrt(max(cov[j, j], 0.0)) / (2.0 * math.sqrt(c[i]))
    for i, k in enumerate(names):
        coeff[k] = math.sqrt(c[i])
    i_min = int(np.argmin(model))
    return NoiseCoefficients(method="fit", tau_B=float(taus[i_min]), sigma=sigma, **coeff)


def model_deviation(coeffs: NoiseCoefficients, taus) -> np.ndarray:
    """σ(τ) of the five-term model (NaN terms count as 0), for plotting."""
    taus = np.asarray(taus, dtype=np.float64)
    c = np.array([0.0 if not math.isfinite(v) else v * v
                  for v in (coeffs.Q, coeffs.N, coeffs.B, coeffs.K, coeffs.R)])
    return np.sqrt(_design(taus, "QNBKR") @ c)
