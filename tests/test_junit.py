"""Spec results as JUnit XML (issue 19): `hil report --junit`, `hil sweep --spec --junit`.

The XML is read back with junitparser (an independent parser) and validated
against the Jenkins/Ant JUnit schema that GitHub Actions reporters, GitLab and
Jenkins read (tests/data/junit-jenkins.xsd); the numbers in it are compared with
the report's own JSON of the same run.
"""

import json
import math
from pathlib import Path

import junitparser
import pytest
from lxml import etree

import cli

ROOT = Path(__file__).resolve().parents[1]
XSD = etree.XMLSchema(etree.parse(str(ROOT / "tests" / "data" / "junit-jenkins.xsd")))


def run_cli(capsys, *args):
    """`hil ARGS` in this process (the kernels stay loaded); returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def validate(path) -> None:
    doc = etree.parse(str(path))
    assert XSD.validate(doc), XSD.error_log


def cases_of(path) -> dict:
    xml = junitparser.JUnitXml.fromfile(str(path))
    suites = list(xml)
    return xml, suites, {c.name: c for s in suites for c in s}


@pytest.fixture(scope="module")
def demo_log(demo_run):
    d, r, _ = demo_run
    assert r.returncode == 0, r.stderr
    return d / "demo.mcap"


def test_readme_spec_on_the_demo_log_passes_as_junit(demo_log, tmp_path, capsys):
    spec = ROOT / "examples" / "spec-board.toml"
    before = demo_log.read_bytes()
    code, out, err = run_cli(capsys, "report", demo_log, "-o", tmp_path / "r", "--spec", spec,
                             "--junit", tmp_path / "ci" / "results.xml")
    assert code == 0, err
    assert demo_log.read_bytes() == before
    validate(tmp_path / "ci" / "results.xml")
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    xml, suites, cases = cases_of(tmp_path / "ci" / "results.xml")
    channels = [s for s in rep["series"] if s["kind"] == "channel"]
    # 16 channels + the average + the one named channel + the improvement ratio
    assert len(channels) == 16
    assert [s.name for s in suites] == ["static"]
    assert (xml.tests, xml.failures, xml.errors) == (19, 0, 0)
    assert (suites[0].tests, suites[0].failures) == (19, 0)
    props = {p.name: p.value for p in suites[0].properties()}
    assert props["spec"] == str(spec) and props["array"] == "static" and props["log"] == str(demo_log)
    avg = next(s for s in rep["series"] if s["kind"] == "average")
    v = avg["coefficients"][rep["coefficient_method"]]["N_deg_per_sqrt_h"]
    case = cases["average.z.N_deg_per_sqrt_h"]
    assert case.is_passed and case.classname == "static"
    assert f"value = {v!r}\n" in case.system_out and "limits = [max 0.12]" in case.system_out
    assert "limits = [min 0.1, max 0.4]" in cases["g00.z.N_deg_per_sqrt_h"].system_out
    ratio = rep["improvement"]["z"]["table"][-1]["arw_ratio"]
    assert f"value = {ratio!r}\n" in cases["improvement z k=16.arw_ratio"].system_out


def test_failing_spec_gives_failures_with_values_and_exit_1(demo_log, tmp_path, capsys):
    spec = tmp_path / "tight.toml"
    spec.write_text("[limits.channels]\nN_deg_per_sqrt_h = 0.298\n"
                    "[limits.average]\nN_deg_per_sqrt_h = { min = 0.01, max = 0.05 }\n"
                    "[improvement]\nmin_arw_ratio = 3.0\n")
    code, out, err = run_cli(capsys, "report", demo_log, "-o", tmp_path / "r", "--spec", spec,
                             "--junit", tmp_path / "results.xml")
    assert code == 1
    validate(tmp_path / "results.xml")
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    arw = {s["name"]: s["coefficients"][rep["coefficient_method"]]["N_deg_per_sqrt_h"] for s in rep["series"] if s["kind"] == "channel"}
    too_noisy = sorted(n for n, v in arw.items() if v > 0.298)
    assert 0 < len(too_noisy) < 16  # the limit splits the channels
    xml, suites, cases = cases_of(tmp_path / "results.xml")
    assert xml.tests == 16 + 1 + 1
    assert xml.failures == len(too_noisy) + 1 == suites[0].failures
    failed = sorted(name for name, c in cases.items() if not c.is_passed)
    assert failed == sorted([f"{n}.N_deg_per_sqrt_h" for n in too_noisy] + ["average.z.N_deg_per_sqrt_h"])
    for n in too_noisy:
        (res,) = cases[f"{n}.N_deg_per_sqrt_h"].result
        assert isinstance(res, junitparser.Failure) and res.type == "SpecFailed"
        assert res.message == f"{n}.N_deg_per_sqrt_h = {arw[n]!r}, limits [max 0.298]"
    (res,) = cases["average.z.N_deg_per_sqrt_h"].result
    assert "limits [min 0.01, max 0.05]" in res.message
    assert cases["improvement z k=16.arw_ratio"].is_passed
    # the stderr lines are unchanged: one per failing limit, then the summary
    assert err.count("FAIL ") == len(too_noisy) + 1


def test_junit_needs_a_spec_and_never_overwrites_an_input(demo_log, tmp_path, capsys):
    code, out, err = run_cli(capsys, "report", demo_log, "-o", tmp_path / "r", "--junit", tmp_path / "x.xml")
    assert code == 2 and "--junit" in err and "--spec" in err and len(err.strip().splitlines()) == 1
    before = demo_log.read_bytes()
    spec = ROOT / "examples" / "spec-board.toml"
    code, out, err = run_cli(capsys, "report", demo_log, "-o", tmp_path / "r", "--spec", spec, "--junit", demo_log)
    assert code == 2 and str(demo_log) in err and "Traceback" not in err
    assert demo_log.read_bytes() == before
    assert not (tmp_path / "r").exists()  # refused before any work


def test_xml_escapes_names_and_reads_back_exact_numbers(tmp_path):
    from fusion.junit import Check, Suite, write_junit

    checks = (Check('a<b>&"c', "k", 1e-300, None, 2.5, True),
              Check("x", "not_seen", None, 0.1, None, False),
              Check("y", "v", 0.1 + 0.2, 0.0, 0.3, False))
    p = write_junit(tmp_path / "j.xml", [Suite("arr & co", checks, (("note", "<&>"),)), Suite("empty", ())])
    validate(p)
    xml, suites, cases = cases_of(p)
    assert [s.name for s in suites] == ["arr & co", "empty"]
    assert (xml.tests, xml.failures) == (3, 2) and suites[1].tests == 0
    assert cases['a<b>&"c.k'].is_passed
    (res,) = cases["x.not_seen"].result
    assert res.message == "x.not_seen = not identified, limits [min 0.1]"
    # repr round-trips: 0.30000000000000004 is not 0.3, and stays above its max
    (res,) = cases["y.v"].result
    shown = res.message.split(" = ")[1].split(",")[0]
    assert float(shown) == 0.1 + 0.2 and float(shown) > 0.3
    assert {p.name: p.value for p in suites[0].properties()} == {"note": "<&>"}


@pytest.mark.parametrize("bad", [
    '<testsuites><testsuite name="a" tests="1" errors="0"><testcase name="x"/></testsuite></testsuites>',
    '<testsuites><testsuite name="a" tests="1" failures="0" errors="0"><testcase name="x">'
    '<properties><property name="v" value="1"/></properties></testcase></testsuite></testsuites>',
    '<testsuites><testsuite name="a" tests="-1" failures="0" errors="0"/></testsuites>',
])
def test_the_schema_rejects_what_ci_readers_do_not_take(bad):
    assert not XSD.validate(etree.fromstring(bad))


SWEEP_ARGS = ("sweep", "--scenario", "seed", "--n", "1,4", "--runs", "2", "--duration", "0.1s",
              "--methods", "raw,average", "--workers", "1")


def test_sweep_spec_as_junit(tmp_path, capsys):
    spec = tmp_path / "mse.toml"
    spec.write_text("[limits.average]\nmse = { 1 = 1.0, 4 = 1e-9 }\nimprovement = { 4 = { min = 1.5 } }\n"
                    "[limits.raw]\nmse = { 4 = 1.0 }\n")
    code, out, err = run_cli(capsys, *SWEEP_ARGS, "-o", tmp_path / "sw", "--spec", spec,
                             "--junit", tmp_path / "sweep.xml")
    assert code == 1, err
    validate(tmp_path / "sweep.xml")
    data = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    row = {(r["n"], r["method"]): r for r in data["rows"]}
    xml, suites, cases = cases_of(tmp_path / "sweep.xml")
    assert [s.name for s in suites] == ["sweep seed"]
    assert sorted(cases) == ["average.improvement_N4", "average.mse_N1", "average.mse_N4", "raw.mse_N4"]
    assert xml.failures == 1 and not cases["average.mse_N4"].is_passed
    (res,) = cases["average.mse_N4"].result
    assert res.message == f"average.mse_N4 = {row[(4, 'average')]['mse']!r}, limits [max 1e-09]"
    # 4 independent gyros: the average's MSE is well below one gyro's
    assert row[(4, "average")]["improvement"] > 1.5 and cases["average.improvement_N4"].is_passed
    assert f"value = {row[(4, 'average')]['improvement']!r}\n" in cases["average.improvement_N4"].system_out
    assert "FAIL average: mse_N4" in err
    props = {p.name: p.value for p in suites[0].properties()}
    assert props["floor"] == repr(data["floor"]) and props["runs"] == "2"
    assert math.isfinite(float(props["floor"]))


@pytest.mark.parametrize("text, needle", [
    ("[limits.ekff]\nmse = { 4 = 1.0 }\n", "limits.ekff"),
    ("[limits.average]\nmse = { 8 = 1.0 }\n", "limits.average.mse.8"),
    ("[limits.average]\nmse = 1.0\n", "limits.average.mse"),
    ("[limits.average]\nslope = { below = 1 }\n", "limits.average.slope"),
    ("[limits.average]\nmse = { 4 = true }\n", "limits.average.mse.4"),
])
def test_bad_sweep_spec_exits_2_before_running(tmp_path, capsys, text, needle):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    code, out, err = run_cli(capsys, *SWEEP_ARGS, "-o", tmp_path / "sw", "--spec", spec)
    assert code == 2 and needle in err and str(spec) in err, err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "sw").exists()


def test_the_sweep_spec_of_docs_ci_is_valid():
    import re
    import tomllib

    from fusion.sweep import SweepSpec, load_sweep_spec

    text = (ROOT / "docs" / "ci.md").read_text()
    (block,) = re.findall(r"```toml\n(.*?)```", text, re.S)
    spec = load_sweep_spec(tomllib.loads(block), "docs/ci.md",
                           SweepSpec("seed", (1, 16), 2, methods=("raw", "average", "ekf")))
    assert spec["limits"]["average"]["improvement"] == {"16": {"min": 8.0}}
    from hil.errors import BadInput

    with pytest.raises(BadInput, match="limits.average.mse.16: no N = 16"):
        load_sweep_spec(tomllib.loads(block), "docs/ci.md", SweepSpec("seed", (1, 4), 2))
