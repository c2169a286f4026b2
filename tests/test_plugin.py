"""The pytest plugin (issue 19): the example project run from a clean venv, and determinism.

The example project (examples/pytest-plugin) is copied to a temporary folder
and run with pytest from a new virtualenv into which the package is installed
from a copy of this source tree (``pip install --no-deps --no-build-isolation``,
so nothing is downloaded): the venv of the CI recipe's run (tests/conftest.py),
built once for both. The venv has no access to this checkout; its third-
party dependencies (numpy, numba, ...) are those of the running environment,
reached through a ``.pth`` file. One example test fails on purpose; it must fail
naming the limit it breaks.
"""

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import gyrobench_pytest as plugin
from venvhelpers import JUNK, child_env

pytest_plugins = ["pytester"]

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "pytest-plugin"


@pytest.fixture(scope="module")
def example_run(ci_recipe_run, tmp_path_factory):
    """The example project run from the venv of the CI recipe (tests/conftest.py): a new venv into
    which only the package was installed, from a copy of the sources (the recipe's Install step)."""
    checkout, env_dir, results = ci_recipe_run
    assert results and results[0][0] == "Install" and results[0][2].returncode == 0, \
        results[0][2].stderr if results else "the CI recipe ran no step"
    where = tmp_path_factory.mktemp("plugin")
    py = env_dir / "bin" / "python"
    env = child_env()
    # the package comes from the venv, not from this checkout
    r = subprocess.run([py, "-c", "import cli, gyrobench_pytest, hil, importlib.metadata as m; "
                        "print(hil.__file__); print(cli.__file__); "
                        "print([e.value for e in m.entry_points(group='pytest11') if e.name == 'gyrobench'])"],
                       capture_output=True, text=True, cwd=where, env=env, check=True)
    files = r.stdout.splitlines()
    assert all(Path(f).resolve().is_relative_to(env_dir.resolve()) for f in files[:2]), files
    assert files[2] == "['gyrobench_pytest']"
    project = where / "project"
    shutil.copytree(EXAMPLE, project, ignore=JUNK)
    junit = where / "example-results.xml"
    r = subprocess.run([py, "-m", "pytest", "-p", "no:cacheprovider", "-rA", f"--junitxml={junit}"],
                       capture_output=True, text=True, cwd=project, env=env, timeout=600)
    return r, junit, project


def test_example_project_runs_from_a_clean_venv(example_run):
    r, junit, project = example_run
    out = r.stdout + r.stderr
    assert r.returncode == 1, out  # exactly the failure made on purpose
    m = re.search(r"(\d+) failed, (\d+) passed", out)
    assert m and (int(m[1]), int(m[2])) == (1, 5), out
    assert "FAILED tests/test_board.py::test_average_meets_the_tight_spec" in out
    for name in ("test_driver_identifies_every_chip_behind_the_mux", "test_driver_reads_a_static_rate_near_zero",
                 "test_driver_sees_the_configured_nack", "test_median_fusion_tracks_the_truth",
                 "test_board_meets_its_spec"):
        assert f"PASSED tests/test_board.py::{name}" in out, out


def test_the_failure_names_the_limit_and_the_value(example_run):
    import junitparser

    r, junit, project = example_run
    xml = junitparser.JUnitXml.fromfile(str(junit))
    cases = {c.name: c for s in xml for c in s}
    (res,) = cases["test_average_meets_the_tight_spec"].result
    text = res.text or ""
    assert f"of {project / 'specs' / 'tight.toml'} failed" in text
    # one line per axis of the average: value and the limit broken
    lines = re.findall(r"average\.([xyz])\.N_deg_per_sqrt_h = ([0-9.e-]+), limits \[max 0\.05\]", text)
    assert [a for a, _ in lines] == ["x", "y", "z"], text
    # a 4-gyro average of 0.3 °/√h parts: about 0.15 °/√h, three times the limit
    assert all(0.1 < float(v) < 0.2 for _, v in lines), lines


def test_every_fixture_is_used_by_the_example():
    text = (EXAMPLE / "tests" / "test_board.py").read_text()
    for name in ("emulated_bench", "recorded_log", "gyro_report"):
        assert re.search(rf"def test_\w+\([^)]*\b{name}\b", text), name
    assert "@pytest.mark.gyro_spec(" in text


# ----------------------------------------------------------------------------- in this process

CONFIG = {
    "bench": {"name": "det"},
    "buses": {"main": "emulated"},
    "gyros": [{"name": "g0", "part": "MPU-6050", "address": 0x68, "odr_hz": 200},
              {"name": "g1", "part": "ICM-42688-P", "address": 0x69, "odr_hz": 200}],
    "emulation": {"scenario": "static", "seed": 5, "clock": "virtual"},
}


def _samples(log):
    from replay.reader import LogReader

    with LogReader(log) as r:
        blocks = list(r.blocks())
        truth = list(r.truth())
    return (np.concatenate([b.t_ns for b in blocks]), np.concatenate([b.raw for b in blocks]),
            np.concatenate([b.status for b in blocks]), np.concatenate([t.values for t in truth]))


def test_same_seed_same_bits_whatever_the_block_size(tmp_path):
    logs = {block: plugin.record_virtual(plugin.config_file(CONFIG, tmp_path / f"c{i}", seed=5),
                                         tmp_path / f"{i}.mcap", 3.0, block=block)
            for i, block in enumerate(("5ms", "10ms", "250ms", "1s"))}
    ref = _samples(logs["10ms"])
    assert ref[0].shape[0] == 600 and ref[1].shape[1] == 6
    assert np.ptp(ref[1]) > 0  # noise is there: equal bits are not equal zeros
    for block, log in logs.items():
        got = _samples(log)
        for a, b in zip(ref, got):
            np.testing.assert_array_equal(a, b, err_msg=block)
    other = _samples(plugin.record_virtual(plugin.config_file(CONFIG, tmp_path / "c9", seed=6),
                                           tmp_path / "9.mcap", 3.0))
    assert not np.array_equal(ref[1], other[1])  # another seed, other bits


def test_dict_and_file_configs_give_the_same_log(tmp_path):
    import tomli_w

    f = tmp_path / "bench.toml"
    f.write_text(tomli_w.dumps(CONFIG))
    a = _samples(plugin.record_virtual(plugin.config_file(CONFIG, tmp_path / "d"), tmp_path / "a.mcap", 1.0))
    b = _samples(plugin.record_virtual(plugin.config_file(f, tmp_path / "e"), tmp_path / "b.mcap", 1.0))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


SERIAL = {"serial": [{"name": "adc4", "port": "/dev/null", "mode": "binary", "channels": 4, "format": "int16",
                      "rate": 1000.0, "rows": 10, "scale": 1e-4, "units": "rad/s"}],
          "emulation": {"scenario": "static", "seed": 1}}
SERIAL_TEST = f"""
import serial
from drivers.serial_protocol import FrameDecoder

CFG = {SERIAL!r}

def test_pty(emulated_bench):
    dev = emulated_bench(CFG)
    dec = FrameDecoder(4, "int16", max_rows=10, synced=False)
    rows = 0
    with serial.Serial(dev.path, timeout=0.5) as port:
        for _ in range(40):
            rows += dec.feed(port.read(4096)).samples.shape[0]
            if rows >= 200:
                break
    assert rows >= 200
"""


def test_emulated_bench_serves_a_serial_config_on_a_pty(pytester):
    """The fixture through pytest itself: frames arrive on the pty, and the device stops after the test."""
    pytester.makepyfile(test_serial=SERIAL_TEST)
    res = pytester.runpytest_inprocess("-p", "no:cacheprovider")
    res.assert_outcomes(passed=1)


def test_recorded_log_refuses_a_serial_config(tmp_path):
    from hil.errors import BadInput

    with pytest.raises(BadInput, match="real time"):
        plugin.record_virtual(plugin.config_file(SERIAL, tmp_path), tmp_path / "s.mcap", 1.0)
    assert not (tmp_path / "s.mcap").exists()


def test_gyro_report_assertions_name_the_limit(tmp_path):
    """assert_within and assert_spec on a report's data: the message has the series, key, value and limit."""
    from fusion.junit import report_checks

    def series(name, kind, axis, n):
        return {"name": name, "kind": kind, "axis": axis, "coefficients": {"fit": {"N_deg_per_sqrt_h": n}}}

    data = {"array": "b", "log": "x.mcap", "coefficient_method": "fit", "improvement": {},
            "series": [series("g0.z", "channel", "z", 0.31), series("g1.z", "channel", "z", 0.45),
                       series("average", "average", "z", 0.27)]}
    spec = {"limits": {"channels": {"N_deg_per_sqrt_h": 0.4}}}
    rep = plugin.GyroReport(data, tmp_path, "spec.toml", report_checks(data, spec, "spec.toml"))
    assert rep.assert_within("g0.z", "N_deg_per_sqrt_h", max=0.4) == 0.31
    assert rep.coefficient("average", "N_deg_per_sqrt_h", axis="z") == 0.27
    with pytest.raises(AssertionError, match=r"^average\.z\.N_deg_per_sqrt_h = 0\.27, limits \[min 0\.3\]$"):
        rep.assert_within("average", "N_deg_per_sqrt_h", axis="z", min=0.3)
    with pytest.raises(AssertionError) as e:
        rep.assert_spec()
    assert str(e.value) == ("1 of 2 limit(s) of spec.toml failed:\n"
                            "  g1.z.N_deg_per_sqrt_h = 0.45, limits [max 0.4]")
    with pytest.raises(KeyError, match="g7.z"):
        rep.coefficient("g7.z", "N_deg_per_sqrt_h")
    assert "1 of 2 failed" in repr(rep)
