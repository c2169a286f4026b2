"""Helpers shared by the plugin and CI recipe tests: a clean virtualenv, a copy of the sources,
and the CI recipe of docs/ci.md run in them (once per session: tests/conftest.py).

The venv is new and empty but for a ``.pth`` file naming the running
environment's site-packages, so the third-party dependencies (numpy, numba,
pytest, pip, setuptools, wheel) are importable and nothing is downloaded; this
checkout itself is not on its path. The package gets in only by being
installed: ``pip install --no-deps --no-build-isolation --no-index``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sysconfig
import venv
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
#: What a checkout of the repository needs to be installed and to run its examples.
SOURCES = ("pyproject.toml", "README.md", "cli.py", "gyrobench_pytest.py", "hil", "drivers", "fusion", "replay",
           "examples")
JUNK = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc", "*.egg-info", "build", ".pytest_cache")
#: The options that keep ``pip install`` offline with the running environment's packages.
OFFLINE_PIP = ("--no-deps", "--no-build-isolation", "--no-index")
GITHUB = ROOT / "examples" / "ci" / "github-actions.yml"
INSTALL = "python -m pip install"


def copy_sources(dest: Path) -> Path:
    """A copy of the repository's files (as a fresh checkout has them) in ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, dest / name, ignore=JUNK)
        else:
            shutil.copy2(p, dest / name)
    return dest


def make_venv(env_dir: Path) -> Path:
    """A new venv that sees the running environment's packages; returns its python."""
    venv.EnvBuilder(with_pip=False, symlinks=True).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "zz_parent_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return py


def child_env(env_dir: Path | None = None) -> dict:
    """The environment of a child process: no PYTHONPATH, the venv's bin first on PATH."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTEST_ADDOPTS", "PYTEST_PLUGINS", "VIRTUAL_ENV")}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    if env_dir is not None:
        env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
        env["VIRTUAL_ENV"] = str(env_dir)
    return env


def github_steps() -> list[dict]:
    """The steps of the GitHub Actions recipe's one job."""
    wf = yaml.safe_load(GITHUB.read_text())
    (job,) = wf["jobs"].values()
    return job["steps"]


def offline(cmd: str) -> str:
    """The one adaptation: pip installs from the checkout with the packages already here."""
    if cmd.startswith(INSTALL + " "):
        return f"{INSTALL} {' '.join(OFFLINE_PIP)} {cmd[len(INSTALL) + 1:]}"
    return cmd


def run_ci_recipe(where: Path):
    """The recipe's ``run:`` steps, in order, in a copy of the sources with a new venv first on
    PATH (what setup-python gives: a python, the package not installed); stops at the first
    failing step. Returns (checkout, venv dir, [(step name, command, completed process)])."""
    checkout = copy_sources(where / "checkout")
    env_dir = where / "venv"
    make_venv(env_dir)
    env = child_env(env_dir)
    results = []
    for step in github_steps():
        if "run" not in step:
            continue
        cmd = offline(step["run"])
        r = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", cmd], cwd=checkout, env=env,
                           capture_output=True, text=True, timeout=600)
        results.append((step.get("name", cmd), cmd, r))
        if r.returncode != 0:
            break
    return checkout, env_dir, results
