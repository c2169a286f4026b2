"""The CLI of the foundation: help speed, `hil model`, `hil simulate`, bad input → exit 2."""

import csv
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HIL = [sys.executable, "-c", "import cli; cli.main()"]


def hil(*args, cwd=None, timeout=300):
    return subprocess.run([*HIL, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def test_help_is_fast_and_imports_nothing_heavy():
    code = ("import sys, time; t = time.perf_counter(); import cli\n"
            "try:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('numpy', 'numba', 'scipy', 'matplotlib', 'dask') if m in sys.modules]\n"
            "print(repr(heavy))")
    # CPU time of the child (user + system), not wall time: on a busy host the
    # wall time measures the other jobs; the work --help does is what is asserted.
    best = math.inf
    for _ in range(3):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        best = min(best, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))
    assert out.returncode == 0
    assert out.stdout.strip().splitlines()[-1] == "[]"
    assert best < 0.5, f"hil --help took {best:.2f} s of CPU"


def test_model_json_and_plots(tmp_path):
    r = hil("model", "--out", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["version"] == 1
    assert rep["transfer_function"]["num"] == [1e9]
    assert rep["transfer_function"]["den"] == pytest.approx([1.0, 1.57, 2.4649e6], rel=1e-12)
    assert 0.97 < rep["scale_factor"] < 0.98
    assert rep["pairs"]["c"]["natural_frequency_hz"] == pytest.approx(300.0)
    # Peak of |G(jω)| near ωn: (1/m)/(ωn²·2ζ√(1−ζ²)), the textbook resonance.
    assert rep["transfer_function"]["resonant_peak_gain"] == pytest.approx(1e9 / (1.57e3**2 * 1e-3), rel=1e-6)
    for name in ("bode", "step"):
        png = Path(rep["files"][name]).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_simulate_csv_columns_and_values(tmp_path):
    out = tmp_path / "run.csv"
    r = hil("simulate", "--scenario", "seed", "--duration", "50ms", "--channels", "3", "--seed", "4",
            "-o", str(out))
    assert r.returncode == 0, r.stderr
    lines = out.read_text().splitlines()
    assert lines[0].startswith("#")
    header = lines[1].split(",")
    assert header == ["t_ns", "truth_z", "g00.z", "g01.z", "g02.z", "g00.z/S", "g01.z/S", "g02.z/S"]
    data = np.array([[float(v) for v in row] for row in csv.reader(lines[2:])])
    assert data.shape == (1000, 8)
    t = data[:, 0] * 1e-9
    np.testing.assert_allclose(t, np.arange(1, 1001) / 20_000.0)
    np.testing.assert_allclose(data[:, 1], 0.1 * np.sin(2 * np.pi * 10 * t), atol=1e-15)
    S = float(lines[0].rsplit("S = ", 1)[1])
    np.testing.assert_array_equal(data[:, 5:], data[:, 2:5] / S)
    # The noise on z is the seed's σ = 0.02, on top of the model output.
    resid = data[:, 2:5] - S * data[:, [1]]
    assert 0.017 < resid[200:].std() < 0.023


@pytest.mark.parametrize("args, needle", [
    (["simulate", "--scenario", "nope", "--duration", "1s", "-o", "x.mcap"], "unknown scenario 'nope'"),
    (["simulate", "--scenario", "seed", "--duration", "-2s", "-o", "x.mcap"], "'-2s'"),
    (["simulate", "--scenario", "seed", "--duration", "ten", "-o", "x.mcap"], "'ten'"),
    (["simulate", "--scenario", "seed", "--duration", "1s", "--channels", "0", "-o", "x.mcap"], "--channels"),
    (["simulate", "--scenario", "seed", "--duration", "1s", "-o", "x.txt"], "x.txt"),
    (["simulate", "--scenario", "bad_param.toml", "--duration", "1s", "-o", "x.mcap"], "'a7'"),
    (["simulate", "--scenario", "nan_table.toml", "--duration", "1s", "-o", "x.mcap"], "line 3"),
    (["simulate", "--scenario", "backwards_table.toml", "--duration", "1s", "-o", "x.mcap"], "line 4"),
    (["simulate", "--scenario", "text_table.toml", "--duration", "1s", "-o", "x.mcap"], "line 2"),
    (["simulate", "--scenario", "bad_stimulus.toml", "--duration", "1s", "-o", "x.mcap"], "stimulus.z.type"),
    (["simulate"], "Missing option"),
])
def test_bad_input_exit_2_one_line(tmp_path, args, needle):
    (tmp_path / "bad_param.toml").write_text('[model]\na7 = 1.0\n')
    (tmp_path / "rate.csv").write_text("t,z\n0,0\nnan,1\n2,2\n")
    (tmp_path / "nan_table.toml").write_text('[stimulus]\nz = {type = "table", file = "rate.csv"}\n')
    (tmp_path / "back.csv").write_text("t,z\n0,0\n1,1\n0.5,2\n")
    (tmp_path / "backwards_table.toml").write_text('[stimulus]\nz = {type = "table", file = "back.csv"}\n')
    (tmp_path / "text.csv").write_text("t,z\n0,fast\n1,1\n")
    (tmp_path / "text_table.toml").write_text('[stimulus]\nz = {type = "table", file = "text.csv"}\n')
    (tmp_path / "bad_stimulus.toml").write_text('[stimulus]\nz = {type = "square"}\n')
    r = hil(*args, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    err = r.stderr.strip().splitlines()
    assert "Traceback" not in r.stderr
    assert any(needle in line for line in err), r.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_simulate_then_export_is_exact(tmp_path):
    """simulate → MCAP → export gives the same float64 bits and ns times as the
    simulation itself (its direct CSV output, written from the same arrays)."""
    args = ["--scenario", "seed", "--duration", "30ms", "--channels", "3", "--seed", "9"]
    assert hil("simulate", *args, "-o", str(tmp_path / "run.mcap")).returncode == 0
    assert hil("simulate", *args, "-o", str(tmp_path / "direct.csv")).returncode == 0
    r = hil("export", str(tmp_path / "run.mcap"), "-o", str(tmp_path / "exported.csv"))
    assert r.returncode == 0, r.stderr

    def table(path, skip_comments=True):
        lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
        return lines[0].split(","), [ln.split(",") for ln in lines[1:]]

    h_exp, rows_exp = table(tmp_path / "exported.csv")
    h_dir, rows_dir = table(tmp_path / "direct.csv")
    assert h_exp == ["t_ns", "g00.z", "g01.z", "g02.z"]
    cols = [h_dir.index(c) for c in h_exp]
    assert len(rows_exp) == len(rows_dir) == 600
    t_exp = np.array([int(r[0]) for r in rows_exp])
    assert np.array_equal(t_exp, np.array([int(r[0]) for r in rows_dir]))
    v_exp = np.array([[float(x) for x in r[1:]] for r in rows_exp])
    v_dir = np.array([[float(r[i]) for i in cols[1:]] for r in rows_dir])
    assert np.array_equal(v_exp.view(np.int64), v_dir.view(np.int64))
    # and the arrays an in-process emulator of the same scenario and seed produces
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario

    block, _ = EmulatedArray(load_scenario("seed"), gyros=3, seed=9).read(600)
    assert np.array_equal(v_exp.view(np.int64), block.values.view(np.int64))
    assert np.array_equal(t_exp, block.t_ns)
