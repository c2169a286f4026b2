"""hil report and hil demo (issue 7): coefficients from emulated logs, 1/√k, spec, schema, bad input."""

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from hil.scenario import Scenario
from hil.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "docs" / "report-schema.json").read_text())
D2R = math.pi / 180


def hil(*args, cwd=None, timeout=600):
    return subprocess.run([sys.executable, "-c", "import cli; cli.main()", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=timeout)


# Configured coefficients of the long emulated log (SI).
ARW = 0.15 * D2R / 60  # 0.15 °/√h
BI = 8.0 * D2R / 3600  # 8 °/h
RRW = 60.0 * D2R / 3600 / 60  # 60 °/h/√h


@pytest.fixture(scope="module")
def long_log(tmp_path_factory):
    """4 h of 8 static emulated gyros at 10 Hz, rate output with ARW, B and RRW.

    Ω = 0 keeps the truth model's output exactly zero, so a coarse internal step
    (10 kHz, still stable for RK4 on the 2.9 kHz modes) is enough here.
    """
    d = tmp_path_factory.mktemp("long")
    sc = Scenario.from_dict({
        "array": {"name": "bench", "gyros": 8, "sample_rate": 10.0, "output": "rate", "internal_rate": 10_000.0},
        "errors": {"arw": ARW, "bias_instability": BI, "rrw": RRW, "bi_tau": [0.5, 300.0]},
    }, "long-static")
    simulate(sc, 4 * 3600.0, d / "run.mcap", seed=4)
    r = hil("report", str(d / "run.mcap"), "-o", str(d / "report"), "--accel-noise-density", "0.006",
            "--accel-random-walk", "0.0002")      # Kalibr's imu.yaml needs them (docs/ros2.md)
    assert r.returncode == 0, r.stderr
    return d, json.loads((d / "report" / "report.json").read_text())


def test_report_json_follows_its_schema(long_log):
    _, rep = long_log
    jsonschema.validate(rep, SCHEMA)
    assert rep["version"] == 1 and rep["reference"] == "truth"


def test_coefficients_recovered_from_emulated_channels(long_log):
    _, rep = long_log
    chans = [s for s in rep["series"] if s["kind"] == "channel"]
    assert len(chans) == 8
    n = np.median([s["coefficients"]["fit"]["si"]["N"] for s in chans])
    b = np.median([s["coefficients"]["fit"]["si"]["B"] or 0.0 for s in chans])
    k = np.median([s["coefficients"]["fit"]["si"]["K"] or 0.0 for s in chans])
    assert abs(n / ARW - 1) < 0.10, n / ARW
    assert abs(b / BI - 1) < 0.25, b / BI
    assert abs(k / RRW - 1) < 0.30, k / RRW


def test_outputs_are_written(long_log):
    d, rep = long_log
    out = d / "report"
    for name in ("report.html", "allan.png", "improvement.png", "timeseries.png", "coefficients.csv",
                 "allan.csv", "improvement.csv", "imu.yaml"):
        assert (out / name).stat().st_size > 100, name
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "<img" in html
    yaml = (out / "imu.yaml").read_text()
    avg = next(s for s in rep["series"] if s["kind"] == "average")
    si = avg["coefficients"][rep["coefficient_method"]]["si"]
    assert f"gyroscope_noise_density: {si['N']:.6e}" in yaml
    assert f"gyroscope_random_walk: {si['K']:.6e}" in yaml and "K, identified" in yaml


@pytest.fixture(scope="module")
def static16(tmp_path_factory):
    d = tmp_path_factory.mktemp("s16")
    sc = Scenario.from_dict({
        "array": {"name": "board", "gyros": 16, "sample_rate": 200.0, "output": "rate"},
        "errors": {"arw": 0.3 * D2R / 60, "bias_instability": 2 * D2R / 3600},
    }, "static16")
    simulate(sc, 600.0, d / "run.mcap", seed=8)
    return d


def test_arw_of_k_subset_average_follows_one_over_sqrt_k(static16):
    r = hil("report", str(static16 / "run.mcap"), "-o", str(static16 / "rep"), "--draws", "4")
    assert r.returncode == 0, r.stderr
    rep = json.loads((static16 / "rep" / "report.json").read_text())
    table = rep["improvement"]["z"]["table"]
    assert [row["k"] for row in table] == list(range(1, 17))
    a1 = table[0]["arw_deg_per_sqrt_h"]
    for row in table:
        expected = a1 / math.sqrt(row["k"])
        assert abs(row["arw_deg_per_sqrt_h"] / expected - 1) < 0.10, row


def test_spec_pass_fail_and_bad_spec(static16, tmp_path):
    run = str(static16 / "run.mcap")
    good = tmp_path / "good.toml"
    good.write_text('[limits.channels]\nN_deg_per_sqrt_h = 0.4\n[limits.average]\nN_deg_per_sqrt_h = 0.1\n'
                    '[improvement]\nmin_arw_ratio = 3.5\n')
    r = hil("report", run, "-o", str(tmp_path / "a"), "--spec", str(good))
    assert r.returncode == 0, r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('[limits.channels]\nN_deg_per_sqrt_h = 0.25\n[limits."g03.z"]\nQ_urad = { min = 1e6 }\n')
    r = hil("report", run, "-o", str(tmp_path / "b"), "--spec", str(bad))
    assert r.returncode == 1, r.stderr
    fails = [line for line in r.stderr.splitlines() if line.startswith("FAIL")]
    assert len(fails) == 17 and any("g03.z: Q_urad" in line for line in fails)
    rep = json.loads((tmp_path / "b" / "report.json").read_text())
    assert rep["spec"]["passed"] is False and len(rep["spec"]["failures"]) == len(fails)
    missing = tmp_path / "missing.toml"
    missing.write_text('[limits."g99.z"]\nN_deg_per_sqrt_h = 1.0\n')
    r = hil("report", run, "-o", str(tmp_path / "c"), "--spec", str(missing))
    assert r.returncode == 2 and "g99.z" in r.stderr and "Traceback" not in r.stderr
    typo = tmp_path / "typo.toml"
    typo.write_text('[limits.channels]\nARW = 1.0\n')
    r = hil("report", run, "-o", str(tmp_path / "d"), "--spec", str(typo))
    assert r.returncode == 2 and "limits.channels.ARW" in r.stderr


def _write(tmp_path, values, rate=100.0):
    from hil.log import LogWriter

    values = np.asarray(values, float)
    t = (np.arange(values.shape[0]) + 1) * int(1e9 / rate)
    with LogWriter(tmp_path / "x.mcap") as w:
        w.write_samples("a", [f"g{i:02d}.z" for i in range(values.shape[1])], t, values)
    return str(tmp_path / "x.mcap")


@pytest.mark.parametrize("values, needle", [
    (np.zeros((3, 2)), "too few"),
    (np.ones((500, 2)), "constant data"),
    (np.where(np.arange(1000)[:, None] == 700, np.nan, np.random.default_rng(1).normal(size=(1000, 2))),
     "row 700"),
])
def test_bad_logs_exit_2(tmp_path, values, needle):
    r = hil("report", _write(tmp_path, values), "-o", str(tmp_path / "r"))
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_short_record_gives_fewer_taus(tmp_path):
    y = np.random.default_rng(2).normal(size=(64, 2))
    r = hil("report", _write(tmp_path, y), "-o", str(tmp_path / "r"), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert 1 <= len(rep["series"][0]["tau"]) <= 5


def test_demo_runs_end_to_end_within_a_minute(demo_run, tmp_path):
    demo, r, elapsed = demo_run
    assert r.returncode == 0, r.stderr
    assert elapsed <= 60.0, elapsed
    lines = r.stdout.splitlines()
    assert any(line.startswith("report: ") for line in lines)
    for head in ("best single channel ARW", "array average ARW", "fused ARW", "improvement of the average",
                 "improvement of the fused output", "why the fused ARW is the average's",
                 "dynamic gain of the EKF (seed scenario, N = 16)"):
        assert any(line.startswith(head) for line in lines), head
    # The seed part: a three-row table (N, average, EKF, floor, gain) and the dynamic gain.
    i = next(k for k, line in enumerate(lines) if line.startswith("seed scenario, MSE"))
    table = {int(c[0]): [float(v) for v in c[1:4]] + [float(c[4].lstrip("×"))]
             for c in (line.split() for line in lines[i + 2:i + 5])}
    assert sorted(table) == [1, 4, 16]
    S = 0.9745  # scale factor of the seed model (README, hil model)
    for n, (avg_mse, ekf_mse, floor, gain) in table.items():
        # The average's MSE: the floor plus the white noise (σ/S)²/N (DESIGN.md §3), within 15 %.
        assert avg_mse == pytest.approx(floor + (0.02 / S) ** 2 / n, rel=0.15), n
        assert gain == pytest.approx(avg_mse / ekf_mse, rel=0.02)
        assert 2e-5 < floor < 3.5e-5  # ≈ 2.7e-5 (DESIGN.md §3)
    assert table[16][3] >= 10.0
    dyn = next(line for line in lines if line.startswith("dynamic gain"))
    assert float(dyn.split("×")[1].split()[0]) == pytest.approx(table[16][3], rel=0.01)
    page = (demo / "report" / "report.html").read_text()
    for png in ("seed-estimate.png", "seed-mse-vs-n.png"):
        assert f'src="{png}"' in page
        assert (demo / "report" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads((demo / "report" / "report.json").read_text())
    jsonschema.validate(rep, SCHEMA)
    avg = next(s for s in rep["series"] if s["kind"] == "average")
    chans = [s for s in rep["series"] if s["kind"] == "channel"]
    # The README's example spec passes on the demo's log.
    r = hil("report", str(demo / "demo.mcap"), "-o", str(tmp_path / "spec-report"),
            "--spec", str(ROOT / "examples" / "spec-board.toml"))
    assert r.returncode == 0, r.stderr
    # 16 independent channels: the average's ARW is ~1/4 of a channel's.
    ratio = np.mean([s["coefficients"]["fit"]["N_deg_per_sqrt_h"] for s in chans]) / \
        avg["coefficients"]["fit"]["N_deg_per_sqrt_h"]
    assert 3.6 < ratio < 4.4


def test_spec_checks_every_axis_of_a_multi_axis_array():
    from fusion.report import check_spec

    def series(name, kind, axis, n):
        return {"name": name, "kind": kind, "axis": axis, "coefficients": {"slope": {"N_deg_per_sqrt_h": n}}}

    rep = {"array": "board", "improvement": {}, "series": [
        series("g00.x", "channel", "x", 0.3), series("g00.y", "channel", "y", 0.3),
        series("average", "average", "x", 5.0), series("average", "average", "y", 0.1)]}
    fails = check_spec(rep, {"limits": {"average": {"N_deg_per_sqrt_h": 1.0}}}, "spec.toml")
    assert [(f["series"], f["value"]) for f in fails] == [("average.x", 5.0)]


def test_every_csv_cell_and_json_value_is_a_plain_number(long_log):
    """coefficients.csv, allan.csv, improvement.csv: every cell past the name columns
    parses as a float or is empty; report.json numeric fields are numbers or null."""
    import csv

    d, rep = long_log
    text_cols = {"series", "axis", "kind", "method"}
    for name in ("coefficients.csv", "allan.csv", "improvement.csv"):
        rows = list(csv.DictReader((d / "report" / name).open()))
        assert rows, name
        for row in rows:
            for col, cell in row.items():
                if col in text_cols:
                    continue
                assert cell == "" or math.isfinite(float(cell)), (name, col, cell)
                assert "np." not in cell and "(" not in cell, (name, col, cell)
    raw = json.loads((d / "report" / "report.json").read_text())

    def walk(obj, path):
        if isinstance(obj, dict):
            for k, v in obj.items():
                if k not in ("notes", "name", "kind", "axis", "array", "log", "reference", "analysed",
                             "coefficient_method", "files", "measure", "axes", "spec"):
                    walk(v, f"{path}.{k}")
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                walk(v, f"{path}[{i}]")
        else:
            assert obj is None or (isinstance(obj, (int, float)) and not isinstance(obj, bool)
                                   and math.isfinite(obj)), (path, obj)

    walk(raw, "report")
    avg = next(s for s in raw["series"] if s["kind"] == "average")
    c = avg["coefficients"]["slope"]
    assert c["si"]["N"] > 0 and c["interval_si"]["N"][0] <= c["si"]["N"] <= c["interval_si"]["N"][1]
    assert set(c["notes"]) | set(c["tau_range_s"]) == set("QNBKR")
