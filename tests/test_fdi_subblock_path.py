"""The monitor on sub-block statistics (fusion.fdi, path "subblock"; docs/fdi.md §3.5, §7) against
the same acceptance as the per-row path: each fault isolated on its channel within its delay, the
ramp after the documented delay, the documented false-alarm rates at lowered thresholds, the same
mask and estimates whatever the block sizes, and the array's accuracy with a failed channel."""

import math

import numpy as np
import pytest

from fusion.api import Fuser
from fusion.fdi import (EXCLUDED, ST_STEP_ROWS, FDISettings, SubblockThresholds, cusum_arl, detection_delays,
                        excluded_intervals, ramp_delay, scenario_faults, subblock_rows)
from hil.block import concat_estimates
from hil.emulator import EmulatedArray
from hil.scenario import load_scenario
from scipy import stats

FS = 20_000.0


def stream(scenario, seconds, *, seed=0, gyros=16, fdi=True, method="average", block=20_000, path="subblock"):
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    emu = EmulatedArray(sc, gyros=gyros, seed=seed)
    f = Fuser(method, emu.channels, sample_rate=emu.sample_rate, units=emu.units, fdi=fdi, fdi_path=path,
              **({"scale_factor": emu.nominal_S} if method in ("average", "ivw") else {}))
    parts, ts, truths = [], [], []
    left = int(round(seconds * emu.sample_rate))
    while left > 0:
        b, truth = emu.read(min(block, left))
        left -= b.n
        parts.append(f.process(b))
        ts.append(b.t_ns)
        truths.append(truth.omega[:, 2])
    parts.append(f.flush())
    masks = [p.mask for p in parts if p.mask is not None and p.mask.shape[0]]
    est = concat_estimates([p.estimates for p in parts if p.estimates.n])
    return f, sc, emu, np.concatenate(ts), np.concatenate(masks), est, np.concatenate(truths)


def poisson_ci(k, level=0.999):
    a = 1 - level
    lo = 0.0 if k == 0 else stats.chi2.ppf(a / 2, 2 * k) / 2
    return lo, stats.chi2.ppf(1 - a / 2, 2 * k + 2) / 2


@pytest.mark.parametrize("scenario, seconds, limit", [
    ("stuck", 1.0, 0.050),
    ("spikes", 1.0, 0.010),
    ("noisy", 1.5, 1.0),
    ("bias-step", 14.2, 2.0),
])
def test_each_fault_isolated_on_its_channel_within_its_delay(scenario, seconds, limit):
    f, sc, emu, t, mask, est, _ = stream(scenario, seconds)
    assert mask.shape == (t.size, 16) and est.n == t.size  # every row fused, the open sub-block at the end too
    iv = excluded_intervals(t, mask, emu.channels)
    (d,) = detection_delays(iv, scenario_faults(sc, emu.channels))
    print(f"{scenario}: {d['channel']} excluded after {d['delay_s'] * 1e3:.2f} ms ({', '.join(d['reasons'])})")
    assert d["detected"] and d["delay_s"] <= limit
    assert set(iv) == {d["channel"]}
    assert iv[d["channel"]][0]["start_ns"] >= d["onset_s"] * 1e9


def test_ramp_detected_after_the_documented_delay():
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


def test_the_sub_block_cusum_keeps_p_step_per_row():
    """§3.5: h for the mean of R rows (x̄·√R ~ N(0, 1), reference ν·√R) with an in-control run
    length of 1/(R·p_step) sub-blocks, in row units √R·h′."""
    from fusion.fdi import subblock_thresholds

    f, *_ = stream("seed", 0.25)
    th, sb = f.fdi.thresholds, f.fdi.sub
    assert isinstance(sb, SubblockThresholds) and sb.rows == subblock_rows(FS) == 64
    R = sb.rows
    assert cusum_arl(-th.nu * math.sqrt(R), sb.h / math.sqrt(R)) == pytest.approx(1.0 / (R * 1e-11), rel=1e-6)
    assert subblock_thresholds(th, FS, FDISettings()).h == sb.h


def lowered(**changes):
    base = dict(p_stuck=1e-30, p_noise=1e-30, p_step=1e-30, spike_k=60.0, spike_count=100_000, readmit=1e-4,
                step_arm=1e-4, dead_time=1.0)
    return FDISettings(**{**base, **changes})


def test_false_alarm_rates_at_lowered_thresholds_match_the_documented_probabilities():
    # variance test over windows of whole sub-blocks: upper-tail alarms per window
    f, *_ = stream("seed", 4.0, seed=8, fdi=lowered(p_noise=0.01, noise_window=0.05))
    st = f.fdi.stats
    windows, k = st[:, 2].sum(), st[:, 7].sum()
    lo, hi = poisson_ci(k)
    print(f"noise: {k} alarms in {windows} windows, expected {0.01 * windows:.1f}")
    assert lo <= 0.01 * windows <= hi
    # CUSUM on sub-block means: both sides at p_step per row
    f, *_ = stream("seed", 3.0, seed=9, fdi=lowered(p_step=1e-4, step_min=50.0, step_arm=1.0))
    st = f.fdi.stats
    rows, k = st[:, ST_STEP_ROWS].sum(), st[:, 6].sum()
    lo, hi = poisson_ci(k)
    print(f"step: {k} alarms in {rows} armed channel-rows, documented {2e-4 * rows:.0f}, "
          f"99.9 % interval of the measured mean {lo:.0f}–{hi:.0f}: ratio {k / (2e-4 * rows):.3f}")
    assert lo <= 2e-4 * rows <= hi


def test_same_mask_and_estimates_whatever_the_block_sizes():
    sc = load_scenario("mixed-faults")
    ref = stream(sc, 1.2, seed=2, method="ekf", block=24_000)
    other = stream(sc, 1.2, seed=2, method="ekf", block=777)
    assert np.array_equal(ref[4], other[4])
    assert np.array_equal(ref[5].value, other[5].value) and np.array_equal(ref[5].var, other[5].var)
    assert np.any(ref[4] & EXCLUDED)


def test_healthy_array_has_no_false_exclusion():
    f, _, _, _, mask, _, _ = stream("seed", 12.0, seed=21)
    assert not np.any(mask & EXCLUDED)
    assert not f.fdi.stats[:, 3:ST_STEP_ROWS].any()
