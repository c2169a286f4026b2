"""The monitor on sub-block statistics (fusion.fdi path "subblock", the default; docs/fdi.md §3.5,
§7). tests/test_fdi.py holds the acceptance (delays, false alarms, online = replay) on it; here:
its thresholds against their formulas, the sub-block variance factor against an AR(1) process's
exact one, the ramp delay, and the same decisions as the per-row path on a stream with every
fault type."""

import math

import numpy as np
import pytest

from fusion.api import Fuser
from fusion.fdi import (EXCLUDED, FDISettings, SubblockThresholds, cusum_arl, detection_delays, excluded_intervals,
                        ramp_delay, scenario_faults, subblock_kappa, subblock_rows, subblock_thresholds)
from hil.emulator import EmulatedArray
from hil.scenario import load_scenario

FS = 20_000.0


def stream(scenario, seconds, *, seed=0, gyros=16, path="subblock", block=20_000):
    sc = load_scenario(scenario)
    emu = EmulatedArray(sc, gyros=gyros, seed=seed)
    f = Fuser("average", emu.channels, sample_rate=emu.sample_rate, units=emu.units, fdi=True, fdi_path=path,
              scale_factor=emu.nominal_S)
    parts, ts = [], []
    left = int(round(seconds * emu.sample_rate))
    while left > 0:
        b, _ = emu.read(min(block, left))
        left -= b.n
        parts.append(f.process(b))
        ts.append(b.t_ns)
    parts.append(f.flush())
    mask = np.concatenate([p.mask for p in parts if p.mask is not None and p.mask.shape[0]])
    rows = sum(p.estimates.n for p in parts)
    decisions = [d for p in parts for d in p.decisions]
    return f, sc, emu, np.concatenate(ts), mask, rows, decisions


def test_the_sub_block_cusum_keeps_p_step_per_row():
    """§3.5: h for the mean of R rows (√R·x̄ ~ N(0, 1), reference √R·ν) with an in-control run
    length of 1/(R·p_step) sub-blocks, in row units √R·h′."""
    f, *_ = stream("seed", 0.25)
    th, sb = f.fdi.thresholds, f.fdi.sub
    assert isinstance(sb, SubblockThresholds) and sb.rows == subblock_rows(FS) == 64
    R = sb.rows
    assert cusum_arl(-th.nu * math.sqrt(R), sb.h / math.sqrt(R)) == pytest.approx(1.0 / (R * 1e-11), rel=1e-6)
    assert subblock_thresholds(th, FS, FDISettings()).h == sb.h
    assert sb.noise_blocks == round(th.noise_rows / R)


def test_sub_block_variance_factor_is_that_of_an_ar1_process():
    """κ_R = R·var(mean of R rows)/σ² = 1 + 2 Σ_{k<R} (1 − k/R) φᵏ for an AR(1) residual of
    coefficient φ (a first-order low-pass filter), against the calibration's estimate."""
    rng = np.random.default_rng(4)
    n, c, R, phi = 200_000, 6, 4, 0.6
    e = rng.standard_normal((n, c))
    r = np.empty_like(e)
    r[0] = e[0]
    for k in range(1, n):  # the reference process, built plainly
        r[k] = phi * r[k - 1] + e[k]
    sigma = np.full(c, 1.0 / math.sqrt(1 - phi * phi))
    exact = 1 + 2 * sum((1 - k / R) * phi ** k for k in range(1, R))
    got = subblock_kappa(r, [np.arange(c)], sigma, R)
    print(f"κ_R: {got[0]:.3f}, exact {exact:.3f}")
    assert got == pytest.approx(np.full(c, exact), rel=0.03)
    assert np.all(subblock_kappa(r, [np.arange(c)], sigma, 1) == 1.0)


def test_a_channel_with_no_valid_calibration_rows_takes_its_axis_factor_quietly():
    """A channel dead through the whole calibration (all NaN) gets its axis's κ_R, and the
    calibration says nothing on stderr about it (no numpy warning reaches a user)."""
    import warnings
    rng = np.random.default_rng(5)
    r = rng.standard_normal((4096, 4))
    r[:, 2] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = subblock_kappa(r, [np.arange(4)], np.ones(4), 8)
    assert np.isfinite(got).all() and got[2] == np.median(got[[0, 1, 3]])


def test_ramp_detected_after_the_documented_delay():
    """docs/fdi.md §4 with the sub-block CUSUM's h (row units)."""
    f, sc, emu, t, mask, _, _ = stream("drift", 15.0)
    iv = excluded_intervals(t, mask, emu.channels)
    (d,) = detection_delays(iv, scenario_faults(sc, emu.channels))
    th = f.fdi.thresholds
    j = f.fdi.channels.index(d["channel"])
    slope = sc.faults[0].amplitude / FS * th.inv_sigma[j] / math.sqrt(th.kappa[j])
    predicted = ramp_delay(slope, th.nu, f.fdi.sub.h) / FS
    print(f"drift: detected after {d['delay_s']:.3f} s, documented {predicted:.3f} s")
    assert set(iv) == {d["channel"]}
    assert 0.75 * predicted <= d["delay_s"] <= 1.25 * predicted


def test_same_decisions_as_the_per_row_path():
    """Every fault type of mixed-faults: the sub-block path excludes and re-admits the channels the
    per-row tests do, within a sub-block of their rows; every row is fused (the open sub-block at
    the end too)."""
    runs = {p: stream("mixed-faults", 2.5, seed=3, path=p, block=777) for p in ("row", "subblock")}
    out = {}
    for p, (f, sc, emu, t, mask, rows, decisions) in runs.items():
        assert rows == t.size and mask.shape == (t.size, 16)
        out[p] = [(d.channel, d.action, d.t_ns) for d in decisions]
    print(out)
    assert [(c, a) for c, a, _ in out["row"]] == [(c, a) for c, a, _ in out["subblock"]]
    R = subblock_rows(FS)
    for (_, _, t0), (_, _, t1) in zip(out["row"], out["subblock"]):
        assert abs(t1 - t0) <= R * 1e9 / FS
    assert np.any(runs["subblock"][4] & EXCLUDED)


def test_prepare_with_held_rows_equals_prepare_of_the_joined_rows():
    """The fuser's open sub-block: Averager.prepare(values, status, before) gives the bits of the
    rows joined first (NaN, status bits, a masked channel and a calibration included)."""
    from fusion.average import Averager, Calibration

    rng = np.random.default_rng(7)
    ch = [f"g{i:02d}.z" for i in range(6)]
    cal = Calibration({ch[1]: 0.3, ch[4]: -1.25}, {ch[2]: 1.1, ch[5]: 0.97})
    avg = Averager(ch, mask=[ch[3]], calibration=cal, sigma=0.1)
    values = rng.standard_normal((300, 6))
    values[[5, 17, 250], [0, 2, 5]] = np.nan
    status = rng.integers(0, 4, (300, 6)).astype(np.uint8) * (rng.random((300, 6)) < 0.05)
    for nb in (1, 40, 63):
        y, v = avg.prepare(values[nb:], status, values[:nb])
        y0, v0 = avg.prepare(values, status)
        assert y.flags.f_contiguous and y.shape == y0.shape
        assert np.array_equal(y, y0, equal_nan=True) and np.array_equal(v, v0)
    assert np.array_equal(avg.prepare(values, status, values[:0])[0], avg.prepare(values, status)[0],
                          equal_nan=True)


def test_blocks_shorter_than_a_sub_block_give_the_bits_of_one_block():
    """Blocks of 1 to 1000 rows, many shorter than a sub-block (their rows wait, joined to the next
    ones), against the whole stream in one block: the same mask, estimates and decisions."""
    sc = load_scenario("mixed-faults")
    ref = EmulatedArray(sc, gyros=16, seed=3)
    whole, _ = ref.read(int(0.6 * FS))
    sizes = [1, 3, 61, 200, 17, 64, 1000, 5, 127]

    def run(blocks):
        f = Fuser("average", ref.channels, sample_rate=FS, units=ref.units, fdi=True, scale_factor=ref.nominal_S)
        parts = [f.process(b) for b in blocks] + [f.flush()]
        parts = [p for p in parts if p.estimates.n]
        return (np.concatenate([p.mask for p in parts]), np.concatenate([p.estimates.value for p in parts]),
                np.concatenate([p.estimates.t_ns for p in parts]), [d for p in parts for d in p.decisions])

    cuts, k, i = [], 0, 0
    while k < whole.n:
        cuts.append(k)
        k += sizes[i % len(sizes)]
        i += 1
    pieces = [whole.slice(a, b) for a, b in zip(cuts, cuts[1:] + [whole.n])]
    m0, v0, t0, d0 = run([whole])
    m1, v1, t1, d1 = run(pieces)
    assert len(pieces) > 60 and m0.shape[0] == whole.n
    assert np.array_equal(t0, t1) and np.array_equal(m0, m1)
    assert np.array_equal(v0, v1, equal_nan=True) and d0 == d1
    assert (m0 & EXCLUDED).any()  # the faults were seen: the comparison covers decisions
