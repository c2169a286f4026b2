"""Fault detection and isolation (fusion/fdi.py, docs/fdi.md): each fault type isolated on the
right channel within its delay, false-alarm rates against the documented probabilities, the
array's accuracy kept, online = replay, the I2C path's NACKs."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from fusion.api import Fuser, fuse
from fusion.fdi import (EVENT_KIND, EXCLUDED, MASK_METHOD, ST_STEP_ROWS, FDISettings, cusum_arl, detection_delays,
                        excluded_intervals, ramp_delay, scenario_faults)
from hil.block import SampleBlock, concat, concat_estimates
from hil.emulator import EmulatedArray
from hil.errormodel import ErrorProcess
from hil.errors import BadInput
from hil.scenario import load_scenario
from loghelpers import mux_bench, run_cli
from replay.reader import LogReader

ROOT = Path(__file__).resolve().parents[1]
FS = 20_000.0


def stream(scenario, seconds, *, seed=0, gyros=16, fdi=True, method="average", block=20_000):
    """Emulate and fuse block by block (bounded memory): (fuser, t_ns, mask, estimate, truth Ω)."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    emu = EmulatedArray(sc, gyros=gyros, seed=seed)
    f = Fuser(method, emu.channels, sample_rate=emu.sample_rate, units=emu.units, fdi=fdi,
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
    return f, sc, emu, np.concatenate(ts), (np.concatenate(masks) if masks else None), est, np.concatenate(truths)


def delays_of(scenario, seconds, seed=0):
    f, sc, emu, t, mask, _, _ = stream(scenario, seconds, seed=seed)
    iv = excluded_intervals(t, mask, emu.channels)
    return f, iv, detection_delays(iv, scenario_faults(sc, emu.channels))


@pytest.mark.parametrize("scenario, seconds, limit", [
    ("stuck", 1.0, 0.050),
    ("spikes", 1.0, 0.010),
    ("noisy", 1.5, 1.0),
    ("bias-step", 14.2, 2.0),
])
def test_each_fault_isolated_on_its_channel_within_its_delay(scenario, seconds, limit):
    _, iv, delays = delays_of(scenario, seconds)
    (d,) = delays
    print(f"{scenario}: {d['channel']} excluded after {d['delay_s'] * 1e3:.2f} ms ({', '.join(d['reasons'])})")
    assert d["detected"] and d["delay_s"] <= limit
    assert set(iv) == {d["channel"]}  # no other channel excluded
    assert iv[d["channel"]][0]["start_ns"] >= d["onset_s"] * 1e9  # never before the fault


def test_ramp_detected_after_the_documented_delay():
    """docs/fdi.md §4: a residual ramp of slope a (σ units per sample) crosses the CUSUM after
    ν/a + √(2(h + 1.166)/a) samples."""
    f, iv, (d,) = delays_of("drift", 15.0)
    th = f.fdi.thresholds
    j = f.fdi.channels.index(d["channel"])
    slope = load_scenario("drift").faults[0].amplitude / FS * th.inv_sigma[j] / math.sqrt(th.kappa[j])
    predicted = ramp_delay(slope, th.nu, th.h) / FS
    print(f"drift: detected after {d['delay_s']:.3f} s, documented {predicted:.3f} s")
    assert set(iv) == {d["channel"]}
    # the first-passage time scatters by √(b/Δ³) around the mean: ±25 % at this slope
    assert 0.75 * predicted <= d["delay_s"] <= 1.25 * predicted


def test_mixed_faults_isolate_each_bad_channel_and_readmit_the_spiking_one():
    _, iv, delays = delays_of("mixed-faults", 2.5)
    found = {d["channel"]: d for d in delays if d["detected"]}
    assert set(found) == {"g02.z", "g07.z", "g11.z"}  # the step at 11 s is beyond this run
    assert set(iv) == set(found)
    assert found["g02.z"]["delay_s"] <= 0.05 and found["g07.z"]["delay_s"] <= 0.01
    assert found["g11.z"]["delay_s"] <= 1.0
    # the burst's last spike comes just before 0.85 s: back after the 1 s healthy window
    (spiky,) = iv["g07.z"]
    assert spiky["end_ns"] is not None and 1.8e9 < spiky["end_ns"] <= 1.85e9 + 1e6


def test_failed_channel_keeps_the_healthy_15_channel_accuracy():
    """Seed EKF, 10 runs of 1 s: with FDI the MSE is within 1.2× of 15 healthy gyros (upper 95 %
    bound of the mean paired ratio), without it far worse."""
    failed, seed = load_scenario("failed-channel"), load_scenario("seed")
    settle = int(failed.settle * FS)
    ratios_on, ratios_off = [], []
    for run in range(10):
        mse = {}
        for key, sc, gyros, fdi in (("on", failed, 16, True), ("off", failed, 16, None), ("n15", seed, 15, None)):
            emu = EmulatedArray(sc, gyros=gyros, seed=100 + run)
            b, truth = emu.read(int(FS))
            est = fuse(b, "ekf", fdi=fdi).estimates.value[:, 0]
            mse[key] = float(np.mean((est[settle:] - truth.omega[settle:, 2]) ** 2))
        ratios_on.append(mse["on"] / mse["n15"])
        ratios_off.append(mse["off"] / mse["n15"])
    on, off = np.array(ratios_on), np.array(ratios_off)
    t = stats.t.ppf(0.975, on.size - 1)
    hi_on = on.mean() + t * on.std(ddof=1) / math.sqrt(on.size)
    lo_off = off.mean() - t * off.std(ddof=1) / math.sqrt(off.size)
    print(f"MSE / healthy N=15: FDI on {on.mean():.3f} (95 % upper {hi_on:.3f}), "
          f"off {off.mean():.2f} (95 % lower {lo_off:.2f})")
    assert hi_on <= 1.2
    assert lo_off > 3.0


def test_an_hour_of_a_healthy_array_has_no_false_exclusion():
    """1 h of 16 static gyros at 100 Hz: the static scenario's full IEEE 952 error model (white
    noise, bias instability, rate random walk, bias and scale spread) on Ω = 0, without the
    truth model's 80 kHz integration of a zero rate (the soak test below runs the emulator)."""
    sc = load_scenario("static")
    errors = ErrorProcess(sc.errors, 16, sc.sample_rate, seed=11)
    channels = [f"g{i:02d}.z" for i in range(16)]
    f = Fuser("average", channels, sample_rate=sc.sample_rate, units="rad/s", fdi=True)
    excluded = 0
    for k in range(6):
        n = 60_000
        t = np.round((np.arange(k * n, (k + 1) * n) + 1) * 1e7).astype(np.int64)
        b = SampleBlock.from_values("static", channels, t, errors.apply(np.zeros((n, 16))))
        res = f.process(b)
        excluded += int(np.count_nonzero(res.mask & EXCLUDED)) if res.mask is not None else 0
    res = f.flush()
    assert f.fdi.row == 360_000
    assert excluded == 0 and not res.decisions
    assert not f.fdi.stats[:, 3:ST_STEP_ROWS].any()  # no exclusion onset of any test


@pytest.mark.soak
def test_an_hour_of_the_emulated_static_array_has_no_false_exclusion():
    f, _, emu, t, mask, _, _ = stream("static", 3600.0, block=60_000)
    assert mask.shape == (360_000, 16)
    assert not np.any(mask & EXCLUDED)
    assert not f.fdi.stats[:, 3:ST_STEP_ROWS].any()  # no exclusion onset of any test


def poisson_ci(k, level=0.999):
    """Exact (Garwood) interval of a Poisson mean from k events."""
    a = 1 - level
    lo = 0.0 if k == 0 else stats.chi2.ppf(a / 2, 2 * k) / 2
    return lo, stats.chi2.ppf(1 - a / 2, 2 * k + 2) / 2


def lowered(**changes):
    # every other test out of the way: a false alarm of one test must not hide another's
    base = dict(p_stuck=1e-30, p_noise=1e-30, p_step=1e-30, spike_k=60.0, spike_count=100_000, readmit=1e-4,
                step_arm=1e-4, dead_time=1.0)
    return FDISettings(**{**base, **changes})


def test_false_alarm_rates_at_lowered_thresholds_match_the_documented_probabilities():
    # outliers: two-sided normal tail per sample
    f, *_ = stream("seed", 2.0, seed=7, fdi=lowered(spike_k=3.0))
    st = f.fdi.stats
    n, k = st[:, 0].sum(), st[:, 1].sum()
    lo, hi = poisson_ci(k)
    expected = n * math.erfc(3.0 / math.sqrt(2.0))
    print(f"outliers: {k} in {n} channel-rows, expected {expected:.0f}")
    assert lo <= expected <= hi
    # variance test: upper-tail alarms per window
    f, *_ = stream("seed", 4.0, seed=8, fdi=lowered(p_noise=0.01, noise_window=0.01))
    st = f.fdi.stats
    windows, k = st[:, 2].sum(), st[:, 7].sum()
    lo, hi = poisson_ci(k)
    print(f"noise: {k} alarms in {windows} windows, expected {0.01 * windows:.1f}")
    assert lo <= 0.01 * windows <= hi
    # CUSUM: two sides, each with in-control run length 1/p_step samples (Siegmund); counted
    # over the rows in which the test ran on an admitted channel (the kernel counts them: the
    # offset learning starts from the calibration rows, so it arms before step_arm of
    # processed rows). The documented rate must lie within the measured interval. The test runs
    # on sub-block means (docs/fdi.md §3.5): p_step·R per sub-block must stay small for Siegmund's
    # approximation (at 1e-3 per row, 0.064 per sub-block, it overstates the rate: 0.64×)
    f, *_ = stream("seed", 3.0, seed=9, fdi=lowered(p_step=1e-4, step_min=50.0, step_arm=1.0))
    st = f.fdi.stats
    rows, k = st[:, ST_STEP_ROWS].sum(), st[:, 6].sum()
    lo, hi = poisson_ci(k)
    print(f"step: {k} alarms in {rows} armed channel-rows, documented {2e-4 * rows:.0f}, "
          f"99.9 % interval of the measured mean {lo:.0f}–{hi:.0f}: ratio {k / (2e-4 * rows):.3f}")
    assert lo <= 2e-4 * rows <= hi


def test_scale_difference_is_learnt_without_the_consensus_noise_bias():
    """A channel's scale difference ε against the consensus (docs/fdi.md §2): regressed on the
    consensus of the same row, the residual (which holds the other channels' noise with the
    opposite sign) gives ε ≈ −var(noise)/var(m) ≈ −0.01 on every channel with none; with the
    consensus 32 rows before as the instrument ε is found where it is, and nowhere else."""
    rng = np.random.default_rng(3)
    n, rows = 16, 60_000
    t = np.arange(rows) / FS
    omega = 0.1 * np.sin(2 * np.pi * 10 * t)
    scale = np.ones(n)
    scale[3] = 1.01
    y = omega[:, None] * scale + 0.02 * rng.standard_normal((rows, n))
    f = Fuser("average", [f"g{i:02d}.z" for i in range(n)], sample_rate=FS, units="rad/s", fdi=True)
    f.process(SampleBlock.from_values("syn", f.avg.channels, np.arange(1, rows + 1) * 50_000, y))
    eps = f.fdi.scale_differences()
    # the standard error of ε: noise/swing over √n rows, ≈ 0.0015 here
    se = 0.02 * math.sqrt(1.1) / (0.1 / math.sqrt(2)) / math.sqrt(rows)
    print(f"ε learnt: g03 {eps[3]:.4f} (true 0.0100), others within ±{np.abs(np.delete(eps, 3)).max():.4f}")
    assert abs(eps[3] - 0.01) < 4 * se
    assert np.all(np.abs(np.delete(eps, 3)) < 4 * se)


def test_consensus_is_the_median_of_the_other_valid_channels():
    """docs/fdi.md §2 against numpy's median of the other valid channels of the axis: odd and
    even counts, ties (quantised values), invalid samples, rows with fewer than 3 valid."""
    from fusion.fdi import consensus_residuals

    rng = np.random.default_rng(12)
    groups = [np.arange(0, 9), np.arange(9, 17)]  # 9 and 8 channels: both parities when one leaves
    y = rng.standard_normal((400, 17))
    y[200:] = np.round(y[200:] * 2) / 2  # many ties
    valid = rng.random((400, 17)) > 0.15
    valid[:20, 2:9] = False  # rows with only 2 valid channels on the first axis
    r, cons = consensus_residuals(y, valid, groups)
    for g in groups:
        for k in range(y.shape[0]):
            ok = [c for c in g if valid[k, c]]
            for c in g:
                others = [y[k, j] for j in ok if j != c]
                if len(ok) < 3 or not valid[k, c]:
                    assert np.isnan(cons[k, c]) and np.isnan(r[k, c])
                else:
                    assert cons[k, c] == np.median(others), (k, c)
                    assert r[k, c] == y[k, c] - cons[k, c]


def test_siegmund_run_length_is_that_of_a_simulated_cusum():
    """The formula behind h, against a direct simulation of the CUSUM on N(0, 1) samples."""
    from fusion.fdi import cusum_threshold

    nu = 0.25
    h = cusum_threshold(nu, 200.0)
    assert cusum_arl(-nu, h) == pytest.approx(200.0, rel=1e-6)
    rng = np.random.default_rng(5)
    x = rng.standard_normal(2_000_000)
    g, alarms = 0.0, 0
    # plain loop over a small array: the reference, not the product's code
    for v in x[:400_000]:
        g = max(0.0, g + v - nu)
        if g > h:
            alarms += 1
            g = 0.0
    lo, hi = poisson_ci(alarms, 0.99)
    assert lo <= 400_000 / 200.0 <= hi


def test_same_mask_and_estimates_whatever_the_block_sizes():
    sc = load_scenario("mixed-faults")
    ref = stream(sc, 1.2, seed=2, method="ekf", block=24_000)
    other = stream(sc, 1.2, seed=2, method="ekf", block=777)
    assert np.array_equal(ref[4], other[4])
    assert np.array_equal(ref[5].value, other[5].value) and np.array_equal(ref[5].var, other[5].var)
    assert np.any(ref[4] & EXCLUDED)


def test_every_method_leaves_the_excluded_channel_out():
    emu = EmulatedArray(load_scenario("stuck"), gyros=8, seed=4)
    b, truth = emu.read(16_000)
    for method in ("average", "ivw", "ratekf", "ekf"):
        on = fuse(b, method, fdi=True)
        off = fuse(b, method)
        late = slice(12_000, None)  # 0.1 s after the stuck onset at 0.5 s
        e_on = np.mean((on.estimates.value[late, 0] - truth.omega[late, 2]) ** 2)
        e_off = np.mean((off.estimates.value[late, 0] - truth.omega[late, 2]) ** 2)
        assert e_on < 0.75 * e_off, method  # the stuck error is 1/8 of a 0.1 rad/s swing
        assert on.mask.shape == (b.n, 8) and off.mask is None
        assert [d.channel for d in on.decisions] == ["g05.z"]


def test_bad_settings_are_one_clear_line():
    with pytest.raises(BadInput, match=r"fdi: unknown key 'spike'"):
        FDISettings.from_dict({"spike": 3})
    with pytest.raises(BadInput, match=r"fdi.p_step: a false-alarm probability must be < 0.5"):
        FDISettings.from_dict({"p_step": 0.7})
    with pytest.raises(BadInput, match=r"fdi.readmit: expected a positive number"):
        FDISettings.from_dict({"readmit": "1s"})


# 500 Hz: 8 chips at 1 kHz would need 123 % of the 400 kHz bus (drivers/budget.py)
EMULATION = """
seed = 3
clock = "virtual"
stimulus.z = { type = "sine", amplitude = 0.5, frequency = 1.0 }
errors.arw = 8.7266e-05
errors.bias_spread = 8.7266e-04
errors.scale_spread = 0.005
"""
NACK = """
[[faults]]
device = "g03"
kind = "nack"
start = 5.0
duration = 2.0
"""


def test_i2c_nack_burst_excluded_then_readmitted_online_equals_replay(tmp_path, capsys):
    cfg = tmp_path / "bench.toml"
    cfg.write_text(mux_bench("board", 8, odr_hz=500, range_dps=250, emulation=EMULATION, extra=NACK))
    rec, rep = tmp_path / "rec.mcap", tmp_path / "rep.mcap"
    code, out, err = run_cli(["record", cfg, "--duration", "10s", "-o", rec, "--fuse", "average"], capsys)
    assert code in (0, None), err
    with LogReader(rec) as r:
        events = [e for e in r.events() if e.kind == EVENT_KIND]
        block = concat(list(r.blocks("board")))
        mask_est = concat_estimates(list(r.estimates("board", MASK_METHOD)))
        est = concat_estimates(list(r.estimates("board", "average")))
    # every sample of the other chips is there; g03's are flagged, not dropped
    assert block.n == 5_000
    others = [i for i, c in enumerate(block.channels) if not c.startswith("g03.")]
    assert not np.any(block.status[:, others] & 2)
    g03 = [i for i, c in enumerate(block.channels) if c.startswith("g03.")]
    texts = [e.text for e in events]
    assert texts == [f"exclude {block.channels[j]} (dead)" for j in g03] + \
                    [f"readmit {block.channels[j]}" for j in g03]
    excl = next(e.t_ns for e in events if e.text.startswith("exclude")) / 1e9
    back = next(e.t_ns for e in events if e.text.startswith("readmit")) / 1e9
    missing = np.flatnonzero(np.any(block.status[:, g03] & 2, axis=1))
    first, last = block.t_ns[missing[0]] / 1e9, block.t_ns[missing[-1]] / 1e9
    print(f"g03 missing {first:.3f}–{last:.3f} s; excluded at {excl:.3f} s, re-admitted at {back:.3f} s")
    assert 4.9 <= first and last <= 9.0 and last - first >= 1.9  # the 2 s NACK burst (and the driver's recovery)
    assert first <= excl <= first + 0.012  # dead_time: 5 samples at 500 Hz
    assert last + 1.0 - 1e-9 <= back <= last + 1.004  # the 1 s healthy window after the last missing sample
    assert mask_est.axes == block.channels
    # replay: the same mask and estimates, bit for bit, and the decisions once
    code, out, err = run_cli(["fuse", rec, "--method", "average", "-o", rep], capsys)
    assert code in (0, None), err
    with LogReader(rep) as r:
        assert [e.text for e in r.events() if e.kind == EVENT_KIND] == texts
        m2 = concat_estimates(list(r.estimates("board", MASK_METHOD)))
        e2 = concat_estimates(list(r.estimates("board", "average")))
    assert np.array_equal(m2.value, mask_est.value) and np.array_equal(m2.t_ns, mask_est.t_ns)
    assert np.array_equal(e2.value, est.value) and np.array_equal(e2.var, est.var)
    code, out, err = run_cli(["fuse", rec, "--method", "average", "-o", tmp_path / "off.mcap", "--fdi", "off"],
                             capsys)
    with LogReader(tmp_path / "off.mcap") as r:
        assert not list(r.estimates("board", MASK_METHOD))
        assert not [e for e in r.events() if e.kind == EVENT_KIND]


def test_fuse_reports_each_channels_exclusions_and_the_delay_against_the_injected_fault(tmp_path, capsys):
    """`hil fuse` shows per channel the excluded intervals with reasons and, for the faults of
    the log's scenario, the detection delay: the same numbers as the mask in the output log."""
    import json

    run, out = tmp_path / "stuck.mcap", tmp_path / "fused.mcap"
    code, _, err = run_cli(["simulate", "--scenario", "stuck", "--duration", "0.8s", "--channels", "8",
                            "--seed", "3", "-o", run], capsys)
    assert code in (0, None), err
    code, text, err = run_cli(["fuse", run, "--method", "average", "-o", out, "--json"], capsys)
    assert code in (0, None), err
    fdi = json.loads(text)["arrays"]["stuck"]["fdi"]
    with LogReader(out) as r:
        m = concat_estimates(list(r.estimates("stuck", MASK_METHOD)))
    ex = (m.value.astype(np.uint8) & EXCLUDED) != 0
    j = m.axes.index("g05.z")
    first = int(np.argmax(ex[:, j]))
    assert set(fdi["excluded"]) == {"g05.z"} and ex[:, j].any() and not np.delete(ex, j, axis=1).any()
    (iv,) = fdi["excluded"]["g05.z"]["intervals"]
    assert iv["start_s"] == m.t_ns[first] / 1e9 and iv["end_s"] is None and "stuck" in iv["reasons"]
    assert fdi["excluded"]["g05.z"]["excluded_rows"] == int(ex[:, j].sum()) == m.n - first
    (d,) = fdi["faults"]
    assert (d["channel"], d["kind"], d["onset_s"], d["detected"]) == ("g05.z", "stuck", 0.5, True)
    assert d["delay_s"] == pytest.approx(max(0.0, m.t_ns[first] / 1e9 - 0.5), abs=1e-12)
    assert 0.0 <= d["delay_s"] <= 0.05
    code, text, err = run_cli(["fuse", run, "--method", "average", "-o", tmp_path / "f2.mcap"], capsys)
    assert f"stuck: FDI excluded g05.z: {iv['start_s']:.4f}–end s (" in text
    assert f"stuck: FDI fault stuck on g05.z at 0.5 s: detected after {d['delay_s'] * 1e3:.2f} ms" in text
    # hil report on the fused log: the same intervals and delays in report.json, and the mask plot
    code, text, err = run_cli(["report", out, "-o", tmp_path / "rep", "--json"], capsys)
    assert code in (0, None), err
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["fdi"] == fdi
    import jsonschema

    jsonschema.validate(rep, json.loads((ROOT / "docs" / "report-schema.json").read_text()))
    from matplotlib.image import imread

    px = np.round(imread(tmp_path / "rep" / "fdi_mask.png")[:, :, :3] * 255).astype(int)
    red = np.all(px == (0xd6, 0x28, 0x28), axis=2)  # the excluded colour: one channel's row, late in time
    rows, cols = np.nonzero(red)
    assert red.sum() > 100 and np.ptp(rows) < px.shape[0] / 8 and cols.min() > 0.5 * px.shape[1]


def test_sweep_of_a_fault_scenario_shows_the_mse_with_fdi_on_and_off_beside_the_healthy_array(tmp_path, capsys):
    """`hil sweep --scenario stuck`: per N the average's MSE without FDI, with it, and that of the
    N − 1 channels no fault touches; each task's columns are those of independent fusions."""
    import json

    from fusion.sweep import task_seed

    out = tmp_path / "sw"
    code, text, err = run_cli(["sweep", "--scenario", "stuck", "--n", "8", "--runs", "3", "--duration", "1.5s",
                               "--methods", "average", "--workers", "1", "-o", out, "--json"], capsys)
    assert code in (0, None), err
    (row,) = json.loads(text)["rows"]
    print(f"stuck, N = 8: MSE off {row['mse']:.3e}, FDI on {row['mse_fdi']:.3e}, "
          f"healthy N−1 {row['mse_healthy']:.3e} (rad/s)²")
    assert row["mse_lo"] > row["mse_fdi_hi"]  # the stuck channel drags the plain average down
    assert row["mse_fdi_hi"] >= row["mse_healthy_lo"] and row["mse_fdi_lo"] <= 1.2 * row["mse_healthy_hi"]
    # one task by hand: the healthy column is the fault-free scenario with 7 gyros, same seed
    sc = load_scenario("stuck")
    emu = EmulatedArray(sc.with_changes(faults=()), gyros=7, seed=task_seed(0, 8, 1))
    b, truth = emu.read(30_000)
    est = fuse(b, "average", scale_factor=emu.nominal_S).estimates.value[:, 0]
    keep = truth.t_ns >= sc.settle * 1e9
    task = json.loads((out / "tasks" / "n0008-r0001.json").read_text())
    assert task["mse_healthy"]["average"] == float(np.mean((est[keep] - truth.omega[keep, 2]) ** 2))
    header = (out / "sweep.csv").read_text().splitlines()[0].split(",")
    assert {"mse_fdi", "mse_healthy"} <= set(header)
