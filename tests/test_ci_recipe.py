"""The CI recipes of docs/ci.md run as written (issue 19).

The GitHub Actions workflow's ``run:`` steps are run, in order, as shell
commands in a fresh temporary checkout (a copy of the repository's files), with
a new venv's ``bin`` first on PATH as ``actions/setup-python`` would put it. The
``uses:`` steps are the runner's (checkout, setup-python, upload-artifact): the
checkout is the copy, and the upload step's paths must all exist. One
adaptation, documented in docs/ci.md: ``pip install`` gets
``--no-deps --no-build-isolation --no-index``, so the install takes the test
environment's packages instead of downloading them. The GitLab job must hold
the same commands in the same order.
"""

import subprocess
from pathlib import Path

import junitparser
import pytest
import yaml

from venvhelpers import child_env, github_steps

ROOT = Path(__file__).resolve().parents[1]
GITLAB = ROOT / "examples" / "ci" / "gitlab-ci.yml"


def test_gitlab_job_runs_the_same_commands():
    runs = [s["run"] for s in github_steps() if "run" in s]
    job = yaml.safe_load(GITLAB.read_text())["gyro-bench"]
    assert job["script"] == runs
    assert job["artifacts"]["reports"]["junit"] == "results/junit.xml"
    assert job["artifacts"]["when"] == "always"
    uses = [s["uses"].split("@")[0] for s in github_steps() if "uses" in s]
    assert uses == ["actions/checkout", "actions/setup-python", "actions/upload-artifact"]


@pytest.fixture
def ci_run(ci_recipe_run):
    """The recipe run once per session (tests/conftest.py); test_plugin.py reuses its venv."""
    return ci_recipe_run


def test_workflow_steps_run_in_a_fresh_directory(ci_run):
    checkout, env_dir, results = ci_run
    names = [n for n, _, _ in results]
    assert names == ["Install", "Warm the kernels", "Record the emulated bench", "Report against the spec"]
    for name, cmd, r in results:
        assert r.returncode == 0, f"{name}: {cmd}\n{r.stdout}\n{r.stderr}"
    # hil is the venv's, installed by the Install step
    r = subprocess.run(["bash", "-c", "command -v hil"], env=child_env(env_dir), capture_output=True, text=True)
    assert Path(r.stdout.strip()).parent == env_dir / "bin"
    # every path the upload step names exists
    (upload,) = [s for s in github_steps() if s.get("uses", "").startswith("actions/upload-artifact")]
    assert upload["if"] == "always()"
    paths = [p for p in upload["with"]["path"].split("\n") if p.strip()]
    assert paths and all((checkout / p).exists() for p in paths), paths
    assert (checkout / "report" / "report.html").stat().st_size > 0


def test_junit_of_the_recipe_has_every_limit(ci_run):
    checkout, env_dir, results = ci_run
    xml = junitparser.JUnitXml.fromfile(str(checkout / "results" / "junit.xml"))
    (suite,) = list(xml)
    assert suite.name == "ci8"
    # 8 gyros × 3 axes against the channel limit, the average of each axis, the improvement of each axis
    assert (xml.tests, xml.failures, xml.errors) == (24 + 3 + 3, 0, 0)
    names = {c.name for c in suite}
    assert {"g07.z.N_deg_per_sqrt_h", "average.y.N_deg_per_sqrt_h", "improvement x k=8.arw_ratio"} <= names
    report_step = next(r for n, _, r in results if n == "Report against the spec")
    assert "report: report/report.html" in report_step.stdout
