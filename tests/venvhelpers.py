"""Helpers shared by the plugin and CI recipe tests: a clean virtualenv and a copy of the sources.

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

ROOT = Path(__file__).resolve().parents[1]
#: What a checkout of the repository needs to be installed and to run its examples.
SOURCES = ("pyproject.toml", "README.md", "cli.py", "gyrobench_pytest.py", "hil", "drivers", "fusion", "replay",
           "examples")
JUNK = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc", "*.egg-info", "build", ".pytest_cache")
#: The options that keep ``pip install`` offline with the running environment's packages.
OFFLINE_PIP = ("--no-deps", "--no-build-isolation", "--no-index")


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


def install(py: Path, src: Path) -> None:
    r = subprocess.run([py, "-m", "pip", "install", "--quiet", *OFFLINE_PIP, str(src)],
                       capture_output=True, text=True, cwd=src.parent, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def child_env(env_dir: Path | None = None) -> dict:
    """The environment of a child process: no PYTHONPATH, the venv's bin first on PATH."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTEST_ADDOPTS", "PYTEST_PLUGINS", "VIRTUAL_ENV")}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    if env_dir is not None:
        env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
        env["VIRTUAL_ENV"] = str(env_dir)
    return env
