"""IEEE Std 952 coefficients recovered from synthetic gyro records whose
parameters are known by construction."""

import functools
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from fusion import allan, noise
from hil.errors import BadInput

RATE = 20.0           # Hz
N_SAMPLES = 1 << 23   # 4.2e5 s
N_TRUE = 1e-3         # rad/√s      white rate noise, PSD N²
B_TRUE = 1e-3         # rad/s       bias instability (flat Allan floor 0.6643 B)
K_TRUE = 6e-5         # rad/s/√s    rate random walk
GM_TIMES = 10.0 ** np.arange(-1.0, 5.6, 0.5)   # Gauss–Markov correlation times [s]


def gm_avar_unit(phi, m):
    """Allan variance of a unit-variance AR(1) (autocovariance φ^|j|) averaged over
    m samples: (1/m²) Σ_{|j|<m} (m−|j|)(r(j) − r(j+m))."""
    j = np.arange(1, m)
    var_mean = m + 2.0 * np.sum((m - j) * phi ** j)
    k = np.arange(1, 2 * m)
    cov_next = np.sum((m - np.abs(k - m)) * phi ** k)
    return (var_mean - cov_next) / m ** 2


def gm_scale():
    """Common variance of the Gauss–Markov terms that puts their summed Allan
    variance (closed form) at (0.6643 B)² on average over 10 s … 1e4 s."""
    phis = np.exp(-1.0 / (RATE * GM_TIMES))
    ms = (RATE * 10.0 ** np.arange(1, 4.01, 0.25)).astype(int)
    unit = np.array([sum(gm_avar_unit(p, int(m)) for p in phis) for m in ms])
    return (noise.B_FLOOR * B_TRUE) ** 2 / np.exp(np.mean(np.log(unit))), phis


@pytest.fixture(scope="module")
def gyro():
    rng = np.random.default_rng(2024)
    q2, phis = gm_scale()
    y = N_TRUE * math.sqrt(RATE) * rng.standard_normal(N_SAMPLES)          # ARW
    y += np.cumsum(K_TRUE / math.sqrt(RATE) * rng.standard_normal(N_SAMPLES))  # RRW
    for phi in phis:                                                       # B
        e = math.sqrt(q2 * (1 - phi * phi)) * rng.standard_normal(N_SAMPLES)
        y += lfilter([1.0], [1.0, -phi], e)
    y += 0.02                                                              # bias
    return y


@pytest.fixture(scope="module")
def gyro_adev(gyro):
    return allan.oadev(gyro, RATE, "octave")


def rel(a, b):
    return abs(a / b - 1.0)


def test_slope_readoff_recovers_n_b_k(gyro_adev):
    c = noise.slope_coefficients(gyro_adev)
    assert rel(c.N, N_TRUE) < 0.10, c
    assert rel(c.B, B_TRUE) < 0.25, c
    assert rel(c.K, K_TRUE) < 0.30, c
    assert 10 < c.tau_B < 1e4


@pytest.mark.parametrize("grid", ["octave", "dense"])
def test_fit_recovers_n_b_k(gyro, grid):
    c = noise.fit_coefficients(allan.oadev(gyro, RATE, grid))
    assert rel(c.N, N_TRUE) < 0.10, c
    assert rel(c.B, B_TRUE) < 0.25, c
    assert rel(c.K, K_TRUE) < 0.30, c
    assert set(c.sigma) >= {"N", "B", "K"}


def test_fit_recovers_q_and_r():
    """Quantization (white angle noise of std Q) and a rate ramp R."""
    rate, n = 100.0, 200_000
    q_true, r_true, n_true = 2e-4, 1e-5, 2e-4
    rng = np.random.default_rng(9)
    theta = q_true * rng.standard_normal(n + 1)
    t = np.arange(n) / rate
    y = np.diff(theta) * rate + n_true * math.sqrt(rate) * rng.standard_normal(n) + r_true * t
    res = allan.oadev(y, rate, "octave")
    c = noise.fit_coefficients(res, terms="QNR")
    assert rel(c.Q, q_true) < 0.10, c
    assert rel(c.N, n_true) < 0.10, c
    assert rel(c.R, r_true) < 0.05, c
    s = noise.slope_coefficients(res)
    assert rel(s.Q, q_true) < 0.15 and rel(s.R, r_true) < 0.10, s
    assert res.alpha[0] == 2          # quantization identified at the shortest τ


def test_white_noise_only_leaves_other_slopes_unidentified():
    rng = np.random.default_rng(4)
    res = allan.oadev(0.01 * rng.standard_normal(100_000), 100.0)
    s = noise.slope_coefficients(res)
    assert rel(s.N, 0.001) < 0.05
    assert math.isnan(s.K) and math.isnan(s.R) and math.isnan(s.B)
    f = noise.fit_coefficients(res, terms="NK")
    assert rel(f.N, 0.001) < 0.05 and f.K < 1e-5


def test_constant_data_is_bad_input():
    res = allan.oadev(np.full(1000, 1.5), 10.0)
    for fn in (noise.slope_coefficients, noise.fit_coefficients):
        with pytest.raises(BadInput, match="constant data"):
            fn(res)


def test_unit_converters():
    deg = math.pi / 180
    assert noise.to_deg_per_sqrt_hour(deg / 60) == pytest.approx(1.0)      # 1 °/√h
    assert noise.to_deg_per_hour(deg / 3600) == pytest.approx(1.0)         # 1 °/h
    assert noise.to_deg_per_hour_sqrt_hour(deg / 3600 / 60) == pytest.approx(1.0)
    assert noise.to_rad_per_s_sqrt_hz(1.7e-4) == 1.7e-4
    for to, back in ((noise.to_deg_per_sqrt_hour, noise.from_deg_per_sqrt_hour),
                     (noise.to_deg_per_hour, noise.from_deg_per_hour),
                     (noise.to_deg_per_hour_sqrt_hour, noise.from_deg_per_hour_sqrt_hour)):
        assert back(to(3.3e-5)) == pytest.approx(3.3e-5)
    u = noise.NoiseCoefficients(Q=1e-6, N=deg / 60, B=deg / 3600, K=deg / 216000, R=0.0,
                                method="fit").in_units()
    assert u["N_deg_per_sqrt_h"] == pytest.approx(1) and u["B_deg_per_h"] == pytest.approx(1)
    assert u["K_deg_per_h_sqrt_h"] == pytest.approx(1) and u["Q_urad"] == pytest.approx(1)


# --------------------------------------------------------------------------- shaped outputs
# Emulated static channels shaped as each part's output chain (drivers.chips
# output_shaping): white rate noise at the filter's rate through the modelled
# low-pass, decimated to the ODR, quantised; bias instability and rate random
# walk (far below every filter's bandwidth) added at the ODR.

from drivers import chips                        # noqa: E402
from hil.errormodel import ErrorModel, ErrorProcess  # noqa: E402
from hil.shaping import Shaper, Shaping, hold_repeat  # noqa: E402

SH_RATE = 100.0
SH_ROWS = 1 << 17
SH_CH = 8
SH_N = noise.from_deg_per_sqrt_hour(0.15)
SH_B = noise.from_deg_per_hour(4.0)
SH_K = noise.from_deg_per_hour_sqrt_hour(12.3)   # in test_b_and_k_through_shaping


def shaped(shaping, rows=SH_ROWS, channels=SH_CH, seed=0, hold=1):
    white = ErrorProcess(ErrorModel(arw=SH_N), channels, shaping.rate_hz, seed=seed).noise(
        rows * shaping.decimation // hold)
    y = Shaper(shaping, channels).process(white)
    y = hold_repeat(y, hold)
    return y + colored(shaping.odr_hz * hold, y.shape[0], channels, seed + 1)


@functools.lru_cache(maxsize=4)
def colored(rate, rows, channels, seed):
    """Bias instability + rate random walk at the output rate (shared by the settings)."""
    model = ErrorModel(bias_instability=SH_B, bi_per_decade=2)
    return ErrorProcess(model, channels, rate, seed=seed).noise(rows)


SETTINGS = [  # (part, ODR, low-pass code): the reset (or driver-default) code and one other
    (chips.MPU6050, 100.0, 3), (chips.MPU6050, 100.0, 2),
    (chips.ICM42688P, 200.0, None), (chips.ICM42688P, 200.0, 5),
    (chips.LSM6DSO, 104.0, None), (chips.LSM6DSO, 52.0, 2),
    (chips.BMI088_GYRO, 100.0, 0x05), (chips.BMI088_GYRO, 100.0, 0x07),
    (chips.L3GD20H, 100.0, None), (chips.L3GD20H, 100.0, 1),
]


def output_arw(shaping):
    """N of the shaped output, from the chain's own design (scipy): white noise of
    density N through the low-pass H, decimated by D without anti-aliasing, has the
    density N·√(Σ_k |H(e^{j2πk/D})|²) (the aliases folded onto 0 Hz), plus the LSB's
    white quantisation noise lsb²/12 per sample."""
    from scipy.signal import sosfreqz

    gain2 = 1.0
    if shaping.bandwidth_hz is not None:
        from hil.shaping import butterworth_sos

        sos = butterworth_sos(shaping.order, shaping.bandwidth_hz, shaping.rate_hz)
        _, h = sosfreqz(sos, worN=2 * np.pi * np.arange(shaping.decimation) / shaping.decimation)
        gain2 = float(np.sum(np.abs(h) ** 2))
    return math.sqrt(SH_N ** 2 * gain2 + shaping.lsb ** 2 / 12.0 / shaping.odr_hz)


def medians(ys, rate):
    cs = [noise.slope_coefficients(allan.oadev(ys[:, c], rate)) for c in range(ys.shape[1])]
    for c in cs:   # every present term is identified, never 0
        assert math.isfinite(c.N) and c.N > 0, c.notes
    return float(np.median([c.N for c in cs]))


@pytest.mark.parametrize("part,odr,code", SETTINGS, ids=[f"{p.part}-{o:g}-{c}" for p, o, c in SETTINGS])
def test_region_readoff_recovers_terms_through_each_chip_filter(part, odr, code):
    sh = part.output_shaping(odr, code, range_dps=250 if part is not chips.L3GD20H else 245)
    assert sh.bandwidth_hz is None or sh.bandwidth_hz <= odr
    n = medians(shaped(sh, rows=int(SH_ROWS * odr / SH_RATE)), sh.odr_hz)
    assert rel(n, output_arw(sh)) < 0.10, (n / output_arw(sh), output_arw(sh) / SH_N)


@pytest.fixture(scope="module")
def slow_chain():
    """8 channels of 11.6 h at 12.5 Hz through the LSM6DSO's modelled low-pass,
    with B and K: floor from ~12 s to ~500 s, then the +½ rise."""
    sh = chips.LSM6DSO.output_shaping(12.5, None, range_dps=250)
    rows, C = 1 << 19, 8
    y = Shaper(sh, C).process(ErrorProcess(ErrorModel(arw=SH_N), C, sh.rate_hz, seed=3).noise(rows))
    y += ErrorProcess(ErrorModel(bias_instability=SH_B, rrw=SH_K, bi_tau=(1.0, 1e4), bi_per_decade=1),
                      C, sh.odr_hz, seed=4).noise(rows)
    return sh, y


def test_b_and_k_through_shaping(slow_chain):
    """B and K (the long-τ terms) through a slow part's output chain (slow_chain)."""
    sh, y = slow_chain
    C = y.shape[1]
    cs = [noise.slope_coefficients(allan.oadev(y[:, c], sh.odr_hz)) for c in range(C)]
    for c in cs:
        assert all(math.isfinite(getattr(c, k)) and getattr(c, k) > 0 for k in "NBK"), c.notes
        assert all(k in c.interval and k in c.tau_range for k in "NBK")
    n, b, k = (float(np.median([getattr(c, t) for c in cs])) for t in "NBK")
    assert rel(n, output_arw(sh)) < 0.10 and rel(b, SH_B) < 0.25 and rel(k, SH_K) < 0.30, \
        (n / output_arw(sh), b / SH_B, k / SH_K)
    fit = [noise.fit_coefficients(allan.oadev(y[:, c], sh.odr_hz)) for c in range(C)]
    assert all(f.B > 0 for f in fit)       # the cross-check does not zero B here either


def test_two_fold_sample_and_hold_is_not_read_as_noise():
    """A host polling twice per output update: the first octaves are not −½ (the
    curve is held flat, then falls steeper), so they must not set N."""
    sh = Shaping(rate_hz=50.0)       # a 50 Hz ODR polled at 100 Hz
    y = shaped(sh, hold=2)
    _, _, slope, _ = noise.local_slopes(allan.oadev(y[:, 0], 2 * sh.odr_hz))
    assert slope[0] > -0.25 and slope[1] - slope[0] < -0.3     # flat, then falling faster
    n = medians(y, 2 * sh.odr_hz)
    assert rel(n, SH_N) < 0.10, n / SH_N
    fit = noise.fit_coefficients(allan.oadev(y[:, 0], 2 * sh.odr_hz))
    assert rel(fit.N, SH_N) > 0.15          # the global fit is bent by the hold


def coverage(rate, rows, channels, model, seed, terms):
    """Fraction of identified channels whose 68 % interval holds the configured value."""
    y = ErrorProcess(model, channels, rate, seed=seed).noise(rows)
    true = {"N": model.arw, "B": model.bias_instability}
    hit, seen = dict.fromkeys(terms, 0), dict.fromkeys(terms, 0)
    for c in range(channels):
        co = noise.slope_coefficients(allan.oadev(y[:, c], rate))
        for k in terms:
            if k in co.interval:
                seen[k] += 1
                lo, hi = co.interval[k]
                hit[k] += lo <= true[k] <= hi
    return {k: hit[k] / seen[k] for k in terms}, seen


def test_intervals_cover_the_configured_values(capsys):
    """68 % intervals cover the configured value in 60-76 % of >= 200 identified
    channels, for N (white noise with a far floor) and for B (a floor from ~20 s
    to the end of 1.8 h records). B's interval is the parametric bootstrap of the
    minimum read-off (noise.minimum_interval); the χ² interval of σ at the
    minimum alone covered 80 % of such channels."""
    cov_n, seen_n = coverage(10.0, 1 << 14, 256, ErrorModel(arw=1e-3, bias_instability=2e-4,
                                                               bi_tau=(1.0, 1e5)), 11, "N")
    cov_b, seen_b = coverage(10.0, 1 << 16, 320, ErrorModel(arw=1e-3, bias_instability=3.4e-4,
                                                               bi_tau=(1.0, 1e5)), 11, "B")
    with capsys.disabled():
        print(f"\ninterval coverage: N {cov_n['N']:.3f} over {seen_n['N']} channels, "
              f"B {cov_b['B']:.3f} over {seen_b['B']} channels")
    assert seen_n["N"] == 256 and seen_b["B"] >= 200, (seen_n, seen_b)
    assert 0.60 <= cov_n["N"] <= 0.76 and 0.60 <= cov_b["B"] <= 0.76, (cov_n, cov_b)


def test_readoffs_agree_with_allantools_and_an_ieee952_readoff(slow_chain):
    """Independent reference: allantools' OADEV and an IEEE 952 Annex C read-off
    written here (σ at τ = 1 s on the −½ line; σ_min/0.6643 and its τ)."""
    import allantools

    sh = chips.L3GD20H.output_shaping(100.0, 1)
    y = shaped(sh, channels=1, seed=5)[:, 0]
    ours = noise.slope_coefficients(allan.oadev(y, sh.odr_hz))
    taus, dev, _, _ = allantools.oadev(y, rate=sh.odr_hz, data_type="freq", taus="octave")[:4]
    # −½ line: mean of σ·√τ over the octaves where σ√τ is flat to 3 % of its neighbour
    sq = dev * np.sqrt(taus)
    flat = [i for i in range(1, len(sq) - 1) if abs(sq[i + 1] / sq[i] - 1) < 0.05 and
            abs(sq[i] / sq[i - 1] - 1) < 0.05 and taus[i] < 5.0]
    n_ref = float(np.mean(sq[flat]))
    assert rel(ours.N, n_ref) < 0.02, ours.N / n_ref
    # B: σ_min/0.6643 of allantools' curve, on a record that shows the floor
    sh, ys = slow_chain
    for c in range(2):
        ours = noise.slope_coefficients(allan.oadev(ys[:, c], sh.odr_hz))
        taus, dev = allantools.oadev(ys[:, c], rate=sh.odr_hz, data_type="freq", taus="octave")[:2]
        b_ref = float(dev.min()) / math.sqrt(2 * math.log(2) / math.pi)
        assert math.isfinite(ours.B) and rel(ours.B, b_ref) < 0.02, (ours.B, b_ref)
        assert ours.tau_B == pytest.approx(float(taus[np.argmin(dev)]))


# --------------------------------------------------------------------------- N, B and K through shaping
# Static arrays of 8 channels and REC_S seconds with all three terms, shaped as each
# part's output chain at its reset (or driver-default) code and one other, the
# realistic-static scenario, and a 2× sample-and-hold: the default method recovers
# the configured N (the chain's output N, output_arw), B and K.
# Made directly by hil.shaping.shaped_static (white noise through the chain; the
# slow terms made at 100 Hz and held at the ODR; quantised to the LSB).

REC_S = float(1 << 20) / 100.0       # 2.9 h
REC_CH = 8
REC_N = noise.from_deg_per_sqrt_hour(0.6)
REC_B = noise.from_deg_per_hour(40.0)
REC_K = noise.from_deg_per_hour_sqrt_hour(250.0)


def rec_array(sh, hold=1):
    """The shaped static array at sh.odr_hz·hold for REC_S seconds."""
    from hil.shaping import shaped_static

    return shaped_static(sh, REC_S, REC_CH, arw=REC_N, bias_instability=REC_B, rrw=REC_K,
                         hold=hold, seed=int(sh.rate_hz))


def rec_medians(y, rate):
    """Medians over the channels. No term is ever 0, and N, B and K, all present,
    are identified on every channel (with an interval and a τ-range)."""
    cs = [noise.slope_coefficients(allan.oadev(y[:, c], rate)) for c in range(y.shape[1])]
    for k in "NBK":
        vals = [getattr(c, k) for c in cs]
        assert all(math.isfinite(v) and v > 0 for v in vals), (k, [c.notes.get(k) for c in cs])
        assert all(k in c.interval and k in c.tau_range for c in cs), k
    return {k: float(np.median([getattr(c, k) for c in cs])) for k in "NBK"}


def assert_recovered(m, n_true):
    got = (m["N"] / n_true, m["B"] / REC_B, m["K"] / REC_K)
    print(f"N {got[0]:.3f} B {got[1]:.3f} K {got[2]:.3f} (median / configured)")
    assert abs(got[0] - 1) < 0.10 and abs(got[1] - 1) < 0.25 and abs(got[2] - 1) < 0.30, got


#: The default suite runs one setting that filters at its ODR (the cheapest to
#: make; a slow low-pass, with no −½ run, is test_a_slow_lowpass_…); all ten are
#: a soak run (-m soak): the MPU-6050's filter runs at 1 kHz, 10^7 input samples
#: per channel, ~15 s of CPU each on a quiet core.
DEFAULT_REC = {("BMI088-gyro", 100.0, 0x07)}
REC_SETTINGS = [pytest.param(p, o, c, id=f"{p.part}-{o:g}-{c}", marks=(
    () if (p.part, o, c) in DEFAULT_REC else (pytest.mark.soak,))) for p, o, c in SETTINGS]


@pytest.mark.parametrize("part,odr,code", REC_SETTINGS)
def test_region_readoff_recovers_n_b_k_through_each_chip_filter(part, odr, code):
    sh = part.output_shaping(odr, code, range_dps=250 if part is not chips.L3GD20H else 245)
    y, rate = rec_array(sh)
    n_out = math.sqrt(output_arw(Shaping(sh.rate_hz, sh.bandwidth_hz, sh.order, sh.decimation)) ** 2
                      / SH_N ** 2 * REC_N ** 2 + sh.lsb ** 2 / 12.0 / sh.odr_hz)
    assert_recovered(rec_medians(y, rate), n_out)


def test_region_readoff_recovers_n_b_k_through_a_two_fold_hold():
    y, rate = rec_array(Shaping(rate_hz=50.0), hold=2)
    assert rate == 100.0
    assert_recovered(rec_medians(y, rate), REC_N)


def test_region_readoff_recovers_n_b_k_on_realistic_static():
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario

    sc = load_scenario("realistic-static")
    e = sc.errors
    assert (e.arw, e.bias_instability, e.rrw) == pytest.approx((REC_N, REC_B, REC_K), rel=1e-4)
    y = EmulatedArray(sc, gyros=REC_CH, seed=3).read(int(REC_S * sc.sample_rate))[0].values
    # its output chain's N: white noise through the 20 Hz low-pass at 200 Hz, every 4th kept
    n_out = output_arw(Shaping(sc.shaping.rate_hz, sc.shaping.bandwidth_hz, sc.shaping.order,
                               sc.shaping.decimation)) / SH_N * REC_N
    n_out = math.sqrt(n_out ** 2 + sc.shaping.lsb ** 2 / 12.0 / sc.shaping.odr_hz)
    assert_recovered(rec_medians(y, sc.sample_rate), n_out)


def test_a_slow_lowpass_has_no_half_slope_run_and_n_comes_from_the_joint_fit():
    """BMI088 12 Hz at 100 Hz (as LSM6DSO 13 Hz at 52 Hz, L3GD20H 12.5 Hz at 100 Hz):
    between the roll-off and the floor the local slope gets no steeper than −0.45,
    so no −½ run exists; N comes from N²/τ + a/τ² + floor fitted after the roll-off
    (noise.n_joint). On a floor that stays flat down to 0.01 s (flicker-like, as a
    real part's) it is the output's N within 2 %; with the emulator's default floor
    (its fastest Gauss–Markov process at 1 s, so the floor falls below 1 s) it
    reads ~5 % low, still within 10 %."""
    sh = chips.BMI088_GYRO.output_shaping(100.0, 0x05, range_dps=250)
    n_out = sh.output_arw(REC_N)
    from hil.shaping import shaped_static

    for bi_tau, limit in (((0.01, 1e4), 0.02), ((1.0, 1e4), 0.10)):
        y, rate = shaped_static(sh, REC_S, 2, arw=REC_N, bias_instability=REC_B, rrw=REC_K,
                                seed=7, bi_tau=bi_tau)
        for c in range(y.shape[1]):
            res = allan.oadev(y[:, c], rate)
            _, _, slope, _ = noise.local_slopes(res)
            assert slope[:12].min() > -0.45, slope
            co = noise.slope_coefficients(res)
            lo, hi = co.interval["N"]
            t0, t1 = co.tau_range["N"]
            # starts after the roll-off (≥ 6 time constants of the 12 Hz low-pass,
            # slope already below −0.3 there), ends at the floor's minimum
            assert t0 >= 6.0 / (2 * math.pi * sh.bandwidth_hz) and t1 == co.tau_B
            assert slope[int(np.searchsorted(res.taus, t0))] < -0.3
            assert lo < co.N < hi and rel(co.N, n_out) < limit, (bi_tau, co.N / n_out)


@functools.lru_cache(maxsize=1)
def white_2_9h():
    """An octave-grid OADEV of 2.9 h at 100 Hz (its τ and edf)."""
    return allan.oadev(np.random.default_rng(1).standard_normal(1 << 20), 100.0)


@pytest.mark.parametrize("k_dph", [250.0, 150.0])
def test_a_last_tau_below_the_floor_hides_neither_b_nor_k(k_dph):
    """The longest τ of an octave grid has edf ≈ 2: on a 2.9 h record it may fall
    below a floor the curve has already risen from (one channel of 8 in the MPU-6050
    and 2×-hold rows did). The exact N + B + K curve with the edf of such a record
    and its last point put at 0.9 × the floor: B is still σ_min/0.6643 at the
    interior minimum, and K is read on the rise before the last point."""
    import dataclasses

    k = noise.from_deg_per_hour_sqrt_hour(k_dph)
    res = white_2_9h()
    t = res.taus
    dev = np.sqrt(REC_N ** 2 / t + (noise.B_FLOOR * REC_B) ** 2 + k ** 2 * t / 3.0)
    dev[-1] = 0.9 * dev.min()
    c = noise.slope_coefficients(dataclasses.replace(res, dev=dev))
    i = int(np.argmin(dev[:-1]))
    assert c.B == pytest.approx(dev[i] / noise.B_FLOOR, rel=1e-12) and c.tau_B == t[i] < t[-2]
    assert rel(c.K, k) < 0.05 and c.tau_range["K"][1] < t[-1], (c.K / k, c.tau_range)
    assert "B" in c.interval and "K" in c.interval


def ieee952_k_readoff(taus, dev, n_phase, n_si, tau_end):
    """K by the read-off of docs/allan.md ("Reading K"), written here on allantools'
    OADEV: the floor σ_min² less N²/τ_min; from the minimum to ``tau_end``, the points
    whose rise r = σ² − floor − N²/τ is at least half of σ²; ln K the mean of
    ½ ln(3 r/τ) weighted by 1/(g² ψ′(edf/2)/4), g = σ²/r, with
    allantools' Greenhall edf for random-walk FM (α = −2) at each τ."""
    import allantools
    from scipy.special import polygamma

    i = int(np.argmin(dev))
    floor2 = max(dev[i] ** 2 - n_si ** 2 / taus[i], 0.0)
    sel = [j for j in range(i, len(taus)) if taus[j] <= tau_end * (1 + 1e-9)
           and dev[j] ** 2 - floor2 - n_si ** 2 / taus[j] >= 0.5 * dev[j] ** 2]
    t, s2 = taus[sel], dev[sel] ** 2
    r = s2 - floor2 - n_si ** 2 / t
    m = np.rint(t / taus[0]).astype(int)
    edf = np.array([allantools.edf_greenhall(alpha=-2, d=2, m=int(k), N=n_phase, overlapping=True)
                    for k in m])
    g = s2 / r
    w = 1.0 / (g ** 2 * polygamma(1, edf / 2.0) / 4.0)
    return math.exp(np.sum(w * 0.5 * np.log(3.0 * r / t)) / w.sum()), t


def test_k_agrees_with_an_ieee952_readoff_on_allantools(slow_chain):
    """Independent reference for K: the read-off of docs/allan.md written here on
    allantools' curve, over the τ-range the product reports, agrees within 2 %."""
    import allantools

    sh, ys = slow_chain
    for c in range(4):
        ours = noise.slope_coefficients(allan.oadev(ys[:, c], sh.odr_hz))
        taus, dev = allantools.oadev(ys[:, c], rate=sh.odr_hz, data_type="freq", taus="octave")[:2]
        k_ref, used = ieee952_k_readoff(taus, dev, ys.shape[0] + 1, ours.N, ours.tau_range["K"][1])
        assert ours.tau_range["K"] == pytest.approx((used[0], used[-1]))
        assert rel(ours.K, k_ref) < 0.02, (c, ours.K / k_ref)
        lo, hi = ours.interval["K"]
        assert lo < ours.K < hi


def test_side_by_side_table_is_current():
    """docs/allan.md's side-by-side table was made by benchmarks/noise_table.py from
    the code and data as they are now (its marker holds their digest; the script's
    --check recomputes the whole table)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "noise_table.py"
    spec = importlib.util.spec_from_file_location("noise_table", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    block = mod.current_block(mod.DOC.read_text())
    assert f"sha256={mod.digest()} " in block.splitlines()[0], \
        "docs/allan.md's table is stale: run python benchmarks/noise_table.py --write"
    rows = [r for r in block.splitlines()
            if r.startswith("| ") and not r.startswith(("| part", "| ---"))]
    assert len(rows) == len(mod.SETTINGS) + 2
