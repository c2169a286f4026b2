"""MSE-vs-N sweeps (issue 8): the seed paper's curve, harder scenarios, executors, resume."""

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy import stats

from fusion.sweep import SweepSpec, run_sweep

FULL_N = (1, 2, 4, 8, 16, 32, 64)


def rows_of(result, method):
    return {r["n"]: r for r in result.to_json()["rows"] if r["method"] == method}


@pytest.fixture(scope="module")
def seed_sweep(tmp_path_factory):
    spec = SweepSpec("seed", FULL_N, 10, duration=1.0, methods=("average", "ekf", "ekf_x8", "ratekf"))
    return run_sweep(spec, tmp_path_factory.mktemp("seed"), workers=2)


def test_seed_average_noise_falls_as_one_over_n(seed_sweep):
    data = seed_sweep.to_json()
    assert 2.0e-5 < data["floor"] < 3.5e-5  # DESIGN.md §3: ≈2.7e-5 rad²/s²
    assert abs(data["slopes"]["average"] + 1.0) <= 0.1
    avg = rows_of(seed_sweep, "average")
    # Independently of the fit: the noise part at N is (σ/S)²/N within 5 %.
    from hil.model import scale_factor

    s2 = (0.02 / scale_factor()) ** 2
    for n, r in avg.items():
        assert abs(r["noise"] / (s2 / n) - 1) < 0.05, n


def test_seed_best_fused_is_ten_times_better_than_the_average(seed_sweep):
    avg = rows_of(seed_sweep, "average")
    for n in FULL_N:
        best = min(rows_of(seed_sweep, m)[n]["mse_hi"] for m in ("ekf", "ekf_x8", "ratekf"))
        # Upper end of the best method's CI against the lower end of the average's.
        assert best <= avg[n]["mse_lo"] / 10, n


def test_heterogeneous_inverse_variance_beats_plain_average(tmp_path):
    spec = SweepSpec("heterogeneous", (16,), 10, duration=1.0, methods=("average", "ivw"))
    res = run_sweep(spec, tmp_path, workers=2)
    assert rows_of(res, "ivw")[16]["mse"] <= 0.8 * rows_of(res, "average")[16]["mse"]


def test_correlated_average_flattens_at_the_theoretical_floor(tmp_path):
    runs = 10
    spec = SweepSpec("correlated", FULL_N, runs, duration=1.0, methods=("average",), correlation=0.1)
    res = run_sweep(spec, tmp_path, workers=2)
    data = res.to_json()
    theory = data["average_noise_theory"]
    avg = rows_of(res, "average")
    # Simultaneous 95 % intervals over the seven N (Bonferroni: each at 1 − 0.05/7),
    # built from the same per-run MSEs as the reported 95 % CI.
    k = stats.t.ppf(1 - 0.025 / len(FULL_N), runs - 1) / stats.t.ppf(0.975, runs - 1)
    for n in FULL_N:
        r = avg[n]
        half = k * (r["mse_hi"] - r["mse"])
        expected = data["floor"] + theory[str(n)]
        assert abs(r["mse"] - expected) <= half, (n, r["mse"], expected, half)
    # It flattens: from 32 to 64 gyros the noise part falls by far less than 2×.
    assert avg[32]["noise"] / avg[64]["noise"] < 1.2


def test_dask_local_cluster_and_local_pool_give_the_same_bits(tmp_path):
    spec = SweepSpec("seed", (1, 2, 4), 2, duration=0.2, seed=5)
    local = run_sweep(spec, tmp_path / "local", workers=2).to_json()
    serial = run_sweep(spec, tmp_path / "serial", workers=1).to_json()
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = run_sweep(spec, tmp_path / "dask", dask=cluster.scheduler_address).to_json()
    assert json.dumps(local) == json.dumps(dask) == json.dumps(serial)


def test_interrupted_sweep_resumes_from_finished_tasks(tmp_path):
    spec = SweepSpec("seed", (1, 2), 2, duration=0.1, methods=("average",))
    first = run_sweep(spec, tmp_path, workers=1).to_json()
    tasks = sorted((tmp_path / "tasks").glob("*.json"))
    assert len(tasks) == 4
    stamps = {p.name: p.stat().st_mtime_ns for p in tasks}
    tasks[1].unlink()
    tasks[2].write_text('{"n": 2, "ru')  # cut short while being written
    time.sleep(0.01)
    again = run_sweep(spec, tmp_path, workers=1).to_json()
    assert json.dumps(first) == json.dumps(again)
    now = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "tasks").glob("*.json")}
    assert now[tasks[0].name] == stamps[tasks[0].name] and now[tasks[3].name] == stamps[tasks[3].name]
    assert now[tasks[1].name] != stamps[tasks[1].name]
    # Another sweep in the same folder is refused.
    from hil.errors import BadInput

    with pytest.raises(BadInput, match="different sweep"):
        run_sweep(SweepSpec("seed", (1, 2), 2, duration=0.2), tmp_path, workers=1)


def hil(*args, timeout=120):
    return subprocess.run([sys.executable, "-c", "import cli; cli.main()", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_sweep_cli_outputs(tmp_path):
    r = hil("sweep", "--scenario", "seed", "--n", "1,4", "--runs", "2", "--duration", "100ms",
            "--methods", "average,ekf", "-o", str(tmp_path), "--workers", "1", "--json")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["version"] == 1 and data["floor"] > 0
    assert {"n", "method", "mse", "mse_lo", "mse_hi", "runs"} <= set(data["rows"][0])
    assert json.loads((tmp_path / "sweep.json").read_text()) == data
    import jsonschema
    from pathlib import Path

    schema = json.loads((Path(__file__).resolve().parents[1] / "docs" / "sweep-schema.json").read_text())
    jsonschema.validate(data, schema)
    assert (tmp_path / "sweep.csv").read_text().splitlines()[0].startswith("n,method,mse,mse_lo,mse_hi,runs")
    assert (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    assert "data:image/png;base64," in (tmp_path / "sweep.html").read_text()


@pytest.mark.parametrize("args, needle", [
    (["--n", "0,2"], "--n"),
    (["--runs", "0"], "--runs"),
    (["--n", "1,x"], "--n"),
    (["--methods", "kalman"], "unknown method 'kalman'"),
    (["--scenario", "moon"], "unknown scenario 'moon'"),
    (["--dask", "tcp://127.0.0.1:9"], "cannot reach the scheduler"),
])
def test_sweep_bad_input(tmp_path, args, needle):
    base = {"--scenario": "seed", "--n": "1", "--runs": "1", "--duration": "100ms"}   # past the 50 ms settle
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    start = 0.0
    if "--dask" in args:  # what this host takes to start a process that loads dask, now
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-c", "import cli, distributed"], check=True)
        start = time.monotonic() - t0
    t0 = time.monotonic()
    r = hil("sweep", *[x for kv in base.items() for x in kv], "-o", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    # the scheduler's connect timeout is 5 s (dask's own default, 30 s, would fail this)
    assert time.monotonic() - t0 < 5.0 + 2 * start + 5.0
