"""fusion.allan against allantools (an independent implementation, test-only)
and against known properties of synthetic noise."""

import numpy as np
import pytest

import allantools
import allantools.ci as atci

from fusion import allan
from hil.errors import BadInput

RATE = 50.0


def drifting_rate(n, seed=3):
    """White rate noise + bias + linear drift + a little rate random walk."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    return (1e-3 * rng.standard_normal(n) + 0.01 + 2e-8 * t
            + 1e-6 * np.cumsum(rng.standard_normal(n)))


@pytest.fixture(scope="module")
def y():
    # 60 000 samples: octave τ reach m = 2^14, past the short/long kernel split.
    return drifting_rate(60_000)


def reference(kind, y, taus):
    return getattr(allantools, kind)(y, rate=RATE, data_type="freq", taus=taus)


@pytest.mark.parametrize("kind", ["oadev", "adev", "mdev"])
@pytest.mark.parametrize("grid", ["octave", "dense"])
def test_matches_allantools(kind, grid, y):
    ours = getattr(allan, kind)(y, RATE, grid)
    taus_ref, dev_ref, _, n_ref = reference(kind, y, ours.taus)
    np.testing.assert_array_equal(taus_ref, ours.taus)
    np.testing.assert_array_equal(n_ref, ours.n)
    assert np.max(np.abs(ours.dev / dev_ref - 1)) < 1e-9
    assert len(ours) > (14 if grid == "octave" else 60)


@pytest.mark.parametrize("kind", ["oadev", "adev", "mdev"])
@pytest.mark.parametrize("grid", ["octave", "decade", "all"])
def test_named_grids_equal_allantools_grids(kind, grid):
    y = drifting_rate(3000, seed=11)
    ours = getattr(allan, kind)(y, RATE, grid)
    taus_ref, dev_ref, _, _ = reference(kind, y, grid)
    np.testing.assert_array_equal(taus_ref, ours.taus)
    assert np.max(np.abs(ours.dev / dev_ref - 1)) < 1e-9


@pytest.mark.parametrize("short_m,block", [(0, 64), (10**9, 64), (10**9, 1000), (16, 257)])
def test_kernel_paths_agree(short_m, block, y):
    """Both oadev kernels (block-local phase, sample-by-sample update) and block
    boundaries give allantools' values."""
    ms = allan.grid_m("dense", allan._max_m("oadev", y.size))
    ns = allan.terms("oadev", y.size, ms)
    dev = np.sqrt(allan._oavar_sums(y, ms, ns, short_m, block) / (2.0 * ms * ms * ns))
    _, dev_ref, _, _ = reference("oadev", y, ms / RATE)
    assert np.max(np.abs(dev / dev_ref - 1)) < 1e-9


def test_explicit_taus_and_m(y):
    taus = [0.02, 0.05, 0.3, 1.0, 7.5, 100.0, 1e6]      # last one is too long: dropped
    by_tau = allan.oadev(y, RATE, taus)
    by_m = allan.oadev(y, RATE, m=np.round(np.array(taus[:-1]) * RATE).astype(int))
    np.testing.assert_array_equal(by_tau.m, [1, 2, 15, 50, 375, 5000])
    np.testing.assert_array_equal(by_tau.dev, by_m.dev)
    _, dev_ref, _, _ = reference("oadev", y, by_tau.taus)
    assert np.max(np.abs(by_tau.dev / dev_ref - 1)) < 1e-9


@pytest.mark.parametrize("kind", ["oadev", "adev", "mdev"])
def test_confidence_interval_matches_allantools(kind, y):
    res = getattr(allan, kind)(y, RATE, "octave")
    for dev, edf, lo, hi in zip(res.dev, res.edf, res.dev_lo, res.dev_hi):
        lo_ref, hi_ref = atci.confidence_interval(dev, edf)
        assert abs(lo / lo_ref - 1) < 1e-3 and abs(hi / hi_ref - 1) < 1e-3
        assert lo < dev < hi
    lo90, hi90 = allan.confidence_interval(res.dev, res.edf, ci=0.9)
    ref90 = [atci.confidence_interval(d, e, ci=0.9) for d, e in zip(res.dev, res.edf)]
    assert np.max(np.abs(lo90 / [r[0] for r in ref90] - 1)) < 1e-3
    assert np.max(np.abs(hi90 / [r[1] for r in ref90] - 1)) < 1e-3


@pytest.mark.parametrize("overlapping,modified", [(True, False), (False, False), (True, True)])
def test_edf_greenhall_matches_allantools(overlapping, modified):
    checked = 0
    for alpha in (2, 1, 0, -1, -2):
        for n_phase in (50, 1001, 100_001):
            for m in (1, 2, 3, 8, 33, 256, 4096):
                if (3 if modified else 2) * m + 2 > n_phase:
                    continue
                try:
                    ref = atci.edf_greenhall(alpha=alpha, d=2, m=m, N=n_phase,
                                             overlapping=overlapping, modified=modified)
                except NotImplementedError:   # allantools lacks Greenhall's case 4, r ≤ d
                    continue
                ours = allan.edf_greenhall(alpha, 2, m, n_phase, overlapping, modified)
                assert ours == pytest.approx(ref, rel=1e-9), (alpha, n_phase, m)
                checked += 1
    assert checked > 60


def test_edf_simple_matches_allantools():
    for alpha in (2, 1, 0, -1, -2):
        for n_phase, m in ((1001, 1), (1001, 2), (1001, 64), (100_001, 1000)):
            assert allan.edf_simple(n_phase, m, alpha) == pytest.approx(
                atci.edf_simple(n_phase, m, alpha), rel=1e-12)
    res = allan.oadev(drifting_rate(5000), RATE, edf="simple", noise="arw")
    assert res.edf[3] == pytest.approx(atci.edf_simple(5001, int(res.m[3]), 0), rel=1e-12)


@pytest.mark.parametrize("alpha,make", [
    (0, lambda rng, n: rng.standard_normal(n)),                  # white rate (ARW)
    (-2, lambda rng, n: np.cumsum(rng.standard_normal(n))),      # rate random walk
    (2, lambda rng, n: np.diff(rng.standard_normal(n + 1))),     # white angle (quantization)
])
def test_noise_identification(alpha, make):
    rng = np.random.default_rng(7)
    z = make(rng, 4000)
    assert allan.identify_noise(z) == alpha
    assert atci.autocorr_noise_id(z, 1, data_type="freq")[0] == alpha


def test_flicker_identified_and_used():
    # 1/f rate noise (bias instability) by spectral shaping of white noise.
    rng = np.random.default_rng(8)
    n = 1 << 15
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n)
    spec[1:] /= np.sqrt(f[1:])
    spec[0] = 0
    z = np.fft.irfft(spec, n)
    assert allan.identify_noise(z) == -1
    res = allan.oadev(z, 1.0, m=[1, 4], noise="auto")
    assert list(res.alpha) == [-1, -1]
    assert res.edf[0] == pytest.approx(atci.edf_greenhall(-1, 2, 1, n + 1, True, False))


def test_streaming_equals_batch():
    rng = np.random.default_rng(5)
    y = drifting_rate(250_001, seed=5)
    batch = allan.oadev(y, RATE)
    acc = allan.StreamingAllan(RATE, max_m=1 << 20)
    pos = 0
    while pos < y.size:                       # ragged chunks, some of one sample
        n = int(rng.choice([1, 7, 4096, 65_536, 70_001]))
        acc.update(y[pos:pos + n])
        pos += n
    res = acc.result()
    np.testing.assert_array_equal(res.m, batch.m)
    np.testing.assert_array_equal(res.n, batch.n)
    assert np.max(np.abs(res.dev / batch.dev - 1)) < 1e-9
    np.testing.assert_array_equal(res.alpha, batch.alpha)
    assert np.max(np.abs(res.dev_hi / batch.dev_hi - 1)) < 1e-9


def test_streaming_reads_only_the_ring_places_it_wrote(monkeypatch):
    """The ring and the block-sum buffer are not zeroed: filled with NaN instead, every
    deviation and block sum keeps the bits of zeroed ones (a read of a place never
    written would give NaN)."""
    y = drifting_rate(40_000, seed=7)
    fills = []

    def run():
        acc = allan.StreamingAllan(RATE, max_m=1 << 12, ring_m=1 << 8, samples=y.size)
        assert np.all(acc._ring == acc._ring[0]) or np.all(np.isnan(acc._ring))   # as allocated
        fills.append(acc._ring[0])
        for a in range(0, y.size, 3_001):
            acc.update(y[a:a + 3_001])
        return acc.result(), {int(m): acc.block_sums(int(m)) for m in acc.taus_m()}

    def filled(value):
        def alloc(shape, *a, **k):
            out = np.zeros(shape, *a, **k)
            out[...] = value
            return out
        return alloc

    monkeypatch.setattr(allan.np, "empty", filled(0.0))
    zeroed, zsums = run()
    monkeypatch.setattr(allan.np, "empty", filled(np.nan))
    res, sums = run()
    monkeypatch.undo()
    assert fills[0] == 0.0 and np.isnan(fills[1])
    assert np.all(np.isfinite(res.dev))
    np.testing.assert_array_equal(res.dev, zeroed.dev)
    np.testing.assert_array_equal(res.alpha, zeroed.alpha)
    assert sums.keys() == zsums.keys() and any(v is not None for v in sums.values())
    for m, v in sums.items():
        assert (v is None and zsums[m] is None) or np.array_equal(v, zsums[m]), m


def test_streaming_memory_does_not_grow():
    acc = allan.StreamingAllan(RATE, max_m=1 << 10)
    state = lambda: sum(v.nbytes for v in vars(acc).values() if isinstance(v, np.ndarray))
    before = state()
    rng = np.random.default_rng(1)
    acc.consume(rng.standard_normal(100_000) for _ in range(20))
    assert state() == before < 8 * 2**20
    res = acc.result()
    assert res.n_samples == 2_000_000 and res.m[-1] == 1 << 10
    # white noise of unit variance: σ(τ) = 1/√m
    assert np.allclose(res.dev * np.sqrt(res.m), 1.0, rtol=0.05)


def test_short_record_gives_fewer_taus():
    y = drifting_rate(10)
    res = allan.oadev(y, RATE)
    np.testing.assert_array_equal(res.m, [1, 2, 4])
    _, dev_ref, _, _ = reference("oadev", y, "octave")
    assert np.max(np.abs(res.dev / dev_ref - 1)) < 1e-9
    assert list(allan.mdev(y, RATE).m) == [1, 2]
    assert list(allan.adev(y, RATE).m) == [1, 2]


def test_constant_data_gives_zero_deviation():
    res = allan.oadev(np.full(1000, 0.25), RATE)
    assert np.all(res.dev == 0) and np.all(res.dev_lo == 0) and np.all(res.dev_hi == 0)


@pytest.mark.parametrize("bad,match", [
    (np.array([1.0, 2.0, np.nan, 4.0, 5.0]), "non-finite value nan at sample 2"),
    (np.array([1.0, np.inf, 3.0, 4.0]), "non-finite value inf at sample 1"),
    (np.zeros((10, 2)), "1-D"),
    (np.zeros(0), "empty"),
    (np.array([1.0, 2.0]), "too short for any τ"),
    (np.array(["a", "b", "c"]), "expected numbers"),
])
def test_bad_input_raises(bad, match):
    with pytest.raises(BadInput, match=match):
        allan.oadev(bad, RATE)


def test_bad_arguments_raise():
    y = drifting_rate(1000)
    for kwargs, match in [
        (dict(rate=0.0), "positive"),
        (dict(rate=RATE, taus="weekly"), "unknown name"),
        (dict(rate=RATE, noise="pink"), "unknown"),
        (dict(rate=RATE, edf="exact"), "edf method"),
        (dict(rate=RATE, ci=1.5), "between 0 and 1"),
        (dict(rate=RATE, taus=[1e9]), "too short"),
    ]:
        with pytest.raises(BadInput, match=match):
            allan.oadev(y, **kwargs)
    with pytest.raises(BadInput, match="overlapping Allan deviation only"):
        allan.mdev(y, RATE, edf="simple")
    acc = allan.StreamingAllan(RATE, max_m=16)
    with pytest.raises(BadInput, match="sample 3"):
        acc.update(np.array([0.0, 1.0, 2.0, np.nan]))
    with pytest.raises(BadInput, match="too short"):
        allan.StreamingAllan(RATE).result()


def test_white_phase_edf_at_longest_tau_is_finite():
    """Greenhall's case 4 with r ≤ d (allantools raises there): positive, finite,
    at most the number of summands M and at least M/a0 (a0 = 35/18, d = 2)."""
    rng = np.random.default_rng(12)
    res = allan.oadev(np.diff(rng.standard_normal(4001)), 1.0, noise="wpm")
    assert np.all(np.isfinite(res.edf)) and np.all(res.edf > 0)
    for m, e in zip(res.m, res.edf):
        M = 1 + (m * (res.n_samples + 1 - (1 + 2 * m))) // m
        assert M / (35 / 18) - 1e-9 <= e <= M + 1e-9
