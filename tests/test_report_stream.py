"""The streaming report (issue 18) against whole-array references; the spilled long-τ
path of StreamingAllan against allantools; the fleet report; fuse --plot from one EKF run."""

import csv
import json
import math
from pathlib import Path

import allantools
import numpy as np
import pytest

import fusion.report as report_mod
from fusion import allan
from fusion.noise import fit_coefficients, slope_coefficients, to_deg_per_sqrt_hour
from fusion.report import subset_plan
from fusion.report_run import run_fleet, run_report
from hil.scenario import Scenario
from hil.simulate import simulate
from replay.reader import LogReader, read_blocks, read_truth

D2R = math.pi / 180
RATE = 10.0


def _scenario(gyros=6):
    return Scenario.from_dict({
        "array": {"name": "bench", "gyros": gyros, "sample_rate": RATE, "output": "rate",
                  "internal_rate": 10_000.0},
        "errors": {"arw": 0.3 * D2R / 60, "bias_instability": 5.0 * D2R / 3600, "rrw": 20.0 * D2R / 3600 / 60,
                   "bi_tau": [0.5, 100.0]},
    }, "stream-static")


@pytest.fixture(scope="module")
def static_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    simulate(_scenario(), 1800.0, d / "run.mcap", seed=7)
    return d / "run.mcap"


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def test_spilled_long_tau_equal_allantools_and_batch():
    rng = np.random.default_rng(3)
    y = 0.02 + rng.normal(0, 1e-3, 50_000) + np.cumsum(rng.normal(0, 2e-6, 50_000))
    acc = allan.StreamingAllan(100.0, max_m=1 << 13, ring_m=64, samples=y.size)
    for a in range(0, y.size, 7_001):
        acc.update(y[a:a + 7_001])
    res = acc.result()
    acc.close()
    assert res.m[-1] == 1 << 13 and (res.m > 64).sum() == 7   # seven τ from the spill
    ref = allan.oadev(y, 100.0, m=res.m)
    assert _rel(res.dev, ref.dev) < 1e-9
    assert np.array_equal(res.alpha, ref.alpha) and _rel(res.edf, ref.edf) < 1e-12
    _, ad, _, _ = allantools.oadev(y, rate=100.0, data_type="freq", taus=res.m / 100.0)
    assert _rel(res.dev, ad) < 1e-9


def _reference(path, draws=3, array="bench", rate=RATE, fused=None):
    """The report's numbers from whole arrays with the batch functions; ``fused``: the
    method whose estimates (minus the truth, where the filter gave one) are a series."""
    blk = read_blocks(path, array)
    tr = read_truth(path)
    truth = np.interp(blk.t_ns, tr.t_ns, tr.values[:, list(tr.axes).index("z")])
    err = blk.values - truth[:, None]
    series = {}
    for c, name in enumerate(blk.channels):
        series[name] = err[:, c]
    series["average"] = err.mean(axis=1)
    if fused:
        with LogReader(path) as r:
            est = list(r.estimates(array, fused))
        t = np.concatenate([b.t_ns for b in est])
        v = np.concatenate([b.value[:, 0] for b in est])
        ok = np.isfinite(v)
        series[fused] = v[ok] - np.interp(t[ok], tr.t_ns, tr.values[:, list(tr.axes).index("z")])
    out = {}
    max_m = 1 << int(math.floor(math.log2(err.shape[0] // 4)))  # the report's τ range: up to a quarter
    for name, e in series.items():
        res = allan.oadev(e, rate, m=allan.grid_m("octave", max_m))
        out[name] = (res, fit_coefficients(res), slope_coefficients(res), float(np.mean(e * e)))
    imp = {}
    for k, idx in subset_plan(err.shape[1], draws, 0):
        e = err[:, idx].mean(axis=1)
        sub_m = min(1 << int(math.floor(math.log2(e.size // 4))), 1 << int(math.floor(math.log2(100 * rate))))
        res = allan.oadev(e, rate, m=allan.grid_m("octave", sub_m))
        imp.setdefault(k, []).append((float(np.mean(e * e)),
                                      to_deg_per_sqrt_hour(fit_coefficients(res, terms="QNBK").N)))
    return out, imp


def _assert_report_equals_reference(rep, ref, imp):
    got = {s["name"]: s for s in rep["series"]}
    assert set(got) == set(ref)
    for name, (res, fit, slope, mse) in ref.items():
        s = got[name]
        assert _rel(s["tau"], res.taus) == 0
        assert _rel(s["sigma"], res.dev) < 1e-9
        assert _rel(s["edf"], res.edf) < 1e-9
        assert _rel(s["mse"], mse) < 1e-9
        for m, c in (("fit", fit), ("slope", slope)):
            for k in "QNBKR":
                v, r = s["coefficients"][m]["si"][k], getattr(c, k)
                if r is None or not math.isfinite(r):
                    assert v is None, (name, m, k)
                else:
                    assert v is not None and abs(v - r) <= 1e-9 * abs(r) + 1e-300, (name, m, k, v, r)
    table = {r["k"]: r for r in rep["improvement"]["z"]["table"]}
    assert sorted(table) == sorted(imp)
    for k, rows in imp.items():
        assert table[k]["draws"] == len(rows)
        assert _rel(table[k]["mse"], np.mean([r[0] for r in rows])) < 1e-9
        assert _rel(table[k]["arw_deg_per_sqrt_h"], np.mean([r[1] for r in rows])) < 1e-9


@pytest.mark.parametrize("ring_m", [report_mod.RING_M, 8])
def test_streaming_report_equals_whole_array_reference(static_log, tmp_path, monkeypatch, ring_m):
    monkeypatch.setattr(report_mod, "RING_M", ring_m)   # 8: most τ come through the spill file
    rep, _files, _ = run_report(str(static_log), tmp_path / "rep", progress=False)
    assert rep["settle_s"] == 0 and rep["rows_without_reference"] == 0
    ref, imp = _reference(static_log)
    _assert_report_equals_reference(rep, ref, imp)
    got = {s["name"]: s for s in rep["series"]}
    # the channels' curves against allantools too
    blk = read_blocks(static_log, "bench")
    s = got[blk.channels[0]]
    _, ad, _, _ = allantools.oadev(blk.values[:, 0] - 0.0, rate=RATE, data_type="freq", taus=np.array(s["tau"]))
    assert _rel(s["sigma"], ad) < 1e-9


def test_streaming_report_equals_the_batch_numbers_on_the_demo_log(demo_run, tmp_path):
    """The demo's own log (16 channels, truth, online ratekf estimates): every series,
    coefficient and improvement row of the streamed report equals the batch oadev path."""
    out, r, _ = demo_run
    assert r.returncode == 0, r.stderr
    log = out / "demo.mcap"
    before = log.read_bytes()
    rep, _files, _ = run_report(str(log), tmp_path / "rep", progress=False)
    assert rep["rate_hz"] == 100.0 and rep["samples"] == 30_000
    assert [s["name"] for s in rep["series"] if s["kind"] == "fused"] == ["ratekf"]
    ref, imp = _reference(log, array=rep["array"], rate=rep["rate_hz"], fused="ratekf")
    _assert_report_equals_reference(rep, ref, imp)
    assert log.read_bytes() == before


def test_report_on_two_processes_gives_the_same_bits_as_one(static_log, tmp_path):
    reps = [run_report(str(static_log), tmp_path / f"w{w}", progress=False, workers=w)[0] for w in (1, 2)]
    docs = [json.loads((tmp_path / f"w{w}" / "report.json").read_text()) for w in (1, 2)]
    for d in docs:
        d.pop("files")
    assert docs[0] == docs[1]
    for a, b in zip(reps[0]["series"], reps[1]["series"]):
        assert a["sigma"] == b["sigma"] and a["mse"] == b["mse"]
        assert all(np.array_equal(x, y) for x, y in zip(a["_plot"], b["_plot"]))
    assert reps[0]["improvement"] == reps[1]["improvement"]


def test_log_outline_gives_what_log_info_gives(demo_run, static_log, tmp_path):
    """The report's first look at a log (headers only) equals hil info's full pass."""
    from replay.info import log_info, log_outline

    fused_log = tmp_path / "fused.mcap"
    from fusion.fuse_run import fuse_log

    fuse_log(str(static_log), str(fused_log), "average")
    for log in (demo_run[0] / "demo.mcap", static_log, fused_log):
        a, b = log_info(str(log)), log_outline(str(log))
        keys = ("name", "topic", "units", "rows", "rate_hz")
        assert [{k: x[k] for k in keys} for x in a["arrays"]] == [{k: x[k] for k in keys} for x in b["arrays"]]
        assert [[c["name"] for c in x["channels"]] for x in a["arrays"]] == \
            [[c["name"] for c in x["channels"]] for x in b["arrays"]]
        assert (a["truth"] is None) == (b["truth"] is None)
        keys = ("topic", "array", "method", "axes")
        assert [{k: f[k] for k in keys} for f in a["fused"]] == [{k: f[k] for k in keys} for f in b["fused"]]
    assert log_outline(str(fused_log))["fused"][0]["method"] == "average"
    assert log_outline(str(static_log))["arrays"][0]["rows"] == 18_000


def test_fleet_report_writes_one_report_per_log_and_a_table(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    for i in range(3):
        simulate(_scenario(gyros=3), 60.0, logs / f"bench{i}.mcap", seed=i)
    (logs / "notes.txt").write_text("not a log")
    fleet, files, failures = run_fleet(logs, tmp_path / "out", progress=False)
    assert failures == [] and fleet["logs"] == 3
    for i in range(3):
        rep = json.loads((tmp_path / "out" / f"bench{i}" / "report.json").read_text())
        assert rep["samples"] == 600
    with open(files["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert [r["log"] for r in rows] == ["bench0.mcap", "bench1.mcap", "bench2.mcap"]
    for i, r in enumerate(rows):
        rep = json.loads((tmp_path / "out" / f"bench{i}" / "report.json").read_text())
        avg = next(s for s in rep["series"] if s["kind"] == "average")
        assert float(r["average_arw_deg_per_sqrt_h"]) == avg["coefficients"]["slope"]["N_deg_per_sqrt_h"]
        arws = [s["coefficients"]["slope"]["N_deg_per_sqrt_h"] for s in rep["series"] if s["kind"] == "channel"]
        assert float(r["best_arw_deg_per_sqrt_h"]) == min(arws)
    assert all(r["spec"] == "" for r in rows)   # no --spec: no verdict
    assert "bench2.mcap" in Path(files["html"]).read_text()
    # one table row per log, and a seed log with the same array name is a different row
    assert json.loads(Path(files["json"]).read_text())["rows"][1]["report"].endswith("bench1")


def test_fuse_plot_uses_the_states_of_the_one_ekf_run(tmp_path, monkeypatch):
    import fusion.ekf
    from fusion.fuse_run import fuse_log
    from hil.scenario import load_scenario

    sc = load_scenario("seed")
    simulate(sc, 0.1, tmp_path / "seed.mcap", gyros=2, seed=1, states=True)

    def second_run(*a, **k):
        raise AssertionError("the EKF ran a second time for the plot")

    monkeypatch.setattr(fusion.ekf, "run_ekf", second_run)
    summary = fuse_log(str(tmp_path / "seed.mcap"), str(tmp_path / "out.mcap"), "ekf", plot_dir=str(tmp_path / "p"))
    assert sorted(Path(p).name for p in summary["plots"]) == ["seed-ekf-states.png", "seed-ekf.png"]
    assert (tmp_path / "p" / "seed-ekf-states.png").stat().st_size > 10_000


def test_truth_rows_at_the_sample_times_from_blocks_of_any_split():
    """The report's truth rows (replay.align.follow): one long sample block over many
    short truth blocks, or the reverse, give np.interp of the whole truth at the
    sample times, NaN outside it, and exact rows at equal times without interpolation."""
    from replay.align import follow

    rng = np.random.default_rng(3)
    tt = np.cumsum(rng.integers(5, 15, 3000)).astype(np.int64)
    tv = rng.normal(size=(tt.size, 3))
    ts = np.sort(rng.integers(tt[0] - 50, tt[-1] + 50, 5000)).astype(np.int64)
    want = np.column_stack([np.interp(ts, tt, tv[:, k]) for k in range(3)])
    want[(ts < tt[0]) | (ts > tt[-1])] = np.nan
    for truth_cut, sample_cut in ((7, 5000), (1500, 3), (1, 1), (3000, 5000)):
        blocks = [(tt[a:a + truth_cut], tv[a:a + truth_cut]) for a in range(0, tt.size, truth_cut)]
        f = follow(iter(blocks), 3, interpolate=True)
        got = np.concatenate([f.rows_at(ts[a:a + sample_cut]) for a in range(0, ts.size, sample_cut)])
        assert np.array_equal(got, want, equal_nan=True), (truth_cut, sample_cut)
    exact = follow(iter([(tt[a:a + 9], tv[a:a + 9]) for a in range(0, tt.size, 9)]), 3)
    got = np.concatenate([exact.rows_at(tt[a:a + 700]) for a in range(0, tt.size, 700)])
    assert np.array_equal(got, tv)
